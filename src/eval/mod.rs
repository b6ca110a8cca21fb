//! Replay a trace causally through the engine and score every method against truth
//! (`TRACE_FORMAT.md`, "Scoring"). (Skeleton: to be written.)
