//! Writing trace folders. (Skeleton: to be written.)

use std::path::Path;

use super::{Trace, TraceError};

pub fn write(dir: &Path, _trace: &Trace) -> Result<(), TraceError> {
    Err(TraceError::File { file: dir.display().to_string(), problem: "trace writing is not yet available".into() })
}
