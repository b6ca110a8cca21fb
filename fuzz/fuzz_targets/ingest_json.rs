//! Fuzz target `ingest_json`: see `swarmloc::fuzzing::ingest_json`.
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| swarmloc::fuzzing::ingest_json(data));
