//! Smooth 3-D flight paths for the simulator: a random-waypoint follower with bounded
//! acceleration, and the circular orbit of a relay UAV used as a moving reference node.
//!
//! The follower steers its velocity towards the next waypoint at a cruise speed drawn per leg,
//! braking on approach (v ≤ √(a_max·dist)) so it never orbits a waypoint. The commanded
//! acceleration is limited to `a_max` and passed through a first-order lag of 0.3 s, so the
//! acceleration is continuous and |a| ≤ a_max at all times; position and velocity are integrated
//! exactly for the piecewise-constant acceleration of each substep of at most 20 ms.

use rand::Rng;
use rand_chacha::ChaCha8Rng;

/// Largest integration substep (s).
const MAX_STEP_S: f64 = 0.02;
/// Time constant of the velocity loop (s).
const VELOCITY_TAU_S: f64 = 1.0;
/// Time constant of the acceleration lag (s).
const ACCEL_TAU_S: f64 = 0.3;
/// Distance at which a waypoint counts as reached (m).
const CAPTURE_M: f64 = 3.0;
/// Largest climb or descent rate (m/s).
const MAX_CLIMB_MPS: f64 = 3.0;

/// Box the waypoints are drawn from, and the speeds and acceleration of the legs.
#[derive(Debug, Clone, Copy)]
pub(crate) struct FlightLimits {
    pub half_side_m: f64,
    pub alt_min_m: f64,
    pub alt_max_m: f64,
    pub speed_min_mps: f64,
    pub speed_max_mps: f64,
    pub accel_max_mps2: f64,
}

/// State of one UAV following random waypoints.
#[derive(Debug, Clone)]
pub(crate) struct Flight {
    pub t: f64,
    pub pos: [f64; 3],
    pub vel: [f64; 3],
    acc: [f64; 3],
    waypoint: [f64; 3],
    cruise_mps: f64,
    limits: FlightLimits,
}

fn sub(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

fn norm(a: [f64; 3]) -> f64 {
    (a[0] * a[0] + a[1] * a[1] + a[2] * a[2]).sqrt()
}

impl Flight {
    /// Start at a random point of the box, already flying towards the first waypoint.
    pub(super) fn new(limits: FlightLimits, rng: &mut ChaCha8Rng) -> Self {
        let pos = Self::random_point(&limits, rng);
        let mut f = Flight { t: 0.0, pos, vel: [0.0; 3], acc: [0.0; 3], waypoint: pos, cruise_mps: 0.0, limits };
        f.next_leg(rng);
        let to = sub(f.waypoint, f.pos);
        let dist = norm(to).max(1e-9);
        let speed = f.cruise_mps.min((f.limits.accel_max_mps2 * dist).sqrt());
        f.vel =
            [to[0] / dist * speed, to[1] / dist * speed, (to[2] / dist * speed).clamp(-MAX_CLIMB_MPS, MAX_CLIMB_MPS)];
        f
    }

    fn random_point(l: &FlightLimits, rng: &mut ChaCha8Rng) -> [f64; 3] {
        let h = l.half_side_m;
        let z = if l.alt_max_m > l.alt_min_m { rng.random_range(l.alt_min_m..l.alt_max_m) } else { l.alt_min_m };
        [rng.random_range(-h..h), rng.random_range(-h..h), z]
    }

    /// Draw a waypoint at least 2·capture away and a cruise speed for the new leg.
    fn next_leg(&mut self, rng: &mut ChaCha8Rng) {
        let l = self.limits;
        for _ in 0..16 {
            self.waypoint = Self::random_point(&l, rng);
            if norm(sub(self.waypoint, self.pos)) > 2.0 * CAPTURE_M {
                break;
            }
        }
        self.cruise_mps = if l.speed_max_mps > l.speed_min_mps {
            rng.random_range(l.speed_min_mps..l.speed_max_mps)
        } else {
            l.speed_min_mps
        };
    }

    /// Integrate up to time `t` (no-op if `t` is not later than the current time).
    pub(super) fn advance_to(&mut self, t: f64, rng: &mut ChaCha8Rng) {
        while self.t < t {
            let remaining = t - self.t;
            let h = remaining.min(MAX_STEP_S);
            self.step(h, rng);
            self.t = if h == remaining { t } else { self.t + h };
        }
    }

    fn step(&mut self, h: f64, rng: &mut ChaCha8Rng) {
        let l = self.limits;
        let mut to = sub(self.waypoint, self.pos);
        if norm(to) < CAPTURE_M {
            self.next_leg(rng);
            to = sub(self.waypoint, self.pos);
        }
        let dist = norm(to).max(1e-9);
        let speed = self.cruise_mps.min((l.accel_max_mps2 * dist).sqrt());
        let mut v_des = [to[0] / dist * speed, to[1] / dist * speed, to[2] / dist * speed];
        v_des[2] = v_des[2].clamp(-MAX_CLIMB_MPS, MAX_CLIMB_MPS);
        let mut a_cmd = sub(v_des, self.vel).map(|x| x / VELOCITY_TAU_S);
        let n = norm(a_cmd);
        if n > l.accel_max_mps2 {
            a_cmd = a_cmd.map(|x| x * l.accel_max_mps2 / n);
        }
        let w = (h / ACCEL_TAU_S).min(1.0);
        for (k, a_k) in a_cmd.iter().enumerate() {
            self.acc[k] += (a_k - self.acc[k]) * w;
            self.pos[k] += self.vel[k] * h + 0.5 * self.acc[k] * h * h;
            self.vel[k] += self.acc[k] * h;
        }
    }
}

/// A relay UAV that knows its own position, circling the centre of the area at constant height.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Orbit {
    pub radius_m: f64,
    pub alt_m: f64,
    pub speed_mps: f64,
    pub phase_rad: f64,
}

impl Orbit {
    pub(super) fn position(&self, t: f64) -> [f64; 3] {
        let w = self.speed_mps / self.radius_m.max(1e-9);
        let a = self.phase_rad + w * t;
        [self.radius_m * a.cos(), self.radius_m * a.sin(), self.alt_m]
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn flight_stays_smooth_bounded_and_moving() {
        let limits = FlightLimits {
            half_side_m: 60.0,
            alt_min_m: 10.0,
            alt_max_m: 40.0,
            speed_min_mps: 2.0,
            speed_max_mps: 10.0,
            accel_max_mps2: 2.0,
        };
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let mut f = Flight::new(limits, &mut rng);
        let (mut prev_v, mut speeds) = (f.vel, Vec::new());
        for k in 1..=6000 {
            f.advance_to(k as f64 * 0.1, &mut rng);
            let dv = norm(sub(f.vel, prev_v)) / 0.1;
            assert!(dv <= 2.0 + 1e-9, "acceleration {dv} above the limit at step {k}");
            assert!(f.pos[0].abs() < 80.0 && f.pos[1].abs() < 80.0, "left the area: {:?}", f.pos);
            assert!(f.pos[2] > 5.0 && f.pos[2] < 45.0, "altitude out of range: {}", f.pos[2]);
            prev_v = f.vel;
            speeds.push(norm(f.vel));
        }
        let mean = speeds.iter().sum::<f64>() / speeds.len() as f64;
        assert!((2.0..10.0).contains(&mean), "mean speed {mean}");
        assert!(speeds.iter().all(|s| *s < 10.5));
    }
}
