//! The server's implementation of the viewer's [`SessionGraphs`]: sessions from the
//! service's registry, thumbnails from its store, query embeddings through the engine
//! queue (so a localisation waits its turn with the frames and obeys the same limits).

use std::sync::Arc;

use crate::graph::mapper::Mapper;
use crate::service::{ingest, Service};
use crate::viewer::routes::{QueryImage, QueryVectors, SessionGraphs, ViewerError};

#[derive(Clone)]
pub struct ServiceGraphs {
    service: Arc<Service>,
}

impl ServiceGraphs {
    pub fn new(service: Arc<Service>) -> ServiceGraphs {
        ServiceGraphs { service }
    }
}

impl SessionGraphs for ServiceGraphs {
    fn with_mapper<R>(&self, session: &str, f: impl FnOnce(&Mapper) -> R) -> Option<R> {
        let entry = self.service.session(session).ok()?;
        let live = entry.lock();
        Some(f(live.session.mapper()))
    }

    fn thumbnail(&self, session: &str, frame_id: &str) -> Option<Arc<[u8]>> {
        self.service.thumbnails.get(session, frame_id)
    }

    async fn embed_query(&self, session: &str, query: QueryImage) -> Result<QueryVectors, ViewerError> {
        let entry = self.service.session(session)?;
        let v = ingest::embed_query(&self.service, &entry, query.image, query.detections).await?;
        Ok(QueryVectors { place: v.place, objects: v.objects })
    }
}
