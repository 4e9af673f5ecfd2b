//! The server: a listener, one thread per connection, and one inference worker that
//! samples queued requests in batches.
//!
//! A connection thread reads the HTTP request itself (so `GET /healthz` and `GET /stats`
//! answer without a WebSocket), completes the WebSocket handshake, sends the metadata, then
//! reads one observation at a time: it decodes and prepares it (images resized, state
//! normalized, prompt tokenized) on its own thread, queues it for the worker and writes the
//! result back. Requests of different connections are decoded in parallel and sampled
//! together; a slow or vanished client holds only its own thread. Socket reads wake every
//! [`POLL`] to notice a shutdown, which closes each WebSocket with code 1001.

use std::io::{self, Read, Write};
use std::net::{SocketAddr, TcpListener, TcpStream, ToSocketAddrs};
use std::panic::AssertUnwindSafe;
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::sync::mpsc::{self, Receiver, SyncSender};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use quovla_train::policy::{Policy, Prepared};
use tungstenite::protocol::frame::coding::CloseCode;
use tungstenite::protocol::{CloseFrame, WebSocketConfig};
use tungstenite::{Message, WebSocket};

use crate::latency::{Latency, Sample, Summary};
use crate::msgpack::{self, Value};
use crate::numpy::encode_f32;
use crate::observation::{read_observation, Metadata, ObsMap};
use crate::ServeError;

/// How often a blocked socket read or accept wakes to check for shutdown.
pub const POLL: Duration = Duration::from_millis(100);
/// How long a client may take to send its HTTP request.
const HANDSHAKE_TIMEOUT: Duration = Duration::from_secs(10);
/// How long a write may block on a client that does not read.
const WRITE_TIMEOUT: Duration = Duration::from_secs(30);
/// Longest HTTP request head read before the handshake.
const MAX_HEAD: usize = 16 << 10;
/// How long a closing connection waits for the client's close frame.
const CLOSE_WAIT: Duration = Duration::from_secs(2);

/// What a server is started with.
#[derive(Debug, Clone)]
pub struct ServeOptions {
    /// Actions per returned chunk (the first N of the model's); `None`: all of them.
    pub action_horizon: Option<usize>,
    /// Largest WebSocket message (and frame) accepted, in bytes.
    pub max_message_bytes: usize,
    /// Connections served at once; more are answered `503` and closed.
    pub max_connections: usize,
    /// Requests sampled together at most.
    pub max_batch: usize,
    /// Seed of the noise of requests that name none: request k gets `seed + k`.
    pub seed: u64,
    /// Period of the latency line in the log; `None`: never.
    pub stats_every: Option<Duration>,
}

impl Default for ServeOptions {
    fn default() -> ServeOptions {
        ServeOptions {
            action_horizon: None,
            max_message_bytes: 64 << 20,
            max_connections: 128,
            max_batch: 8,
            seed: 0,
            stats_every: Some(Duration::from_secs(60)),
        }
    }
}

/// Where the server's log lines go (the binary prints them).
pub type LogSink = Arc<dyn Fn(&str) + Send + Sync>;

/// A bound server, not yet serving.
pub struct Server {
    listener: TcpListener,
    shared: Arc<Shared>,
    jobs: Receiver<Job>,
    job_sender: SyncSender<Job>,
}

struct Shared {
    policy: Arc<Policy>,
    map: ObsMap,
    metadata: Vec<u8>,
    options: ServeOptions,
    action_horizon: usize,
    latency: Mutex<Latency>,
    shutdown: Arc<AtomicBool>,
    open: AtomicUsize,
    next_seed: AtomicU64,
    log: LogSink,
}

/// One prepared request waiting for the model.
struct Job {
    prepared: Prepared,
    seed: u64,
    queued: Instant,
    reply: mpsc::Sender<Result<Sampled, String>>,
}

/// A worker's answer.
struct Sampled {
    actions: Vec<Vec<f32>>,
    model_ms: f64,
    queue_ms: f64,
}

impl Server {
    /// Binds `addr` for `policy`, with `map` naming the observation keys; `checkpoint` is
    /// what the metadata calls the checkpoint (its path).
    pub fn bind(
        addr: impl ToSocketAddrs,
        policy: Arc<Policy>,
        map: ObsMap,
        options: ServeOptions,
        log: LogSink,
        checkpoint: &str,
    ) -> Result<Server, ServeError> {
        let shape = policy.shape().clone();
        let action_horizon = match options.action_horizon {
            Some(n) if n == 0 || n > shape.horizon => {
                return Err(ServeError::Options(format!(
                    "--action-horizon {n}: the policy's chunks have {} actions",
                    shape.horizon
                )))
            }
            Some(n) => n,
            None => shape.horizon,
        };
        if options.max_batch == 0 || options.max_connections == 0 {
            return Err(ServeError::Options(
                "the batch size and the connection limit must be at least 1".into(),
            ));
        }
        let metadata = Metadata {
            action_horizon,
            model_horizon: shape.horizon,
            action_dim: shape.action_dim,
            state_dim: shape.state_dim,
            image_size: shape.image_size,
            checkpoint_step: policy.step(),
            checkpoint: checkpoint.to_string(),
            sample_steps: policy.sample_steps(),
        };
        let listener = TcpListener::bind(addr).map_err(ServeError::Bind)?;
        let mut frame = Vec::new();
        msgpack::encode(&metadata.to_value(&map), &mut frame);
        // Each connection has at most one request in the queue.
        let (job_sender, jobs) = mpsc::sync_channel(options.max_connections);
        Ok(Server {
            listener,
            jobs,
            job_sender,
            shared: Arc::new(Shared {
                policy,
                map,
                metadata: frame,
                action_horizon,
                options,
                latency: Mutex::new(Latency::default()),
                shutdown: Arc::new(AtomicBool::new(false)),
                open: AtomicUsize::new(0),
                next_seed: AtomicU64::new(0),
                log,
            }),
        })
    }

    /// The address it listens on (the port, when bound to port 0).
    pub fn local_addr(&self) -> Result<SocketAddr, ServeError> {
        self.listener.local_addr().map_err(ServeError::Bind)
    }

    /// The flag that stops [`Server::run`]: set it (from a signal handler, say) and every
    /// connection is closed, the requests in flight answered, and `run` returns.
    pub fn shutdown_flag(&self) -> Arc<AtomicBool> {
        self.shared.shutdown.clone()
    }

    /// Serves until the shutdown flag is set.
    pub fn run(self) -> Result<Summary, ServeError> {
        let Server {
            listener,
            shared,
            jobs,
            job_sender,
        } = self;
        listener.set_nonblocking(true).map_err(ServeError::Bind)?;
        let worker = {
            let shared = shared.clone();
            std::thread::Builder::new()
                .name("quovla-infer".into())
                .spawn(move || infer_worker(&shared, &jobs))
                .map_err(ServeError::Thread)?
        };
        let reporter = shared.options.stats_every.map(|every| {
            let shared = shared.clone();
            std::thread::spawn(move || report_periodically(&shared, every))
        });
        let mut threads: Vec<JoinHandle<()>> = Vec::new();
        while !shared.shutdown.load(Ordering::SeqCst) {
            match listener.accept() {
                Ok((stream, peer)) => {
                    threads.retain(|t| !t.is_finished());
                    if shared.open.load(Ordering::SeqCst) >= shared.options.max_connections {
                        refuse_busy(stream);
                        (shared.log)(&format!(
                            "{peer}: refused, {} connections open",
                            shared.options.max_connections
                        ));
                        continue;
                    }
                    shared.open.fetch_add(1, Ordering::SeqCst);
                    let (conn_shared, jobs) = (shared.clone(), job_sender.clone());
                    let spawned = std::thread::Builder::new()
                        .name(format!("quovla-conn-{peer}"))
                        .spawn(move || {
                            let _open = OpenConnection(&conn_shared.open);
                            let served = std::panic::catch_unwind(AssertUnwindSafe(|| {
                                serve_connection(stream, peer, &conn_shared, &jobs)
                            }));
                            if served.is_err() {
                                (conn_shared.log)(&format!(
                                    "{peer}: internal error, connection dropped"
                                ));
                            }
                        });
                    match spawned {
                        Ok(t) => threads.push(t),
                        Err(e) => {
                            shared.open.fetch_sub(1, Ordering::SeqCst);
                            (shared.log)(&format!("{peer}: no thread for the connection: {e}"));
                        }
                    }
                }
                Err(e) if e.kind() == io::ErrorKind::WouldBlock => std::thread::sleep(POLL / 5),
                Err(e) => {
                    // Out of file descriptors and the like: wait for connections to close.
                    (shared.log)(&format!("accept: {e}"));
                    std::thread::sleep(POLL);
                }
            }
        }
        drop(listener);
        for t in threads {
            let _ = t.join();
        }
        drop(job_sender);
        let _ = worker.join();
        if let Some(r) = reporter {
            let _ = r.join();
        }
        Ok(shared.summary())
    }
}

/// Counts a connection as open for as long as it lives, however its thread ends.
struct OpenConnection<'a>(&'a AtomicUsize);

impl Drop for OpenConnection<'_> {
    fn drop(&mut self) {
        self.0.fetch_sub(1, Ordering::SeqCst);
    }
}

/// The model's loop: one request, plus whatever else is queued up to the batch size, sampled
/// together.
fn infer_worker(shared: &Shared, jobs: &Receiver<Job>) {
    while let Ok(first) = jobs.recv() {
        let mut batch = vec![first];
        while batch.len() < shared.options.max_batch {
            match jobs.try_recv() {
                Ok(job) => batch.push(job),
                Err(_) => break,
            }
        }
        let started = Instant::now();
        let inputs: Vec<(&Prepared, u64)> = batch.iter().map(|j| (&j.prepared, j.seed)).collect();
        let result = std::panic::catch_unwind(AssertUnwindSafe(|| {
            quovla_model::threads::on_worker(|| shared.policy.sample_batch(&inputs))
        }));
        let model_ms = started.elapsed().as_secs_f64() * 1e3;
        match result {
            Ok(Ok(chunks)) => {
                for (job, chunk) in batch.into_iter().zip(chunks) {
                    let _ = job.reply.send(Ok(Sampled {
                        actions: chunk,
                        model_ms,
                        queue_ms: started.duration_since(job.queued).as_secs_f64() * 1e3,
                    }));
                }
            }
            Ok(Err(e)) => {
                let text = format!("sampling failed: {e}");
                for job in batch {
                    let _ = job.reply.send(Err(text.clone()));
                }
            }
            Err(_) => {
                (shared.log)(
                    "internal error: the model panicked; its batch was answered with an error",
                );
                for job in batch {
                    let _ = job
                        .reply
                        .send(Err("internal error: the model panicked".into()));
                }
            }
        }
    }
}

fn report_periodically(shared: &Shared, every: Duration) {
    let mut last_reported = 0;
    let mut next = Instant::now() + every;
    while !shared.shutdown.load(Ordering::SeqCst) {
        std::thread::sleep(POLL);
        if Instant::now() < next {
            continue;
        }
        next += every;
        let summary = shared.summary();
        if summary.requests != last_reported {
            last_reported = summary.requests;
            (shared.log)(&summary_line(&summary));
        }
    }
}

/// One log line of a latency summary.
pub fn summary_line(s: &Summary) -> String {
    let mut line = format!("{} requests ({} errors)", s.requests, s.errors);
    for (name, p) in [
        ("server", &s.server_ms),
        ("model", &s.model_ms),
        ("outside the model", &s.outside_model_ms),
    ] {
        if let Some(p) = p {
            line.push_str(&format!("; {name} {p}"));
        }
    }
    line
}

impl Shared {
    /// The latency record; a thread that panicked holding it left it consistent (every
    /// update is one push or one increment).
    fn latency(&self) -> std::sync::MutexGuard<'_, Latency> {
        self.latency
            .lock()
            .unwrap_or_else(|poisoned| poisoned.into_inner())
    }

    fn summary(&self) -> Summary {
        self.latency().summary()
    }

    fn record(&self, sample: Option<Sample>) {
        let mut l = self.latency();
        match sample {
            Some(s) => l.record(s),
            None => l.record_error(),
        }
    }
}

fn refuse_busy(mut stream: TcpStream) {
    let _ = stream.set_nonblocking(false);
    let _ = stream.set_write_timeout(Some(Duration::from_millis(200)));
    let _ = stream.write_all(
        b"HTTP/1.1 503 Service Unavailable\r\nContent-Length: 29\r\nConnection: close\r\n\r\nToo many connections, retry.\n",
    );
}

/// A stream that first gives back the bytes already read from it.
struct Replay {
    head: Vec<u8>,
    at: usize,
    stream: TcpStream,
}

impl Read for Replay {
    fn read(&mut self, buf: &mut [u8]) -> io::Result<usize> {
        if self.at < self.head.len() {
            let n = buf.len().min(self.head.len() - self.at);
            buf[..n].copy_from_slice(&self.head[self.at..self.at + n]);
            self.at += n;
            return Ok(n);
        }
        self.stream.read(buf)
    }
}

impl Write for Replay {
    fn write(&mut self, buf: &[u8]) -> io::Result<usize> {
        self.stream.write(buf)
    }
    fn flush(&mut self) -> io::Result<()> {
        self.stream.flush()
    }
}

/// The request head, read until the blank line (bytes past it included), or `None` when the
/// client sent no HTTP request in time.
fn read_head(stream: &mut TcpStream) -> Option<Vec<u8>> {
    let deadline = Instant::now() + HANDSHAKE_TIMEOUT;
    let mut head = Vec::with_capacity(1024);
    let mut buf = [0u8; 2048];
    while !head.windows(4).any(|w| w == b"\r\n\r\n") {
        if head.len() > MAX_HEAD || Instant::now() > deadline {
            return None;
        }
        match stream.read(&mut buf) {
            Ok(0) => return None,
            Ok(n) => head.extend_from_slice(&buf[..n]),
            Err(e) if is_retryable(&e) => {}
            Err(_) => return None,
        }
    }
    Some(head)
}

/// The request's path and whether it asks for a WebSocket.
fn parse_head(head: &[u8]) -> Option<(String, bool)> {
    let mut headers = [httparse::EMPTY_HEADER; 64];
    let mut req = httparse::Request::new(&mut headers);
    req.parse(head).ok()?;
    let path = req.path?.to_string();
    let upgrade = req.headers.iter().any(|h| {
        h.name.eq_ignore_ascii_case("upgrade")
            && String::from_utf8_lossy(h.value)
                .to_ascii_lowercase()
                .contains("websocket")
    });
    Some((path, upgrade))
}

fn http_reply(stream: &mut TcpStream, status: &str, content_type: &str, body: &str) {
    let _ = write!(
        stream,
        "HTTP/1.1 {status}\r\nContent-Type: {content_type}\r\nContent-Length: {}\r\nConnection: close\r\n\r\n{body}",
        body.len()
    );
    let _ = stream.flush();
}

fn serve_connection(
    mut stream: TcpStream,
    peer: SocketAddr,
    shared: &Shared,
    jobs: &SyncSender<Job>,
) {
    let log = &shared.log;
    let _ = stream.set_nonblocking(false);
    let _ = stream.set_nodelay(true);
    let _ = stream.set_read_timeout(Some(POLL));
    let _ = stream.set_write_timeout(Some(WRITE_TIMEOUT));
    let Some(head) = read_head(&mut stream) else {
        return;
    };
    let Some((path, upgrade)) = parse_head(&head) else {
        http_reply(
            &mut stream,
            "400 Bad Request",
            "text/plain",
            "not an HTTP request\n",
        );
        return;
    };
    let route = path.split('?').next().unwrap_or("");
    if route == "/healthz" {
        http_reply(&mut stream, "200 OK", "text/plain", "OK\n");
        return;
    }
    if route == "/stats" {
        let body = serde_json::to_string(&shared.summary()).unwrap_or_default() + "\n";
        http_reply(&mut stream, "200 OK", "application/json", &body);
        return;
    }
    if !upgrade {
        http_reply(
            &mut stream,
            "426 Upgrade Required",
            "text/plain",
            "a quovla policy server: connect with a WebSocket (openpi_client.WebsocketClientPolicy)\n",
        );
        return;
    }
    let config = WebSocketConfig::default()
        .max_message_size(Some(shared.options.max_message_bytes))
        .max_frame_size(Some(shared.options.max_message_bytes));
    let replay = Replay {
        head,
        at: 0,
        stream,
    };
    let mut ws = match tungstenite::accept_with_config(replay, Some(config)) {
        Ok(ws) => ws,
        Err(e) => {
            log(&format!("{peer}: WebSocket handshake failed: {e}"));
            return;
        }
    };
    log(&format!(
        "{peer}: connected ({} open)",
        shared.open.load(Ordering::SeqCst)
    ));
    let mut requests = 0u64;
    let end = match session(&mut ws, shared, jobs, &mut requests) {
        Ok(End::ClientClosed) => "closed by the client".to_string(),
        Ok(End::Gone) => "the client went away".to_string(),
        Ok(End::Shutdown) => {
            close(&mut ws, CloseCode::Away, "server shutting down");
            "closed: server shutting down".to_string()
        }
        Err(e) => {
            shared.record(None);
            let text = e.to_string();
            // openpi's server: the error as a text frame, then close with 1011.
            let sent = ws.send(Message::text(text.clone())).is_ok();
            if sent {
                close(
                    &mut ws,
                    CloseCode::Error,
                    "internal server error; the error was the previous frame",
                );
            }
            format!("closed after an error: {text}")
        }
    };
    log(&format!("{peer}: {requests} requests, {end}"));
}

enum End {
    /// A close frame.
    ClientClosed,
    /// The socket failed or was reset (a client that vanished, mid-request or not).
    Gone,
    /// The server is stopping.
    Shutdown,
}

/// Why a request failed; the text the client gets.
#[derive(Debug, thiserror::Error)]
enum RequestError {
    #[error("{0}")]
    Bad(String),
    #[error("connection: {0}")]
    Socket(tungstenite::Error),
}

impl From<tungstenite::Error> for RequestError {
    fn from(e: tungstenite::Error) -> Self {
        RequestError::Socket(e)
    }
}

/// A read or write that timed out (the socket timeouts) or was interrupted: try again.
fn is_retryable(e: &io::Error) -> bool {
    matches!(
        e.kind(),
        io::ErrorKind::WouldBlock | io::ErrorKind::TimedOut | io::ErrorKind::Interrupted
    )
}

fn is_timeout(e: &tungstenite::Error) -> bool {
    matches!(e, tungstenite::Error::Io(io) if is_retryable(io))
}

fn session(
    ws: &mut WebSocket<Replay>,
    shared: &Shared,
    jobs: &SyncSender<Job>,
    requests: &mut u64,
) -> Result<End, RequestError> {
    if send_patiently(ws, Message::binary(shared.metadata.clone()), shared).is_err() {
        return Ok(End::Gone);
    }
    let mut prev_total_ms: Option<f64> = None;
    loop {
        if shared.shutdown.load(Ordering::SeqCst) {
            return Ok(End::Shutdown);
        }
        let message = match ws.read() {
            Ok(m) => m,
            Err(e) if is_timeout(&e) => continue,
            Err(tungstenite::Error::ConnectionClosed | tungstenite::Error::AlreadyClosed) => {
                return Ok(End::ClientClosed)
            }
            Err(tungstenite::Error::Protocol(
                tungstenite::error::ProtocolError::ResetWithoutClosingHandshake,
            ))
            | Err(tungstenite::Error::Io(_)) => return Ok(End::Gone),
            Err(tungstenite::Error::Capacity(e)) => {
                return Err(RequestError::Bad(format!(
                    "the message is over the server's limit of {} bytes ({e})",
                    shared.options.max_message_bytes
                )))
            }
            Err(e) => return Err(e.into()),
        };
        let received = Instant::now();
        let frame = match message {
            Message::Binary(b) => b,
            Message::Text(_) => {
                return Err(RequestError::Bad(
                    "expected a binary frame holding a msgpack observation (openpi_client's msgpack_numpy), got a text frame".into(),
                ))
            }
            Message::Close(_) => return Ok(End::ClientClosed),
            _ => continue,
        };
        let reply = answer(&frame, shared, jobs, received, prev_total_ms)?;
        if send_patiently(ws, Message::binary(reply), shared).is_err() {
            return Ok(End::Gone);
        }
        *requests += 1;
        prev_total_ms = Some(received.elapsed().as_secs_f64() * 1e3);
    }
}

/// One observation frame to one encoded reply.
fn answer(
    frame: &[u8],
    shared: &Shared,
    jobs: &SyncSender<Job>,
    received: Instant,
    prev_total_ms: Option<f64>,
) -> Result<Vec<u8>, RequestError> {
    let bad = RequestError::Bad;
    let value = msgpack::decode(frame).map_err(|e| bad(e.to_string()))?;
    let policy = &shared.policy;
    let request = read_observation(&value, &shared.map, policy.shape().state_dim)
        .map_err(|e| bad(e.to_string()))?;
    let prepared = policy
        .prepare(&request.observation)
        .map_err(|e| bad(e.to_string()))?;
    let seed = request.seed.unwrap_or_else(|| {
        shared
            .options
            .seed
            .wrapping_add(shared.next_seed.fetch_add(1, Ordering::SeqCst))
    });
    let (reply, answered) = mpsc::channel();
    let job = Job {
        prepared,
        seed,
        queued: Instant::now(),
        reply,
    };
    jobs.send(job)
        .map_err(|_| bad("the server is shutting down".into()))?;
    let sampled = answered
        .recv()
        .map_err(|_| bad("the server is shutting down".into()))?
        .map_err(bad)?;
    let (h, d) = (shared.action_horizon, policy.shape().action_dim);
    let flat: Vec<f32> = sampled
        .actions
        .iter()
        .take(h)
        .flat_map(|row| row.iter().copied())
        .collect();
    let server_ms = received.elapsed().as_secs_f64() * 1e3;
    let mut server_timing = vec![("infer_ms", Value::F64(server_ms))];
    if let Some(prev) = prev_total_ms {
        server_timing.push(("prev_total_ms", Value::F64(prev)));
    }
    let result = Value::map([
        ("actions", encode_f32(&flat, &[h, d])),
        (
            "policy_timing",
            Value::map([("infer_ms", Value::F64(sampled.model_ms))]),
        ),
        ("server_timing", Value::map(server_timing)),
    ]);
    let mut out = Vec::with_capacity(flat.len() * 4 + 256);
    msgpack::encode(&result, &mut out);
    shared.record(Some(Sample {
        server_ms: received.elapsed().as_secs_f64() * 1e3,
        model_ms: sampled.model_ms,
        queue_ms: sampled.queue_ms,
    }));
    Ok(out)
}

/// Sends one message; a write that times out is retried until [`WRITE_TIMEOUT`] has passed.
fn send_patiently(
    ws: &mut WebSocket<Replay>,
    message: Message,
    shared: &Shared,
) -> Result<(), RequestError> {
    let deadline = Instant::now() + WRITE_TIMEOUT;
    let mut result = ws.send(message);
    while let Err(e) = &result {
        if !is_timeout(e) || Instant::now() > deadline || shared.shutdown.load(Ordering::SeqCst) {
            break;
        }
        result = ws.flush();
    }
    result.map_err(RequestError::from)
}

/// Sends a close frame, ends our half of the TCP stream, and reads (discarding) until the
/// client closes its half or [`CLOSE_WAIT`] has passed. Closing a socket with unread bytes
/// in it resets the connection, and a client that sees the reset drops the frames it had
/// not handed to its caller yet, the error frame among them (Python `websockets` does).
/// After a frame that could not be read (one over the size limit) the rest of it is raw
/// bytes, so the drain is on the TCP stream, not through tungstenite.
fn close(ws: &mut WebSocket<Replay>, code: CloseCode, reason: &str) {
    if ws
        .close(Some(CloseFrame {
            code,
            reason: reason.into(),
        }))
        .is_err()
    {
        return;
    }
    let deadline = Instant::now() + CLOSE_WAIT;
    while ws.flush().is_err_and(|e| is_timeout(&e)) && Instant::now() < deadline {}
    let stream = &mut ws.get_mut().stream;
    let _ = stream.shutdown(std::net::Shutdown::Write);
    let mut buf = vec![0u8; 64 << 10];
    while Instant::now() < deadline {
        match stream.read(&mut buf) {
            Ok(0) => return,
            Ok(_) => {}
            Err(e) if is_retryable(&e) => {}
            Err(_) => return,
        }
    }
}
