//! Fuzz target `trace_csv`: see `swarmloc::fuzzing::trace_csv`.
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| swarmloc::fuzzing::trace_csv(data));
