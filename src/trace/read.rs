//! Reading trace folders. (Skeleton: to be written.)

use std::path::Path;

use thiserror::Error;

use super::Trace;

/// A trace that cannot be read: always names the file, and the line and column where there is one.
#[derive(Debug, Error)]
pub enum TraceError {
    #[error("{file}: {problem}")]
    File { file: String, problem: String },
    #[error("{file}:{line}:{column}: {problem}")]
    At { file: String, line: u64, column: String, problem: String },
}

pub fn load(dir: &Path) -> Result<Trace, TraceError> {
    Err(TraceError::File { file: dir.display().to_string(), problem: "trace reading is not yet available".into() })
}
