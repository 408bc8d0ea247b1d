//! Online fine-tuning, the one entry point `farl finetune` and `farl bench` share: builds an
//! experiment from registry names (envs from an [`EnvFactory`], the method's learner, and its
//! shield of critic + recovery when it has one, all loading the pre-trained artifacts), evaluates
//! the policy, fine-tunes it online, evaluates it again, and writes the run's files.
//!
//! Every seed comes from the run seed `ExperimentConfig::run_seed` through named streams
//! ([`Stream`]), so the same config gives the same run from the CLI and from the bench.

use std::path::Path;

use farl_core::registry::{build_critic, build_learner, build_recovery, PluginKind};
use farl_core::rng::Stream;
use farl_core::{
    make_envs, BuildContext, EnvFactory, EnvSpec, Error, ExperimentConfig, Learner, PluginRef,
    RecoveryPolicy, Result, SafetyCritic, VecEnv,
};
use farl_envs::rollout::{evaluate, RolloutStats};

use crate::artifacts::Manifest;
use crate::runner::{run_online_with, PeriodicEval, RunOptions, RunReport};
use crate::session::{SessionOptions, SESSION_DIR};
use crate::shield::Shield;

/// Episodes averaged for the initial and final returns of a run's summary.
pub const SUMMARY_WINDOW: usize = 20;

/// Parallel envs when a run does not say (fewer when the env allows fewer side by side).
pub const DEFAULT_ENVS: usize = 16;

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
    /// How many of the env may run side by side (`None`: any).
    pub max_parallel: Option<usize>,
}

/// The pre-training of `pretrained`, checked to be finished and for `cfg`'s task.
fn load_manifest(cfg: &ExperimentConfig, pretrained: &Path) -> Result<Manifest> {
    let manifest = Manifest::load(pretrained)?;
    manifest.check_task(&cfg.task, pretrained)?;
    if !manifest.complete {
        return Err(Error::Config {
            context: pretrained.display().to_string(),
            message: "its pre-training did not finish; run `farl pretrain` again to resume it"
                .into(),
        });
    }
    Ok(manifest)
}

/// Builds the envs (`n_envs` of them from `envs`, `None`: as many as the env allows, up to
/// [`DEFAULT_ENVS`]), learner and shield named by `cfg` with artifacts from `pretrained`.
pub fn build_experiment(
    cfg: &ExperimentConfig,
    pretrained: &Path,
    envs: &dyn EnvFactory,
    n_envs: Option<usize>,
) -> Result<Experiment> {
    cfg.validate(&format!("method `{}`", cfg.method))?;
    let manifest = load_manifest(cfg, pretrained)?;
    let seed = Stream::Experiment.of(cfg.run_seed());
    let built = make_envs(envs, n_envs, DEFAULT_ENVS, Stream::EnvBuild.of(seed))?;
    let max_parallel = built[0].max_parallel();
    // Physics steps of the envs spread over the cores; PPO's update uses a second core too.
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    let venv = VecEnv::new(built, Stream::VecEnv.of(seed))?.with_step_threads(cores);
    let spec = venv.spec().clone();
    if spec.name != cfg.task {
        return Err(Error::Config {
            context: format!("env `{}`", envs.name()),
            message: format!(
                "scores task `{}`, the experiment is for `{}`",
                spec.name, cfg.task
            ),
        });
    }
    manifest.check_dims(spec.obs_dim, spec.act_dim, &cfg.method)?;
    let ctx = |stream: Stream| BuildContext {
        seed: stream.of(seed),
        env_spec: Some(spec.clone()),
        artifacts: Some(pretrained.to_path_buf()),
    };
    let learner = build_learner(
        &cfg.learner.name,
        &cfg.learner.config,
        &ctx(Stream::Learner),
    )?;
    let shield = match (&cfg.critic, &cfg.recovery) {
        (Some(c), Some(r)) => Some(
            Shield::new(
                build_shield_critic(c, &manifest, &ctx(Stream::Critic))?,
                build_shield_recovery(r, &manifest, &ctx(Stream::Recovery))?,
            )
            .with_hold_steps(cfg.shield.hold_steps)
            .with_release_fraction(cfg.shield.release_fraction)
            .with_action_bounds(spec.action_low.clone(), spec.action_high.clone()),
        ),
        _ => None,
    };
    Ok(Experiment {
        venv,
        learner,
        shield,
        manifest,
        max_parallel,
    })
}

/// The critic `section` names, as the pre-training trained it (its recorded config, with the
/// section's keys taking their place) and at its calibrated ε_safe unless the section sets
/// `threshold`.
pub fn build_shield_critic(
    section: &PluginRef,
    manifest: &Manifest,
    ctx: &BuildContext,
) -> Result<Box<dyn SafetyCritic>> {
    let record = manifest.record(PluginKind::Critic, &section.name)?;
    // Checked before the critic is built, so a missing threshold is the error, not a load.
    let threshold = match (section.config.contains_key("threshold"), record.threshold) {
        (true, _) => None,
        (false, Some(eps)) => Some(eps),
        (false, None) => {
            return Err(Error::Config {
                context: format!("critic `{}`", section.name),
                message: "the pre-training recorded no calibrated threshold for it; set `threshold` in its section or pre-train again".into(),
            })
        }
    };
    let mut critic = build_critic(&section.name, &record.merged(&section.config), ctx)?;
    if let Some(eps) = threshold {
        critic.set_threshold(eps);
    }
    Ok(critic)
}

/// The recovery `section` names, as the pre-training trained it (see [`build_shield_critic`]).
pub fn build_shield_recovery(
    section: &PluginRef,
    manifest: &Manifest,
    ctx: &BuildContext,
) -> Result<Box<dyn RecoveryPolicy>> {
    let record = manifest.record(PluginKind::Recovery, &section.name)?;
    build_recovery(&section.name, &record.merged(&section.config), ctx)
}

/// One fine-tuning run: the experiment, where it starts from, its budget.
pub struct FinetuneRequest<'a> {
    /// Task, method, seeds and the components' sections.
    pub cfg: &'a ExperimentConfig,
    /// Folder written by `farl pretrain`.
    pub pretrained: &'a Path,
    /// How to make the envs.
    pub envs: &'a dyn EnvFactory,
    /// Parallel envs (`None`: as many as the env allows, up to [`DEFAULT_ENVS`]).
    pub n_envs: Option<usize>,
    /// Online env steps, summed over the envs.
    pub steps: usize,
    /// Also stop after this many finished episodes (`None`: the step budget alone).
    pub episodes: Option<usize>,
    /// Polled before every step: `true` ends the run early, written as it stands and not
    /// evaluated after (Ctrl-C; `None`: never).
    pub stop: Option<fn() -> bool>,
    /// Mean-action evaluation episodes before and after fine-tuning, each in a fresh env from
    /// `envs` (0: none; `None`: [`DEFAULT_EVAL_EPISODES`], or none for an env that runs one at
    /// a time, such as a robot).
    pub eval_episodes: Option<usize>,
    /// Periodic mean-action evaluations during the run (none by default), each on
    /// [`PeriodicEvalRequest::episodes`] episodes in an env of their own.
    pub periodic_eval: Option<PeriodicEvalRequest>,
    /// Keep the run resumable in `<out>/session` ([`crate::session`]; needs an output folder).
    pub session: SessionMode,
}

/// Whether a run keeps a resumable session in its output folder.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum SessionMode {
    /// No session (the default; `farl bench` resumes whole cells instead).
    #[default]
    Off,
    /// Start one, saved as the run goes; refused where one is saved already.
    Start,
    /// Continue the one saved there.
    Resume,
}

/// How often a run evaluates its policy's mean action while it learns.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PeriodicEvalRequest {
    /// Env steps between evaluations.
    pub every_steps: usize,
    /// Episodes per evaluation (50 resolve about 5 normalised points on FailureBench).
    pub episodes: usize,
}

/// Evaluation episodes before and after a run when it does not say.
pub const DEFAULT_EVAL_EPISODES: usize = 10;

/// What a run produced.
pub struct FinetuneOutcome {
    /// The online run, episode by episode.
    pub report: RunReport,
    /// The evaluation of the policy before fine-tuning (`None` without evaluation episodes).
    pub before: Option<RolloutStats>,
    /// The evaluation after it.
    pub after: Option<RolloutStats>,
    /// The pre-training's manifest.
    pub manifest: Manifest,
}

/// Evaluates `learner`'s mean actions for `episodes` episodes in a fresh env (none: `None`).
fn evaluate_policy(
    envs: &dyn EnvFactory,
    learner: &dyn Learner,
    episodes: usize,
    seed: u64,
) -> Result<Option<RolloutStats>> {
    if episodes == 0 {
        return Ok(None);
    }
    let mut env = envs.make(seed)?;
    Ok(Some(evaluate(
        env.as_mut(),
        learner.policy(),
        0.0,
        episodes,
        seed,
    )?))
}

/// The run's evaluation episodes; refuses a run that cannot go to its end, before any work: no
/// steps, or evaluation episodes on an env that runs one at a time (they need a second copy).
fn eval_episodes(
    req: &FinetuneRequest<'_>,
    spec: &EnvSpec,
    max_parallel: Option<usize>,
) -> Result<usize> {
    if req.steps == 0 {
        return Err(Error::Config {
            context: "finetune".into(),
            message: "steps must be at least 1".into(),
        });
    }
    let one_at_a_time = max_parallel == Some(1);
    match req.eval_episodes {
        None if one_at_a_time => Ok(0),
        None => Ok(DEFAULT_EVAL_EPISODES),
        Some(n) if n > 0 && one_at_a_time => Err(Error::Config {
            context: format!("env `{}`", spec.name),
            message: "runs one at a time, so it cannot be evaluated beside the run; use --eval-episodes 0".into(),
        }),
        Some(n) => Ok(n),
    }
}

/// The run's periodic evaluation, on an env of its own; refused, before any work, on an env
/// that runs one at a time (a robot: there is no second arm to evaluate on).
fn periodic_eval(
    req: &FinetuneRequest<'_>,
    max_parallel: Option<usize>,
    run_seed: u64,
) -> Result<Option<PeriodicEval>> {
    let Some(p) = req.periodic_eval else {
        return Ok(None);
    };
    let c = farl_core::validate::Checker::new("finetune periodic evaluation");
    c.count(
        "every_steps",
        p.every_steps,
        1,
        farl_core::validate::MAX_COUNT,
    )?;
    c.count("episodes", p.episodes, 1, 100_000)?;
    if max_parallel == Some(1) {
        return Err(Error::Config {
            context: "finetune periodic evaluation".into(),
            message: "the env runs one at a time, so it cannot be evaluated beside the run".into(),
        });
    }
    let seed = Stream::Evaluation.of(run_seed);
    Ok(Some(PeriodicEval {
        env: req.envs.make(seed)?,
        every_steps: p.every_steps,
        episodes: p.episodes,
        seed,
    }))
}

/// Runs `req`: evaluation, `req.steps` env steps of online fine-tuning, evaluation; when `out`
/// is given writes the run's metrics, its config and the policy there. `on_progress(env_steps,
/// report)` is called after every learner update.
pub fn finetune(
    req: &FinetuneRequest<'_>,
    out: Option<&Path>,
    on_progress: impl FnMut(usize, &RunReport),
) -> Result<FinetuneOutcome> {
    if let Some(dir) = out {
        std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
    }
    let mut ex = build_experiment(req.cfg, req.pretrained, req.envs, req.n_envs)?;
    let spec = ex.venv.spec().clone();
    let episodes = eval_episodes(req, &spec, ex.max_parallel)?;
    let run_seed = req.cfg.run_seed();
    let before = evaluate_policy(
        req.envs,
        ex.learner.as_ref(),
        episodes,
        Stream::Evaluation.of(run_seed),
    )?;
    let opts = RunOptions {
        steps: req.steps,
        episodes: req.episodes,
        seed: Stream::Online.of(run_seed),
        expert_return: ex.manifest.expert_return,
        stop: req.stop,
        session: session_options(req, out, ex.venv.len())?,
    };
    let mut periodic = periodic_eval(req, ex.max_parallel, run_seed)?;
    let report = run_online_with(
        &mut ex.venv,
        ex.learner.as_mut(),
        ex.shield.as_mut(),
        &opts,
        periodic.as_mut(),
        on_progress,
    )?;
    if let Some(dir) = out {
        write_run(dir, req.cfg, &report, ex.learner.as_ref())?;
    }
    // An interrupted run is over now: no evaluation after it.
    let after = match report.interrupted {
        true => None,
        false => evaluate_policy(
            req.envs,
            ex.learner.as_ref(),
            episodes,
            Stream::Evaluation.of(run_seed),
        )?,
    };
    Ok(FinetuneOutcome {
        report,
        before,
        after,
        manifest: ex.manifest,
    })
}

/// Where and as what `req` keeps its session: `<out>/session`, identified by the experiment's
/// config, the pre-training's manifest and the env count.
fn session_options(
    req: &FinetuneRequest<'_>,
    out: Option<&Path>,
    n_envs: usize,
) -> Result<Option<SessionOptions>> {
    let resume = match req.session {
        SessionMode::Off => return Ok(None),
        SessionMode::Start => false,
        SessionMode::Resume => true,
    };
    let out = out.ok_or_else(|| Error::Config {
        context: "finetune".into(),
        message: "a resumable session needs an output folder".into(),
    })?;
    let manifest = std::fs::read_to_string(req.pretrained.join(crate::artifacts::MANIFEST))
        .map_err(|e| Error::io(req.pretrained.join(crate::artifacts::MANIFEST), e))?;
    let identity = format!(
        "{}\nenvs = {n_envs}\npre-training manifest = {}\n",
        req.cfg.to_toml_string(),
        manifest_digest(&manifest)
    );
    Ok(Some(SessionOptions {
        dir: out.join(SESSION_DIR),
        resume,
        identity,
    }))
}

/// A short fingerprint of a pre-training's manifest (CRC-32 and length).
fn manifest_digest(text: &str) -> String {
    format!(
        "crc32 {:08x}, {} bytes",
        crc32fast::hash(text.as_bytes()),
        text.len()
    )
}

/// Writes `metrics.mcap`, `episodes.csv`, `summary.json`, `config.toml` and `policy/`.
fn write_run(
    dir: &Path,
    cfg: &ExperimentConfig,
    report: &RunReport,
    learner: &dyn Learner,
) -> Result<()> {
    report.write(
        dir,
        SUMMARY_WINDOW,
        &[
            ("task", cfg.task.clone()),
            ("method", cfg.method.clone()),
            ("seed", cfg.seed.to_string()),
            ("data_seed", cfg.data_seed.to_string()),
        ],
    )?;
    farl_core::io::write_atomic(dir.join("config.toml"), cfg.to_toml_string().as_bytes())?;
    learner.save(&dir.join("policy"))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::artifacts::{world_model_member, ComponentRecord};
    use farl_core::{Env, ObsNormalizer};
    use farl_models::checkpoint::Checkpoint;
    use farl_models::{WorldModel, WorldModelConfig};

    #[test]
    fn a_shield_critic_runs_at_its_calibrated_threshold_and_needs_one() {
        let dir = tempfile::tempdir().unwrap();
        WorldModel::new(WorldModelConfig::new(2, 1).latent(16).hidden(32), 3)
            .unwrap()
            .save(dir.path().join(world_model_member(0)))
            .unwrap();
        let spec = crate::toy::Reach::new().spec().clone();
        let mut m = Manifest::new("toy-reach", 2, 1, ObsNormalizer::identity(2), None);
        let mut record = ComponentRecord {
            name: "world-model".into(),
            config: toml::Table::new(),
            threshold: Some(0.07),
            metrics: Default::default(),
        };
        m.set_record(PluginKind::Critic, record.clone());
        let ctx = BuildContext {
            seed: 0,
            env_spec: Some(spec),
            artifacts: Some(dir.path().to_path_buf()),
        };
        let section = |text: &str| PluginRef {
            name: "world-model".into(),
            config: toml::from_str(text).unwrap(),
        };
        m.save(dir.path()).unwrap();
        let critic = build_shield_critic(&section(""), &m, &ctx).unwrap();
        assert_eq!(critic.threshold(), 0.07);
        let critic = build_shield_critic(&section("threshold = 0.2"), &m, &ctx).unwrap();
        assert_eq!(
            critic.threshold(),
            0.2,
            "the experiment's own threshold wins"
        );
        record.threshold = None;
        m.set_record(PluginKind::Critic, record);
        m.save(dir.path()).unwrap();
        let err = build_shield_critic(&section(""), &m, &ctx)
            .err()
            .unwrap()
            .to_string();
        assert!(err.contains("no calibrated threshold"), "{err}");
        let err = build_shield_critic(&section("threshold = nan"), &m, &ctx)
            .err()
            .unwrap()
            .to_string();
        assert!(err.contains("threshold") && err.contains("NaN"), "{err}");
    }
}
