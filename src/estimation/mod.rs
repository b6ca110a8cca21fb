//! Pure estimation math: no I/O, no async, no allocation on the per-report hot path.
//!
//! Every file names the equations of `docs/METHOD.md` it implements.

pub(crate) mod allan;
pub(crate) mod calibrate;
pub mod channel;
pub(crate) mod channel_est;
pub(crate) mod channel_pool;
pub(crate) mod gamma;
pub mod geodesy;
pub mod ls;
pub(crate) mod multilat;
pub mod params;
pub mod range_ekf;
pub(crate) mod range_ekf_colored;
pub(crate) mod range_ekf_imu;
pub(crate) mod range_ekf_white;
pub mod tight;

use thiserror::Error;

/// A numerical condition the caller must handle: reported, never a panic or a NaN in the output.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum NumError {
    #[error("matrix is singular or ill-conditioned ({0})")]
    Singular(&'static str),
    #[error("covariance is not positive definite ({0})")]
    NotPositiveDefinite(&'static str),
    #[error("iteration did not converge after {0} steps")]
    NotConverged(usize),
    #[error("too few data: {have} given, {need} needed")]
    TooFew { have: usize, need: usize },
    #[error("non-finite value in {0}")]
    NonFinite(&'static str),
}
