//! The store's semantics without a disk: for tests, and for running without persistence.
//! Values are kept as clones, so what `load` returns cannot alias the caller's state.

use std::collections::HashMap;
use std::sync::{Mutex, MutexGuard};

use crate::graph::mapper::{FrameInput, Mapper};
use crate::store::{Append, Salvage, SessionMeta, SessionStore, SessionSummary, Snapshot, StoreError, StoredSession};

struct Entry {
    meta: SessionMeta,
    last_active_ms: u64,
    log: Vec<FrameInput>,
    snapshot: Option<Snapshot>,
    /// JPEG previews by place index.
    thumbnails: HashMap<u64, Vec<u8>>,
}

#[derive(Default)]
pub struct MemoryStore {
    sessions: Mutex<HashMap<String, Entry>>,
}

impl MemoryStore {
    pub fn new() -> MemoryStore {
        MemoryStore::default()
    }

    fn sessions(&self) -> MutexGuard<'_, HashMap<String, Entry>> {
        self.sessions.lock().unwrap_or_else(|e| e.into_inner())
    }
}

impl SessionStore for MemoryStore {
    fn create(&self, meta: &SessionMeta) -> Result<(), StoreError> {
        let mut sessions = self.sessions();
        if sessions.contains_key(&meta.id) {
            return Err(StoreError::SessionExists(meta.id.clone()));
        }
        sessions.insert(
            meta.id.clone(),
            Entry {
                meta: meta.clone(),
                last_active_ms: meta.created_at_ms,
                log: Vec::new(),
                snapshot: None,
                thumbnails: HashMap::new(),
            },
        );
        Ok(())
    }

    fn update_meta(&self, meta: &SessionMeta) -> Result<(), StoreError> {
        let mut sessions = self.sessions();
        let entry = sessions.get_mut(&meta.id).ok_or_else(|| StoreError::SessionNotFound(meta.id.clone()))?;
        entry.meta = meta.clone();
        Ok(())
    }

    fn append_many(&self, appends: &[Append<'_>]) -> Vec<Result<(), StoreError>> {
        let mut sessions = self.sessions();
        appends
            .iter()
            .map(|a| {
                let entry = sessions.get_mut(a.id).ok_or_else(|| StoreError::SessionNotFound(a.id.to_string()))?;
                let stored = entry.log.len() as u64;
                if stored != a.first_seq {
                    return Err(StoreError::OutOfOrder { session: a.id.to_string(), stored, first_seq: a.first_seq });
                }
                entry.log.extend_from_slice(a.frames);
                let previews = (a.first_seq..).zip(a.thumbnails.iter().take(a.frames.len()));
                entry.thumbnails.extend(previews.filter_map(|(seq, t)| t.map(|jpeg| (seq, jpeg.to_vec()))));
                entry.last_active_ms = entry.last_active_ms.max(a.now_ms);
                Ok(())
            })
            .collect()
    }

    fn put_thumbnails(&self, id: &str, thumbnails: &[(u64, &[u8])]) -> Result<(), StoreError> {
        let mut sessions = self.sessions();
        let entry = sessions.get_mut(id).ok_or_else(|| StoreError::SessionNotFound(id.to_string()))?;
        let stored = entry.log.len() as u64;
        if let Some(&(seq, _)) = thumbnails.iter().find(|(seq, _)| *seq >= stored) {
            return Err(StoreError::OutOfOrder { session: id.to_string(), stored, first_seq: seq });
        }
        entry.thumbnails.extend(thumbnails.iter().map(|&(seq, jpeg)| (seq, jpeg.to_vec())));
        Ok(())
    }

    fn thumbnail(&self, id: &str, seq: u64) -> Result<Option<Vec<u8>>, StoreError> {
        Ok(self.sessions().get(id).and_then(|e| e.thumbnails.get(&seq).cloned()))
    }

    fn save_snapshot(&self, id: &str, mapper: &Mapper) -> Result<(), StoreError> {
        let mut sessions = self.sessions();
        let entry = sessions.get_mut(id).ok_or_else(|| StoreError::SessionNotFound(id.to_string()))?;
        let frames = mapper.places().len() as u64;
        let stored = entry.log.len() as u64;
        if frames > stored {
            return Err(StoreError::OutOfOrder { session: id.to_string(), stored, first_seq: frames });
        }
        if entry.snapshot.as_ref().is_none_or(|s| s.frames < frames) {
            entry.snapshot = Some(Snapshot { frames, mapper: mapper.clone() });
        }
        Ok(())
    }

    fn load(&self, id: &str) -> Result<Option<StoredSession>, StoreError> {
        let sessions = self.sessions();
        Ok(sessions.get(id).map(|e| {
            let start = e.snapshot.as_ref().map_or(0, |s| s.frames as usize);
            StoredSession {
                meta: e.meta.clone(),
                frames: e.log.len() as u64,
                last_active_ms: e.last_active_ms,
                snapshot: e.snapshot.clone(),
                tail: e.log[start..].to_vec(),
            }
        }))
    }

    fn list(&self) -> Result<Vec<SessionSummary>, StoreError> {
        let mut all: Vec<SessionSummary> = self
            .sessions()
            .values()
            .map(|e| SessionSummary {
                id: e.meta.id.clone(),
                frames: e.log.len() as u64,
                created_at_ms: e.meta.created_at_ms,
                last_active_ms: e.last_active_ms,
            })
            .collect();
        all.sort_by(|a, b| (a.created_at_ms, &a.id).cmp(&(b.created_at_ms, &b.id)));
        Ok(all)
    }

    fn delete(&self, id: &str) -> Result<bool, StoreError> {
        Ok(self.sessions().remove(id).is_some())
    }

    fn salvage(&self, id: &str) -> Result<Option<Salvage>, StoreError> {
        Ok(self.sessions().get(id).map(|e| Salvage {
            id: id.to_string(),
            meta: Ok(e.meta.clone()),
            frames_recorded: Some(e.log.len() as u64),
            last_active_ms: Some(e.last_active_ms),
            frames: (0u64..).zip(e.log.iter().cloned().map(Ok)).collect(),
        }))
    }
}
