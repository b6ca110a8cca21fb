//! MQTT ingestion against a real Mosquitto broker, started here on an ephemeral port in a
//! temporary folder (Debian package `mosquitto`; `.ci/run` installs it). Without it the tests
//! say that they are skipped — unless `SWARMLOC_REQUIRE_MOSQUITTO` is set (CI), then they fail.

mod server_support;

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::Duration;

use rumqttc::{AsyncClient, Event, EventLoop, MqttOptions, Packet, QoS};
use serde_json::{Value, json};
use server_support::*;
use swarmloc::server::mqtt::MqttConfig;

/// A Mosquitto broker of the test's own: stopped (SIGTERM, then waited for) when dropped.
struct Broker {
    child: Option<Child>,
    port: u16,
    dir: tempfile::TempDir,
}

fn mosquitto_binary() -> Option<PathBuf> {
    ["/usr/sbin/mosquitto", "/usr/bin/mosquitto", "/usr/local/sbin/mosquitto"]
        .iter()
        .map(PathBuf::from)
        .find(|p| p.exists())
}

/// The broker, or `None` (and a line saying the test is skipped) when Mosquitto is missing.
fn broker_or_skip(test: &str) -> Option<Broker> {
    let Some(bin) = mosquitto_binary() else {
        skip(test, "SWARMLOC_REQUIRE_MOSQUITTO", "no mosquitto binary (apt-get install mosquitto, or run .ci/run)");
        return None;
    };
    let dir = tempfile::tempdir().unwrap();
    let port = free_port();
    let mut b = Broker { child: None, port, dir };
    b.start(&bin);
    Some(b)
}

fn running_as_root() -> bool {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| s.lines().find(|l| l.starts_with("Uid:")).map(|l| l.split_whitespace().nth(1) == Some("0")))
        .unwrap_or(false)
}

impl Broker {
    fn start(&mut self, bin: &Path) {
        let data = self.dir.path().join("data");
        std::fs::create_dir_all(&data).unwrap();
        let conf = self.dir.path().join("mosquitto.conf");
        // As root, Mosquitto drops to user `mosquitto` unless told otherwise, and then cannot
        // write its persistence file into our folder.
        let user = if running_as_root() { "user root\n" } else { "" };
        std::fs::write(
            &conf,
            format!(
                "listener {} 127.0.0.1\nallow_anonymous true\npersistence true\npersistence_location {}/\nautosave_interval 1\n{user}",
                self.port,
                data.display()
            ),
        )
        .unwrap();
        let log = std::fs::File::create(self.dir.path().join("mosquitto.log")).unwrap();
        let child = Command::new(bin).arg("-c").arg(&conf).stdout(Stdio::null()).stderr(log).spawn().unwrap();
        self.child = Some(child);
        let start = std::time::Instant::now();
        while std::net::TcpStream::connect(("127.0.0.1", self.port)).is_err() {
            assert!(start.elapsed() < Duration::from_secs(10), "mosquitto did not start: {}", self.log());
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    fn stop(&mut self) {
        if let Some(mut c) = self.child.take() {
            let _ = Command::new("kill").arg("-TERM").arg(c.id().to_string()).status();
            let _ = c.wait();
        }
    }

    fn restart(&mut self) {
        self.stop();
        self.start(&mosquitto_binary().unwrap());
    }

    fn log(&self) -> String {
        std::fs::read_to_string(self.dir.path().join("mosquitto.log")).unwrap_or_default()
    }
}

impl Drop for Broker {
    fn drop(&mut self) {
        self.stop();
    }
}

/// A test client: publishes and receives through its own event loop task.
struct Client {
    client: AsyncClient,
    rx: tokio::sync::mpsc::UnboundedReceiver<Event>,
}

fn client(id: &str, port: u16) -> Client {
    let mut o = MqttOptions::new(id, "127.0.0.1", port);
    o.set_keep_alive(Duration::from_secs(5)).set_clean_session(false).set_max_packet_size(4 << 20, 4 << 20);
    let (client, events) = AsyncClient::new(o, 256);
    let (tx, rx) = tokio::sync::mpsc::unbounded_channel();
    tokio::spawn(pump(events, tx));
    Client { client, rx }
}

async fn pump(mut events: EventLoop, tx: tokio::sync::mpsc::UnboundedSender<Event>) {
    loop {
        match events.poll().await {
            Ok(ev) => {
                if tx.send(ev).is_err() {
                    return;
                }
            }
            Err(rumqttc::ConnectionError::RequestsDone) => return,
            Err(_) => tokio::time::sleep(Duration::from_millis(100)).await,
        }
    }
}

impl Client {
    /// Publish at QoS 1 and wait for the broker's PUBACK (`false`: none within 3 s).
    async fn publish_acked(&mut self, topic: &str, payload: String) -> bool {
        if self.client.publish(topic, QoS::AtLeastOnce, false, payload).await.is_err() {
            return false;
        }
        let deadline = tokio::time::Instant::now() + Duration::from_secs(3);
        loop {
            match tokio::time::timeout_at(deadline, self.rx.recv()).await {
                Ok(Some(Event::Incoming(Packet::PubAck(_)))) => return true,
                Ok(Some(_)) => {}
                Ok(None) | Err(_) => return false,
            }
        }
    }

    /// The next message on a subscribed topic, within `within`.
    async fn next_publish(&mut self, within: Duration) -> Option<(String, Value)> {
        let deadline = tokio::time::Instant::now() + within;
        loop {
            match tokio::time::timeout_at(deadline, self.rx.recv()).await {
                Ok(Some(Event::Incoming(Packet::Publish(p)))) => {
                    return Some((p.topic.clone(), serde_json::from_slice(&p.payload).unwrap_or(Value::Null)));
                }
                Ok(Some(_)) => {}
                Ok(None) | Err(_) => return None,
            }
        }
    }
}

fn topic_of(path: &str) -> String {
    format!("swarmloc/v1/{}", path.trim_start_matches("/api/v1/"))
}

fn mqtt_config(port: u16, client_id: &str) -> MqttConfig {
    MqttConfig { host: "127.0.0.1".into(), port, client_id: client_id.into(), publish_fixes: true }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_flight_over_mqtt_gives_live_fixes_and_bad_messages_are_refused_and_counted() {
    let Some(broker) = broker_or_skip("a_flight_over_mqtt_gives_live_fixes_and_bad_messages_are_refused_and_counted")
    else {
        return;
    };
    let port = broker.port;
    let s = TestServer::start(|c| c.mqtt = Some(mqtt_config(port, "swarmloc-flow"))).await;
    let tr = flight(2, 20.0, 3);
    declare_nodes(&s, &tr).await;
    wait_for("the server's MQTT connection", Duration::from_secs(10), || async {
        (s.metric("swarmloc_mqtt_connected").await == 1.0).then_some(())
    })
    .await;
    let mut errors = client("test-errors", port);
    errors.client.subscribe("swarmloc/v1/errors", QoS::AtLeastOnce).await.unwrap();
    errors.client.subscribe("swarmloc/v1/fixes/+", QoS::AtMostOnce).await.unwrap();
    let mut publisher = client("test-publisher", port);
    for (path, body) in bodies(&tr, 0.5) {
        assert!(publisher.publish_acked(&topic_of(&path), body.to_string()).await, "broker took {path}");
    }
    // Every report was committed, and both UAVs have live fixes.
    let n = tr.rssi.len() as i64;
    wait_for("every report committed", Duration::from_secs(20), || async {
        (s.db_scalar("SELECT COUNT(*) FROM rssi").await == n).then_some(())
    })
    .await;
    wait_for("fixes of both UAVs", Duration::from_secs(20), || async {
        let uavs = s.get("/api/v1/uavs").await;
        (uavs.as_array().map_or(0, Vec::len) == 2).then_some(())
    })
    .await;
    // ... published on swarmloc/v1/fixes/{uav} too.
    let (topic, fix) = loop {
        let (t, v) = errors.next_publish(Duration::from_secs(10)).await.expect("a fix on swarmloc/v1/fixes/+");
        if t.starts_with("swarmloc/v1/fixes/") {
            break (t, v);
        }
    };
    assert_eq!(fix["type"], "fix");
    assert_eq!(topic, format!("swarmloc/v1/fixes/{}", fix["uav"].as_str().unwrap()));

    // ESPresense: the room is the node, the device the UAV, the server's clock the time.
    let room = &tr.nodes[0].node;
    let esp = json!({"id": "apple:1007:11", "rssi": -71.25, "distance": 2.87, "int": 1021});
    assert!(publisher.publish_acked(&format!("espresense/devices/apple:1007:11/{room}"), esp.to_string()).await);
    wait_for("the ESPresense report", Duration::from_secs(10), || async {
        let sql = "SELECT COUNT(*) FROM rssi r JOIN uavs u ON u.id = r.uav_id WHERE u.name = 'apple:1007:11' AND r.rssi_dbm = -71.25";
        (s.db_scalar(sql).await == 1).then_some(())
    })
    .await;

    // Refused: not JSON, a wrong type (with its item and field), an unknown node.
    let rejected_before = s.metric("swarmloc_mqtt_messages_total{outcome=\"rejected\"}").await;
    let now = now();
    let spaced_device = format!("espresense/devices/ d1/{room}");
    let bad = [
        ("swarmloc/v1/reports", "{not json".to_string()),
        (
            "swarmloc/v1/reports",
            json!({"reports": [{"t": now, "uav": "u", "node": room, "rssi_dbm": "loud"}]}).to_string(),
        ),
        ("espresense/devices/d1/no-such-room", json!({"rssi": -60}).to_string()),
        // The one id rule (issue 9 item 6): a device id with a leading space is not a UAV id.
        (spaced_device.as_str(), json!({"rssi": -60}).to_string()),
    ];
    for (topic, payload) in &bad {
        assert!(publisher.publish_acked(topic, payload.clone()).await);
    }
    let mut seen = Vec::new();
    while seen.len() < bad.len() {
        let (t, v) = errors.next_publish(Duration::from_secs(10)).await.expect("an error report per refused message");
        if t == "swarmloc/v1/errors" {
            seen.push(v);
        }
    }
    assert!(seen[0]["error"]["error"].as_str().unwrap().contains("malformed JSON"), "{}", seen[0]);
    assert_eq!(seen[1]["error"]["details"][0]["field"], "rssi_dbm", "{}", seen[1]);
    assert_eq!(seen[1]["error"]["details"][0]["index"], 0);
    assert!(seen[2]["error"]["error"].as_str().unwrap().contains("unknown node"), "{}", seen[2]);
    assert_eq!(seen[2]["topic"], "espresense/devices/d1/no-such-room");
    assert_eq!(seen[3]["error"]["details"][0]["field"], "uav", "{}", seen[3]);
    assert!(seen[3]["error"]["error"].as_str().unwrap().contains("white space"), "{}", seen[3]);
    let rejected = s.metric("swarmloc_mqtt_messages_total{outcome=\"rejected\"}").await;
    assert_eq!(rejected - rejected_before, 4.0);
    assert!(s.metric("swarmloc_reports_rejected_total{reason=\"unknown_node\"}").await >= 1.0);
    assert_eq!(s.db_scalar("SELECT COUNT(*) FROM rssi").await, n + 1, "nothing of a refused message is stored");
    s.stop().await;
    drop(broker);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_broker_restart_loses_no_acknowledged_message() {
    let Some(mut broker) = broker_or_skip("a_broker_restart_loses_no_acknowledged_message") else {
        return;
    };
    let port = broker.port;
    let s = TestServer::start(|c| c.mqtt = Some(mqtt_config(port, "swarmloc-restart"))).await;
    let (st, b) = s.put_node("a", &json!({"x": 0.0, "y": 0.0, "z": 0.0})).await;
    assert_eq!(st, 200, "{b}");
    wait_for("the server's MQTT connection", Duration::from_secs(10), || async {
        (s.metric("swarmloc_mqtt_connected").await == 1.0).then_some(())
    })
    .await;
    let mut publisher = client("test-publisher-restart", port);
    let t0 = now() - 30.0;
    let (total, mut acked) = (120, Vec::new());
    for i in 0..total {
        if i == total / 2 {
            broker.restart();
        }
        // One report per message, each at its own time; a message the broker did not
        // acknowledge is sent again (after the restart) until it does.
        let t = t0 + f64::from(i) * 0.01;
        let body = json!({"reports": [{"t": t, "uav": "u1", "node": "a", "rssi_dbm": -60.0}]}).to_string();
        for attempt in 0.. {
            if publisher.publish_acked("swarmloc/v1/reports", body.clone()).await {
                acked.push(t);
                break;
            }
            assert!(attempt < 20, "message {i} never acknowledged by the restarted broker: {}", broker.log());
        }
    }
    assert_eq!(acked.len(), total as usize);
    // Every acknowledged message is stored (at least once: a redelivery may repeat one).
    wait_for("every acknowledged report committed", Duration::from_secs(30), || async {
        (s.db_scalar("SELECT COUNT(DISTINCT t) FROM rssi").await == i64::from(total)).then_some(())
    })
    .await;
    assert!(s.metric("swarmloc_mqtt_connected").await == 1.0, "reconnected after the restart");
    s.stop().await;
}
