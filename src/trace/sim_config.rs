//! Settings of the flight simulator (`simulate.rs`) and its two presets: [`SimConfig::paper`],
//! the set-up of the paper (docs/METHOD.md "Reported results"), and [`SimConfig::default`], a small
//! swarm. Every preset value says where it comes from; none was tuned to an estimator's result.
//!
//! The noise parameters are those of docs/METHOD.md eq. 4–11: σv (white), σφ and T (Gauss–Markov).

use serde::{Deserialize, Serialize};

use super::simulate::SimError;

/// Speed of light (m/s).
const C_MPS: f64 = 299_792_458.0;

/// RSS at 1 m (dBm) of a transmitter of `tx_power_dbm` at `freq_hz` over free space with 0 dBi
/// antennas: `P_t − 20·log10(4π·d0·f/c)`, d0 = 1 m. At 2.462 GHz the loss at 1 m is 40.27 dB.
pub(super) fn free_space_p0_dbm(tx_power_dbm: f64, freq_hz: f64) -> f64 {
    tx_power_dbm - 20.0 * (4.0 * std::f64::consts::PI * freq_hz / C_MPS).log10()
}

/// Everything the simulator needs. Distances in metres, times in seconds, levels in dB/dBm.
/// Serialises into `trace.json` (`config`); deserialises with missing fields taken from
/// [`SimConfig::default`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct SimConfig {
    /// Number of UAVs.
    pub uavs: usize,
    /// Number of reference nodes, the moving one included.
    pub nodes: usize,
    /// Length of the flight (s).
    pub duration_s: f64,
    /// Broadcast rate of each UAV (Hz); every node hears every broadcast unless it is lost.
    pub rate_hz: f64,
    /// Seed of every random draw.
    pub seed: u64,
    /// Make the last node a relay UAV that knows its position (circling the area; `node_track`).
    pub moving_node: bool,

    /// Side of the square flight area centred on the origin; ground nodes stand near the circle
    /// through its corners (at its corners when there are four).
    pub area_m: f64,
    /// Height range of the ground nodes.
    pub node_height_min_m: f64,
    pub node_height_max_m: f64,
    /// Altitude range of the UAVs' waypoints.
    pub alt_min_m: f64,
    pub alt_max_m: f64,
    /// Range of the cruise speed drawn for each leg between waypoints.
    pub speed_min_mps: f64,
    pub speed_max_mps: f64,
    /// Largest acceleration of a UAV.
    pub accel_max_mps2: f64,
    /// Height and speed of the relay's circle (radius 0.2·area).
    pub relay_alt_m: f64,
    pub relay_speed_mps: f64,
    /// Rate of the relay's `node_track` rows (Hz).
    pub track_rate_hz: f64,

    /// Mean RSS at 1 m over the nodes (dBm).
    pub p0_dbm: f64,
    /// Standard deviation of a node's P0 about `p0_dbm` (antenna and hardware differences).
    pub p0_spread_db: f64,
    /// Mean path-loss exponent γ.
    pub gamma: f64,
    /// Standard deviation of a node's γ about `gamma`.
    pub gamma_spread: f64,
    /// Stationary standard deviation of the slow Gauss–Markov drift of γ on each link.
    pub gamma_drift: f64,
    /// Correlation time of that drift (s).
    pub gamma_drift_tau_s: f64,
    /// White RSS noise σv per report (dB).
    pub sigma_v_db: f64,
    /// Stationary standard deviation σφ of the Gauss–Markov shadowing per link (dB).
    pub sigma_phi_db: f64,
    /// Correlation time T of the shadowing (s).
    pub tau_s: f64,
    /// Standard deviation of the error of each report's timestamp (s): a node's clock jitters
    /// against the UAVs' by this much (NTP over Wi-Fi, a BLE gateway's scheduling). The report is
    /// simulated at the true time and written with the jittered one. Default 0.
    pub clock_jitter_s: f64,
    /// Rate (Hz) at which every ground node hears every other ground node (0 = never): rows of
    /// `rssi.csv` whose `uav` is the sending node's name, over the same channel model, each pair
    /// with one constant shadowing draw (static geometry). Default 0.
    pub node_links_hz: f64,
    /// Probability that a report is in a deep fade, and the fade's depth range (dB, one-sided).
    pub fade_prob: f64,
    pub fade_min_db: f64,
    pub fade_max_db: f64,
    /// Probability that a report is lost.
    pub loss_prob: f64,
    /// Round reported RSS to whole dBm, as real radios do.
    pub quantize: bool,
    /// Reports weaker than this are lost (dBm).
    pub sensitivity_dbm: f64,
    /// Write each node's true P0 and nominal γ into `nodes.csv` (a calibrated deployment);
    /// otherwise leave them empty (to be calibrated or estimated).
    pub calibrated: bool,

    /// Write `imu.csv` (velocity and, with `baro`, altitude).
    pub imu: bool,
    /// IMU rate (Hz).
    pub imu_rate_hz: f64,
    /// White noise of each velocity component (m/s).
    pub imu_noise_mps: f64,
    /// Standard deviation of each velocity component's initial bias (m/s).
    pub imu_bias_mps: f64,
    /// Random-walk intensity of the velocity bias (m/s per √s).
    pub imu_bias_walk: f64,
    /// Report barometric altitude (`alt`); `false` leaves it empty.
    pub baro: bool,
    /// Standard deviation of the per-UAV constant barometric offset (m).
    pub baro_offset_m: f64,
    /// White noise of the barometric altitude (m).
    pub baro_noise_m: f64,
    /// Rate of the `truth.csv` rows (Hz).
    pub truth_rate_hz: f64,
}

impl Default for SimConfig {
    /// A realistic small swarm: 4 UAVs, 6 nodes (5 on the ground, 1 relay UAV), 120 s at 10 Hz,
    /// flying 2–10 m/s at 10–40 m over a 150 m square. Radio, noise, IMU and barometer are those
    /// of [`SimConfig::paper`] (the same 802.11 radio), with the IMU at 20 Hz.
    fn default() -> Self {
        SimConfig {
            uavs: 4,
            nodes: 6,
            duration_s: 120.0,
            moving_node: true,
            area_m: 150.0,
            alt_min_m: 10.0,
            alt_max_m: 40.0,
            speed_min_mps: 2.0,
            speed_max_mps: 10.0,
            relay_alt_m: 50.0,
            relay_speed_mps: 5.0,
            imu_rate_hz: 20.0,
            ..SimConfig::paper()
        }
    }
}

impl SimConfig {
    /// The paper's set-up (docs/METHOD.md "Reported results"; paper section 5): one UAV over an open
    /// lawn, 802.11b/g at 2.462 GHz, 5 dBm, 1 Mb/s, range < 60 m, filter at 10 Hz, IMU and
    /// pressure sensor on board, DGPS as truth.
    ///
    /// - `uavs = 1`: the paper flew one UAV.
    /// - `nodes = 4`, no moving node: the paper ranged to one ground base station; four nodes at
    ///   the corners of the field let positions be scored too (four ranges give a free 3-D fix
    ///   without the barometer, docs/METHOD.md "Problem"), while every single link is still the
    ///   paper's link. Heights 0.5–3 m (tripods on the ground).
    /// - `area_m = 36`, altitude 5–25 m: keeps every link under 60 m (at most
    ///   √(2·36² + 25²) ≈ 57 m from a corner node to the opposite corner at top altitude).
    /// - `rate_hz = 10`, `truth_rate_hz = 10`, `imu_rate_hz = 10`: the paper's EKF runs at
    ///   10 Hz; it gives no other rate.
    /// - `duration_s = 300`, speeds 2–6 m/s, acceleration ≤ 2 m/s²: not given by the paper; a
    ///   five-minute flight of a small multirotor crossing a 36 m field in 6–18 s.
    /// - `p0_dbm = −35.27`: 5 dBm minus the free-space loss at 1 m at 2.462 GHz (40.27 dB,
    ///   [`free_space_p0_dbm`]), 0 dBi antennas; `p0_spread_db = 1` for unit-to-unit differences.
    /// - `gamma = 2.2`, spread 0.1: an open lawn is near free space (γ = 2); the ground
    ///   reflection of low nodes raises it slightly (measured low-height open-field exponents are
    ///   typically 2–2.5). The paper stresses that γ drifts as the UAV moves (its section 5.3),
    ///   without a number: `gamma_drift = 0.05` with a 60 s correlation time, kept small so the
    ///   coloured term its Allan figure shows stays φ (≈ 0.75 dB at 30 m).
    /// - `sigma_v_db = 3`, `sigma_phi_db = 2`, `tau_s = 20`: the paper's Allan figure (Fig. 2)
    ///   shows real RSS leaving the white-noise slope −1 and turning to a positive slope at the
    ///   right end of the plot, which ends at lg τ = 1 (τ = 10 s): the coloured part must still be
    ///   rising at 10 s, so T is tens of seconds (Gauss–Markov AVAR rises for τ ≲ T) — T = 20 s.
    ///   σv = 3 dB is a typical per-packet spread of 802.11 RSSI on a moving link. With these, the
    ///   minimum of σv²/(fτ) + AVAR_GM(τ) (docs/METHOD.md eq. 11) sits at τ ≈ 2.9 s (lg τ ≈ 0.46), so
    ///   the slope is positive over the right half-decade of the plot, as in the figure; σφ = 2 dB
    ///   is the value that puts it there (a test checks this).
    /// - `fade_prob = 0.01`, 10–25 dB; `loss_prob = 0.02`; integer dBm; sensitivity −95 dBm:
    ///   not in the paper; rare one-sided deep fades of multipath, a light loss rate for 1 Mb/s
    ///   DSSS within 60 m, and the usual 1 Mb/s receiver sensitivity (no link here comes near it).
    /// - IMU: white 0.1 m/s, initial bias 0.05 m/s, bias walk 0.02 m/s/√s (a MEMS inertial
    ///   velocity that drifts by ~0.3 m/s over five minutes); barometer offset 1 m, noise 0.3 m.
    ///   The paper names the sensors (3 gyros, accelerometer, magnetometers, pressure sensor)
    ///   but not their noise; these are typical of such units.
    pub fn paper() -> Self {
        SimConfig {
            uavs: 1,
            nodes: 4,
            duration_s: 300.0,
            rate_hz: 10.0,
            seed: 1,
            moving_node: false,
            area_m: 36.0,
            node_height_min_m: 0.5,
            node_height_max_m: 3.0,
            alt_min_m: 5.0,
            alt_max_m: 25.0,
            speed_min_mps: 2.0,
            speed_max_mps: 6.0,
            accel_max_mps2: 2.0,
            relay_alt_m: 35.0,
            relay_speed_mps: 3.0,
            track_rate_hz: 10.0,
            p0_dbm: free_space_p0_dbm(5.0, 2.462e9),
            p0_spread_db: 1.0,
            gamma: 2.2,
            gamma_spread: 0.1,
            gamma_drift: 0.05,
            gamma_drift_tau_s: 60.0,
            sigma_v_db: 3.0,
            sigma_phi_db: 2.0,
            tau_s: 20.0,
            clock_jitter_s: 0.0,
            node_links_hz: 0.0,
            fade_prob: 0.01,
            fade_min_db: 10.0,
            fade_max_db: 25.0,
            loss_prob: 0.02,
            quantize: true,
            sensitivity_dbm: -95.0,
            calibrated: true,
            imu: true,
            imu_rate_hz: 10.0,
            imu_noise_mps: 0.1,
            imu_bias_mps: 0.05,
            imu_bias_walk: 0.02,
            baro: true,
            baro_offset_m: 1.0,
            baro_noise_m: 0.3,
            truth_rate_hz: 10.0,
        }
    }

    /// Check every setting; the first invalid one is the error.
    pub fn validate(&self) -> Result<(), SimError> {
        let bad = |field: &'static str, problem: &str| Err(SimError::Invalid { field, problem: problem.into() });
        if self.uavs == 0 {
            return bad("uavs", "at least one UAV is needed");
        }
        if self.nodes == 0 || (self.moving_node && self.nodes < 2) {
            return bad("nodes", "at least one node is needed, and one more than the moving node");
        }
        let positive = [
            ("duration_s", self.duration_s),
            ("rate_hz", self.rate_hz),
            ("area_m", self.area_m),
            ("speed_max_mps", self.speed_max_mps),
            ("accel_max_mps2", self.accel_max_mps2),
            ("relay_speed_mps", self.relay_speed_mps),
            ("track_rate_hz", self.track_rate_hz),
            ("gamma", self.gamma),
            ("tau_s", self.tau_s),
            ("gamma_drift_tau_s", self.gamma_drift_tau_s),
            ("imu_rate_hz", self.imu_rate_hz),
            ("truth_rate_hz", self.truth_rate_hz),
        ];
        for (field, v) in positive {
            if !(v.is_finite() && v > 0.0) {
                return bad(field, "must be a positive finite number");
            }
        }
        let non_negative = [
            ("speed_min_mps", self.speed_min_mps),
            ("p0_spread_db", self.p0_spread_db),
            ("gamma_spread", self.gamma_spread),
            ("gamma_drift", self.gamma_drift),
            ("sigma_v_db", self.sigma_v_db),
            ("sigma_phi_db", self.sigma_phi_db),
            ("clock_jitter_s", self.clock_jitter_s),
            ("node_links_hz", self.node_links_hz),
            ("fade_min_db", self.fade_min_db),
            ("imu_noise_mps", self.imu_noise_mps),
            ("imu_bias_mps", self.imu_bias_mps),
            ("imu_bias_walk", self.imu_bias_walk),
            ("baro_offset_m", self.baro_offset_m),
            ("baro_noise_m", self.baro_noise_m),
        ];
        for (field, v) in non_negative {
            if !(v.is_finite() && v >= 0.0) {
                return bad(field, "must be a finite number ≥ 0");
            }
        }
        for (field, v) in [("fade_prob", self.fade_prob), ("loss_prob", self.loss_prob)] {
            if !(0.0..1.0).contains(&v) {
                return bad(field, "must be a probability in [0, 1)");
            }
        }
        for (field, v) in [("p0_dbm", self.p0_dbm), ("sensitivity_dbm", self.sensitivity_dbm)] {
            if !v.is_finite() {
                return bad(field, "must be finite");
            }
        }
        let ordered = [
            ("speed_min_mps", self.speed_min_mps, self.speed_max_mps),
            ("fade_min_db", self.fade_min_db, self.fade_max_db),
            ("alt_min_m", self.alt_min_m, self.alt_max_m),
            ("node_height_min_m", self.node_height_min_m, self.node_height_max_m),
        ];
        for (field, lo, hi) in ordered {
            if !(lo.is_finite() && hi.is_finite() && lo <= hi) {
                return bad(field, "must be finite and not above its maximum");
            }
        }
        if !self.relay_alt_m.is_finite() {
            return bad("relay_alt_m", "must be finite");
        }
        let rows = self.uavs as f64 * self.nodes as f64 * self.duration_s * self.rate_hz;
        if rows > 1e8 {
            return bad("duration_s", "uavs × nodes × duration × rate exceeds 10⁸ reports");
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// σv²/(fτ) + AVAR_GM(τ) (docs/METHOD.md eq. 11), quantisation (1/12 dB²) counted as white.
    fn avar(c: &SimConfig, tau: f64) -> f64 {
        let t = c.tau_s;
        let x = tau / t;
        let white = (c.sigma_v_db.powi(2) + 1.0 / 12.0) / (c.rate_hz * tau);
        let gm = 2.0 * c.sigma_phi_db.powi(2) * t / tau
            * (1.0 - t / (2.0 * tau) * (3.0 - 4.0 * (-x).exp() + (-2.0 * x).exp()));
        white + gm
    }

    #[test]
    fn paper_p0_is_five_dbm_minus_free_space_loss_at_one_metre() {
        assert!((free_space_p0_dbm(0.0, 2.462e9) + 40.27).abs() < 0.005);
        assert_eq!(SimConfig::paper().p0_dbm, free_space_p0_dbm(5.0, 2.462e9));
    }

    /// The justification of σv, σφ, T in `SimConfig::paper`: the Allan variance leaves slope −1,
    /// has its minimum at lg τ ≈ 0.46 and rises over the right half-decade up to lg τ = 1.
    #[test]
    fn paper_noise_reproduces_the_shape_of_the_papers_allan_figure() {
        let c = SimConfig::paper();
        let grid: Vec<f64> = (-100..=100).map(|k| 10f64.powf(k as f64 / 100.0)).collect();
        let (i_min, _) = grid.iter().enumerate().min_by(|a, b| avar(&c, *a.1).total_cmp(&avar(&c, *b.1))).unwrap();
        let lg_min = grid[i_min].log10();
        assert!((0.35..0.6).contains(&lg_min), "minimum at lg τ = {lg_min}");
        let slope = |tau: f64| (avar(&c, tau * 1.1).ln() - avar(&c, tau).ln()) / 1.1f64.ln();
        assert!(slope(0.1) < -0.8, "white-noise slope at 0.1 s: {}", slope(0.1));
        assert!(slope(8.0) > 0.2, "slope at 8 s: {}", slope(8.0));
    }

    #[test]
    fn both_presets_are_valid() {
        SimConfig::paper().validate().unwrap();
        SimConfig::default().validate().unwrap();
    }
}
