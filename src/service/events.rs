//! Per-session event log for `/events`: graph deltas get sequential ids (1, 2, ...) in
//! apply order; the newest `capacity` stay in a ring so a client reconnecting with
//! `Last-Event-ID` gets what it missed, and live subscribers get each new one.

use std::collections::VecDeque;
use std::sync::{Arc, Mutex};

use tokio::sync::broadcast;

use crate::service::delta::FrameDelta;

#[derive(Clone, Debug)]
pub struct Event {
    pub id: u64,
    /// The delta as JSON.
    pub data: Arc<str>,
}

struct Ring {
    next_id: u64,
    events: VecDeque<Event>,
    tx: Option<broadcast::Sender<Event>>,
}

pub struct EventLog {
    ring: Mutex<Ring>,
    capacity: usize,
}

/// What a new subscriber gets: the stored events after its last id, then the live feed.
pub struct Subscription {
    pub backlog: Vec<Event>,
    /// None once the session is deleted.
    pub live: Option<broadcast::Receiver<Event>>,
    /// The oldest requested event had already left the ring.
    pub gap: bool,
}

impl EventLog {
    pub fn new(capacity: usize) -> EventLog {
        EventLog::resume(capacity, 0)
    }

    /// A log whose next id follows `applied` earlier events (a session restored from the
    /// store: those events are gone, but their ids are not reused).
    pub fn resume(capacity: usize, applied: u64) -> EventLog {
        let capacity = capacity.max(1);
        let (tx, _) = broadcast::channel(capacity);
        EventLog {
            ring: Mutex::new(Ring {
                next_id: applied + 1,
                events: VecDeque::with_capacity(capacity.min(4096)),
                tx: Some(tx),
            }),
            capacity,
        }
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, Ring> {
        self.ring.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// Assigns the next id, builds the delta with it, stores and broadcasts it.
    pub fn push(&self, make: impl FnOnce(u64) -> FrameDelta) -> FrameDelta {
        let mut ring = self.lock();
        let id = ring.next_id;
        ring.next_id += 1;
        let delta = make(id);
        let data: Arc<str> = serde_json::to_string(&delta).unwrap_or_else(|e| format!("{{\"error\":\"{e}\"}}")).into();
        let event = Event { id, data };
        if ring.events.len() == self.capacity {
            ring.events.pop_front();
        }
        ring.events.push_back(event.clone());
        if let Some(tx) = &ring.tx {
            // No subscribers is fine: the ring keeps it.
            let _ = tx.send(event);
        }
        delta
    }

    pub fn last_id(&self) -> Option<u64> {
        let ring = self.lock();
        (ring.next_id > 1).then(|| ring.next_id - 1)
    }

    /// Events after `after` (all stored ones when None) and a live receiver, taken under
    /// one lock so nothing falls between the two.
    pub fn subscribe(&self, after: Option<u64>) -> Subscription {
        let ring = self.lock();
        let after = after.unwrap_or(0);
        let backlog: Vec<Event> = ring.events.iter().filter(|e| e.id > after).cloned().collect();
        let oldest = ring.events.front().map_or(ring.next_id, |e| e.id);
        Subscription {
            backlog,
            live: ring.tx.as_ref().map(|tx| tx.subscribe()),
            gap: after + 1 < oldest && after + 1 < ring.next_id,
        }
    }

    /// Ends every live subscription (the session was deleted).
    pub fn close(&self) {
        self.lock().tx = None;
    }
}
