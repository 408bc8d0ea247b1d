//! Fuzz targets for every input farl reads from outside the process, and the tools to run them.
//!
//! Each target takes arbitrary bytes and must return without a panic or an abort whatever they
//! are; a crafted input may only ever be an error. The same functions run under libFuzzer
//! (`RUSTC_BOOTSTRAP=1 cargo fuzz run NAME` in `fuzz/`) and under this crate's seeded mutation fuzzer on
//! stable Rust (`cargo run -p farl-fuzz -- --seconds 20`), which CI runs for a bounded time over
//! the corpus in `fuzz/corpus/NAME/`.
//!
//! Files guarded by checksums are also fed *resealed* (see [`reseal`]): with their CRCs
//! recomputed after the mutation, so the fuzzer reaches the decoders behind the checksum, as a
//! deliberately crafted file would.

#![warn(missing_docs)]

pub mod mutate;
pub mod reseal;
pub mod seeds;
pub mod targets;

/// A fuzz target: a name (its corpus folder) and the function that must accept any bytes.
#[derive(Clone, Copy)]
pub struct Target {
    /// Name, as `cargo fuzz` and the corpus folder know it.
    pub name: &'static str,
    /// Runs the input; returns only if nothing went wrong.
    pub run: fn(&[u8]),
}

/// Every target.
pub const TARGETS: &[Target] = &[
    Target {
        name: "mcap_dataset",
        run: targets::mcap_dataset,
    },
    Target {
        name: "checkpoint",
        run: targets::checkpoint,
    },
    Target {
        name: "manifest",
        run: targets::manifest,
    },
    Target {
        name: "config",
        run: targets::config,
    },
    Target {
        name: "fci_service",
        run: targets::fci_service,
    },
    Target {
        name: "fci_realtime",
        run: targets::fci_realtime,
    },
];

/// The target called `name`.
pub fn target(name: &str) -> Option<Target> {
    TARGETS.iter().copied().find(|t| t.name == name)
}
