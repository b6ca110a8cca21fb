//! The cap on live UAVs (`--max-uavs`, issue 9 item 11): a UAV is live from the batch that
//! names it until `--uav-idle-s` of server clock without one. A batch that would make more UAVs
//! live than the cap is refused whole (429 `too_many_uavs`, the first new UAV's item and field
//! named, `Retry-After` the time until the longest-idle live UAV stops counting), so one client
//! inventing names cannot grow the server's per-UAV state without bound: the engine's
//! shards evict the filters of UAVs idle that long (`Scheduler::evict_idle`), and this table
//! never holds more than the cap.

use std::collections::{HashMap, HashSet};
use std::sync::{Arc, Mutex, PoisonError};

use super::rejection::{Problem, Rejection, sentence};

/// Default of `--max-uavs`.
pub const DEFAULT_MAX_UAVS: usize = 10_000;
/// Default of `--uav-idle-s`.
pub const DEFAULT_UAV_IDLE_S: f64 = 600.0;

/// The live UAVs and when (server clock, Unix s) each last named in a batch. Cheap to clone.
#[derive(Clone)]
pub(crate) struct LiveUavs {
    cap: usize,
    idle_s: f64,
    seen: Arc<Mutex<HashMap<String, f64>>>,
}

/// One UAV id of a batch: its item (`None` for a `quiet` entry) and field.
pub(crate) struct Named<'a> {
    pub index: Option<usize>,
    pub field: &'static str,
    pub uav: &'a str,
}

impl LiveUavs {
    /// `cap` 0: no cap, nothing tracked.
    pub(crate) fn new(cap: usize, idle_s: f64) -> Self {
        Self { cap, idle_s, seen: Arc::default() }
    }

    /// Count the UAVs of a batch live at `now`, or refuse the batch when its new ones would
    /// pass the cap. Returns the UAVs it made live (for [`LiveUavs::forget`] if the commit fails).
    pub(crate) fn admit<'a>(&self, names: impl Iterator<Item = Named<'a>>, now: f64) -> Result<Vec<String>, Rejection> {
        if self.cap == 0 {
            return Ok(Vec::new());
        }
        let mut seen = self.seen.lock().unwrap_or_else(PoisonError::into_inner);
        let live = |t: f64| now - t <= self.idle_s;
        let mut fresh: Vec<Named<'a>> = Vec::new();
        let mut known: Vec<&'a str> = Vec::new();
        // A batch may name tens of thousands of UAVs: each is looked at once.
        let mut in_batch: HashSet<&'a str> = HashSet::new();
        for n in names {
            if !in_batch.insert(n.uav) {
                continue;
            }
            match seen.get(n.uav) {
                Some(&t) if live(t) => known.push(n.uav),
                _ => fresh.push(n),
            }
        }
        if seen.len() + fresh.len() > self.cap {
            seen.retain(|_, t| live(*t));
        }
        if seen.len() + fresh.len() > self.cap {
            let first = &fresh[0];
            let oldest = seen.values().copied().fold(f64::INFINITY, f64::min);
            let retry = (oldest + self.idle_s - now).ceil().max(1.0) as u64;
            let p = Problem {
                index: first.index,
                field: first.field.into(),
                problem: format!(
                    "UAV {:?} is new, and {} UAVs are live: the server tracks at most {} at once (--max-uavs); a UAV stops counting {} s after its last data (--uav-idle-s), the next in {retry} s",
                    first.uav,
                    seen.len(),
                    self.cap,
                    self.idle_s
                ),
                reason: "too_many_uavs",
            };
            let message = sentence(std::slice::from_ref(&p));
            return Err(Rejection::TooManyUavs { message, details: vec![p], retry_after_s: retry });
        }
        for u in &known {
            if let Some(t) = seen.get_mut(*u) {
                *t = now;
            }
        }
        let added: Vec<String> = fresh.iter().map(|n| n.uav.to_owned()).collect();
        for u in &added {
            seen.insert(u.clone(), now);
        }
        Ok(added)
    }

    /// Take back the UAVs a refused commit made live.
    pub(crate) fn forget(&self, added: &[String]) {
        let mut seen = self.seen.lock().unwrap_or_else(PoisonError::into_inner);
        for u in added {
            seen.remove(u);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn names<'a>(v: &'a [&'a str]) -> impl Iterator<Item = Named<'a>> {
        v.iter().enumerate().map(|(i, u)| Named { index: Some(i), field: "uav", uav: u })
    }

    #[test]
    fn the_cap_counts_live_uavs_and_an_idle_one_makes_room() {
        let l = LiveUavs::new(2, 10.0);
        assert_eq!(l.admit(names(&["a", "b", "a"]), 100.0).unwrap(), ["a", "b"]);
        assert_eq!(l.admit(names(&["b", "a"]), 101.0).unwrap(), Vec::<String>::new(), "known: nothing new");
        let Err(e) = l.admit(names(&["a", "c"]), 105.0) else { panic!("a third live UAV") };
        assert_eq!((e.reason(), e.retry_after_s()), ("too_many_uavs", Some(6)), "a and b last seen at 101 s");
        let body = e.body();
        assert_eq!(
            (body["details"][0]["index"].as_u64(), body["details"][0]["field"].as_str()),
            (Some(1), Some("uav"))
        );
        assert!(body["error"].as_str().unwrap().contains("--max-uavs"), "{body}");
        // The refused batch did not count a as seen at 105 s: at 111.5 s a and b are idle.
        assert!(l.admit(names(&["c"]), 111.5).is_ok(), "a and b idle for more than 10 s");
        l.forget(&["c".to_string()]);
        assert_eq!(l.admit(names(&["d", "e"]), 111.6).unwrap(), ["d", "e"], "c was taken back");
    }
}
