//! Live fixes: the hub ([`LiveHub`]: the latest fix of each UAV, and subscriptions by UAV) and
//! its WebSocket endpoint `/api/v1/live?uav=a,b` ([`handler`]); MQTT's fix publisher subscribes
//! to the same hub.
//!
//! Each subscription has its own bounded queue and a filter (the UAVs it asked for, or all): a
//! fix goes only to the subscriptions that want its UAV, so a subscriber is woken only for those.
//! A subscriber whose queue is full misses fixes (counted) instead of holding anyone back; its
//! next receive says so, and the endpoint sends `{"type": "lagged", "missed": N}` and then the
//! latest fix of each UAV it follows (a resync). A client that does not read at all is dropped
//! after `--ws-write-timeout-s` with close 1008 (`ws.rs`), its backlog counted as dropped.

use std::collections::{BTreeMap, HashSet};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex, PoisonError};
use std::time::Duration;

use axum::Extension;
use axum::extract::State;
use axum::extract::ws::{Message, WebSocket, WebSocketUpgrade};
use axum::response::Response;
use futures_util::StreamExt;
use serde::{Deserialize, Serialize};
use tokio::sync::mpsc;
use utoipa::{IntoParams, ToSchema};

use axum::extract::ws::rejection::WebSocketUpgradeRejection;

use super::AppState;
use super::auth::BearerSubprotocol;
use super::error::{ApiError, AppQuery};
use super::ws::{self, Sent};
use crate::estimation::geodesy::enu_to_wgs84;
use crate::model::Origin;
use crate::storage::FixRecord;

/// A fix as the API shows it (`GET /api/v1/uavs`, tracks, live frames): a position estimate of
/// one UAV in the local ENU frame; lat, lon, alt only when the server has a WGS84 origin.
#[derive(Debug, Clone, PartialEq, Serialize, ToSchema)]
#[schema(as = Fix)]
pub struct FixOut {
    #[schema(schema_with = crate::model::schema::uav_id)]
    pub uav: String,
    /// Time of the fix, Unix s.
    pub t: f64,
    /// East, m.
    pub x: f64,
    /// North, m.
    pub y: f64,
    /// Up, m.
    pub z: f64,
    /// Position covariance, m²: `[sxx, syy, szz, sxy, sxz, syz]`.
    #[schema(min_items = 6, max_items = 6)]
    pub cov: [f64; 6],
    #[schema(schema_with = crate::engine::method_schema)]
    pub method: String,
    /// Links (nodes) that contributed.
    pub links: u32,
    /// Geometric dilution of precision of the contributing nodes.
    pub gdop: f64,
    /// WGS84 latitude, degrees (with an origin only).
    #[serde(skip_serializing_if = "Option::is_none")]
    #[schema(required = false, nullable = false)]
    pub lat: Option<f64>,
    /// WGS84 longitude, degrees.
    #[serde(skip_serializing_if = "Option::is_none")]
    #[schema(required = false, nullable = false)]
    pub lon: Option<f64>,
    /// WGS84 ellipsoidal altitude, m.
    #[serde(skip_serializing_if = "Option::is_none")]
    #[schema(required = false, nullable = false)]
    pub alt: Option<f64>,
    /// ENU velocity `[vx, vy, vz]`, m/s, for the methods that estimate it (tight); null for the
    /// range methods.
    #[schema(min_items = 3, max_items = 3, required = true)]
    pub vel: Option<[f64; 3]>,
    /// Velocity covariance, (m/s)²: `[sxx, syy, szz, sxy, sxz, syz]`; null with `vel`.
    #[schema(min_items = 6, max_items = 6, required = true)]
    pub vel_cov: Option<[f64; 6]>,
}

impl FixOut {
    pub fn new(f: &FixRecord, origin: Option<&Origin>) -> Self {
        let geo = origin.map(|o| enu_to_wgs84(o, f.pos));
        Self {
            uav: f.uav.clone(),
            t: f.t,
            x: f.pos[0],
            y: f.pos[1],
            z: f.pos[2],
            cov: f.cov,
            method: f.method.clone(),
            links: f.links,
            gdop: f.gdop,
            lat: geo.map(|g| g.0),
            lon: geo.map(|g| g.1),
            alt: geo.map(|g| g.2),
            vel: f.vel,
            vel_cov: f.vel_cov,
        }
    }
}

/// One broadcast fix: the record and its live frame, serialised once for every client.
#[derive(Debug)]
pub struct LiveFix {
    pub fix: FixOut,
    pub frame: String,
}

/// A server frame of `/api/v1/live`: a new fix (`type` `fix`), or (`type` `lagged`) the client
/// fell behind and `missed` frames were dropped; the latest fix of every UAV it follows then comes.
#[derive(Serialize, ToSchema)]
#[serde(tag = "type", rename_all = "snake_case")]
pub(crate) enum LiveFrame {
    Fix(Box<FixOut>),
    Lagged {
        #[schema(minimum = 1)]
        missed: u64,
    },
}

/// The live hub (cheap to clone).
#[derive(Debug, Clone)]
pub struct LiveHub {
    subscribers: Arc<Mutex<Vec<Subscriber>>>,
    capacity: usize,
    latest: Arc<Mutex<BTreeMap<String, Arc<LiveFix>>>>,
    origin: Option<Origin>,
    /// Cluster mode: every fix published here is also sent on (to NATS, `server::cluster`).
    tap: Option<mpsc::UnboundedSender<FixRecord>>,
}

#[derive(Debug)]
struct Subscriber {
    /// The UAVs it follows; `None`: all.
    filter: Option<HashSet<String>>,
    tx: mpsc::Sender<Arc<LiveFix>>,
    missed: Arc<AtomicU64>,
}

/// One subscription to the hub.
#[derive(Debug)]
pub struct Subscription {
    rx: mpsc::Receiver<Arc<LiveFix>>,
    missed: Arc<AtomicU64>,
}

/// What a subscription receives.
#[derive(Debug)]
pub enum Live {
    Fix(Arc<LiveFix>),
    /// Fixes were missed (the queue was full); what was still queued is dropped with them.
    Lagged(u64),
}

impl Subscription {
    /// The next fix, or the news that some were missed; `None` when the hub is gone.
    pub async fn recv(&mut self) -> Option<Live> {
        let missed = self.missed.swap(0, Ordering::Relaxed);
        if missed > 0 {
            let mut dropped = 0;
            while self.rx.try_recv().is_ok() {
                dropped += 1;
            }
            return Some(Live::Lagged(missed + dropped));
        }
        self.rx.recv().await.map(Live::Fix)
    }

    /// Give up the subscription's backlog: how many fixes were missed or still queued.
    pub fn discard(&mut self) -> u64 {
        let mut n = self.missed.swap(0, Ordering::Relaxed);
        while self.rx.try_recv().is_ok() {
            n += 1;
        }
        n
    }
}

impl LiveHub {
    /// `capacity`: fixes queued per subscriber before it misses some.
    pub fn new(capacity: usize, origin: Option<Origin>) -> Self {
        Self { subscribers: Arc::default(), capacity: capacity.max(1), latest: Arc::default(), origin, tap: None }
    }

    /// Also hand every fix [`LiveHub::publish`]ed to `tap` (not those of [`LiveHub::relay`]).
    pub(crate) fn with_tap(mut self, tap: mpsc::UnboundedSender<FixRecord>) -> Self {
        self.tap = Some(tap);
        self
    }

    /// Subscribe to the fixes of `filter`'s UAVs (`None`: every UAV).
    pub fn subscribe(&self, filter: Option<HashSet<String>>) -> Subscription {
        let (tx, rx) = mpsc::channel(self.capacity);
        let missed = Arc::new(AtomicU64::new(0));
        self.subscribers.lock().unwrap_or_else(PoisonError::into_inner).push(Subscriber {
            filter,
            tx,
            missed: missed.clone(),
        });
        Subscription { rx, missed }
    }

    /// Publish a fix: it becomes the UAV's latest and goes to the subscriptions that follow its
    /// UAV.
    pub fn publish(&self, f: &FixRecord) {
        if let Some(tap) = &self.tap {
            // A closed tap (shutdown) needs nothing more.
            let _ = tap.send(f.clone());
        }
        self.relay(f);
    }

    /// [`LiveHub::publish`] a fix computed elsewhere (another instance of a cluster): it is not
    /// handed to the tap again.
    pub(crate) fn relay(&self, f: &FixRecord) {
        let fix = FixOut::new(f, self.origin.as_ref());
        let frame = serde_json::to_string(&LiveFrame::Fix(Box::new(fix.clone()))).unwrap_or_default();
        let live = Arc::new(LiveFix { fix, frame });
        {
            let mut latest = self.latest.lock().unwrap_or_else(PoisonError::into_inner);
            match latest.get(&live.fix.uav) {
                Some(old) if old.fix.t > live.fix.t => {}
                _ => {
                    latest.insert(live.fix.uav.clone(), live.clone());
                }
            }
        }
        let mut subs = self.subscribers.lock().unwrap_or_else(PoisonError::into_inner);
        subs.retain(|s| {
            if s.filter.as_ref().is_some_and(|f| !f.contains(&live.fix.uav)) {
                return !s.tx.is_closed();
            }
            match s.tx.try_send(live.clone()) {
                Ok(()) => true,
                Err(mpsc::error::TrySendError::Full(_)) => {
                    s.missed.fetch_add(1, Ordering::Relaxed);
                    true
                }
                Err(mpsc::error::TrySendError::Closed(_)) => false,
            }
        });
    }

    /// The latest fix of each UAV, by name.
    pub fn latest(&self) -> Vec<Arc<LiveFix>> {
        self.latest.lock().unwrap_or_else(PoisonError::into_inner).values().cloned().collect()
    }
}

#[derive(Debug, Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
pub(crate) struct LiveQuery {
    /// Comma-separated UAV ids (each under the id rule); absent: every UAV.
    pub uav: Option<String>,
}

/// `GET /api/v1/live` (WebSocket).
#[utoipa::path(get, path = "/api/v1/live", operation_id = "live", tag = "live",
    summary = "Live fixes over a WebSocket",
    description = "WebSocket upgrade (RFC 6455: Connection: Upgrade, Upgrade: websocket, Sec-WebSocket-Key, Sec-WebSocket-Version: 13); the server sends a LiveFrame per new fix. A request that is not a WebSocket upgrade is answered 426 with the JSON error.",
    params(LiveQuery, super::openapi::WsHeaders),
    responses(
        (status = 101, description = "Switching to the WebSocket protocol; server text frames are LiveFrames.", body = LiveFrame),
        (status = 426, description = "Not a WebSocket upgrade request.", body = crate::ingest::rejection::ErrorBody)))]
pub(crate) async fn handler(
    State(state): State<AppState>,
    AppQuery(q): AppQuery<LiveQuery>,
    proto: Option<Extension<BearerSubprotocol>>,
    slot: Option<Extension<super::http::ConnSlot>>,
    ws: Result<WebSocketUpgrade, WebSocketUpgradeRejection>,
) -> Result<Response, ApiError> {
    let mut ws = ws?;
    if let Some(Extension(p)) = proto {
        ws.set_selected_protocol(p.0);
    }
    let filter: Option<HashSet<String>> = match q.uav.as_deref() {
        None | Some("") => None,
        Some(s) => {
            let set: HashSet<String> = s.split(',').map(str::to_owned).collect();
            for u in &set {
                if let Err(p) = crate::ingest::validate::check_id(u) {
                    return Err(ApiError::invalid_param("uav", format!("{u:?} {p}"), "invalid_id"));
                }
            }
            Some(set)
        }
    };
    let tracker = state.tracker.clone();
    Ok(ws.max_message_size(64 * 1024).on_upgrade(move |socket| {
        tracker.track_future(async move {
            // The connection keeps its place under --max-connections while the socket is open.
            let _slot = slot;
            live_loop(state, socket, filter).await
        })
    }))
}

async fn live_loop(state: AppState, socket: WebSocket, filter: Option<HashSet<String>>) {
    let wanted = |uav: &str| filter.as_ref().is_none_or(|f| f.contains(uav));
    let mut sub = state.live.subscribe(filter.clone());
    let (mut sink, mut stream) = socket.split();
    state.metrics.live_subscribers(1);
    let cancel = state.cancel.clone();
    let wt = Duration::from_secs_f64(state.config.ws_write_timeout_s);
    // Every send is bounded (`ws.rs`): a client that does not read is dropped, never waited for.
    let outcome = loop {
        tokio::select! {
            _ = cancel.cancelled() => {
                ws::close(&mut sink, 1001, "server shutting down").await;
                break Sent::Closed;
            }
            msg = stream.next() => match msg {
                Some(Ok(Message::Close(_))) | None => break Sent::Closed,
                Some(Err(e)) => {
                    let (code, reason) = ws::close_for_read_error(&e);
                    ws::close(&mut sink, code, reason).await;
                    break Sent::Closed;
                }
                Some(Ok(_)) => {} // pings are answered by axum; anything else is ignored
            },
            fix = sub.recv() => match fix {
                Some(Live::Fix(f)) => {
                    let sent = ws::send(&mut sink, Message::Text(f.frame.clone().into()), wt, &cancel).await;
                    if sent != Sent::Ok {
                        break sent;
                    }
                }
                Some(Live::Lagged(n)) => {
                    state.metrics.live_dropped(n);
                    let lag = serde_json::to_string(&LiveFrame::Lagged { missed: n }).unwrap_or_default();
                    let mut sent = ws::send(&mut sink, Message::Text(lag.into()), wt, &cancel).await;
                    for f in state.live.latest() {
                        if sent != Sent::Ok {
                            break;
                        }
                        if wanted(&f.fix.uav) {
                            sent = ws::send(&mut sink, Message::Text(f.frame.clone().into()), wt, &cancel).await;
                        }
                    }
                    if sent != Sent::Ok {
                        break sent;
                    }
                }
                None => break Sent::Closed,
            },
        }
    };
    if outcome == Sent::Stalled {
        // The frame that could not be sent and everything still queued for it are lost.
        state.metrics.live_dropped(1 + sub.discard());
        ws::drop_stalled(&mut sink, &state.metrics, "live").await;
    }
    state.metrics.live_subscribers(-1);
}
