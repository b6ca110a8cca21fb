//! Fuzz target `ws_frame`: see `swarmloc::fuzzing::ws_frame`.
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| swarmloc::fuzzing::ws_frame(data));
