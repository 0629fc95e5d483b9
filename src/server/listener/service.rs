//! The hyper service of one connection: each request's body timed, the request counted as
//! busy until its response body is sent, and the router's answer to a body that timed out
//! replaced by one 408.

use std::convert::Infallible;
use std::future::Future;
use std::pin::Pin;
use std::sync::Arc;
use std::task::{Context, Poll};

use axum::body::{Body, Bytes};
use axum::http::{header, HeaderValue, Request, Response};
use axum::response::IntoResponse;
use axum::Router;
use hyper::body::{Frame, Incoming, SizeHint};
use tower::ServiceExt;

use super::body::{BodyLimits, Expired, TimedBody};
use super::conn::{RequestGuard, Watch};
use crate::server::error::ApiError;

pub struct ConnService {
    pub router: Router,
    pub watch: Arc<Watch>,
    pub body: BodyLimits,
}

impl hyper::service::Service<Request<Incoming>> for ConnService {
    type Response = Response<TrackedBody>;
    type Error = Infallible;
    type Future = Pin<Box<dyn Future<Output = Result<Self::Response, Infallible>> + Send>>;

    fn call(&self, req: Request<Incoming>) -> Self::Future {
        let guard = self.watch.begin_request();
        let expired = Expired::default();
        let req = req.map(|b| Body::new(TimedBody::new(b, self.body, expired.clone())));
        let router = self.router.clone();
        Box::pin(async move {
            let Ok(response) = router.oneshot(req).await;
            let response = match expired.get() {
                // Whatever the handler made of the failed read (400, 413...), the cause was
                // the client's pace; and the unread rest of the body ends the connection.
                Some(why) => {
                    let mut r = ApiError::BodyTimeout(why.clone()).into_response();
                    r.headers_mut().insert(header::CONNECTION, HeaderValue::from_static("close"));
                    r
                }
                None => response,
            };
            Ok(response.map(|inner| TrackedBody { inner, _guard: guard }))
        })
    }
}

/// A response body that keeps its request busy (no idle timeout, not evictable) until it
/// is sent or dropped: an SSE stream stays busy for as long as it is open.
pub struct TrackedBody {
    inner: Body,
    _guard: RequestGuard,
}

impl hyper::body::Body for TrackedBody {
    type Data = Bytes;
    type Error = axum::Error;

    fn poll_frame(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<Option<Result<Frame<Bytes>, axum::Error>>> {
        Pin::new(&mut self.inner).poll_frame(cx)
    }

    fn is_end_stream(&self) -> bool {
        self.inner.is_end_stream()
    }

    fn size_hint(&self) -> SizeHint {
        self.inner.size_hint()
    }
}
