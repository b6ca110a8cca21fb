//! Open-loop driving of a server: a dispatcher releases each batch of the [`Swarm`] at its due
//! time into the queue of its stream (a node's reports and positions, the IMU, or the one
//! gateway). Each stream has a worker of its own that sends its batches in order, one at a time
//! (HTTP requests on a shared keep-alive pool, or an ingest WebSocket of its own, which may keep
//! `ws_window` frames in flight), like the independent devices they stand for: one node's slow
//! answer holds back that node only. At most
//! `concurrency` requests are in flight over all streams. A batch that leaves after its due
//! time (its stream's previous batch not yet answered, or no request slot free) is booked late,
//! rather than the offered rate silently slowing: the report then says the generator did not
//! keep up. When the run ends, what a stream has not sent yet is not sent: the run's offered
//! rate is what left within it.

use std::collections::{BTreeMap, VecDeque};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use futures_util::{SinkExt, StreamExt};
use tokio::sync::{Semaphore, mpsc};
use tokio_tungstenite::tungstenite::Message;

use super::live::Departures;
use super::report::Samples;
use super::swarm::{Batch, Kind, Swarm, unix_now};

/// How batches travel.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Transport {
    /// One POST per batch (`/api/v1/reports`, `/api/v1/imu`, `/api/v1/nodes/{node}/positions`).
    Http,
    /// Frames on `/api/v1/ingest`, one socket per stream, up to `Target::ws_window` frames in
    /// flight per socket (acks come back in frame order).
    Ws,
}

/// Where and how to drive.
#[derive(Debug, Clone)]
pub struct Target {
    /// `http://host:port` (no trailing slash).
    pub base: String,
    /// Further servers (a cluster's other front ends): streams go to `base` and these in turn.
    pub others: Vec<String>,
    pub token: Option<String>,
    pub transport: Transport,
    pub concurrency: usize,
    /// Frames one WebSocket stream sends before it waits for the oldest one's ack (1: one at a
    /// time, like an HTTP stream). A streaming node sends its next batch when it is due, not
    /// when the last one is answered.
    pub ws_window: usize,
}

impl Target {
    /// The target of the `i`-th stream.
    fn for_stream(&self, i: usize) -> Target {
        let n = 1 + self.others.len();
        match i % n {
            0 => self.clone(),
            k => Target { base: self.others[k - 1].clone(), others: Vec::new(), ..self.clone() },
        }
    }

    pub fn ws_url(&self, path: &str) -> String {
        let base = self.base.replacen("https://", "wss://", 1).replacen("http://", "ws://", 1);
        match &self.token {
            Some(t) => format!("{base}{path}?token={t}"),
            None => format!("{base}{path}"),
        }
    }

    fn http_url(&self, kind: &Kind) -> String {
        match kind {
            Kind::Reports => format!("{}/api/v1/reports", self.base),
            Kind::Imu => format!("{}/api/v1/imu", self.base),
            Kind::Positions { node } => format!("{}/api/v1/nodes/{node}/positions", self.base),
        }
    }
}

/// Counters the workers fill in.
#[derive(Debug, Default)]
pub struct SendStats {
    pub reports_sent: u64,
    pub reports_accepted: u64,
    pub side_sent: u64,
    pub ack: Samples,
    pub lag: Samples,
    pub late: u64,
    pub batches: u64,
    pub errors: BTreeMap<String, u64>,
    pub first_due: Option<Instant>,
    pub last_done: Option<Instant>,
}

impl SendStats {
    fn error(&mut self, kind: &Kind, what: String) {
        *self.errors.entry(format!("{} {what}", kind.key())).or_default() += 1;
    }
}

struct Job {
    batch: Batch,
    due: Instant,
}

/// Shared between the dispatcher, the workers and the caller.
#[derive(Clone)]
pub struct Shared {
    pub stats: Arc<Mutex<SendStats>>,
    pub departures: Arc<Mutex<Departures>>,
}

/// Drive `target` with `swarm` until the next batch would be due after `until` (or forever when
/// `None`) or `stop` turns true. `progress` is called after each report batch is released with
/// the time elapsed since the start.
pub async fn drive(
    mut swarm: Swarm,
    target: &Target,
    shared: &Shared,
    until: Option<Instant>,
    mut stop: tokio::sync::watch::Receiver<bool>,
    progress: &(dyn Fn(Duration) + Sync),
) -> anyhow::Result<()> {
    let slots = Arc::new(Semaphore::new(target.concurrency.max(1)));
    // Set when the run ends: the workers send nothing more (their backlog is not offered).
    let over = Arc::new(std::sync::atomic::AtomicBool::new(false));
    let client = reqwest::Client::builder()
        .pool_max_idle_per_host(target.concurrency.max(1))
        .tcp_nodelay(true)
        .timeout(Duration::from_secs(30))
        .build()?;
    // One queue and worker per stream, made when the stream's first batch is due.
    let mut streams: std::collections::HashMap<String, mpsc::UnboundedSender<Job>> = Default::default();
    let mut handles = Vec::new();
    let mut spawn_worker = |stream: &str| {
        let (tx, rx) = mpsc::unbounded_channel::<Job>();
        let (shared, target, client) = (shared.clone(), target.for_stream(handles.len()), client.clone());
        let gate = Gate { slots: slots.clone(), over: over.clone() };
        handles.push(tokio::spawn(async move {
            match target.transport {
                Transport::Http => http_worker(rx, &client, &target, &shared, &gate).await,
                Transport::Ws => ws_worker(rx, &target, &shared, &gate).await,
            }
        }));
        tracing::debug!(stream, "load stream started");
        tx
    };
    // Unix time ↔ monotonic clock, fixed once.
    let (start, start_unix) = (Instant::now(), unix_now());
    let at = |due_unix: f64| start + Duration::from_secs_f64((due_unix - start_unix).max(0.0));
    let mut side = Vec::new();
    'run: loop {
        let batch = swarm.next(&mut side);
        let due = at(batch.due_unix);
        // The run lasts `--duration` of wall clock, also when the generator is behind its
        // schedule (then it reports the rate it did offer).
        if until.is_some_and(|u| due > u || Instant::now() >= u) {
            break;
        }
        tokio::select! {
            _ = tokio::time::sleep_until(due.into()) => {}
            _ = stop.changed() => break 'run,
        }
        for b in side.drain(..).chain(std::iter::once(batch)) {
            let job = Job { due: at(b.due_unix), batch: b };
            let tx = match streams.get(&job.batch.stream) {
                Some(tx) => tx,
                None => streams.entry(job.batch.stream.clone()).or_insert_with(|| spawn_worker(&job.batch.stream)),
            };
            if tx.send(job).is_err() {
                break 'run;
            }
        }
        if let Ok(mut s) = shared.stats.lock() {
            s.first_due.get_or_insert(due);
        }
        progress(start.elapsed());
    }
    over.store(true, std::sync::atomic::Ordering::Relaxed);
    drop(streams);
    for h in handles {
        let _ = h.await;
    }
    Ok(())
}

/// What a worker waits for before it sends: a request slot, unless the run is over.
struct Gate {
    slots: Arc<Semaphore>,
    over: Arc<std::sync::atomic::AtomicBool>,
}

impl Gate {
    /// A request slot, or `None` once the run is over.
    async fn pass(&self) -> Option<tokio::sync::SemaphorePermit<'_>> {
        let permit = self.slots.acquire().await.ok()?;
        (!self.over.load(std::sync::atomic::Ordering::Relaxed)).then_some(permit)
    }
}

/// Book the departure of a job; returns the send instant.
fn depart(shared: &Shared, job: &Job) -> Instant {
    let sent = Instant::now();
    if job.batch.kind == Kind::Reports {
        if let Ok(mut d) = shared.departures.lock() {
            d.record(&job.batch.uav_first_t, sent);
        }
        if let Ok(mut s) = shared.stats.lock() {
            s.batches += 1;
            s.reports_sent += job.batch.n as u64;
            let lag_ms = sent.saturating_duration_since(job.due).as_secs_f64() * 1e3;
            s.lag.push(lag_ms);
            s.late += u64::from(lag_ms > 10.0);
        }
    } else if let Ok(mut s) = shared.stats.lock() {
        s.side_sent += job.batch.n as u64;
    }
    sent
}

/// Book the answer of a job: `Ok(accepted)` or `Err(status or failure)`.
fn answer(shared: &Shared, job: &Job, sent: Instant, result: Result<u64, String>) {
    let done = Instant::now();
    let Ok(mut s) = shared.stats.lock() else { return };
    s.last_done = Some(done);
    match result {
        Ok(n) if job.batch.kind == Kind::Reports => {
            s.reports_accepted += n;
            s.ack.push(done.duration_since(sent).as_secs_f64() * 1e3);
        }
        Ok(_) => {}
        Err(what) => s.error(&job.batch.kind, what),
    }
}

fn accepted_of(body: &[u8]) -> Result<u64, String> {
    let v: serde_json::Value = serde_json::from_slice(body).map_err(|_| "200 without JSON".to_string())?;
    v.get("accepted").and_then(|a| a.as_u64()).ok_or_else(|| "200 without accepted".to_string())
}

async fn http_worker(
    mut rx: mpsc::UnboundedReceiver<Job>,
    client: &reqwest::Client,
    target: &Target,
    shared: &Shared,
    gate: &Gate,
) {
    while let Some(job) = rx.recv().await {
        let Some(_slot) = gate.pass().await else { break };
        let body = job.batch.http_body();
        let mut req = client.post(target.http_url(&job.batch.kind)).header("content-type", "application/json");
        if let Some(t) = &target.token {
            req = req.bearer_auth(t);
        }
        let sent = depart(shared, &job);
        let result = match req.body(body).send().await {
            Ok(res) if res.status().is_success() => match res.bytes().await {
                Ok(b) => accepted_of(&b),
                Err(_) => Err("body read failed".into()),
            },
            Ok(res) => Err(res.status().as_u16().to_string()),
            Err(e) if e.is_timeout() => Err("timeout".into()),
            Err(e) if e.is_connect() => Err("connect failed".into()),
            Err(_) => Err("request failed".into()),
        };
        answer(shared, &job, sent, result);
    }
}

type Ws = tokio_tungstenite::WebSocketStream<tokio_tungstenite::MaybeTlsStream<tokio::net::TcpStream>>;

async fn ws_worker(mut rx: mpsc::UnboundedReceiver<Job>, target: &Target, shared: &Shared, gate: &Gate) {
    let url = target.ws_url("/api/v1/ingest");
    let window = target.ws_window.max(1);
    let mut socket: Option<(WsSink, WsStream)> = None;
    let mut seq: u64 = 0;
    // Frames sent and not answered yet, oldest first, each with its request slot.
    let mut in_flight: VecDeque<(u64, Job, Instant, tokio::sync::SemaphorePermit<'_>)> = VecDeque::new();
    let mut open = true;
    loop {
        tokio::select! {
            job = rx.recv(), if open && in_flight.len() < window => {
                let Some(job) = job else { open = false; continue };
                let Some(slot) = gate.pass().await else { open = false; continue };
                if socket.is_none() {
                    socket = tokio_tungstenite::connect_async(url.as_str()).await.ok().map(|(s, _)| s.split());
                }
                let Some((sink, _)) = socket.as_mut() else {
                    let sent = depart(shared, &job);
                    answer(shared, &job, sent, Err("ws connect failed".into()));
                    continue;
                };
                seq += 1;
                let frame = job.batch.ws_frame(seq);
                let sent = depart(shared, &job);
                in_flight.push_back((seq, job, sent, slot));
                if sink.send(Message::Text(frame.into())).await.is_err() {
                    fail_all(shared, &mut in_flight, "ws closed on send");
                    socket = None;
                }
            }
            msg = next_frame(&mut socket), if !in_flight.is_empty() => match msg {
                Ok(v) => {
                    // Acks come in frame order; anything else (a server notice) is skipped.
                    let front = in_flight.front().map(|f| f.0);
                    if v.get("ack").and_then(|a| a.as_u64()) != front {
                        continue;
                    }
                    if let Some((_, job, sent, _slot)) = in_flight.pop_front() {
                        answer(shared, &job, sent, ack_result(&v));
                    }
                }
                Err(what) => {
                    fail_all(shared, &mut in_flight, what);
                    socket = None;
                }
            },
            else => break,
        }
    }
    if let Some((mut sink, _)) = socket {
        let _ = sink.close().await;
    }
}

type WsSink = futures_util::stream::SplitSink<Ws, Message>;
type WsStream = futures_util::stream::SplitStream<Ws>;

/// The next JSON text frame of the socket (pending forever without one).
async fn next_frame(socket: &mut Option<(WsSink, WsStream)>) -> Result<serde_json::Value, &'static str> {
    let Some((_, stream)) = socket.as_mut() else { return std::future::pending().await };
    loop {
        match stream.next().await {
            Some(Ok(Message::Text(text))) => {
                return serde_json::from_str(text.as_str()).map_err(|_| "ws non-JSON answer");
            }
            Some(Ok(_)) => continue,
            _ => return Err("ws closed before ack"),
        }
    }
}

/// Every frame in flight failed with `what` (the socket is gone).
fn fail_all(
    shared: &Shared,
    in_flight: &mut VecDeque<(u64, Job, Instant, tokio::sync::SemaphorePermit<'_>)>,
    what: &str,
) {
    for (_, job, sent, _slot) in in_flight.drain(..) {
        answer(shared, &job, sent, Err(what.to_string()));
    }
}

/// The outcome an ack reports.
fn ack_result(v: &serde_json::Value) -> Result<u64, String> {
    if let Some(e) = v.get("error") {
        let code = e.get("status").or_else(|| e.get("code")).map(|c| c.to_string()).unwrap_or_default();
        return Err(format!("ws error {code}").trim_end().to_string());
    }
    v.get("accepted").and_then(|a| a.as_u64()).ok_or_else(|| "ws ack without accepted".into())
}
