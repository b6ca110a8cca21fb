//! MQTT ingestion (`serve --mqtt mqtt://host:port`): a thin edge over the ingest service, like
//! the REST and WebSocket routes.
//!
//! Subscriptions, all QoS 1 (at least once):
//! - `swarmloc/v1/reports`, `swarmloc/v1/imu`, `swarmloc/v1/gps`: the JSON bodies of
//!   `POST /api/v1/reports`, `/imu`, `/gps` (with `until` and `quiet` if wanted);
//! - `swarmloc/v1/nodes/{node}/positions`: the body of `POST /api/v1/nodes/{node}/positions`;
//! - `espresense/devices/{device}/{room}`: an ESPresense report (`{"rssi": -71.25, ...}`; the
//!   firmware sends no time, so the server's clock at receipt is `t`), the room as the node id
//!   (declared with `PUT /api/v1/nodes/{room}` like any node), the device id as the UAV id.
//!
//! Each message is one batch, submitted in arrival order (so each node's stream keeps its
//! order) and acknowledged to the broker (PUBACK) only once its batch is committed — or refused:
//! a refused message is acknowledged too (it would be refused again), published with its
//! rejection on `swarmloc/v1/errors` (`{"topic", "error": {"error", "details"}}`) and counted
//! in `/metrics`. So a crash loses nothing the broker was told was taken: unacknowledged messages
//! are delivered again to the persistent session (clean session off, a fixed client id) when
//! the server reconnects. A lost connection is retried with backoff (0.1 s doubling to 5 s); the
//! subscriptions are renewed whenever the broker has no session for the client.
//!
//! With `--mqtt-publish-fixes`, every live fix is also published (QoS 0) on
//! `swarmloc/v1/fixes/{uav}` as the `/api/v1/live` frame.

use std::time::Duration;

use rumqttc::{
    AsyncClient, ConnectionError, Event, MqttOptions, Packet, Publish, QoS, SubscribeFilter, SubscribeReasonCode,
};
use serde::Deserialize;
use tokio_util::sync::CancellationToken;

use super::ingest::{GpsBody, ImuBody, PositionsBody, ReportsBody};
use super::live::LiveHub;
use crate::ingest::{Ingest, Rejection, Submission, now};
use crate::model::RssiReport;

/// Topics swarmloc subscribes to.
pub const TOPICS: [&str; 5] = [
    "swarmloc/v1/reports",
    "swarmloc/v1/imu",
    "swarmloc/v1/gps",
    "swarmloc/v1/nodes/+/positions",
    "espresense/devices/+/+",
];
/// Where refused messages are published.
pub const ERRORS_TOPIC: &str = "swarmloc/v1/errors";

/// Where to connect.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct MqttConfig {
    pub host: String,
    pub port: u16,
    /// The persistent session's client id (`?client_id=` in the URL; default `swarmloc`).
    pub client_id: String,
    pub publish_fixes: bool,
}

impl MqttConfig {
    /// Parse `mqtt://host[:port][?client_id=ID]` (port 1883 by default).
    pub fn parse(url: &str, publish_fixes: bool) -> Result<Self, String> {
        let rest = url
            .strip_prefix("mqtt://")
            .or_else(|| url.strip_prefix("tcp://"))
            .ok_or_else(|| format!("--mqtt {url:?}: expected mqtt://host[:port][?client_id=ID]"))?;
        let (hostport, query) = rest.split_once('?').unwrap_or((rest, ""));
        let hostport = hostport.trim_end_matches('/');
        let (host, port) = match hostport.rsplit_once(':') {
            Some((h, p)) => (h, p.parse::<u16>().map_err(|_| format!("--mqtt {url:?}: bad port {p:?}"))?),
            None => (hostport, 1883),
        };
        if host.is_empty() {
            return Err(format!("--mqtt {url:?}: no host"));
        }
        let mut client_id = "swarmloc".to_owned();
        for kv in query.split('&').filter(|s| !s.is_empty()) {
            match kv.split_once('=') {
                Some(("client_id", v)) if !v.is_empty() => client_id = v.to_owned(),
                _ => return Err(format!("--mqtt {url:?}: unknown or empty query parameter {kv:?} (only client_id)")),
            }
        }
        Ok(Self { host: host.to_owned(), port, client_id, publish_fixes })
    }
}

/// An ESPresense device report (the fields swarmloc uses; the others are ignored).
#[derive(Debug, Deserialize)]
struct EspReport {
    rssi: f64,
}

/// The submission a message on `topic` carries.
fn submission(topic: &str, payload: &[u8]) -> Result<Submission, Rejection> {
    use crate::ingest::rejection::parse_json_object as parse_json;
    match topic {
        "swarmloc/v1/reports" => parse_json::<ReportsBody>(payload)?.submission(),
        "swarmloc/v1/imu" => parse_json::<ImuBody>(payload)?.submission(),
        "swarmloc/v1/gps" => parse_json::<GpsBody>(payload)?.submission(),
        t => {
            if let Some(node) = t.strip_prefix("swarmloc/v1/nodes/").and_then(|r| r.strip_suffix("/positions")) {
                return parse_json::<PositionsBody>(payload)?.submission(node.to_owned());
            }
            let parts: Vec<&str> =
                t.strip_prefix("espresense/devices/").map(|r| r.split('/').collect()).unwrap_or_default();
            if let [device, room] = parts[..] {
                let r: EspReport = parse_json(payload)?;
                let report = RssiReport { t: now(), uav: device.to_owned(), node: room.to_owned(), rssi_dbm: r.rssi };
                return Ok(Submission::Reports { items: vec![report], until: None });
            }
            Err(Rejection::invalid(
                None,
                "topic",
                format!("{t:?} is not a swarmloc or ESPresense topic"),
                "invalid_value",
            ))
        }
    }
}

/// Run until `cancel`: connect, subscribe, ingest, acknowledge; reconnect with backoff.
pub async fn run(config: MqttConfig, ingest: Ingest, live: LiveHub, cancel: CancellationToken) {
    let mut opts = MqttOptions::new(config.client_id.clone(), config.host.clone(), config.port);
    opts.set_keep_alive(Duration::from_secs(15))
        .set_clean_session(false)
        .set_manual_acks(true)
        .set_max_packet_size(4 << 20, 1 << 20);
    let (client, mut events) = AsyncClient::new(opts, 1024);
    let fixes = config.publish_fixes.then(|| tokio::spawn(publish_fixes(client.clone(), live, cancel.clone())));
    let metrics = ingest.metrics().clone();
    let mut backoff = Duration::from_millis(100);
    loop {
        let ev = tokio::select! {
            _ = cancel.cancelled() => break,
            ev = events.poll() => ev,
        };
        match ev {
            // Connected means subscribed: with a session the broker kept, at once; otherwise
            // once the broker has acknowledged the subscription (one SUBSCRIBE for every topic),
            // so that a message published after `swarmloc_mqtt_connected` is 1 reaches us.
            Ok(Event::Incoming(Packet::ConnAck(ack))) => {
                backoff = Duration::from_millis(100);
                tracing::info!(host = %config.host, port = config.port, session = ack.session_present, "MQTT connected");
                if ack.session_present {
                    metrics.mqtt_connected(true);
                } else {
                    let filters = TOPICS.iter().map(|t| SubscribeFilter::new((*t).to_owned(), QoS::AtLeastOnce));
                    if let Err(e) = client.try_subscribe_many(filters) {
                        tracing::warn!(error = %e, "MQTT subscribe failed");
                    }
                }
            }
            Ok(Event::Incoming(Packet::SubAck(ack))) => {
                let refused = ack.return_codes.iter().filter(|c| matches!(c, SubscribeReasonCode::Failure)).count();
                if refused > 0 {
                    tracing::warn!(refused, "the MQTT broker refused {refused} of swarmloc's topic subscriptions");
                }
                metrics.mqtt_connected(true);
            }
            Ok(Event::Incoming(Packet::Publish(p))) => handle(&client, &ingest, p).await,
            Ok(_) => {}
            Err(ConnectionError::RequestsDone) => break,
            Err(e) => {
                metrics.mqtt_connected(false);
                tracing::warn!(error = %e, retry_in_ms = backoff.as_millis() as u64, "MQTT connection lost");
                tokio::select! {
                    _ = cancel.cancelled() => break,
                    _ = tokio::time::sleep(backoff) => {}
                }
                backoff = (backoff * 2).min(Duration::from_secs(5));
            }
        }
    }
    metrics.mqtt_connected(false);
    if let Some(f) = fixes {
        f.abort();
    }
}

/// Submit one message; acknowledge it once committed or refused (a refusal is published and
/// counted). A message the server could not take now (shutting down, storage failure) is not
/// acknowledged: the broker delivers it again.
async fn handle(client: &AsyncClient, ingest: &Ingest, p: Publish) {
    let metrics = ingest.metrics();
    let result = match submission(&p.topic, &p.payload) {
        Ok(s) => ingest.submit(s).await.map(|_| ()),
        Err(e) => {
            ingest.count_rejection(&e, 1);
            Err(e)
        }
    };
    match result {
        Ok(()) => metrics.mqtt_message("accepted"),
        Err(
            Rejection::Unavailable
            | Rejection::Starting
            | Rejection::StorageFull
            | Rejection::StorageGone(_)
            | Rejection::DatabaseUnreachable(_)
            | Rejection::BusUnavailable(_)
            | Rejection::Internal(_),
        ) => {
            metrics.mqtt_message("retried");
            return;
        }
        Err(e) => {
            metrics.mqtt_message("rejected");
            let body = serde_json::json!({"topic": p.topic, "error": e.body()});
            if let Err(err) = client.try_publish(ERRORS_TOPIC, QoS::AtLeastOnce, false, body.to_string()) {
                tracing::warn!(error = %err, "MQTT error report not published");
            }
        }
    }
    if let Err(e) = client.try_ack(&p) {
        tracing::warn!(error = %e, "MQTT ack not queued; the broker will deliver the message again");
    }
}

async fn publish_fixes(client: AsyncClient, live: LiveHub, cancel: CancellationToken) {
    let mut sub = live.subscribe(None);
    loop {
        let f = tokio::select! {
            _ = cancel.cancelled() => return,
            f = sub.recv() => f,
        };
        match f {
            Some(super::live::Live::Fix(f)) => {
                let topic = format!("swarmloc/v1/fixes/{}", f.fix.uav);
                let _ = client.try_publish(topic, QoS::AtMostOnce, false, f.frame.as_bytes().to_vec());
            }
            Some(super::live::Live::Lagged(_)) => {}
            None => return,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn urls_parse_with_defaults_and_errors_name_the_problem() {
        let c = MqttConfig::parse("mqtt://127.0.0.1:18830", false).unwrap();
        assert_eq!((c.host.as_str(), c.port, c.client_id.as_str()), ("127.0.0.1", 18830, "swarmloc"));
        let c = MqttConfig::parse("mqtt://broker?client_id=gs-1", true).unwrap();
        assert_eq!((c.port, c.client_id.as_str(), c.publish_fixes), (1883, "gs-1", true));
        for bad in ["http://x", "mqtt://:1", "mqtt://x:port", "mqtt://x?user=a"] {
            assert!(MqttConfig::parse(bad, false).is_err(), "{bad}");
        }
    }

    #[test]
    fn topics_map_to_submissions() {
        let s = submission("swarmloc/v1/reports", br#"{"reports":[{"t":1.0,"uav":"u","node":"a","rssi_dbm":-60}]}"#);
        assert!(matches!(s, Ok(Submission::Reports { ref items, until: None }) if items.len() == 1));
        let s =
            submission("swarmloc/v1/nodes/relay/positions", br#"{"positions":[{"t":1,"x":0,"y":0,"z":1}],"until":2}"#);
        assert!(matches!(s, Ok(Submission::Positions { ref node, until: Some(_), .. }) if node == "relay"));
        let s = submission(
            "espresense/devices/apple:1007:11/living_room",
            br#"{"id":"apple:1007:11","rssi":-71.25,"distance":2.9}"#,
        );
        match s {
            Ok(Submission::Reports { items, .. }) => {
                assert_eq!(
                    (items[0].uav.as_str(), items[0].node.as_str(), items[0].rssi_dbm),
                    ("apple:1007:11", "living_room", -71.25)
                );
            }
            other => panic!("{other:?}"),
        }
        let e = submission("espresense/devices/d/room", br#"{"distance":2}"#).unwrap_err();
        assert!(e.to_string().contains("rssi"), "{e}");
        assert!(submission("espresense/devices/d/room/extra", b"{}").is_err());
        assert!(submission("swarmloc/v1/imu", b"{not json").is_err());
    }
}
