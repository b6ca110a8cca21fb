//! Method names (part of the CLI and JSON interface) and the factory of per-UAV filters.

use std::fmt;
use std::str::FromStr;

use serde::{Deserialize, Serialize};

use super::{EngineConfig, UavFilter, UavIx};

/// The positioning methods. Their names are part of the CLI and JSON interface.
/// Their names live in [`MethodKind::name`] alone: JSON, the command line (`clap::ValueEnum` in
/// `cli`) and the OpenAPI document read them from there.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum MethodKind {
    /// Plain baseline: invert each sample, 1 s moving mean, least-squares multilateration.
    Baseline,
    /// The paper's least-squares ranging over the last M samples.
    Ls,
    /// Range EKF, state [d], coloured noise folded into R.
    EkfWhite,
    /// Range EKF, state [d, φ], φ first-order Gauss–Markov (docs/METHOD.md eq. 12–23).
    EkfColored,
    /// The same with the IMU velocity projected on the line of sight as control input ψ.
    EkfColoredImu,
    /// Ours: one filter per UAV on position and velocity plus a coloured bias per link.
    Tight,
}

impl MethodKind {
    /// Every method, in the order reports and tables list them.
    pub const ALL: [MethodKind; 6] = [
        MethodKind::Baseline,
        MethodKind::Ls,
        MethodKind::EkfWhite,
        MethodKind::EkfColored,
        MethodKind::EkfColoredImu,
        MethodKind::Tight,
    ];

    pub const fn name(self) -> &'static str {
        match self {
            MethodKind::Baseline => "baseline",
            MethodKind::Ls => "ls",
            MethodKind::EkfWhite => "ekf-white",
            MethodKind::EkfColored => "ekf-colored",
            MethodKind::EkfColoredImu => "ekf-colored-imu",
            MethodKind::Tight => "tight",
        }
    }
}

impl fmt::Display for MethodKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl Serialize for MethodKind {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_str(self.name())
    }
}

impl<'de> Deserialize<'de> for MethodKind {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        let s = <std::borrow::Cow<'de, str>>::deserialize(d)?;
        s.parse().map_err(serde::de::Error::custom)
    }
}

impl FromStr for MethodKind {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        MethodKind::ALL.into_iter().find(|m| m.name() == s).ok_or_else(|| {
            let names: Vec<_> = MethodKind::ALL.iter().map(|m| m.name()).collect();
            format!("unknown method {s:?}; expected one of {}", names.join(", "))
        })
    }
}

/// The range methods: a filter per link, then multilateration (`engine::range`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RangeMethod {
    Baseline,
    Ls,
    EkfWhite,
    EkfColored,
    EkfColoredImu,
}

impl RangeMethod {
    pub const fn kind(self) -> MethodKind {
        match self {
            RangeMethod::Baseline => MethodKind::Baseline,
            RangeMethod::Ls => MethodKind::Ls,
            RangeMethod::EkfWhite => MethodKind::EkfWhite,
            RangeMethod::EkfColored => MethodKind::EkfColored,
            RangeMethod::EkfColoredImu => MethodKind::EkfColoredImu,
        }
    }
}

/// How a method runs: its per-UAV filter family.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Family {
    /// Per-link range filters and multilateration (`engine::range`, `engine::link_filter`).
    Range(RangeMethod),
    /// One filter per UAV on position, velocity and a coloured bias per link (`engine::tight`).
    Tight,
}

impl MethodKind {
    /// The family of the method (an exhaustive match: a new method must say how it runs).
    pub const fn family(self) -> Family {
        match self {
            MethodKind::Baseline => Family::Range(RangeMethod::Baseline),
            MethodKind::Ls => Family::Range(RangeMethod::Ls),
            MethodKind::EkfWhite => Family::Range(RangeMethod::EkfWhite),
            MethodKind::EkfColored => Family::Range(RangeMethod::EkfColored),
            MethodKind::EkfColoredImu => Family::Range(RangeMethod::EkfColoredImu),
            MethodKind::Tight => Family::Tight,
        }
    }
}

/// How the path-loss exponent γ is obtained.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum GammaMode {
    /// γ from `nodes.csv` / the node registry (or the configured default).
    #[default]
    Fixed,
    /// The paper's damped Gauss–Newton over the last M samples (docs/METHOD.md eq. 24–29).
    Adaptive,
}

impl FromStr for GammaMode {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "fixed" => Ok(GammaMode::Fixed),
            "adaptive" => Ok(GammaMode::Adaptive),
            _ => Err(format!("unknown gamma mode {s:?}; expected fixed or adaptive")),
        }
    }
}

impl fmt::Display for GammaMode {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            GammaMode::Fixed => "fixed",
            GammaMode::Adaptive => "adaptive",
        })
    }
}

/// A fresh filter for a newly seen UAV running the configured method.
pub(crate) fn new_filter(config: &EngineConfig, uav: UavIx) -> Box<dyn UavFilter> {
    match config.method.family() {
        Family::Tight => Box::new(super::tight::TightUav::new(config, uav)),
        Family::Range(m) => Box::new(super::range::RangeUav::new(config, uav, m)),
    }
}

#[cfg(test)]
mod tests {
    use super::MethodKind;

    #[test]
    fn json_names_are_the_method_names_and_round_trip() {
        for m in MethodKind::ALL {
            let j = serde_json::to_value(m).unwrap();
            assert_eq!(j, serde_json::Value::String(m.name().into()));
            assert_eq!(serde_json::from_value::<MethodKind>(j).unwrap(), m);
            assert_eq!(m.name().parse::<MethodKind>().unwrap(), m);
        }
        let e = serde_json::from_str::<MethodKind>("\"ekf\"").unwrap_err().to_string();
        assert!(e.contains("unknown method \"ekf\"; expected one of baseline, ls"), "{e}");
    }
}
