#![no_main]
//! libFuzzer harness of `farl_fuzz::targets::checkpoint`.

libfuzzer_sys::fuzz_target!(|data: &[u8]| farl_fuzz::targets::checkpoint(data));
