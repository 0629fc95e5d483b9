//! [`SessionGraphs`] over the server's own state: sessions from the registry, thumbnails
//! from a [`ThumbnailStore`] the ingest path fills, query embeddings from the engine queue
//! (so a localisation waits its turn with the frames and obeys the same limits).

use std::sync::Arc;

use axum::http::StatusCode;

use crate::graph::mapper::Mapper;
use crate::server::error::ApiError;
use crate::server::ingest::{check_frames, RawFrame};
use crate::server::state::SharedState;
use crate::viewer::routes::{QueryImage, QueryVectors, SessionGraphs, ViewerError};
use crate::viewer::thumbnail::ThumbnailStore;

/// The name the query image is validated under (it appears in error messages only).
const QUERY_FRAME_ID: &str = "query";

#[derive(Clone)]
pub struct AppGraphs {
    pub app: SharedState,
    pub thumbnails: Arc<ThumbnailStore>,
}

impl AppGraphs {
    pub fn new(app: SharedState, thumbnails: Arc<ThumbnailStore>) -> AppGraphs {
        AppGraphs { app, thumbnails }
    }
}

fn service_error(e: ApiError) -> ViewerError {
    ViewerError::Service {
        status: e.status(),
        error_type: e.error_type().to_string(),
        message: e.to_string(),
    }
}

impl SessionGraphs for AppGraphs {
    fn with_mapper<R>(&self, session: &str, f: impl FnOnce(&Mapper) -> R) -> Option<R> {
        let entry = self.app.session(session).ok()?;
        let live = entry.lock();
        Some(f(live.session.mapper()))
    }

    fn thumbnail(&self, session: &str, frame_id: &str) -> Option<Arc<[u8]>> {
        self.thumbnails.get(session, frame_id)
    }

    async fn embed_query(
        &self,
        session: &str,
        query: QueryImage,
    ) -> Result<QueryVectors, ViewerError> {
        let entry = self.app.session(session).map_err(service_error)?;
        let box_source = entry.lock().session.config.box_source;
        let raw = RawFrame {
            frame_id: QUERY_FRAME_ID.to_string(),
            image: query.image,
            detections: query.detections,
        };
        let mut checked = check_frames(&self.app.limits, box_source, vec![raw])
            .await
            .map_err(service_error)?;
        let prepared = checked
            .pop()
            .map(|c| c.prepared)
            .ok_or_else(|| service_error(ApiError::Internal("query frame vanished".into())))?;
        let rx = self
            .app
            .engine
            .submit(vec![prepared], None, |result| result.map(|out| out.vectors))
            .map_err(|e| service_error(e.into()))?;
        let vectors = rx
            .await
            .map_err(|_| service_error(ApiError::NotReady("the engine stopped".into())))?
            .map_err(|e| service_error(e.into()))?;
        let v = vectors.into_iter().next().ok_or(ViewerError::Service {
            status: StatusCode::INTERNAL_SERVER_ERROR,
            error_type: "internal".into(),
            message: "the model returned no vectors for the query".into(),
        })?;
        Ok(QueryVectors {
            place: v.place,
            objects: v.objects,
        })
    }
}
