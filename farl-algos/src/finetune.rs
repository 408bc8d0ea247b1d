//! Builds an experiment from registry names and runs online fine-tuning: `n_envs` copies of the
//! task env in a [`VecEnv`], the method's learner, and its shield (critic + recovery) when it has
//! one, all loading the pre-trained artifacts. This is what `farl finetune` and the benchmark call.

use std::path::Path;

use farl_core::registry::{build_critic, build_env, build_learner, build_recovery};
use farl_core::rng::derive_seed;
use farl_core::{BuildContext, Env, ExperimentConfig, Learner, Result, VecEnv};

use crate::artifacts::Manifest;
use crate::runner::{run_online, RunOptions, RunReport};
use crate::shield::Shield;

/// Episodes averaged for the initial and final returns of a run's summary.
pub const SUMMARY_WINDOW: usize = 20;

/// Everything a method needs, built and loaded.
pub struct Experiment {
    /// The vectorised task env.
    pub venv: VecEnv,
    /// The online learner.
    pub learner: Box<dyn Learner>,
    /// The shield, for shielded methods.
    pub shield: Option<Shield>,
    /// The pre-trained artifacts' manifest.
    pub manifest: Manifest,
}

/// Builds the env, learner and shield named by `cfg` with artifacts from `pretrained`.
pub fn build_experiment(
    cfg: &ExperimentConfig,
    pretrained: &Path,
    n_envs: usize,
) -> Result<Experiment> {
    cfg.validate(&format!("method `{}`", cfg.method))?;
    let manifest = Manifest::load(pretrained)?;
    let env_ctx = BuildContext::with_seed(derive_seed(cfg.seed, 1));
    let envs: Vec<Box<dyn Env>> = (0..n_envs.max(1))
        .map(|_| build_env(&cfg.task, &cfg.env, &env_ctx))
        .collect::<Result<_>>()?;
    // Physics steps of the envs spread over the cores; PPO's update uses a second core too.
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    let venv = VecEnv::new(envs, derive_seed(cfg.seed, 2))?.with_step_threads(cores);
    let spec = venv.spec().clone();
    manifest.check_dims(spec.obs_dim, spec.act_dim, &cfg.method)?;
    let ctx = |stream: u64| BuildContext {
        seed: derive_seed(cfg.seed, stream),
        env_spec: Some(spec.clone()),
        artifacts: Some(pretrained.to_path_buf()),
    };
    let learner = build_learner(&cfg.learner.name, &cfg.learner.config, &ctx(3))?;
    let shield = match (&cfg.critic, &cfg.recovery) {
        (Some(c), Some(r)) => Some(
            Shield::new(
                build_critic(&c.name, &c.config, &ctx(4))?,
                build_recovery(&r.name, &r.config, &ctx(5))?,
            )
            .with_hold_steps(cfg.shield.hold_steps)
            .with_release_fraction(cfg.shield.release_fraction),
        ),
        _ => None,
    };
    Ok(Experiment {
        venv,
        learner,
        shield,
        manifest,
    })
}

/// Runs `steps` env steps of online fine-tuning and, when `out` is given, writes the run's
/// metrics and the config there.
pub fn finetune(
    cfg: &ExperimentConfig,
    pretrained: &Path,
    steps: usize,
    n_envs: usize,
    out: Option<&Path>,
    on_progress: impl FnMut(usize, &RunReport),
) -> Result<RunReport> {
    let mut ex = build_experiment(cfg, pretrained, n_envs)?;
    let opts = RunOptions {
        steps,
        seed: derive_seed(cfg.seed, 6),
        expert_return: ex.manifest.expert_return,
    };
    let report = run_online(
        &mut ex.venv,
        ex.learner.as_mut(),
        ex.shield.as_mut(),
        &opts,
        on_progress,
    )?;
    if let Some(dir) = out {
        report.write(
            dir,
            SUMMARY_WINDOW,
            &[
                ("task", cfg.task.clone()),
                ("method", cfg.method.clone()),
                ("seed", cfg.seed.to_string()),
            ],
        )?;
        farl_core::io::write_atomic(dir.join("config.toml"), cfg.to_toml_string().as_bytes())?;
        ex.learner.save(&dir.join("policy"))?;
    }
    Ok(report)
}
