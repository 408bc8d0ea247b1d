//! `farl collect --teleop DEVICE [--config robot.toml]`: demonstrations recorded by
//! teleoperation through an env (the `robot` env of the config on an arm, or a simulated task),
//! with the terminal showing what is being recorded.

use std::io::{IsTerminal, Write};
use std::path::Path;
use std::time::Instant;

use anyhow::Context;
use farl_core::registry::PluginConfig;
use farl_core::{Dataset, DemoKind, EnvFactory};
use farl_hw::env::plugin::build_operator;
use farl_hw::teleop::{self, RecordConfig, RecordStatus};

use super::collect::CollectArgs;

/// Teleoperated episodes kept by default.
const DEFAULT_EPISODES: usize = 20;

/// The `task` and `[env]` of an experiment config (its other sections are for fine-tuning).
fn env_of_config(path: &Path) -> anyhow::Result<(String, PluginConfig)> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    let table: toml::Table =
        toml::from_str(&text).with_context(|| format!("parsing {}", path.display()))?;
    let task = match table.get("task") {
        Some(toml::Value::String(t)) => t.clone(),
        _ => anyhow::bail!("{}: needs a `task = \"...\"` line", path.display()),
    };
    let env = match table.get("env") {
        None => PluginConfig::new(),
        Some(toml::Value::Table(t)) => t.clone(),
        Some(other) => anyhow::bail!(
            "{}: `env` must be a section, found {}",
            path.display(),
            other.type_str()
        ),
    };
    Ok((task, env))
}

/// A device whose session also ends, saving what was kept, on Ctrl-C or `kill` (the keyboard
/// reads Ctrl-C as a key itself).
struct Interruptible(Box<dyn teleop::Teleop>);

impl teleop::Teleop for Interruptible {
    fn name(&self) -> &str {
        self.0.name()
    }

    fn begin_episode(&mut self, episode: usize, seed: u64) -> farl_core::Result<()> {
        self.0.begin_episode(episode, seed)
    }

    fn poll(&mut self, obs: &[f32], now: f64) -> farl_core::Result<teleop::TeleopInput> {
        let mut input = self.0.poll(obs, now)?;
        if super::interrupt::requested() {
            input.mark = Some(teleop::Mark::Quit);
        }
        Ok(input)
    }
}

/// Records `kind` demos with `device` as `args` say (see the module docs).
pub fn record(args: &CollectArgs, device: &str, kind: DemoKind) -> anyhow::Result<Dataset> {
    teleop::check_device(device)?;
    let (task, section) = match &args.config {
        Some(path) => env_of_config(path)?,
        None => (args.task.clone().unwrap_or_default(), PluginConfig::new()),
    };
    if let (Some(flag), Some(_)) = (&args.task, &args.config) {
        anyhow::ensure!(
            *flag == task,
            "--task {flag} disagrees with the config's task `{task}`"
        );
    }
    let operator_name = section
        .get("operator")
        .and_then(toml::Value::as_str)
        .unwrap_or("auto")
        .to_string();
    let scene_control = section.get("scene_control").and_then(toml::Value::as_str);
    let mut operator = build_operator(&operator_name, scene_control)?;
    let factory = farl_core::config::env_plugin(&task, &section)?;
    let mut env = factory.make(args.seed)?;
    let scored = env.spec().name.clone();
    super::interrupt::install();
    let mut device_handle = Interruptible(teleop::build_teleop(device, &scored, kind)?);
    let mut cfg = RecordConfig::new(kind, args.episodes.unwrap_or(DEFAULT_EPISODES), args.seed);
    if device != "scripted" {
        // A person drives at the task's rate, also in a simulated task.
        cfg.pace = Some(1.0 / env.spec().control_hz as f64);
    }
    eprintln!(
        "recording {} {} episodes of `{scored}` through env `{}` with the {device}{}",
        cfg.episodes,
        kind.as_str(),
        factory.name(),
        if device == "keyboard" {
            " (wasd/arrows move, r/f up/down, Enter success, x failure, Backspace discard, h reset, Space record, q quit)"
        } else {
            ""
        }
    );
    let start = Instant::now();
    let live = std::io::stderr().is_terminal();
    let (mut data, report) = teleop::record_demos(
        env.as_mut(),
        &mut device_handle,
        operator.as_mut(),
        &cfg,
        farl_envs::version::version_for(&scored),
        &mut || start.elapsed().as_secs_f64(),
        &mut |s| show(s, live),
    )?;
    drop(device_handle);
    data.set_recording("teleop", device);
    data.set_recording("env", factory.name());
    for key in ["estimator", "operator"] {
        if let Some(v) = section.get(key).and_then(toml::Value::as_str) {
            data.set_recording(key, v);
        }
    }
    if let Some(robot) = section.get("robot").and_then(toml::Value::as_table) {
        for (key, value) in robot {
            data.set_recording(format!("robot.{key}"), value.to_string().trim_matches('"'));
        }
    }
    let labels: Vec<String> = report
        .labels
        .iter()
        .map(|(id, label)| format!("{id}:{label}"))
        .collect();
    data.set_recording("labels", labels.join(","));
    eprintln!(
        "kept {} episodes ({} failures), dropped {}, {} scene resets{}",
        report.kept,
        report.failures,
        report.dropped,
        report.interventions,
        if report.quit {
            "; the operator quit"
        } else {
            ""
        }
    );
    anyhow::ensure!(report.kept > 0, "no episode was kept: nothing to write");
    Ok(data)
}

/// The status line (rewritten in place on a terminal) and a line per finished episode. On a
/// terminal lines end in `\r\n`: the keyboard device holds it in raw mode.
fn show(s: &RecordStatus<'_>, live: bool) {
    let mut err = std::io::stderr();
    if let Some(ended) = s.ended {
        // On a terminal the line replaces the status line; in a log it is a plain line.
        let (clear, end) = if live {
            ("\r\x1b[2K", "\r\n")
        } else {
            ("", "\n")
        };
        let _ = write!(
            err,
            "{clear}episode {}/{}: {ended} after {} steps, {} recorded{end}",
            s.episode, s.episodes, s.step, s.recorded
        );
        return;
    }
    if !live {
        return;
    }
    let v: Vec<String> = s.action.iter().map(|a| format!("{a:+.2}")).collect();
    let _ = write!(
        err,
        "\r\x1b[2Kepisode {}/{}  step {:4}  {}  action [{}]{}",
        s.episode,
        s.episodes,
        s.step,
        if s.recording {
            format!("recording ({} steps)", s.recorded)
        } else {
            "not recording (Space starts)".into()
        },
        v.join(" "),
        if s.stale {
            "  no input: holding still"
        } else {
            ""
        }
    );
    let _ = err.flush();
}
