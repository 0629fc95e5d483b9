//! Response bodies written while they are sent. A producer runs on a blocking thread and
//! writes into a [`ChunkWriter`], whose 64 KiB chunks go through a bounded channel to the
//! body: an export of any size holds a few chunks in memory, a client that reads slowly
//! slows the producer down (it waits for room in the channel), and a client that hangs up
//! stops it at its next chunk.

use std::io::{self, Write};

use axum::body::{Body, Bytes};
use axum::http::header::CONTENT_TYPE;
use axum::response::{IntoResponse, Response};
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;

/// Bytes a chunk carries (the last one may be shorter).
pub const CHUNK_BYTES: usize = 64 * 1024;
/// Chunks waiting for the connection: enough to keep a fast socket busy while the
/// producer writes the next one.
const CHUNKS_QUEUED: usize = 4;

type Chunk = io::Result<Bytes>;

/// An `io::Write` that hands its bytes to the response body in [`CHUNK_BYTES`] chunks,
/// waiting while the body's queue is full. Only for a blocking thread.
pub struct ChunkWriter {
    buf: Vec<u8>,
    tx: mpsc::Sender<Chunk>,
    hung_up: bool,
}

impl ChunkWriter {
    fn new(tx: mpsc::Sender<Chunk>) -> ChunkWriter {
        ChunkWriter { buf: Vec::with_capacity(CHUNK_BYTES), tx, hung_up: false }
    }

    fn send(&mut self) -> io::Result<()> {
        if self.buf.is_empty() {
            return Ok(());
        }
        let chunk = std::mem::replace(&mut self.buf, Vec::with_capacity(CHUNK_BYTES));
        self.tx.blocking_send(Ok(Bytes::from(chunk))).map_err(|_| {
            self.hung_up = true;
            io::Error::new(io::ErrorKind::BrokenPipe, "the client stopped reading the response")
        })
    }
}

impl Write for ChunkWriter {
    fn write(&mut self, data: &[u8]) -> io::Result<usize> {
        if self.buf.len() + data.len() > CHUNK_BYTES {
            self.send()?;
        }
        self.buf.extend_from_slice(data);
        Ok(data.len())
    }

    fn flush(&mut self) -> io::Result<()> {
        self.send()
    }
}

/// A 200 response of `content_type` whose body `produce` writes on a blocking thread.
/// If `produce` fails for any other reason than the client hanging up, the body ends with
/// an error, so the client sees a broken transfer rather than a short document.
pub fn streamed_response<F>(content_type: &'static str, produce: F) -> Response
where
    F: FnOnce(&mut ChunkWriter) -> io::Result<()> + Send + 'static,
{
    let (tx, rx) = mpsc::channel::<Chunk>(CHUNKS_QUEUED);
    tokio::task::spawn_blocking(move || {
        let mut w = ChunkWriter::new(tx);
        let written = produce(&mut w).and_then(|()| w.flush());
        match written {
            Err(_) if w.hung_up => tracing::debug!("a streamed response was abandoned by its client"),
            Err(e) => {
                tracing::error!(error = %e, "a streamed response failed");
                let _ = w.tx.blocking_send(Err(e));
            }
            Ok(()) => {}
        }
    });
    ([(CONTENT_TYPE, content_type)], Body::from_stream(ReceiverStream::new(rx))).into_response()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn chunks_are_full_until_the_last_and_carry_every_byte() {
        let (tx, mut rx) = mpsc::channel(1024);
        let mut w = ChunkWriter::new(tx);
        let data: Vec<u8> = (0..3 * CHUNK_BYTES + 123).map(|i| (i % 251) as u8).collect();
        for piece in data.chunks(1000) {
            w.write_all(piece).unwrap();
        }
        w.flush().unwrap();
        drop(w);
        let mut got = Vec::new();
        let mut sizes = Vec::new();
        while let Ok(chunk) = rx.try_recv() {
            let chunk = chunk.unwrap();
            sizes.push(chunk.len());
            got.extend_from_slice(&chunk);
        }
        assert_eq!(got, data);
        assert!(sizes[..sizes.len() - 1].iter().all(|&n| n <= CHUNK_BYTES && n > CHUNK_BYTES - 1000), "{sizes:?}");
    }

    #[test]
    fn a_hung_up_client_stops_the_producer() {
        let (tx, rx) = mpsc::channel(CHUNKS_QUEUED);
        drop(rx);
        let mut w = ChunkWriter::new(tx);
        let mut written = 0;
        let err = loop {
            match w.write_all(&[b'x'; 1000]) {
                Ok(()) => written += 1000,
                Err(e) => break e,
            }
        };
        assert_eq!(err.kind(), io::ErrorKind::BrokenPipe);
        assert!(w.hung_up);
        assert!(written <= CHUNK_BYTES, "{written} bytes accepted after the client had gone");
    }
}
