//! One websocket client from upgrade to close: the metadata frame first,
//! then one answer per frame. A bad frame is answered with a text frame
//! carrying a one-line error and the connection stays usable; a frame over
//! the size limit, a client silent past the idle timeout or one that stops
//! reading closes only this connection. Each client has at most one plan in
//! flight, so none takes more than its share of the engine.

use super::batcher::{Job, Planned};
use super::http::Replay;
use super::protocol::{decode_observation, one_line};
use super::session::{Policy, Session, Step};
use futures_util::stream::{SplitSink, SplitStream};
use futures_util::{SinkExt, StreamExt};
use std::sync::Arc;
use std::time::{Duration, Instant};
use tokio::sync::{mpsc, oneshot, watch};
use tokio::time::timeout;
use tokio_tungstenite::tungstenite::error::{CapacityError, Error as WsError};
use tokio_tungstenite::tungstenite::protocol::frame::coding::CloseCode;
use tokio_tungstenite::tungstenite::protocol::CloseFrame;
use tokio_tungstenite::tungstenite::Message;
use tokio_tungstenite::WebSocketStream;

/// The limits a connection runs under.
#[derive(Clone, Copy, Debug)]
pub struct Limits {
    pub max_frame_bytes: usize,
    /// A client that sends nothing (not even a ping) for this long is closed.
    pub idle: Duration,
}

type Ws = WebSocketStream<Replay>;

const AWAY: (CloseCode, &str) = (CloseCode::Away, "the server is shutting down");

/// How long a draining connection waits for frames already sent.
const DRAIN_GRACE: Duration = Duration::from_millis(200);

/// Serves one upgraded connection until the client leaves, breaks the
/// protocol, idles out, or the server drains (`stop`): a request in flight
/// is answered before the close.
pub async fn serve(
    ws: Ws,
    policy: Arc<Policy>,
    jobs: mpsc::Sender<Job>,
    limits: Limits,
    mut stop: watch::Receiver<bool>,
) {
    let (mut tx, mut rx) = ws.split();
    if !send(
        &mut tx,
        Message::Binary(policy.metadata(limits.max_frame_bytes).into()),
        limits.idle,
    )
    .await
    {
        return;
    }
    let mut session = match Session::new(policy) {
        Ok(s) => s,
        Err(e) => {
            let _ = send(
                &mut tx,
                Message::Text(one_line(&format!("error: {e}")).into()),
                limits.idle,
            )
            .await;
            return;
        }
    };
    // A frame that arrived while a plan was in flight, answered next.
    let mut pending: Option<Message> = None;
    let mut drain_until: Option<Instant> = None;
    let close_reason = loop {
        let msg = match pending.take() {
            Some(m) => Ok(m),
            None if *stop.borrow() => {
                // Draining: frames that arrive within a short grace of the
                // stop (sent before it, still on their way through the
                // socket) are answered, then the connection closes.
                let until = *drain_until.get_or_insert_with(|| Instant::now() + DRAIN_GRACE);
                match tokio::time::timeout_at(until.into(), rx.next()).await {
                    Ok(Some(m)) => m,
                    _ => break Some(AWAY),
                }
            }
            None => {
                tokio::select! {
                    r = stop.changed() => match r {
                        Ok(()) => continue,
                        // The server is gone without a drain.
                        Err(_) => break Some(AWAY),
                    },
                    r = timeout(limits.idle, rx.next()) => match r {
                        Err(_) => break Some((CloseCode::Policy, "idle timeout")),
                        Ok(None) => break None,
                        Ok(Some(m)) => m,
                    },
                }
            }
        };
        let reply = match msg {
            Ok(Message::Binary(bytes)) => {
                let start = Instant::now();
                // Decoding and the history (a cloud's encoding: a large
                // cloud takes a while) run off the I/O threads, so one
                // client's heavy frame does not hold up the others' sockets.
                let (back, step) = match tokio::task::spawn_blocking(move || {
                    let step = decode_observation(&bytes).and_then(|r| session.step(r));
                    (session, step)
                })
                .await
                {
                    Ok(done) => done,
                    Err(_) => break Some((CloseCode::Error, "internal error")),
                };
                session = back;
                match step {
                    Err(e) => Message::Text(one_line(&format!("error: {e}")).into()),
                    Ok(Step::Reply(b)) => Message::Binary(b.into()),
                    Ok(Step::Plan(plan)) => {
                        let (reply, answer) = oneshot::channel();
                        if jobs.send(Job { plan, reply }).await.is_err() {
                            break Some(AWAY);
                        }
                        match wait_plan(answer, &mut rx, &mut pending).await {
                            None => break None,
                            Some(Ok(Planned {
                                sampled,
                                plan_ms,
                                batch,
                            })) => {
                                let infer_ms = start.elapsed().as_secs_f64() * 1e3;
                                Message::Binary(
                                    session.answer(&sampled, plan_ms, batch, infer_ms).into(),
                                )
                            }
                            Some(Err(e)) => Message::Text(one_line(&format!("error: {e}")).into()),
                        }
                    }
                }
            }
            Ok(Message::Text(_)) => Message::Text(
                "error: frames are binary msgpack (a map of modality name to array); this was text"
                    .into(),
            ),
            Ok(Message::Close(_)) => break None,
            Ok(_) => continue,
            Err(WsError::Capacity(CapacityError::MessageTooLong { size, max_size })) => {
                let msg = format!("error: a frame of {size} bytes is over the limit of {max_size}");
                let _ = send(&mut tx, Message::Text(msg.into()), limits.idle).await;
                break Some((CloseCode::Size, "frame over the size limit"));
            }
            Err(_) => break None,
        };
        if !send(&mut tx, reply, limits.idle).await {
            break None;
        }
    };
    if let Some((code, reason)) = close_reason {
        let frame = CloseFrame {
            code,
            reason: reason.into(),
        };
        let _ = send(&mut tx, Message::Close(Some(frame)), limits.idle).await;
    }
}

/// Sends one message; a client that stops reading cannot hold the task:
/// the send gives up after `limit`.
async fn send(tx: &mut SplitSink<Ws, Message>, m: Message, limit: Duration) -> bool {
    matches!(timeout(limit, tx.send(m)).await, Ok(Ok(())))
}

/// Waits for the batcher's answer while watching the socket: a client that
/// leaves mid-request gets no answer (`None`; its plan is skipped if not
/// begun), and a frame it sends meanwhile is kept for afterwards.
async fn wait_plan(
    mut answer: oneshot::Receiver<std::result::Result<Planned, String>>,
    rx: &mut SplitStream<Ws>,
    pending: &mut Option<Message>,
) -> Option<std::result::Result<Planned, String>> {
    loop {
        tokio::select! {
            r = &mut answer => {
                return Some(r.unwrap_or_else(|_| Err("the planner stopped".into())));
            }
            m = rx.next(), if pending.is_none() => match m {
                Some(Ok(Message::Close(_))) | Some(Err(_)) | None => return None,
                Some(Ok(m @ (Message::Binary(_) | Message::Text(_)))) => *pending = Some(m),
                Some(Ok(_)) => {}
            },
        }
    }
}
