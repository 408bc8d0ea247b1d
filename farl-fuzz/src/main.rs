//! `farl-fuzz`: writes the seed corpus, and fuzzes every target on stable Rust for a bounded
//! time (CI runs `farl-fuzz run --seconds 20`). A panic saves the input that caused it under
//! `--crashes` before the process fails. An allocation above [`MAX_ALLOCATION`] counts as a
//! crash too (a crafted length that asks for gigabytes is an abort waiting for a smaller
//! machine): it is refused, the input saved to `fuzz/crashes/oversized-allocation`, and the
//! process aborts.

use std::cell::RefCell;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use anyhow::{bail, Context};
use clap::{Parser, Subcommand};
use farl_fuzz::{mutate::mutate, Target, TARGETS};

#[derive(Parser)]
#[command(about = "Fuzz farl's readers: datasets, checkpoints, manifests, configs, the FCI wire")]
struct Cli {
    #[command(subcommand)]
    command: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Write the valid seed inputs of every target into CORPUS/TARGET/.
    Seed {
        /// Corpus folder.
        #[arg(long, default_value = "fuzz/corpus")]
        corpus: PathBuf,
    },
    /// Replay the corpus, then mutate it for SECONDS per target.
    Run {
        /// Targets (default: all).
        targets: Vec<String>,
        /// Seconds of mutation per target after the replay.
        #[arg(long, default_value_t = 20.0)]
        seconds: f64,
        /// Corpus folder (one subfolder per target).
        #[arg(long, default_value = "fuzz/corpus")]
        corpus: PathBuf,
        /// Where a crashing input is saved.
        #[arg(long, default_value = "fuzz/crashes")]
        crashes: PathBuf,
        /// Seed of the mutations.
        #[arg(long, default_value_t = 0)]
        seed: u64,
    },
}

/// The largest single allocation a target may make.
const MAX_ALLOCATION: usize = 1 << 30;

/// The system allocator, refusing allocations above [`MAX_ALLOCATION`].
struct CappedAllocator;

// SAFETY: every request is passed to the system allocator unchanged, or refused with null,
// which the allocation API allows.
unsafe impl std::alloc::GlobalAlloc for CappedAllocator {
    unsafe fn alloc(&self, layout: std::alloc::Layout) -> *mut u8 {
        if layout.size() > MAX_ALLOCATION {
            return oversized();
        }
        // SAFETY: the caller's layout, passed on.
        unsafe { std::alloc::System.alloc(layout) }
    }
    unsafe fn alloc_zeroed(&self, layout: std::alloc::Layout) -> *mut u8 {
        if layout.size() > MAX_ALLOCATION {
            return oversized();
        }
        // SAFETY: the caller's layout, passed on.
        unsafe { std::alloc::System.alloc_zeroed(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: std::alloc::Layout) {
        // SAFETY: `ptr` came from this allocator, which is the system's.
        unsafe { std::alloc::System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: std::alloc::Layout, new: usize) -> *mut u8 {
        if new > MAX_ALLOCATION {
            return oversized();
        }
        // SAFETY: the caller's pointer and layout, passed on.
        unsafe { std::alloc::System.realloc(ptr, layout, new) }
    }
}

#[global_allocator]
static ALLOCATOR: CappedAllocator = CappedAllocator;

/// Saves the running input without allocating (libc calls on fixed paths) and returns null,
/// so the allocation fails and the process aborts (the standard library names the size).
fn oversized() -> *mut u8 {
    CURRENT.with(|c| {
        if let Ok(c) = c.try_borrow() {
            // SAFETY: fixed NUL-terminated paths; the buffer is the live input.
            unsafe {
                libc::mkdir(c"fuzz/crashes".as_ptr(), 0o755);
                let path = c"fuzz/crashes/oversized-allocation";
                let fd = libc::open(
                    path.as_ptr(),
                    libc::O_WRONLY | libc::O_CREAT | libc::O_TRUNC,
                    0o644,
                );
                if fd >= 0 {
                    libc::write(fd, c.1.as_ptr().cast(), c.1.len());
                    libc::close(fd);
                }
            }
        }
    });
    std::ptr::null_mut()
}

thread_local! {
    /// The input being run, saved by the panic hook.
    static CURRENT: RefCell<(&'static str, Vec<u8>)> = const { RefCell::new(("", Vec::new())) };
}

fn main() -> anyhow::Result<()> {
    match Cli::parse().command {
        Cmd::Seed { corpus } => seed(&corpus),
        Cmd::Run {
            targets,
            seconds,
            corpus,
            crashes,
            seed,
        } => {
            if !(seconds.is_finite() && seconds >= 0.0) {
                bail!("--seconds must be a finite number ≥ 0, got {seconds}");
            }
            let chosen = choose(&targets)?;
            install_crash_hook(crashes);
            for t in chosen {
                fuzz(
                    t,
                    &corpus.join(t.name),
                    Duration::from_secs_f64(seconds),
                    seed,
                )?;
            }
            Ok(())
        }
    }
}

fn choose(names: &[String]) -> anyhow::Result<Vec<Target>> {
    if names.is_empty() {
        return Ok(TARGETS.to_vec());
    }
    names
        .iter()
        .map(|n| {
            farl_fuzz::target(n).with_context(|| {
                let known: Vec<_> = TARGETS.iter().map(|t| t.name).collect();
                format!("unknown target `{n}` (known: {})", known.join(", "))
            })
        })
        .collect()
}

fn seed(corpus: &Path) -> anyhow::Result<()> {
    for (target, name, bytes) in farl_fuzz::seeds::all() {
        let dir = corpus.join(target);
        std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
        farl_core::io::write_atomic(dir.join(&name), &bytes)?;
        println!("{target}/{name}: {} bytes", bytes.len());
    }
    Ok(())
}

fn install_crash_hook(crashes: PathBuf) {
    let default = std::panic::take_hook();
    std::panic::set_hook(Box::new(move |info| {
        CURRENT.with(|c| {
            let (target, input) = &*c.borrow();
            let path = crashes.join(format!("{target}-{:08x}", crc32fast::hash(input)));
            let saved =
                std::fs::create_dir_all(&crashes).and_then(|_| std::fs::write(&path, input));
            match saved {
                Ok(()) => eprintln!(
                    "farl-fuzz: {target} crashed; input saved to {}",
                    path.display()
                ),
                Err(e) => eprintln!("farl-fuzz: {target} crashed; saving the input failed: {e}"),
            }
        });
        default(info);
    }));
}

fn run_one(t: Target, input: &[u8]) {
    CURRENT.with(|c| {
        let mut c = c.borrow_mut();
        c.0 = t.name;
        c.1.clear();
        c.1.extend_from_slice(input);
    });
    (t.run)(input);
}

fn fuzz(t: Target, dir: &Path, budget: Duration, seed: u64) -> anyhow::Result<()> {
    let corpus = read_corpus(dir)?;
    let t0 = Instant::now();
    for input in &corpus {
        run_one(t, input);
    }
    let mut rng =
        farl_core::rng::rng_from_seed(seed ^ u64::from(crc32fast::hash(t.name.as_bytes())));
    let mut buf = Vec::new();
    let mut execs = 0u64;
    let start = Instant::now();
    while start.elapsed() < budget {
        // Check the clock every few inputs only: some targets run in microseconds.
        for _ in 0..16 {
            let a = &corpus[rand::Rng::gen_range(&mut rng, 0..corpus.len())];
            let b = &corpus[rand::Rng::gen_range(&mut rng, 0..corpus.len())];
            mutate(&mut rng, a, b, &mut buf);
            run_one(t, &buf);
            execs += 1;
        }
    }
    let secs = t0.elapsed().as_secs_f64();
    println!(
        "{}: {} corpus inputs replayed, {execs} mutated inputs in {secs:.1} s ({:.0}/s), no crash",
        t.name,
        corpus.len(),
        execs as f64 / start.elapsed().as_secs_f64().max(1e-9)
    );
    Ok(())
}

fn read_corpus(dir: &Path) -> anyhow::Result<Vec<Vec<u8>>> {
    let entries = std::fs::read_dir(dir).with_context(|| {
        format!(
            "reading the corpus {} (run `farl-fuzz seed`)",
            dir.display()
        )
    })?;
    let mut paths: Vec<PathBuf> = entries
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.is_file())
        .collect();
    paths.sort();
    if paths.is_empty() {
        bail!(
            "the corpus {} is empty (run `farl-fuzz seed`)",
            dir.display()
        );
    }
    paths
        .iter()
        .map(|p| std::fs::read(p).with_context(|| format!("reading {}", p.display())))
        .collect()
}
