//! Tuning of the `tight` filter that is not a channel noise parameter (those are
//! [`crate::estimation::params::NoiseParams`], docs/METHOD.md eq. 8–13): motion model, gating, IMU and
//! barometer models, initialisation and silence rules. Every default is argued from physics or the
//! sensor, not fitted to a scored trace.

use serde::{Deserialize, Serialize};

/// Tuning of the `tight` filter (`EngineConfig::tight`, TOML/JSON table `tight`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TightParams {
    /// Horizontal white-acceleration power spectral density q_h (m²/s³) of the nearly-constant
    /// velocity model: per axis `Q_pp = q·Δ³/3, Q_pv = q·Δ²/2, Q_vv = q·Δ`.
    /// Default 1.0: an RMS velocity change of 1 m/s over 1 s — a person walking and turning, or a
    /// multirotor cruising between waypoints (both change velocity by ~1 m/s per second).
    pub accel_psd_h: f64,
    /// Vertical white-acceleration PSD q_v (m²/s³). Default 0.25: climbs and descents are
    /// gentler than horizontal manoeuvres (½ m/s per second RMS), and height is the weakly observed
    /// axis with nodes near the ground, so a smaller q_v keeps it from wandering.
    pub accel_psd_v: f64,
    /// Motion modes without an IMU (`crate::estimation::tight::TightModes`, docs/METHOD.md
    /// "Motion modes"): a second motion model with both acceleration PSDs multiplied by this,
    /// mixed with the nominal one by the IMM estimator; `None` = the nominal model alone. Default
    /// `Some(0.1)`: a steady walk or cruise changes its velocity by about 0.3 m/s per second
    /// (q ≈ 0.1 m²/s³) against the nominal model's 1 m/s. Never used once an inertial velocity is
    /// applied: the IMU is then the motion model.
    pub steady_accel_scale: Option<f64>,
    /// Mean time (s) the target stays in one motion mode, which sets the IMM's transition
    /// probabilities. Default 10: a walk or a cruise leg lasts tens of seconds, a turn a few.
    pub mode_sojourn_s: f64,
    /// One-sided deep-fade gate (in σ of the innovation): a report whose RSS is more than this
    /// many σ *below* the prediction is rejected (deep fades only ever lower the RSS). Default 3.
    pub fade_gate_sigma: f64,
    /// Below-prediction innovations between this many σ and the gate are down-weighted (Huber,
    /// one-sided): shallow fades are common and would otherwise pull the estimate away from the
    /// node. Default 2.
    pub fade_huber_sigma: f64,
    /// A link whose reports were rejected this many times in a row is no longer treated as fading
    /// but as a filter that is off: its next low report is used, down-weighted to the gate
    /// (Huber), so the gate cannot lock the filter out of the truth. Default 3 (a fade lasts a few
    /// reports at 10 Hz).
    pub fade_max_consecutive: u32,
    /// Above-prediction innovations beyond this many σ are down-weighted (Huber), never rejected.
    /// Default 4.
    pub huber_high_sigma: f64,
    /// White noise σ of each IMU velocity component (m/s). Default 0.1 (a consumer INS).
    pub imu_sigma_mps: f64,
    /// Stationary σ of the IMU velocity bias (m/s), a Gauss–Markov state per axis. Default 0.3.
    pub imu_bias_sigma_mps: f64,
    /// Correlation time of the IMU velocity bias (s): a slow drift, close to a random walk over
    /// a flight. Default 300.
    pub imu_bias_tau_s: f64,
    /// White noise σ of the barometric altitude (m). Default 0.5.
    pub baro_sigma_m: f64,
    /// Stationary σ of the barometric offset state (m): a barometer's absolute altitude is off by
    /// metres (weather, reference pressure). Default 3. Correlation time below.
    pub baro_offset_sigma_m: f64,
    /// Correlation time of the barometric offset (s). Default 3600 (weather changes slowly).
    pub baro_offset_tau_s: f64,
    /// σ of a trusted GPS position (m) per axis. Default 0.5.
    pub gps_sigma_m: f64,
    /// Prior σ of the velocity at initialisation (m/s). Default 3 (unknown heading at walking to
    /// moderate flying speed).
    pub init_vel_sigma_mps: f64,
    /// Floor on the initial position σ per axis (m): the multilateration covariance is raised to
    /// at least this (a few reports through a shadowed channel never locate to better). Default 2.
    pub init_pos_sigma_floor_m: f64,
    /// Reports are collected for this long (s) after the first one before the filter is
    /// initialised (the mean RSS per link over the window is multilaterated). Default 1.
    pub init_window_s: f64,
    /// After this long (s) without any RSSI report the UAV has no fix (not a stale
    /// extrapolation) and the next reports initialise the filter afresh. Default 3.
    pub silence_s: f64,
    /// Positive distance floor (m) where the channel is linearised. Default 0.5.
    pub min_distance_m: f64,
    /// Every this many seconds (0 = never) the mean RSS per link over the interval is
    /// multilaterated on its own, and when the filter's position disagrees with that snapshot
    /// beyond `consistency_chi2` (Mahalanobis², both covariances), the position covariance is
    /// widened by the disagreement (and the velocity variance by `init_vel_sigma_mps²`): a guard
    /// against a filter that has drifted into a wrong mode where the link biases explain the data.
    /// Default 1 s.
    pub consistency_check_s: f64,
    /// χ² threshold (3 degrees of freedom) of that check. Default 16.3 (99.9 %).
    pub consistency_chi2: f64,
    /// Estimate the white RSS variance online (covariance matching on the innovations) instead of
    /// trusting σv from the configuration; see `TightFilter::update_rssi`. Default on: σv is the
    /// noise parameter most often misconfigured, and an understated σv makes the filter
    /// overconfident. The estimate only ever raises the configured variance, never lowers it:
    /// σv comes from a calibration (`swarmloc allan`) or a documented default, and innovations
    /// smaller than it say more often that the bias states or P absorbed part of them than that
    /// the radio is quieter. Measured (README "Honest uncertainty"): allowed down to a quarter of
    /// it, kolakowski-robot-test had coverage95 0.64 and NEES 7.3; floored, 0.85 and 4.6.
    pub adaptive_r: bool,
    /// Memory of that estimate, in reports. Default 200 (20 s of one link at 10 Hz, a few seconds
    /// of all links).
    pub adaptive_r_reports: f64,
    /// Height of the ground in the trace frame (m), or `None` for no constraint. The UAV is kept
    /// at or above it; this removes the mirror solution below nodes that stand near the ground.
    /// Default `Some(0.0)`: this project's traces (simulated and the real ones) put the floor or
    /// ground at z = 0.
    pub ground_z_m: Option<f64>,
    /// Add the second-order variance of the channel in p to R (Gaussian second-order filter),
    /// capped at the white variance. Default on. Uncapped it fed back on short indoor ranges (a
    /// large P inflates R, the reports stop correcting, P grows: p80 20.6 m vs 4.8 m off on
    /// kolakowski-robot-calibration); capped, p80 4.70 m there and 6.87 m on danis-static
    /// (off: 4.76 / 6.97).
    pub second_order: bool,
    /// The RSS model's slope in the position by statistical linear regression over the position's
    /// covariance (six sigma points) instead of its gradient at the estimate, whenever the
    /// position's spread exceeds a tenth of the range; the points' spread is capped at this
    /// fraction of the range (`estimation::tight::statistical_slope`). `None` = the gradient (the
    /// plain EKF). Default `Some(0.3)`: no point nearer the node than half the range. Far from
    /// the nodes, the gradient at a wrong height took the height for observed. Measured on the
    /// grid (README "The scenario grid"): NEES lower on 22 of 23 rows (the other equal), p80
    /// −2.9…+1.6 % (`no-baro` +1.6 %), kolakowski-robot-test calibrated 3.43 → 3.33 m; 0.45 was
    /// also tried, better on `no-imu` and worse on danis-rectangular (4.10 → 4.28 m); uncapped,
    /// kolakowski-robot-test 3.43 → 4.94 m.
    pub slope_spread: Option<f64>,
    /// Two height hypotheses at a high node's plane (`estimation::tight::TightHypotheses`,
    /// docs/METHOD.md "Two places at once"): a new filter whose height straddles the plane of a
    /// node at least 6 m above the ground is cut there, one hypothesis on each side, both
    /// followed and weighed by the likelihood of every later measurement, the fix their mixture;
    /// the loser is dropped once the odds pass this factor. `None` = one filter. Default
    /// `Some(1000)`: a hypothesis goes only when the reports make it a thousand times less likely
    /// than the other (3.7 σ of evidence). Measured on the grid
    /// (README "The fold of a high node"): `no-baro` p80 24.38 → 18.42 m, coverage95 0.81 → 0.94;
    /// `no-imu` 36.10 → 34.28 m, 0.80 → 0.84; every other row unchanged.
    pub rival_max_odds: Option<f64>,
    /// Without a barometer, the height is the weakly observed axis (nodes and target near one
    /// plane, or a ground ring): a pseudo-measurement `z = z_ref + n`, n ~ N(0, σ²), pulls the
    /// height toward the last trusted one `z_ref` (a GPS fix's; without GPS, the
    /// initialisation's) once per `consistency_check_s` (every 1 s when that is 0) so it cannot
    /// drift with the vertical process noise (docs/METHOD.md "Height without a barometer").
    /// `None` = off. Applied only while the target is in the nodes' layer
    /// (`engine::tight::VERTICAL_SHARE_WEAK`): a UAV above the nodes is not pulled down.
    /// - σ is this value or, when larger, the range one report of the nearest node resolves
    ///   (`d·ln10·√(σv² + σφ²)/(10γ)`): tens of metres for a UAV far from its nodes, which the
    ///   anchor must not hold at a height it never measured (`simulate --no-imu` seeds 1–3:
    ///   coverage95 0.75 / 0.66 / 0.70 with 3 m, 0.84 / 0.78 / 0.75 with the bound).
    /// - Never applied once a barometric altitude or an inertial velocity has been seen: the IMU's
    ///   vertical velocity carries the height. Anchored, a UAV with an IMU but no barometer was
    ///   held at the height of its initialisation or last GPS fix while it climbed
    ///   (`simulate --no-baro` seeds 1–3: position p80 22.4 / 29.1 / 26.4 m, coverage95
    ///   0.77 / 0.57 / 0.74 anchored, 19.4 / 29.1 / 23.5 m, 0.92 / 0.73 / 0.77 not; among ground
    ///   nodes only, mean NEES 471 against 2.1).
    ///
    /// Default `Some(3.0)` m: a weak pull against metres of vertical drift. Measured (README
    /// "Self-calibration"): other references did not hold up — the mean height of the heard
    /// nodes helped the indoor traces but made UAVs flying without a barometer far overconfident
    /// (NEES 10–27 → 47–99).
    pub height_anchor_sigma_m: Option<f64>,
    /// Self-calibration: every report while a GPS position is at most
    /// `engine::tight::GPS_CALIBRATION_AGE_S` old updates the shared estimate of its node's P0
    /// and γ (`crate::estimation::channel_est`), and every filter uses that estimate with its
    /// uncertainty. Default on.
    pub self_calibrate: bool,
    /// Keep updating the node estimates after the GPS period, from the filter's own position
    /// (with its covariance in the report's variance). Default off: measured (README, "Self-
    /// calibration"), it runs away on the real indoor traces without IMU, whose positions come from
    /// the very channel it would calibrate (kolakowski-robot-calibration, 20 s GPS, undeclared
    /// channel: position p80 9.95 → 40.68 m), and gained on only one of two simulated tuning flights.
    pub self_calibrate_after_gps: bool,
    /// Factor on the variance of a report used for the channel after the GPS period (≥ 1: the
    /// position it is measured from was itself solved with the same channel). Default 10.
    pub self_calibrate_deweight: f64,
    /// Stationary σ of a per-link drift of the path-loss exponent (the paper's section 5.3: γ
    /// changes with the geometry under the link), carried in the link bias as the RSS variance
    /// `(10·σ·log10 d)²` it causes at the link's range, with the shadowing's correlation time.
    /// Default 0. Measured at 0.1 (grid of README "The scenario grid", and tuning flights): with γ
    /// drifting by 0.15, coverage95 0.73 → 0.80; elsewhere the covariance becomes conservative
    /// (coverage95 0.98–1.00, NEES 1.4–2.0) and on the in-test simulator, which has no drift, the
    /// filter got worse (a noiseless flight's p95 0.91 → 4.44 m, NEES 4.62 → 9.61 with a biased IMU):
    /// set it from knowledge of the site, not by default.
    pub gamma_drift_sigma: f64,
    /// Report each fix's covariance multiplied by `TightFilter::correlation_factor`: when the
    /// recent RSS innovations of a link are positively correlated (their Bartlett-weighted
    /// correlation summed over lags 1–16 reports beyond what a white sequence gives), the filter
    /// has credited the reports with `1 + 2·Σρ` times the information they carry, so its
    /// covariance is that much too small. Only the reported covariance changes, never the state.
    /// Default on. Measured (`scripts/grid.sh --seeds "1 2 3 4"`, README "Honest uncertainty"):
    /// with the lag-one AR(1) factor `(1+ρ)/(1−ρ)` that came first, coverage95 on the five danis
    /// tracks calibrated on danis-static went 0.73–0.91 → 0.85–0.98; summing the lags, 0.89–0.99,
    /// kolakowski-robot-test 0.85 → 0.91, γ drift 0.79 → 0.87, a flight simulated with σv 5 dB,
    /// σφ 4 dB, T 5 s but evaluated with the defaults 0.60–0.75 → 0.79–0.89; position errors
    /// identical.
    pub correlation_correction: bool,
    /// Carry an uncertain channel as Schmidt *consider* parameters (docs/METHOD.md "The channel
    /// as consider parameters"): per link, the error of the node's estimate θ = [P0, γ] is a
    /// constant with the estimate's covariance, and the filter keeps its cross-covariance with
    /// the state, so the gain weighs each report by what the channel leaves open and the position
    /// covariance grows as the target moves to ranges where the error of γ shows. Without it, the
    /// uncertainty is folded into the link bias as a Gauss–Markov variance `h Σ hᵀ` at the
    /// current range, which the filter averages down over time and which does not follow the
    /// range. Used only for nodes whose channel is not known to better than
    /// [`CONSIDER_MIN_P0_SIGMA_DB`] / [`CONSIDER_MIN_GAMMA_SIGMA`] (a declared or calibrated node
    /// runs exactly as without it). Default on.
    pub channel_consider: bool,
}

/// A node's P0 σ (dB) above which its channel is a consider parameter of the filters.
pub const CONSIDER_MIN_P0_SIGMA_DB: f64 = 0.5;
/// A node's γ σ above which its channel is a consider parameter of the filters.
pub const CONSIDER_MIN_GAMMA_SIGMA: f64 = 0.05;

impl Default for TightParams {
    fn default() -> Self {
        Self {
            accel_psd_h: 1.0,
            accel_psd_v: 0.25,
            steady_accel_scale: Some(0.1),
            mode_sojourn_s: 10.0,
            fade_gate_sigma: 3.0,
            fade_huber_sigma: 2.0,
            fade_max_consecutive: 3,
            huber_high_sigma: 4.0,
            imu_sigma_mps: 0.1,
            imu_bias_sigma_mps: 0.3,
            imu_bias_tau_s: 300.0,
            baro_sigma_m: 0.5,
            baro_offset_sigma_m: 3.0,
            baro_offset_tau_s: 3600.0,
            gps_sigma_m: 0.5,
            init_vel_sigma_mps: 3.0,
            init_pos_sigma_floor_m: 2.0,
            init_window_s: 1.0,
            silence_s: 3.0,
            min_distance_m: 0.5,
            second_order: true,
            slope_spread: Some(0.3),
            rival_max_odds: Some(1000.0),
            height_anchor_sigma_m: Some(3.0),
            ground_z_m: Some(0.0),
            adaptive_r: true,
            adaptive_r_reports: 200.0,
            consistency_check_s: 1.0,
            consistency_chi2: 16.3,
            self_calibrate: true,
            self_calibrate_after_gps: false,
            self_calibrate_deweight: 10.0,
            gamma_drift_sigma: 0.0,
            correlation_correction: true,
            channel_consider: true,
        }
    }
}
