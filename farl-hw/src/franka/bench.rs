//! The 1 kHz loop benchmark: the `franka` adapter against an in-process mock on loopback, with a
//! 5 Hz policy writing step changes of the target. Reports the loop's per-cycle compute time
//! (state received → command sent) and its timing jitter (spread of the interval between cycle
//! starts, which includes the mock's own scheduling).

use std::time::Duration;

use farl_core::{CartesianVelocityConfig, MotionHandle, Robot, RobotError, Twist};

use super::{Franka, FrankaConfig};
use crate::mock::{Faults, MockConfig, MockFranka, MockMode};

/// What the benchmark measured.
#[derive(Clone, Debug)]
pub struct LoopReport {
    /// Clock mode of the mock.
    pub mode: MockMode,
    /// Cycles measured.
    pub cycles: usize,
    /// Median per-cycle compute time, µs.
    pub compute_median_us: f64,
    /// 99.9th percentile per-cycle compute time, µs.
    pub compute_p999_us: f64,
    /// Worst per-cycle compute time, µs.
    pub compute_max_us: f64,
    /// Mean interval between cycle starts, µs (1000 when keeping up with a free-running robot).
    pub period_mean_us: f64,
    /// Standard deviation of that interval, µs.
    pub period_std_us: f64,
    /// 99.9th percentile of |interval − mean|, µs.
    pub jitter_p999_us: f64,
    /// Worst |interval − mean|, µs.
    pub jitter_max_us: f64,
    /// Commands the mock applied.
    pub commands_applied: u64,
    /// Cycles the mock saw without a valid command.
    pub lost_commands: u64,
    /// How the motion ended: `ok`, or the error (on a loaded, non-real-time machine a stall of
    /// 20 ms ends it with the communication reflex, exactly as a real Panda would).
    pub outcome: String,
}

impl std::fmt::Display for LoopReport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        writeln!(f, "mock mode           {:?}", self.mode)?;
        writeln!(f, "cycles              {}", self.cycles)?;
        writeln!(
            f,
            "compute per cycle   median {:.2} us   p99.9 {:.2} us   max {:.2} us",
            self.compute_median_us, self.compute_p999_us, self.compute_max_us
        )?;
        writeln!(
            f,
            "cycle period        mean {:.1} us   std {:.1} us   jitter p99.9 {:.1} us   max {:.1} us",
            self.period_mean_us, self.period_std_us, self.jitter_p999_us, self.jitter_max_us
        )?;
        writeln!(
            f,
            "mock                applied {} commands, {} cycles without one",
            self.commands_applied, self.lost_commands
        )?;
        write!(f, "motion ended        {}", self.outcome)
    }
}

fn percentile(sorted: &[f64], p: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let i = ((sorted.len() - 1) as f64 * p).round() as usize;
    sorted[i]
}

/// Runs the loop for `seconds` of robot time against a fresh mock in `mode`, the real-time
/// thread at SCHED_FIFO `realtime_priority` if given.
pub fn run_loop_benchmark(
    seconds: f64,
    mode: MockMode,
    realtime_priority: Option<i32>,
) -> Result<LoopReport, RobotError> {
    let mock = MockFranka::start(MockConfig {
        mode,
        faults: Faults::default(),
        ..MockConfig::default()
    })
    .map_err(|e| RobotError::Network(format!("starting the mock: {e}")))?;
    let mut robot = Franka::new(FrankaConfig {
        addr: mock.addr().to_string(),
        realtime_priority,
        ..FrankaConfig::default()
    });
    robot.connect()?;
    let mut motion = robot.start_motion(&CartesianVelocityConfig::default())?;
    // 5 Hz square wave in x and y, inside the default workspace box.
    let steps = (seconds * 5.0).ceil() as usize;
    for k in 0..steps {
        let s = if k % 2 == 0 { 0.05 } else { -0.05 };
        if motion.set_target(Twist::linear(s, -s, 0.0)).is_err() || robot.wait_for(0.2).is_err() {
            break;
        }
    }
    motion.stop()?;
    let outcome = match motion.wait() {
        Ok(()) => "ok".to_string(),
        Err(e) => e.to_string(),
    };
    let timing = motion.timing();
    let mut compute: Vec<f64> = timing.compute_ns.iter().map(|&n| n as f64 / 1e3).collect();
    compute.sort_by(f64::total_cmp);
    let period: Vec<f64> = timing.period_ns.iter().map(|&n| n as f64 / 1e3).collect();
    let mean = period.iter().sum::<f64>() / period.len().max(1) as f64;
    let var = period.iter().map(|p| (p - mean).powi(2)).sum::<f64>() / period.len().max(1) as f64;
    let mut dev: Vec<f64> = period.iter().map(|p| (p - mean).abs()).collect();
    dev.sort_by(f64::total_cmp);
    std::thread::sleep(Duration::from_millis(5));
    let stats = mock.stats();
    Ok(LoopReport {
        mode,
        cycles: compute.len(),
        compute_median_us: percentile(&compute, 0.5),
        compute_p999_us: percentile(&compute, 0.999),
        compute_max_us: compute.last().copied().unwrap_or(f64::NAN),
        period_mean_us: mean,
        period_std_us: var.sqrt(),
        jitter_p999_us: percentile(&dev, 0.999),
        jitter_max_us: dev.last().copied().unwrap_or(f64::NAN),
        commands_applied: stats.commands_applied,
        lost_commands: stats.lost_commands,
        outcome,
    })
}
