//! MAVLink in (issue 11 item 2): `serve --mavlink-in udpin:ADDR:PORT` listens for MAVLink 2
//! (and 1) telemetry of the vehicles and ingests, for each vehicle whose system id is mapped to
//! a UAV (`PUT /api/v1/uavs/{uav}` `{"mavlink_sysid": N}`), its inertial velocity and barometric
//! altitude as IMU samples — through the same validation and durable path as `POST /api/v1/imu`
//! (`Ingest::submit`: the samples of one UAV in one burst of datagrams form a batch; a refused
//! batch is submitted again sample by sample, so only the refused samples are lost).
//!
//! - `LOCAL_POSITION_NED`: `vx, vy, vz` (NED, m/s) → the sample's ENU velocity (vy, vx, −vz);
//! - `ALTITUDE`: `altitude_amsl` − the origin's altitude → the sample's `alt` (ENU up, m), used
//!   for the next `LOCAL_POSITION_NED` when at most 0.5 s older (else `alt` is empty);
//! - time: the vehicle's `time_boot_ms` on the Unix clock of its `SYSTEM_TIME`
//!   (`time_unix_usec − time_boot_ms`, the latest); before a `SYSTEM_TIME` arrives, the offset
//!   is taken once from the server's clock at the first message (so a stream stays in order).
//!
//! What is promised: MAVLink has no acknowledgement, so nothing is acknowledged; a sample is used
//! once committed like any IMU sample; a sample refused (validation, a full disk) is not stored,
//! logged and counted (`swarmloc_mavlink_in_total{outcome="rejected"}`, and
//! `swarmloc_reports_rejected_total` like any refusal); messages of an unmapped system id are
//! ignored (logged, `outcome="unmapped"`). A datagram lost on the way is lost. Other messages
//! (`SCALED_PRESSURE`, `VFR_HUD`, …) are ignored: a pressure needs a reference to be an altitude,
//! and `VFR_HUD` has no time.

use std::collections::HashMap;
use std::net::SocketAddr;

use ::mavlink::dialects::common::MavMessage;
use tokio::net::UdpSocket;
use tokio_util::sync::CancellationToken;

use super::mavlink::SysidMap;
use crate::ingest::{Ingest, Submission};
use crate::model::{ImuSample, Origin};

/// Per vehicle: the boot-time → Unix offset and the latest altitude.
#[derive(Debug, Default, Clone, Copy)]
struct Vehicle {
    /// Unix s − boot s; `from_system_time` says whether a SYSTEM_TIME gave it.
    offset: Option<f64>,
    from_system_time: bool,
    /// (Unix s, ENU up m) of the latest ALTITUDE.
    alt: Option<(f64, f64)>,
}

/// What to do with one decoded message of vehicle `v` (the IMU sample it completes, if any).
fn apply(v: &mut Vehicle, msg: &MavMessage, origin: &Origin, now: f64) -> Option<(f64, [f64; 3], Option<f64>)> {
    let offset = |v: &mut Vehicle, boot_s: f64| *v.offset.get_or_insert(now - boot_s);
    match msg {
        MavMessage::SYSTEM_TIME(s) if s.time_unix_usec > 0 => {
            v.offset = Some(s.time_unix_usec as f64 / 1e6 - f64::from(s.time_boot_ms) / 1e3);
            v.from_system_time = true;
            None
        }
        MavMessage::ALTITUDE(a) => {
            // time_usec is since boot (or Unix when large, MAVLink's convention).
            let s = a.time_usec as f64 / 1e6;
            let t = if s > 1e9 { s } else { offset(v, s) + s };
            if a.altitude_amsl.is_finite() {
                v.alt = Some((t, f64::from(a.altitude_amsl) - origin.alt));
            }
            None
        }
        MavMessage::LOCAL_POSITION_NED(p) => {
            let boot = f64::from(p.time_boot_ms) / 1e3;
            let t = offset(v, boot) + boot;
            let vel = [f64::from(p.vy), f64::from(p.vx), -f64::from(p.vz)];
            let alt = v.alt.filter(|(ta, _)| (t - ta).abs() <= 0.5).map(|(_, z)| z);
            Some((t, vel, alt))
        }
        _ => None,
    }
}

/// Listen on `addr` until `cancel`, ingesting the telemetry of mapped vehicles.
pub(crate) async fn run(
    addr: SocketAddr,
    ingest: Ingest,
    sysids: SysidMap,
    origin: Origin,
    metrics: crate::metrics::Metrics,
    cancel: CancellationToken,
) {
    let sock = match UdpSocket::bind(addr).await {
        Ok(s) => s,
        Err(e) => {
            tracing::error!(%addr, error = %e, "cannot listen for MAVLink in (--mavlink-in)");
            return;
        }
    };
    tracing::info!(%addr, "MAVLink in: vehicle telemetry as IMU samples");
    let mut vehicles: HashMap<u8, Vehicle> = HashMap::new();
    let mut unmapped: HashMap<u8, u64> = HashMap::new();
    let mut buf = vec![0u8; 65_536];
    loop {
        let n = tokio::select! {
            _ = cancel.cancelled() => return,
            r = sock.recv_from(&mut buf) => match r { Ok((n, _)) => n, Err(_) => continue },
        };
        // The datagrams already waiting join this one: one batch per UAV and burst, in order.
        let mut datagrams = vec![buf[..n].to_vec()];
        while datagrams.len() < 512 {
            match sock.try_recv_from(&mut buf) {
                Ok((n, _)) => datagrams.push(buf[..n].to_vec()),
                Err(_) => break,
            }
        }
        let mut batches: Vec<(String, Vec<ImuSample>)> = Vec::new();
        for d in &datagrams {
            let mut reader = ::mavlink::MavlinkReader::new(&d[..]);
            while let Ok((h, msg)) = reader.read_any_message::<MavMessage>() {
                let Ok(sysid) = u8::try_from(h.system_id) else { continue };
                let Some(uav) = sysids.uav_of(sysid) else {
                    let c = unmapped.entry(sysid).or_default();
                    *c += 1;
                    metrics.mavlink_in("unmapped", 1);
                    if c.is_power_of_two() && matches!(msg, MavMessage::LOCAL_POSITION_NED(_)) {
                        tracing::warn!(
                            sysid,
                            messages = *c,
                            "MAVLink in: system id not mapped to a UAV (PUT /api/v1/uavs/{{uav}}); ignored"
                        );
                    }
                    continue;
                };
                let now = crate::ingest::now();
                let v = vehicles.entry(sysid).or_default();
                let Some((t, vel, alt)) = apply(v, &msg, &origin, now) else { continue };
                let sample = ImuSample { t, uav: uav.clone(), vx: vel[0], vy: vel[1], vz: vel[2], alt };
                match batches.iter_mut().find(|(u, _)| *u == uav) {
                    Some((_, b)) => b.push(sample),
                    None => batches.push((uav, vec![sample])),
                }
            }
        }
        for (uav, items) in batches {
            let n = items.len() as u64;
            match ingest.submit(Submission::Imu { items: items.clone(), until: None }).await {
                Ok(_) => metrics.mavlink_in("accepted", n),
                Err(e) if n == 1 => {
                    metrics.mavlink_in("rejected", 1);
                    tracing::warn!(uav, error = %e, "MAVLink in: sample refused");
                }
                // A batch is all or nothing: sample by sample, only the refused ones are lost.
                Err(_) => {
                    for s in items {
                        match ingest.submit(Submission::Imu { items: vec![s], until: None }).await {
                            Ok(_) => metrics.mavlink_in("accepted", 1),
                            Err(e) => {
                                metrics.mavlink_in("rejected", 1);
                                tracing::warn!(uav, error = %e, "MAVLink in: sample refused");
                            }
                        }
                    }
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use ::mavlink::dialects::common::{ALTITUDE_DATA, LOCAL_POSITION_NED_DATA, SYSTEM_TIME_DATA};

    use super::*;

    #[test]
    fn ned_velocity_becomes_enu_on_the_unix_clock_with_the_altitude_above_the_origin() {
        let o = Origin { lat: 52.0, lon: 21.0, alt: 100.0 };
        let mut v = Vehicle::default();
        let st = SYSTEM_TIME_DATA { time_unix_usec: 1_765_620_010_000_000, time_boot_ms: 10_000 };
        assert!(apply(&mut v, &MavMessage::SYSTEM_TIME(st), &o, 0.0).is_none());
        let a = ALTITUDE_DATA { time_usec: 10_200_000, altitude_amsl: 130.5, ..ALTITUDE_DATA::default() };
        assert!(apply(&mut v, &MavMessage::ALTITUDE(a), &o, 0.0).is_none());
        let p = LOCAL_POSITION_NED_DATA {
            time_boot_ms: 10_500,
            vx: 1.0,
            vy: 2.0,
            vz: -0.5,
            ..LOCAL_POSITION_NED_DATA::default()
        };
        let (t, vel, alt) = apply(&mut v, &MavMessage::LOCAL_POSITION_NED(p.clone()), &o, 0.0).unwrap();
        assert!((t - 1_765_620_010.5).abs() < 1e-6, "{t}");
        assert_eq!(vel, [2.0, 1.0, 0.5]);
        assert_eq!(alt, Some(30.5));
        // An altitude more than 0.5 s old is not used.
        let p = LOCAL_POSITION_NED_DATA { time_boot_ms: 11_000, ..p };
        assert_eq!(apply(&mut v, &MavMessage::LOCAL_POSITION_NED(p), &o, 0.0).unwrap().2, None);
    }

    #[test]
    fn without_system_time_the_first_message_fixes_the_offset() {
        let o = Origin { lat: 52.0, lon: 21.0, alt: 0.0 };
        let mut v = Vehicle::default();
        let p = LOCAL_POSITION_NED_DATA { time_boot_ms: 1_000, ..LOCAL_POSITION_NED_DATA::default() };
        let (t0, ..) = apply(&mut v, &MavMessage::LOCAL_POSITION_NED(p.clone()), &o, 500.0).unwrap();
        assert_eq!(t0, 500.0);
        // Later messages follow the vehicle's clock, not the server's.
        let p = LOCAL_POSITION_NED_DATA { time_boot_ms: 1_100, ..p };
        let (t1, ..) = apply(&mut v, &MavMessage::LOCAL_POSITION_NED(p), &o, 900.0).unwrap();
        assert!((t1 - 500.1).abs() < 1e-9);
    }
}
