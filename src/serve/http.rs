//! What happens before the websocket upgrade: the request head is read
//! (bounded in size and time) and routed. `GET /healthz` answers 200 for load
//! balancers; a websocket request without the API key, when one is set, is
//! refused with 401; anything else that is not an upgrade gets 400. An
//! accepted head is replayed to tungstenite, which does the handshake.

use std::io;
use std::pin::Pin;
use std::task::{Context, Poll};
use std::time::Duration;
use tokio::io::{AsyncRead, AsyncReadExt, AsyncWrite, AsyncWriteExt, ReadBuf};
use tokio::net::TcpStream;

/// A request head larger than this is refused (431).
pub const MAX_HEAD_BYTES: usize = 16 * 1024;
const MAX_HEADERS: usize = 64;

/// What the head asks for.
#[derive(Debug, PartialEq)]
pub enum Route {
    /// A websocket upgrade that may proceed.
    Upgrade,
    /// Answered and closed here: status line and body.
    Answer(&'static str, &'static str),
}

/// Routes a complete request head. `api_key`: the key a websocket request
/// must carry as `Authorization: Api-Key <key>` (openpi-client's header).
pub fn route(head: &[u8], api_key: Option<&str>) -> Route {
    let mut headers = [httparse::EMPTY_HEADER; MAX_HEADERS];
    let mut req = httparse::Request::new(&mut headers);
    match req.parse(head) {
        Ok(httparse::Status::Complete(_)) => {}
        Ok(httparse::Status::Partial) | Err(_) => {
            return Route::Answer("400 Bad Request", "malformed HTTP request\n")
        }
    }
    let path = req.path.unwrap_or("");
    let path = path.split('?').next().unwrap_or("");
    let header = |name: &str| {
        req.headers
            .iter()
            .find(|h| h.name.eq_ignore_ascii_case(name))
            .and_then(|h| std::str::from_utf8(h.value).ok())
            .map(str::trim)
    };
    if req.method != Some("GET") {
        return Route::Answer("405 Method Not Allowed", "only GET is served\n");
    }
    if path == "/healthz" {
        return Route::Answer("200 OK", "ok\n");
    }
    let upgrade = header("upgrade").is_some_and(|u| u.eq_ignore_ascii_case("websocket"));
    if !upgrade {
        return Route::Answer(
            "400 Bad Request",
            "this is a websocket policy server (openpi protocol); GET /healthz for health\n",
        );
    }
    if let Some(key) = api_key {
        let given = header("authorization").and_then(|a| a.strip_prefix("Api-Key "));
        if !given.is_some_and(|g| constant_time_eq(g.trim().as_bytes(), key.as_bytes())) {
            return Route::Answer(
                "401 Unauthorized",
                "a valid 'Authorization: Api-Key <key>' header is required\n",
            );
        }
    }
    Route::Upgrade
}

/// Compares without stopping at the first difference, so the time taken
/// does not tell how much of a guessed key was right.
fn constant_time_eq(a: &[u8], b: &[u8]) -> bool {
    let mut diff = (a.len() ^ b.len()) as u8 | (a.len() != b.len()) as u8;
    for (x, y) in a.iter().zip(b) {
        diff |= x ^ y;
    }
    diff == 0
}

/// Reads up to the end of the request head (`\r\n\r\n`). `Ok(None)`: the
/// peer closed, or the head is over `MAX_HEAD_BYTES`, or it took longer
/// than `limit` (the connection is simply dropped or refused).
pub async fn read_head(stream: &mut TcpStream, limit: Duration) -> io::Result<Option<Vec<u8>>> {
    let read = async {
        let mut head = Vec::with_capacity(1024);
        let mut buf = [0u8; 2048];
        loop {
            let n = stream.read(&mut buf).await?;
            if n == 0 {
                return Ok(None);
            }
            let from = head.len().saturating_sub(3);
            head.extend_from_slice(&buf[..n]);
            if head[from..].windows(4).any(|w| w == b"\r\n\r\n") {
                return Ok(Some(head));
            }
            if head.len() > MAX_HEAD_BYTES {
                return Ok(None);
            }
        }
    };
    match tokio::time::timeout(limit, read).await {
        Ok(r) => r,
        Err(_) => Ok(None),
    }
}

/// Writes a short plain-text response and closes.
pub async fn answer(stream: &mut TcpStream, status: &str, body: &str) {
    let msg = format!(
        "HTTP/1.1 {status}\r\nContent-Type: text/plain\r\nContent-Length: {}\r\nConnection: close\r\n\r\n{body}",
        body.len()
    );
    let _ = tokio::time::timeout(Duration::from_secs(5), async {
        let _ = stream.write_all(msg.as_bytes()).await;
        let _ = stream.shutdown().await;
    })
    .await;
}

/// A stream that first yields the bytes already read (the request head),
/// then reads on from the socket.
pub struct Replay {
    head: Vec<u8>,
    at: usize,
    inner: TcpStream,
}

impl Replay {
    pub fn new(head: Vec<u8>, inner: TcpStream) -> Replay {
        Replay { head, at: 0, inner }
    }
}

impl AsyncRead for Replay {
    fn poll_read(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &mut ReadBuf<'_>,
    ) -> Poll<io::Result<()>> {
        if self.at < self.head.len() {
            let n = (self.head.len() - self.at).min(buf.remaining());
            let at = self.at;
            buf.put_slice(&self.head[at..at + n]);
            self.at += n;
            if self.at == self.head.len() {
                self.head = Vec::new();
                self.at = 0;
            }
            return Poll::Ready(Ok(()));
        }
        Pin::new(&mut self.inner).poll_read(cx, buf)
    }
}

impl AsyncWrite for Replay {
    fn poll_write(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &[u8],
    ) -> Poll<io::Result<usize>> {
        Pin::new(&mut self.inner).poll_write(cx, buf)
    }

    fn poll_flush(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Pin::new(&mut self.inner).poll_flush(cx)
    }

    fn poll_shutdown(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Pin::new(&mut self.inner).poll_shutdown(cx)
    }
}
