//! MAVLink out (issue 11): every live fix of a UAV that has a MAVLink system id
//! (`PUT /api/v1/uavs/{uav}` `{"mavlink_sysid": N}`) goes to the autopilots as MAVLink 2
//! `GPS_INPUT` (a GPS replacement: ArduPilot `GPS_TYPE` = 14, PX4's MAVLink GPS) and, on request,
//! `ODOMETRY` in `MAV_FRAME_LOCAL_NED` (external navigation); a `HEARTBEAT` once a second says
//! a ground-station component is there. `serve --mavlink-out udp:HOST:PORT` (repeatable).
//!
//! The mapping from a fix (README "MAVLink"):
//!
//! - lat / lon from the fix's WGS84 position (the server's `--origin`), alt = the fix's altitude
//!   in the origin's height reference (MAVLink's `alt` is above mean sea level: give the origin's
//!   `alt` as its MSL height);
//! - `horiz_accuracy` = √λmax of the horizontal 2×2 covariance (1σ along the worst horizontal
//!   direction), `vert_accuracy` = σ_up, `speed_accuracy` = √λmax of the 3×3 velocity covariance;
//!   `hdop` = √(σe² + σn²) and `vdop` = σ_up in metres per metre of a unit ranging error (DOP
//!   against a 1 m UERE, i.e. numerically the horizontal and vertical RMS error in metres);
//! - vn / ve / vd from the ENU velocity (NED = N, E, −U); without a velocity (range methods) the
//!   velocity and speed-accuracy fields are flagged ignored;
//! - `fix_type` 3 (3D fix) for every fix; a UAV without a fix gets no message (never a made-up
//!   position); `satellites_visible` = the number of radio links of the fix (not satellites);
//! - GPS week and milliseconds of the week from the fix time (`utc::gps_week_ms`), `time_usec` =
//!   the fix time in Unix µs.
//!
//! `GPS_INPUT` and `ODOMETRY` carry no target system: every autopilot on a link takes every one.
//! They are sent in the name of the vehicle (header system id = the UAV's, component
//! `MAV_COMP_ID_GPS` 220 / `MAV_COMP_ID_VISUAL_INERTIAL_ODOMETRY` 197, as a companion computer
//! does), so an observer can tell them apart, and an endpoint can be limited to one vehicle
//! (`?sysid=N`) so that each autopilot's link carries its own fixes only.

use std::collections::{BTreeMap, HashMap, HashSet};
use std::net::SocketAddr;
use std::str::FromStr;
use std::sync::{Arc, Mutex, PoisonError, RwLock};
use std::time::Duration;

use ::mavlink::MavHeader;
use ::mavlink::dialects::common::{
    GPS_INPUT_DATA, GpsFixType, GpsInputIgnoreFlags, HEARTBEAT_DATA, MavAutopilot, MavFrame, MavMessage, MavModeFlag,
    MavState, MavType, ODOMETRY_DATA,
};
use nalgebra::{Matrix2, Matrix3, SymmetricEigen};
use tokio::io::AsyncWriteExt;
use tokio::net::{TcpStream, UdpSocket};
use tokio::sync::mpsc;
use tokio_util::sync::CancellationToken;

use super::live::{FixOut, Live, LiveHub};
use crate::estimation::geodesy::{ENU_TO_NED, enu_to_ned};

/// `MAV_COMP_ID_GPS`: the component GPS_INPUT is sent as.
pub const COMP_GPS: u8 = 220;
/// `MAV_COMP_ID_VISUAL_INERTIAL_ODOMETRY`: the component ODOMETRY is sent as.
pub const COMP_ODOMETRY: u8 = 197;

/// How to reach one MAVLink peer, spelled as MAVProxy spells it.
#[derive(Debug, Clone, PartialEq)]
pub enum Transport {
    /// `udp:HOST:PORT` / `udpout:HOST:PORT`: datagrams to that address.
    UdpOut(String),
    /// `udpin:ADDR:PORT`: listen there; send to every peer heard from.
    UdpIn(SocketAddr),
    /// `tcp:HOST:PORT`: connect (again, with backoff, when the connection drops) and stream.
    Tcp(String),
}

/// One `--mavlink-out` endpoint: its transport and, with `?sysid=N`, the one vehicle it is for.
#[derive(Debug, Clone, PartialEq)]
pub struct Endpoint {
    pub spec: String,
    pub transport: Transport,
    pub only_sysid: Option<u8>,
}

impl FromStr for Endpoint {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, String> {
        let (main, query) = match s.split_once('?') {
            Some((m, q)) => (m, Some(q)),
            None => (s, None),
        };
        let (scheme, addr) = main.split_once(':').ok_or_else(|| {
            format!("{s:?}: expected udp:HOST:PORT, udpout:HOST:PORT, udpin:ADDR:PORT or tcp:HOST:PORT")
        })?;
        let port_ok =
            addr.rsplit_once(':').is_some_and(|(h, p)| !h.is_empty() && p.parse::<u16>().is_ok_and(|p| p > 0));
        if !port_ok {
            return Err(format!("{s:?}: {addr:?} is not HOST:PORT (a port 1…65535)"));
        }
        let transport = match scheme {
            "udp" | "udpout" => Transport::UdpOut(addr.to_owned()),
            "udpin" => Transport::UdpIn(
                addr.parse()
                    .map_err(|_| format!("{s:?}: udpin needs a numeric ADDR:PORT to listen on (e.g. 0.0.0.0:14550)"))?,
            ),
            "tcp" => Transport::Tcp(addr.to_owned()),
            other => {
                return Err(format!(
                    "{s:?}: unknown transport {other:?} (udp, udpout, udpin or tcp; tcpin and serial are not supported)"
                ));
            }
        };
        let mut only_sysid = None;
        for kv in query.into_iter().flat_map(|q| q.split('&')) {
            match kv.split_once('=') {
                Some(("sysid", v)) => {
                    only_sysid = Some(
                        v.parse::<u8>()
                            .ok()
                            .filter(|n| (1..=254).contains(n))
                            .ok_or_else(|| format!("{s:?}: sysid={v:?} must be a MAVLink system id 1…254"))?,
                    );
                }
                _ => return Err(format!("{s:?}: unknown option {kv:?} (only sysid=N)")),
            }
        }
        Ok(Endpoint { spec: s.to_owned(), transport, only_sysid })
    }
}

/// Which messages go out for each fix.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Messages {
    pub gps_input: bool,
    pub odometry: bool,
}

impl FromStr for Messages {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, String> {
        let mut m = Messages { gps_input: false, odometry: false };
        for name in s.split(',').map(str::trim) {
            match name {
                "gps_input" => m.gps_input = true,
                "odometry" => m.odometry = true,
                other => return Err(format!("unknown MAVLink message {other:?} (gps_input, odometry)")),
            }
        }
        Ok(m)
    }
}

/// `serve --mavlink-out ...` and its options.
#[derive(Debug, Clone)]
pub struct MavlinkConfig {
    pub endpoints: Vec<Endpoint>,
    /// The ground station's system and component id (HEARTBEAT).
    pub sysid: u8,
    pub compid: u8,
    /// Fix messages per UAV and second at most (fixes in between are skipped); 0: every fix.
    pub rate_hz: f64,
    pub messages: Messages,
}

/// UAV → MAVLink system id, shared by the route that sets it and the sender (cheap to clone).
#[derive(Debug, Clone, Default)]
pub struct SysidMap {
    map: Arc<RwLock<BTreeMap<String, u8>>>,
    /// Serialises changes (check, commit, apply) so that two UAVs never get one id.
    change: Arc<tokio::sync::Mutex<()>>,
}

impl SysidMap {
    pub fn new(entries: impl IntoIterator<Item = (String, u8)>) -> Self {
        Self { map: Arc::new(RwLock::new(entries.into_iter().collect())), change: Arc::default() }
    }

    pub fn get(&self, uav: &str) -> Option<u8> {
        self.map.read().unwrap_or_else(PoisonError::into_inner).get(uav).copied()
    }

    /// The UAV that has `sysid`, if any (MAVLink in).
    pub fn uav_of(&self, sysid: u8) -> Option<String> {
        let m = self.map.read().unwrap_or_else(PoisonError::into_inner);
        m.iter().find(|(_, s)| **s == sysid).map(|(u, _)| u.clone())
    }

    pub fn snapshot(&self) -> BTreeMap<String, u8> {
        self.map.read().unwrap_or_else(PoisonError::into_inner).clone()
    }

    /// The UAV other than `uav` that has `sysid`, if any.
    pub fn holder(&self, sysid: u8, uav: &str) -> Option<String> {
        let m = self.map.read().unwrap_or_else(PoisonError::into_inner);
        m.iter().find(|(u, s)| **s == sysid && u.as_str() != uav).map(|(u, _)| u.clone())
    }

    /// The lock to hold from the check to [`Self::apply`].
    pub async fn lock(&self) -> tokio::sync::MutexGuard<'_, ()> {
        self.change.lock().await
    }

    pub fn apply(&self, uav: &str, sysid: Option<u8>) {
        let mut m = self.map.write().unwrap_or_else(PoisonError::into_inner);
        match sysid {
            Some(s) => m.insert(uav.to_owned(), s),
            None => m.remove(uav),
        };
    }
}

/// √ of the largest eigenvalue of a symmetric covariance (the 1σ along its worst direction);
/// NaN when it is not finite.
fn sigma_max2(c: Matrix2<f64>) -> f64 {
    let (a, b, d) = (c[(0, 0)], c[(0, 1)], c[(1, 1)]);
    ((a + d) / 2.0 + (((a - d) / 2.0).powi(2) + b * b).sqrt()).max(0.0).sqrt()
}

fn sigma_max3(c: Matrix3<f64>) -> f64 {
    SymmetricEigen::new(c).eigenvalues.max().max(0.0).sqrt()
}

fn mat3(c: &[f64; 6]) -> Matrix3<f64> {
    let [xx, yy, zz, xy, xz, yz] = *c;
    Matrix3::new(xx, xy, xz, xy, yy, yz, xz, yz, zz)
}

/// The `GPS_INPUT` of a fix, or `None` when the fix has no WGS84 position (no origin) or a
/// covariance that is not finite.
pub fn gps_input(f: &FixOut) -> Option<GPS_INPUT_DATA> {
    let (lat, lon, alt) = (f.lat?, f.lon?, f.alt?);
    let c = mat3(&f.cov);
    if !(c.iter().all(|v| v.is_finite()) && lat.is_finite() && lon.is_finite() && alt.is_finite()) {
        return None;
    }
    let (week, week_ms) = super::utc::gps_week_ms(f.t)?;
    let horiz = sigma_max2(c.fixed_view::<2, 2>(0, 0).into_owned());
    let vert = c[(2, 2)].max(0.0).sqrt();
    let hdop = (c[(0, 0)] + c[(1, 1)]).max(0.0).sqrt();
    let mut ignore = GpsInputIgnoreFlags::empty();
    let (mut vn, mut ve, mut vd, mut speed_acc) = (0.0, 0.0, 0.0, 0.0);
    match (f.vel, f.vel_cov) {
        (Some(v), Some(vc)) if v.iter().chain(vc.iter()).all(|x| x.is_finite()) => {
            let ned = enu_to_ned(v);
            (vn, ve, vd) = (ned[0] as f32, ned[1] as f32, ned[2] as f32);
            speed_acc = sigma_max3(mat3(&vc)) as f32;
        }
        _ => {
            ignore = GpsInputIgnoreFlags::GPS_INPUT_IGNORE_FLAG_VEL_HORIZ
                | GpsInputIgnoreFlags::GPS_INPUT_IGNORE_FLAG_VEL_VERT
                | GpsInputIgnoreFlags::GPS_INPUT_IGNORE_FLAG_SPEED_ACCURACY;
        }
    }
    Some(GPS_INPUT_DATA {
        time_usec: (f.t * 1e6).round().max(0.0) as u64,
        time_week_ms: week_ms,
        lat: (lat * 1e7).round() as i32,
        lon: (lon * 1e7).round() as i32,
        alt: alt as f32,
        hdop: hdop as f32,
        vdop: vert as f32,
        vn,
        ve,
        vd,
        speed_accuracy: speed_acc,
        horiz_accuracy: horiz as f32,
        vert_accuracy: vert as f32,
        ignore_flags: ignore,
        time_week: week,
        gps_id: 0,
        fix_type: GpsFixType::GPS_FIX_TYPE_3D_FIX,
        satellites_visible: f.links.min(255) as u8,
    })
}

/// The 21 upper-triangle entries (row-major) of the 6×6 covariance with `pos` (3×3) as its
/// position block and `angle_var` on the attitude diagonal.
fn upper21(pos: &Matrix3<f64>, angle_var: f64) -> [f32; 21] {
    let mut m = nalgebra::Matrix6::<f64>::zeros();
    m.fixed_view_mut::<3, 3>(0, 0).copy_from(pos);
    for i in 3..6 {
        m[(i, i)] = angle_var;
    }
    let mut out = [0f32; 21];
    let mut k = 0;
    for i in 0..6 {
        for j in i..6 {
            out[k] = m[(i, j)] as f32;
            k += 1;
        }
    }
    out
}

/// The attitude variance ODOMETRY carries (rad²): π², i.e. unknown — swarmloc positions, it does
/// not measure attitude, so its ODOMETRY must not be an autopilot's yaw source.
pub const ODOMETRY_ANGLE_VAR: f64 = std::f64::consts::PI * std::f64::consts::PI;

/// The `ODOMETRY` of a fix in `MAV_FRAME_LOCAL_NED` about the server's origin: position and
/// velocity NED (the ENU → NED change, [`ENU_TO_NED`], applied once here to the vectors and the
/// covariances), identity attitude with [`ODOMETRY_ANGLE_VAR`], angular rates NaN (unknown);
/// without a velocity, velocity NaN and its covariance's first element NaN (MAVLink's
/// "unknown").
pub fn odometry(f: &FixOut) -> Option<ODOMETRY_DATA> {
    let c = mat3(&f.cov);
    if !c.iter().all(|v| v.is_finite()) {
        return None;
    }
    let p = enu_to_ned([f.x, f.y, f.z]);
    let pc = ENU_TO_NED * c * ENU_TO_NED.transpose();
    let (v, vcov) = match (f.vel, f.vel_cov) {
        (Some(v), Some(vc)) if v.iter().chain(vc.iter()).all(|x| x.is_finite()) => {
            let n = enu_to_ned(v);
            let vc = ENU_TO_NED * mat3(&vc) * ENU_TO_NED.transpose();
            ([n[0] as f32, n[1] as f32, n[2] as f32], upper21(&vc, ODOMETRY_ANGLE_VAR))
        }
        _ => {
            let mut u = [0f32; 21];
            u[0] = f32::NAN;
            ([f32::NAN; 3], u)
        }
    };
    Some(ODOMETRY_DATA {
        time_usec: (f.t * 1e6).round().max(0.0) as u64,
        x: p[0] as f32,
        y: p[1] as f32,
        z: p[2] as f32,
        q: [1.0, 0.0, 0.0, 0.0],
        vx: v[0],
        vy: v[1],
        vz: v[2],
        rollspeed: f32::NAN,
        pitchspeed: f32::NAN,
        yawspeed: f32::NAN,
        pose_covariance: upper21(&pc, ODOMETRY_ANGLE_VAR),
        velocity_covariance: vcov,
        frame_id: MavFrame::MAV_FRAME_LOCAL_NED,
        child_frame_id: MavFrame::MAV_FRAME_LOCAL_NED,
    })
}

/// The ground station's `HEARTBEAT`.
pub fn heartbeat() -> HEARTBEAT_DATA {
    HEARTBEAT_DATA {
        custom_mode: 0,
        mavtype: MavType::MAV_TYPE_GCS,
        autopilot: MavAutopilot::MAV_AUTOPILOT_INVALID,
        base_mode: MavModeFlag::empty(),
        system_status: MavState::MAV_STATE_ACTIVE,
        mavlink_version: 3,
    }
}

/// One encoded MAVLink 2 frame and the vehicle it is about (`None`: the heartbeat, for all).
#[derive(Debug)]
struct Frame {
    sysid: Option<u8>,
    bytes: Vec<u8>,
}

/// Encodes frames with a sequence number per sender (system, component).
#[derive(Debug, Default)]
struct Encoder {
    seq: HashMap<(u8, u8), u8>,
}

impl Encoder {
    fn encode(&mut self, sysid: u8, compid: u8, msg: &MavMessage) -> Vec<u8> {
        let s = self.seq.entry((sysid, compid)).or_insert(0);
        let header = MavHeader { system_id: u32::from(sysid), component_id: compid, sequence: *s };
        *s = s.wrapping_add(1);
        let mut out = Vec::with_capacity(::mavlink::consts::MAX_FRAME_SIZE);
        // Writing into a Vec cannot fail.
        let _ = ::mavlink::write_v2_msg(&mut out, header, msg);
        out
    }
}

/// The sender: subscribes to the live fixes, encodes each due fix of a mapped UAV once and hands
/// the frames to every endpoint that wants them; a heartbeat every second. Runs until `cancel`.
pub async fn run(
    cfg: MavlinkConfig,
    live: LiveHub,
    map: SysidMap,
    metrics: crate::metrics::Metrics,
    cancel: CancellationToken,
) {
    let mut outs = Vec::new();
    for ep in &cfg.endpoints {
        let (tx, rx) = mpsc::channel::<Arc<Frame>>(1024);
        tokio::spawn(endpoint(ep.clone(), rx, cancel.clone()));
        outs.push((ep.only_sysid, tx));
    }
    let mut sub = live.subscribe(None);
    let mut enc = Encoder::default();
    let mut last: HashMap<String, f64> = HashMap::new();
    let min_gap = if cfg.rate_hz > 0.0 { 1.0 / cfg.rate_hz } else { 0.0 };
    let mut beat = tokio::time::interval(Duration::from_secs(1));
    let send = |frame: Frame, message: &'static str, outs: &Vec<(Option<u8>, mpsc::Sender<Arc<Frame>>)>| {
        let frame = Arc::new(frame);
        metrics.mavlink_out(message, 1);
        for (only, tx) in outs {
            if only.is_none() || frame.sysid.is_none() || *only == frame.sysid {
                // A full queue (a stalled TCP peer) loses this frame rather than stall the others.
                if tx.try_send(frame.clone()).is_err() {
                    metrics.mavlink_out("dropped", 1);
                }
            }
        }
    };
    loop {
        tokio::select! {
            _ = cancel.cancelled() => break,
            _ = beat.tick() => {
                let bytes = enc.encode(cfg.sysid, cfg.compid, &MavMessage::HEARTBEAT(heartbeat()));
                send(Frame { sysid: None, bytes }, "heartbeat", &outs);
            }
            m = sub.recv() => {
                let Some(m) = m else { break };
                let Live::Fix(f) = m else { continue };
                let f = &f.fix;
                let Some(sysid) = map.get(&f.uav) else { continue };
                // A small tolerance: fixes are on a grid, so 5 Hz of a 10 Hz grid is every other.
                if last.get(&f.uav).is_some_and(|&t| f.t - t < min_gap - 1e-3) {
                    continue;
                }
                let mut sent = false;
                if cfg.messages.gps_input && let Some(g) = gps_input(f) {
                    let bytes = enc.encode(sysid, COMP_GPS, &MavMessage::GPS_INPUT(g));
                    send(Frame { sysid: Some(sysid), bytes }, "gps_input", &outs);
                    sent = true;
                }
                if cfg.messages.odometry && let Some(o) = odometry(f) {
                    let bytes = enc.encode(sysid, COMP_ODOMETRY, &MavMessage::ODOMETRY(o));
                    send(Frame { sysid: Some(sysid), bytes }, "odometry", &outs);
                    sent = true;
                }
                if sent {
                    last.insert(f.uav.clone(), f.t);
                }
            }
        }
    }
}

/// One endpoint's task: writes the frames it is given to its peer(s) until `cancel`.
async fn endpoint(ep: Endpoint, mut rx: mpsc::Receiver<Arc<Frame>>, cancel: CancellationToken) {
    match &ep.transport {
        Transport::UdpOut(addr) => {
            let target = loop {
                match tokio::net::lookup_host(addr.as_str()).await.map(|mut a| a.next()) {
                    Ok(Some(a)) => break a,
                    r => {
                        tracing::warn!(endpoint = %ep.spec, error = ?r.err(), "MAVLink endpoint does not resolve; retrying in 5 s");
                        tokio::select! { _ = cancel.cancelled() => return, _ = tokio::time::sleep(Duration::from_secs(5)) => {} }
                    }
                }
            };
            let bind: SocketAddr =
                if target.is_ipv4() { ([0, 0, 0, 0], 0).into() } else { "[::]:0".parse().unwrap_or(target) };
            let sock = match UdpSocket::bind(bind).await {
                Ok(s) => s,
                Err(e) => {
                    tracing::error!(endpoint = %ep.spec, error = %e, "MAVLink UDP socket");
                    return;
                }
            };
            tracing::info!(endpoint = %ep.spec, %target, "MAVLink out");
            loop {
                tokio::select! {
                    _ = cancel.cancelled() => return,
                    f = rx.recv() => {
                        let Some(f) = f else { return };
                        // A peer that is not listening (ICMP port unreachable) is no reason to stop.
                        let _ = sock.send_to(&f.bytes, target).await;
                    }
                }
            }
        }
        Transport::UdpIn(addr) => {
            let sock = match UdpSocket::bind(addr).await {
                Ok(s) => Arc::new(s),
                Err(e) => {
                    tracing::error!(endpoint = %ep.spec, error = %e, "cannot listen for MAVLink peers");
                    return;
                }
            };
            tracing::info!(endpoint = %ep.spec, "MAVLink out to the peers heard on this address");
            let peers: Arc<Mutex<HashSet<SocketAddr>>> = Arc::default();
            let mut buf = [0u8; 512];
            loop {
                tokio::select! {
                    _ = cancel.cancelled() => return,
                    r = sock.recv_from(&mut buf) => {
                        if let Ok((_, peer)) = r {
                            peers.lock().unwrap_or_else(PoisonError::into_inner).insert(peer);
                        }
                    }
                    f = rx.recv() => {
                        let Some(f) = f else { return };
                        let to: Vec<SocketAddr> = peers.lock().unwrap_or_else(PoisonError::into_inner).iter().copied().collect();
                        for p in to {
                            let _ = sock.send_to(&f.bytes, p).await;
                        }
                    }
                }
            }
        }
        Transport::Tcp(addr) => {
            let mut backoff = Duration::from_millis(100);
            loop {
                let conn = tokio::select! {
                    _ = cancel.cancelled() => return,
                    c = TcpStream::connect(addr.as_str()) => c,
                };
                match conn {
                    Ok(mut s) => {
                        tracing::info!(endpoint = %ep.spec, "MAVLink TCP connected");
                        let _ = s.set_nodelay(true);
                        backoff = Duration::from_millis(100);
                        // Frames queued while disconnected are stale: start from now.
                        while rx.try_recv().is_ok() {}
                        loop {
                            tokio::select! {
                                _ = cancel.cancelled() => return,
                                f = rx.recv() => {
                                    let Some(f) = f else { return };
                                    if s.write_all(&f.bytes).await.is_err() {
                                        break;
                                    }
                                }
                            }
                        }
                        tracing::warn!(endpoint = %ep.spec, "MAVLink TCP connection lost; reconnecting");
                    }
                    Err(e) => tracing::debug!(endpoint = %ep.spec, error = %e, "MAVLink TCP connect failed"),
                }
                tokio::select! { _ = cancel.cancelled() => return, _ = tokio::time::sleep(backoff) => {} }
                backoff = (backoff * 2).min(Duration::from_secs(5));
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::estimation::geodesy::enu_to_wgs84;
    use crate::model::Origin;

    fn fix(vel: Option<[f64; 3]>) -> FixOut {
        let o = Origin { lat: 52.2297, lon: 21.0122, alt: 110.0 };
        let pos = [120.0, -40.0, 25.0];
        let (lat, lon, alt) = enu_to_wgs84(&o, pos);
        FixOut {
            uav: "uav-1".into(),
            t: 1_765_620_000.1,
            x: pos[0],
            y: pos[1],
            z: pos[2],
            // σe 3, σn 2, σu 4, cov(e, n) = 1.5, cov(e, u) = 0.5, cov(n, u) = −0.25.
            cov: [9.0, 4.0, 16.0, 1.5, 0.5, -0.25],
            method: "tight".into(),
            links: 7,
            gdop: 1.8,
            lat: Some(lat),
            lon: Some(lon),
            alt: Some(alt),
            vel,
            vel_cov: vel.map(|_| [0.04, 0.09, 0.01, 0.0, 0.0, 0.0]),
        }
    }

    fn roundtrip(sysid: u8, compid: u8, m: &MavMessage) -> (MavHeader, MavMessage) {
        let bytes = Encoder::default().encode(sysid, compid, m);
        assert_eq!(bytes[0], 0xFD, "MAVLink 2 magic");
        let mut r = ::mavlink::MavlinkReader::new(&bytes[..]);
        r.read_message::<MavMessage>(::mavlink::MavlinkVersion::V2).unwrap()
    }

    #[test]
    fn gps_input_maps_position_accuracy_velocity_and_time() {
        let f = fix(Some([2.0, -1.0, 0.5]));
        let g = gps_input(&f).unwrap();
        let (h, back) = roundtrip(3, COMP_GPS, &MavMessage::GPS_INPUT(g));
        assert_eq!((h.system_id, h.component_id), (3, COMP_GPS));
        let MavMessage::GPS_INPUT(g) = back else { panic!("{back:?}") };
        assert_eq!(g.lat, (f.lat.unwrap() * 1e7).round() as i32);
        assert_eq!(g.lon, (f.lon.unwrap() * 1e7).round() as i32);
        assert!((f64::from(g.alt) - f.alt.unwrap()).abs() < 1e-3);
        // NED: north = ENU y, east = ENU x, down = −up.
        assert_eq!((g.vn, g.ve, g.vd), (-1.0, 2.0, -0.5));
        // Horizontal block [[9, 1.5], [1.5, 4]]: λmax = 6.5 + √(2.5² + 1.5²) = 9.4155.
        assert!((f64::from(g.horiz_accuracy) - 9.415_476_1f64.sqrt()).abs() < 1e-5, "{}", g.horiz_accuracy);
        assert_eq!((g.vert_accuracy, g.vdop), (4.0, 4.0));
        assert!((f64::from(g.hdop) - 13f64.sqrt()).abs() < 1e-6);
        assert!((f64::from(g.speed_accuracy) - 0.3).abs() < 1e-6, "{}", g.speed_accuracy);
        assert_eq!(g.fix_type, GpsFixType::GPS_FIX_TYPE_3D_FIX);
        assert_eq!(g.satellites_visible, 7);
        assert_eq!((g.time_week, g.time_week_ms), (2396, 554_418_100));
        assert_eq!(g.time_usec, 1_765_620_000_100_000);
        assert!(g.ignore_flags.is_empty());
    }

    #[test]
    fn without_velocity_the_velocity_fields_are_ignored_and_without_origin_nothing_is_sent() {
        let g = gps_input(&fix(None)).unwrap();
        assert!(g.ignore_flags.contains(GpsInputIgnoreFlags::GPS_INPUT_IGNORE_FLAG_VEL_HORIZ));
        assert!(g.ignore_flags.contains(GpsInputIgnoreFlags::GPS_INPUT_IGNORE_FLAG_SPEED_ACCURACY));
        let no_origin = FixOut { lat: None, lon: None, alt: None, ..fix(None) };
        assert!(gps_input(&no_origin).is_none());
        let bad = FixOut { cov: [f64::NAN, 1.0, 1.0, 0.0, 0.0, 0.0], ..fix(None) };
        assert!(gps_input(&bad).is_none() && odometry(&bad).is_none());
    }

    /// ENU → NED is done once, for the position, the velocity and both covariances.
    #[test]
    fn odometry_is_local_ned() {
        let f = fix(Some([2.0, -1.0, 0.5]));
        let (h, back) = roundtrip(3, COMP_ODOMETRY, &MavMessage::ODOMETRY(odometry(&f).unwrap()));
        assert_eq!(h.component_id, COMP_ODOMETRY);
        let MavMessage::ODOMETRY(o) = back else { panic!("{back:?}") };
        assert_eq!(o.frame_id, MavFrame::MAV_FRAME_LOCAL_NED);
        assert_eq!((o.x, o.y, o.z), (-40.0, 120.0, -25.0));
        assert_eq!((o.vx, o.vy, o.vz), (-1.0, 2.0, -0.5));
        let p = o.pose_covariance;
        // Row 0 (N): σn² 4, cov(n, e) 1.5, cov(n, d) = −cov(n, u) = 0.25, then the attitude columns.
        assert_eq!(&p[0..3], &[4.0, 1.5, 0.25]);
        // Row 1 (E) from its diagonal: σe² 9, cov(e, d) = −0.5; row 2 (D): σu² 16.
        assert_eq!(&p[6..8], &[9.0, -0.5]);
        assert_eq!(p[11], 16.0);
        assert!((f64::from(p[15]) - ODOMETRY_ANGLE_VAR).abs() < 1e-5 && p[20] == p[15]);
        assert_eq!(&o.velocity_covariance[0..1], &[0.09]);
        assert_eq!(o.velocity_covariance[6], 0.04);
        let none = odometry(&fix(None)).unwrap();
        assert!(none.vx.is_nan() && none.velocity_covariance[0].is_nan());
    }

    #[test]
    fn heartbeat_is_a_ground_station() {
        let (h, back) = roundtrip(255, 190, &MavMessage::HEARTBEAT(heartbeat()));
        assert_eq!((h.system_id, h.component_id), (255, 190));
        let MavMessage::HEARTBEAT(b) = back else { panic!() };
        assert_eq!((b.mavtype, b.autopilot), (MavType::MAV_TYPE_GCS, MavAutopilot::MAV_AUTOPILOT_INVALID));
    }

    #[test]
    fn endpoints_parse_as_mavproxy_spells_them() {
        let e: Endpoint = "udp:127.0.0.1:14550".parse().unwrap();
        assert_eq!((e.transport, e.only_sysid), (Transport::UdpOut("127.0.0.1:14550".into()), None));
        let e: Endpoint = "udpin:0.0.0.0:14551?sysid=2".parse().unwrap();
        assert_eq!((e.transport, e.only_sysid), (Transport::UdpIn("0.0.0.0:14551".parse().unwrap()), Some(2)));
        assert_eq!("tcp:fc.local:5760".parse::<Endpoint>().unwrap().transport, Transport::Tcp("fc.local:5760".into()));
        for bad in
            ["udp:14550", "serial:/dev/ttyS0:57600", "udp:host:0", "udp:h:1?sysid=0", "udp:h:1?rate=5", "udpin:host:1"]
        {
            assert!(bad.parse::<Endpoint>().is_err(), "{bad}");
        }
        assert_eq!("gps_input,odometry".parse::<Messages>().unwrap(), Messages { gps_input: true, odometry: true });
        assert!("gps".parse::<Messages>().is_err());
    }

    #[test]
    fn sysid_map_knows_who_holds_an_id() {
        let m = SysidMap::new([("a".to_string(), 1)]);
        assert_eq!(m.holder(1, "b").as_deref(), Some("a"));
        assert_eq!(m.holder(1, "a"), None);
        m.apply("a", None);
        assert_eq!(m.get("a"), None);
    }
}
