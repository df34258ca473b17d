//! The TCP listener the server runs on. hyper answers requests it cannot
//! parse (a head beyond its limits, a malformed content-length, a bad request
//! line) by itself, before any handler or middleware runs, with an empty
//! body. Each connection is wrapped so that such an automatic answer leaves as
//! problem+json like every other error.

use std::io;
use std::net::SocketAddr;
use std::pin::Pin;
use std::task::{Context, Poll, ready};

use axum::http::StatusCode;
use tokio::io::{AsyncRead, AsyncWrite, ReadBuf};
use tokio::net::{TcpListener, TcpStream};

use crate::service::http::error::{PROBLEM_JSON, ServiceError};

pub struct ProblemListener(pub TcpListener);

impl axum::serve::Listener for ProblemListener {
    type Io = ProblemIo<TcpStream>;
    type Addr = SocketAddr;

    async fn accept(&mut self) -> (Self::Io, Self::Addr) {
        let (stream, addr) = axum::serve::Listener::accept(&mut self.0).await;
        (
            ProblemIo {
                inner: stream,
                replacement: None,
            },
            addr,
        )
    }

    fn local_addr(&self) -> io::Result<SocketAddr> {
        self.0.local_addr()
    }
}

pub struct ProblemIo<S> {
    inner: S,
    replacement: Option<Replacement>,
}

/// A problem response written in place of hyper's automatic head.
struct Replacement {
    bytes: Vec<u8>,
    written: usize,
    /// How many of hyper's bytes it stands for.
    replaces: usize,
}

/// hyper's automatic answer to an unparsable request: a status it uses for
/// parse errors, no content-type and no body. Every response of our own
/// router carries a content-type (errors are problem+json), so nothing else
/// matches. Returns the error and the length of the head.
fn automatic_error(buf: &[u8]) -> Option<(ServiceError, usize)> {
    let rest = buf.strip_prefix(b"HTTP/1.1 ")?;
    let error = match rest.get(..4)? {
        b"400 " => ServiceError::MalformedHttp,
        b"414 " => ServiceError::UriTooLong,
        b"431 " => ServiceError::HeadTooLarge,
        _ => return None,
    };
    let end = buf.windows(4).position(|w| w == b"\r\n\r\n")? + 4;
    let head = String::from_utf8_lossy(&buf[..end]).to_ascii_lowercase();
    let empty = head.contains("\r\ncontent-length: 0\r\n") && !head.contains("\r\ncontent-type:");
    empty.then_some((error, end))
}

fn problem_bytes(error: ServiceError) -> Vec<u8> {
    let status: StatusCode = error.status();
    let body = serde_json::to_vec(&error.into_problem()).expect("a problem body serialises");
    let mut bytes = format!(
        "HTTP/1.1 {} {}\r\ncontent-type: {PROBLEM_JSON}\r\ncontent-length: {}\r\n\
         connection: close\r\n\r\n",
        status.as_u16(),
        status.canonical_reason().unwrap_or("Error"),
        body.len()
    )
    .into_bytes();
    bytes.extend_from_slice(&body);
    bytes
}

impl<S: AsyncRead + Unpin> AsyncRead for ProblemIo<S> {
    fn poll_read(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &mut ReadBuf<'_>,
    ) -> Poll<io::Result<()>> {
        Pin::new(&mut self.inner).poll_read(cx, buf)
    }
}

impl<S: AsyncWrite + Unpin> AsyncWrite for ProblemIo<S> {
    fn poll_write(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &[u8],
    ) -> Poll<io::Result<usize>> {
        let this = &mut *self;
        if this.replacement.is_none() {
            let Some((error, replaces)) = automatic_error(buf) else {
                return Pin::new(&mut this.inner).poll_write(cx, buf);
            };
            this.replacement = Some(Replacement {
                bytes: problem_bytes(error),
                written: 0,
                replaces,
            });
        }
        let replacement = this.replacement.as_mut().expect("set above");
        while replacement.written < replacement.bytes.len() {
            let rest = &replacement.bytes[replacement.written..];
            match ready!(Pin::new(&mut this.inner).poll_write(cx, rest)) {
                Ok(0) => return Poll::Ready(Err(io::ErrorKind::WriteZero.into())),
                Ok(n) => replacement.written += n,
                Err(e) => return Poll::Ready(Err(e)),
            }
        }
        let replaces = replacement.replaces;
        this.replacement = None;
        Poll::Ready(Ok(replaces))
    }

    fn poll_flush(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Pin::new(&mut self.inner).poll_flush(cx)
    }

    fn poll_shutdown(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Pin::new(&mut self.inner).poll_shutdown(cx)
    }

    // Not vectored, so that hyper flattens each response into the buffers
    // `poll_write` sees, and an automatic head arrives whole at its start.
    fn is_write_vectored(&self) -> bool {
        false
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_hypers_empty_parse_error_answers_are_replaced() {
        let automatic = b"HTTP/1.1 431 Request Header Fields Too Large\r\ncontent-length: 0\r\n\
                          date: Tue, 15 Dec 2026 10:00:00 GMT\r\n\r\n";
        let (error, len) = automatic_error(automatic).expect("recognised");
        assert!(matches!(error, ServiceError::HeadTooLarge));
        assert_eq!(len, automatic.len());
        let ours = b"HTTP/1.1 400 Bad Request\r\ncontent-type: application/problem+json\r\n\
                     content-length: 0\r\n\r\n";
        assert!(automatic_error(ours).is_none());
        let success = b"HTTP/1.1 200 OK\r\ncontent-length: 0\r\n\r\n";
        assert!(automatic_error(success).is_none());
    }
}
