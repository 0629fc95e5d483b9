//! The server's implementation of the viewer's [`SessionGraphs`]: sessions from the
//! service's registry, thumbnails from its session store (read on demand, so a restart
//! keeps them and nothing is loaded at restore), query embeddings through the engine
//! queue (so a localisation waits its turn with the frames and obeys the same limits).

use std::sync::Arc;

use crate::graph::mapper::Mapper;
use crate::service::{ingest, Service, ServiceError};
use crate::store::StoreError;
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
    fn with_mapper<R>(&self, session: &str, f: impl FnOnce(&Mapper) -> R) -> Result<R, ViewerError> {
        let entry = self.service.session(session).map_err(|e| match e {
            ServiceError::SessionNotFound(id) => ViewerError::SessionNotFound(id),
            other => ViewerError::Service(other),
        })?;
        let live = entry.lock();
        Ok(f(live.session.mapper()))
    }

    async fn thumbnail(&self, session: &str, frame_id: &str) -> Result<Option<Vec<u8>>, ViewerError> {
        let Some(seq) = self.with_mapper(session, |m| m.place_index(frame_id))? else { return Ok(None) };
        let (store, id) = (self.service.store().clone(), session.to_string());
        let read = tokio::task::spawn_blocking(move || store.thumbnail(&id, seq as u64))
            .await
            .map_err(|e| ServiceError::Internal(format!("thumbnail read task failed: {e}")))?;
        match read {
            Ok(jpeg) => Ok(jpeg),
            // A damaged preview costs the viewer a placeholder, like a missing one.
            Err(e @ (StoreError::Corrupt { .. } | StoreError::Encode { .. })) => {
                tracing::warn!(session, frame_id, error = %e, "unreadable thumbnail; answered as missing");
                Ok(None)
            }
            Err(e) => Err(ServiceError::Store(e).into()),
        }
    }

    async fn embed_query(&self, session: &str, query: QueryImage) -> Result<QueryVectors, ViewerError> {
        let entry = self.service.session(session)?;
        let v = ingest::embed_query(&self.service, &entry, query.image, query.detections).await?;
        Ok(QueryVectors { place: v.place, objects: v.objects })
    }
}
