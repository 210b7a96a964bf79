//! `forcing serve`: the streaming policy over openpi's websocket protocol,
//! so robot stacks in any language (the unmodified `openpi-client` among
//! them) drive it. Connections are tokio tasks, each with its own runtime
//! state (`session`); one engine on its own thread samples the plans that
//! arrive together as one batch (`batcher`). Everything a client can make
//! the server hold is bounded: the number of clients, the size of a frame,
//! the request head, one plan in flight per client.

pub mod batcher;
pub mod connection;
pub mod http;
pub mod protocol;
pub mod session;

pub use protocol::decode_observation;
pub use session::Policy;

use crate::backend::Engine;
use crate::error::{Error, Result};
use crate::{bail, ensure};
use connection::Limits;
use std::net::SocketAddr;
use std::sync::Arc;
use std::time::Duration;
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::{mpsc, watch, Semaphore};
use tokio_tungstenite::tungstenite::protocol::WebSocketConfig;

#[derive(Clone, Debug)]
pub struct ServeOptions {
    /// Where to listen; port 0 picks a free one (`Server::addr` says which).
    pub addr: SocketAddr,
    /// Required as `Authorization: Api-Key <key>` when set.
    pub api_key: Option<String>,
    /// Websocket clients at once; more are refused with 503.
    pub max_clients: usize,
    /// The largest frame a client may send.
    pub max_frame_bytes: usize,
    /// Windows per forward at most.
    pub max_batch: usize,
    /// A client silent this long is closed.
    pub idle: Duration,
    /// How long a drain waits for requests in flight.
    pub drain: Duration,
}

impl ServeOptions {
    pub fn new(addr: SocketAddr) -> ServeOptions {
        ServeOptions {
            addr,
            api_key: None,
            max_clients: 64,
            max_frame_bytes: 1 << 20,
            max_batch: 64,
            idle: Duration::from_secs(60),
            drain: Duration::from_secs(10),
        }
    }

    fn check(&self) -> Result<()> {
        ensure!(self.max_clients >= 1, "--max-clients must be at least 1");
        ensure!(
            self.max_frame_bytes >= 1024,
            "--max-frame-bytes must be at least 1024"
        );
        ensure!(self.max_batch >= 1, "--max-batch must be at least 1");
        ensure!(!self.idle.is_zero(), "--idle-timeout must be positive");
        if let Some(k) = &self.api_key {
            ensure!(
                !k.is_empty() && k.bytes().all(|b| b.is_ascii_graphic()),
                "the API key must be non-empty printable ASCII without spaces"
            );
        }
        Ok(())
    }
}

/// How long a connection may take to send its request head.
const HEAD_TIMEOUT: Duration = Duration::from_secs(10);

/// A running server: listening, its engine on its own thread.
pub struct Server {
    addr: SocketAddr,
    device: String,
    stop: watch::Sender<bool>,
    thread: std::thread::JoinHandle<Result<()>>,
}

impl Server {
    /// Binds, opens the engine (`open` runs on the engine's thread, so an
    /// engine need not move between threads) and starts serving.
    pub fn start(
        mut policy: Policy,
        open: impl FnOnce() -> Result<Box<dyn Engine>> + Send + 'static,
        opts: ServeOptions,
    ) -> Result<Server> {
        opts.check()?;
        let rt = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(2)
            .thread_name("forcing-serve")
            .enable_all()
            .build()
            .map_err(|e| Error::Msg(format!("cannot start the server's runtime: {e}")))?;
        let listener = rt
            .block_on(TcpListener::bind(opts.addr))
            .map_err(|e| Error::Msg(format!("cannot listen on {}: {e}", opts.addr)))?;
        let addr = listener
            .local_addr()
            .map_err(|e| Error::Msg(format!("cannot read the bound address: {e}")))?;
        // One plan in flight per client, so this queue never fills.
        let (jobs, mut queue) = mpsc::channel::<batcher::Job>(opts.max_clients);
        let (opened, ready) = std::sync::mpsc::channel();
        let max_batch = opts.max_batch;
        let engine_thread = std::thread::Builder::new()
            .name("forcing-batcher".into())
            .spawn(move || {
                let mut engine = match open() {
                    Ok(e) => {
                        let _ = opened.send(Ok(e.device_name()));
                        e
                    }
                    Err(e) => {
                        let _ = opened.send(Err(e));
                        return;
                    }
                };
                batcher::run(engine.as_mut(), &mut queue, max_batch);
            })
            .map_err(|e| Error::Msg(format!("cannot start the engine thread: {e}")))?;
        match ready.recv() {
            Ok(Ok(device)) => policy.device = device,
            Ok(Err(e)) => return Err(e),
            Err(_) => bail!("the engine thread stopped while opening the engine"),
        }
        let (stop, stopped) = watch::channel(false);
        let device = policy.device.clone();
        let policy = Arc::new(policy);
        let thread = std::thread::Builder::new()
            .name("forcing-serve".into())
            .spawn(move || {
                rt.block_on(accept_loop(listener, policy, jobs, opts, stopped));
                // Every job sender is gone now, so the batcher returns.
                engine_thread
                    .join()
                    .map_err(|_| Error::Msg("the engine thread panicked".into()))
            })
            .map_err(|e| Error::Msg(format!("cannot start the server thread: {e}")))?;
        Ok(Server {
            addr,
            device,
            stop,
            thread,
        })
    }

    pub fn addr(&self) -> SocketAddr {
        self.addr
    }

    /// The engine's device.
    pub fn device(&self) -> &str {
        &self.device
    }

    /// Drains (no new clients; requests in flight are answered, then every
    /// connection is closed) and waits for the server to stop.
    pub fn shutdown(self) -> Result<()> {
        let _ = self.stop.send(true);
        self.wait()
    }

    /// Waits until the server stops (after `shutdown` from another handle,
    /// or a signal when `stop_on_signals` set it up).
    pub fn wait(self) -> Result<()> {
        self.thread
            .join()
            .map_err(|_| Error::Msg("the server thread panicked".into()))?
    }

    /// Drains on SIGINT or SIGTERM, then `wait` returns.
    pub fn stop_on_signals(&self) -> Result<()> {
        let stop = self.stop.clone();
        let rt = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .map_err(|e| Error::Msg(format!("cannot start the signal runtime: {e}")))?;
        let mut term = rt
            .block_on(async {
                tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate())
            })
            .map_err(|e| Error::Msg(format!("cannot handle SIGTERM: {e}")))?;
        std::thread::Builder::new()
            .name("forcing-signals".into())
            .spawn(move || {
                rt.block_on(async {
                    tokio::select! {
                        _ = tokio::signal::ctrl_c() => {}
                        _ = term.recv() => {}
                    }
                });
                eprintln!("draining: no new clients, answering the requests in flight");
                let _ = stop.send(true);
            })
            .map_err(|e| Error::Msg(format!("cannot start the signal thread: {e}")))?;
        Ok(())
    }
}

async fn accept_loop(
    listener: TcpListener,
    policy: Arc<Policy>,
    jobs: mpsc::Sender<batcher::Job>,
    opts: ServeOptions,
    mut stop: watch::Receiver<bool>,
) {
    let clients = Arc::new(Semaphore::new(opts.max_clients));
    // Connections still sending their request head: as many as clients.
    let heads = Arc::new(Semaphore::new(opts.max_clients));
    let limits = Limits {
        max_frame_bytes: opts.max_frame_bytes,
        idle: opts.idle,
    };
    let config = WebSocketConfig::default()
        .read_buffer_size(32 * 1024)
        .max_message_size(Some(opts.max_frame_bytes))
        .max_frame_size(Some(opts.max_frame_bytes));
    let api_key: Option<Arc<str>> = opts.api_key.as_deref().map(Arc::from);
    let mut tasks = tokio::task::JoinSet::new();
    loop {
        let (stream, _) = tokio::select! {
            _ = stop.changed() => break,
            r = listener.accept() => match r {
                Ok(s) => s,
                // Out of file descriptors and the like: back off, keep serving.
                Err(_) => {
                    tokio::time::sleep(Duration::from_millis(50)).await;
                    continue;
                }
            },
        };
        // Reap finished connections so the set stays as large as the clients.
        while tasks.try_join_next().is_some() {}
        let _ = stream.set_nodelay(true);
        let Ok(head_permit) = heads.clone().try_acquire_owned() else {
            tasks.spawn(refuse(stream));
            continue;
        };
        let (policy, jobs, clients, api_key, stop) = (
            policy.clone(),
            jobs.clone(),
            clients.clone(),
            api_key.clone(),
            stop.clone(),
        );
        tasks.spawn(async move {
            let mut stream = stream;
            let head = match http::read_head(&mut stream, HEAD_TIMEOUT).await {
                Ok(Some(h)) => h,
                _ => return,
            };
            drop(head_permit);
            match http::route(&head, api_key.as_deref()) {
                http::Route::Answer(status, body) => http::answer(&mut stream, status, body).await,
                http::Route::Upgrade => {
                    let Ok(_client) = clients.try_acquire_owned() else {
                        return refuse(stream).await;
                    };
                    let replay = http::Replay::new(head, stream);
                    let accepted = tokio::time::timeout(
                        HEAD_TIMEOUT,
                        tokio_tungstenite::accept_async_with_config(replay, Some(config)),
                    )
                    .await;
                    if let Ok(Ok(ws)) = accepted {
                        connection::serve(ws, policy, jobs, limits, stop).await;
                    }
                }
            }
        });
    }
    drop(listener);
    drop(jobs);
    // Drain: connections answer what is in flight and close; past the
    // drain time the rest are dropped.
    let drained = tokio::time::timeout(opts.drain, async {
        while tasks.join_next().await.is_some() {}
    })
    .await;
    if drained.is_err() {
        tasks.abort_all();
        while tasks.join_next().await.is_some() {}
    }
}

async fn refuse(mut stream: TcpStream) {
    http::answer(
        &mut stream,
        "503 Service Unavailable",
        "the server has as many clients as it takes\n",
    )
    .await
}
