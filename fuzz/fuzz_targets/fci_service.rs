#![no_main]
//! libFuzzer harness of `farl_fuzz::targets::fci_service`.

libfuzzer_sys::fuzz_target!(|data: &[u8]| farl_fuzz::targets::fci_service(data));
