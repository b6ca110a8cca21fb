//! Report-to-live-fix latency: the generator records when each report batch left (per UAV, the
//! time of its oldest report in the batch), a subscriber on `/api/v1/live` receives fixes, and a
//! fix of UAV u at time t is matched to the newest batch of u sent before it that holds a report
//! with time ≤ t. The latency is the fix's arrival minus that batch's departure: on the fix grid
//! it includes the wait for the next grid time (up to `1 / fix rate`), since a report is first in
//! the fix at the next grid time at or after it; with `serve --fix-times broadcast` a report's
//! broadcast has a fix of its own. The *due-to-fix* latency leaves that wait out: the fix's
//! arrival minus its time `t` on the wall clock (the swarm's times are the wall clock; the
//! generator and the server share it), i.e. from the moment the fix's data could all have been
//! sent to the fix on the subscriber's socket.

use std::collections::{HashMap, VecDeque};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use futures_util::StreamExt;
use serde::Deserialize;
use tokio_tungstenite::tungstenite::Message;

use super::report::Samples;

/// Batches older than this are forgotten (a fix matched to them would be meaningless).
const KEEP: Duration = Duration::from_secs(10);

/// Departures of report batches, per UAV index.
#[derive(Debug, Default)]
pub struct Departures {
    per_uav: Vec<VecDeque<(f64, Instant)>>,
}

impl Departures {
    pub fn new(uavs: usize) -> Self {
        Self { per_uav: (0..uavs).map(|_| VecDeque::new()).collect() }
    }

    /// A batch left at `sent` holding reports of each `(uav, oldest report time)`.
    pub fn record(&mut self, uav_first_t: &[(u32, f64)], sent: Instant) {
        for &(u, t) in uav_first_t {
            if let Some(q) = self.per_uav.get_mut(u as usize) {
                q.push_back((t, sent));
                while q.front().is_some_and(|(_, s)| sent.duration_since(*s) > KEEP) {
                    q.pop_front();
                }
            }
        }
    }

    /// When the newest report of `uav` with time ≤ `t` left, if it is still remembered.
    pub fn departure(&self, uav: u32, t: f64) -> Option<Instant> {
        let q = self.per_uav.get(uav as usize)?;
        q.iter().rev().find(|(first_t, _)| *first_t <= t).map(|(_, s)| *s)
    }
}

/// What the live subscriber saw.
#[derive(Debug, Default)]
pub struct LiveStats {
    pub fixes: u64,
    pub unmatched: u64,
    pub latency: Samples,
    /// Fix arrival minus its time (ms).
    pub due_latency: Samples,
    pub last_fix: Option<Instant>,
}

#[derive(Deserialize)]
struct FixFrame<'a> {
    #[serde(rename = "type")]
    kind: &'a str,
    uav: &'a str,
    t: f64,
}

/// Connect to `ws_url` (the full `/api/v1/live` URL) and return the task that records fixes
/// until `stop` fires. Fails if the subscription cannot be opened.
pub async fn subscribe(
    ws_url: &str,
    uav_ix: HashMap<String, u32>,
    departures: Arc<Mutex<Departures>>,
    stats: Arc<Mutex<LiveStats>>,
    mut stop: tokio::sync::watch::Receiver<bool>,
) -> anyhow::Result<tokio::task::JoinHandle<()>> {
    let (ws, _) =
        tokio_tungstenite::connect_async(ws_url).await.map_err(|e| anyhow::anyhow!("subscribing to {ws_url}: {e}"))?;
    let (_sink, mut stream) = ws.split();
    Ok(tokio::spawn(async move {
        loop {
            let msg = tokio::select! {
                m = stream.next() => m,
                _ = stop.changed() => break,
            };
            let Some(Ok(msg)) = msg else { break };
            let Message::Text(text) = msg else { continue };
            let now = Instant::now();
            let Ok(f) = serde_json::from_str::<FixFrame>(text.as_str()) else { continue };
            if f.kind != "fix" {
                continue;
            }
            let sent = uav_ix.get(f.uav).and_then(|&u| departures.lock().ok()?.departure(u, f.t));
            let due_ms = (super::swarm::unix_now() - f.t) * 1e3;
            if let Ok(mut s) = stats.lock() {
                s.fixes += 1;
                s.due_latency.push(due_ms);
                s.last_fix = Some(now);
                match sent {
                    Some(sent) => s.latency.push(now.duration_since(sent).as_secs_f64() * 1e3),
                    None => s.unmatched += 1,
                }
            }
        }
    }))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_fix_matches_the_newest_batch_with_an_older_report() {
        let mut d = Departures::new(2);
        let t0 = Instant::now();
        d.record(&[(0, 10.0), (1, 10.0)], t0);
        d.record(&[(0, 10.5)], t0 + Duration::from_millis(500));
        d.record(&[(0, 11.0)], t0 + Duration::from_millis(1000));
        assert_eq!(d.departure(0, 10.7), Some(t0 + Duration::from_millis(500)));
        assert_eq!(d.departure(0, 11.0), Some(t0 + Duration::from_millis(1000)));
        assert_eq!(d.departure(1, 99.0), Some(t0));
        assert_eq!(d.departure(0, 9.0), None, "no report that old");
        assert_eq!(d.departure(5, 10.0), None, "unknown UAV");
    }
}
