//! The offline phase of FARL (paper §Offline pre-training) from a folder of demonstrations, as
//! stages over plugins, each trained through its trait:
//! 1. **demos**: the folder's task and recovery demos, checked against the task;
//! 2. **task policy**: the offline learner the config names (`uni-o4`) on the task demos;
//! 3. **failure data**: the folder's failure demos, or ones collected with the *pre-trained*
//!    policy plus noise, split into training and held-out episodes;
//! 4. **components**: every critic and recovery the config lists (and what they require),
//!    each fitted, saved and recorded in the manifest;
//! 5. **calibration**: each critic's ε_safe at the target false-positive rate on the held-out
//!    steps, and its ROC-AUC for "a failure within H steps" there and on fresh failure data;
//! 6. **manifest**: marked complete, with the summary beside it.
//!
//! Resumable: a component recorded in the folder's manifest is rebuilt from it, not retrained,
//! and collected data is reused, so a killed run redoes only the stage it was in.

mod components;
mod config;
mod data;
mod summary;

pub use crate::task_policy::RealInteraction;
pub use components::{plan, Plan, Planned};
pub use config::PretrainConfig;
pub use data::{load_data_dir, split_episodes, Demos};
pub use summary::{CriticReport, PretrainSummary, PRETRAIN_SUMMARY};

use std::path::Path;
use std::time::Instant;

use farl_core::registry::{PluginConfig, PluginKind};
use farl_core::rng::Stream;
use farl_core::{
    ActMode, Dataset, EnvFactory, EnvSpec, Error, FitContext, Metrics, OfflineData, Policy,
    RegistryEnvs, Result, SafetyCritic,
};
use farl_envs::demos::{collect_failure_demos, DemoConfig};
use farl_envs::reference::{expert_reference_return, mean_normalized_return, normalized_return};
use farl_envs::rollout::{evaluate, evaluate_episodes, RolloutStats};
use farl_envs::Task;

use crate::artifacts::{save_json, ComponentRecord, Manifest};
use crate::critic_eval::{calibrate, judge};
use components::Built;

/// File name of the failure data `pretrain` collects for training and calibration.
pub const FAILURE_DATA: &str = "failure.mcap";

/// File name of the failure data `pretrain` collects only to judge the critics.
pub const CRITIC_EVAL_FAILURES: &str = "critic_eval_failures.mcap";

/// One pre-training in progress: its settings, its folder and manifest, the clock per stage.
struct Run<'a> {
    task: Task,
    cfg: &'a PretrainConfig,
    seed: u64,
    out: &'a Path,
    env: RegistryEnvs,
    spec: EnvSpec,
    manifest: Manifest,
    seconds: Metrics,
    log: &'a mut dyn FnMut(&str),
}

/// Runs the offline phase for `task_name` on the datasets in `data_dir`, writing artifacts to
/// `out`; `seed` is the parent of every stage's seed stream.
pub fn pretrain(
    task_name: &str,
    data_dir: &Path,
    out: &Path,
    cfg: &PretrainConfig,
    seed: u64,
    log: &mut dyn FnMut(&str),
) -> Result<PretrainSummary> {
    let t0 = Instant::now();
    cfg.validate()?;
    let task = Task::from_name(task_name)?;
    let env = RegistryEnvs::new(task_name, PluginConfig::new());
    let spec = env.make(seed)?.spec().clone();
    let plan = plan(cfg, &spec, log)?;
    let demos = load_demos(data_dir, task, log)?;
    let calibrates = plan.components.iter().any(|p| p.kind == PluginKind::Critic);
    if calibrates && !demos.failure.is_empty() {
        data::check_heldout_split(&demos.failure, cfg.heldout_fraction, data_dir)?;
    }
    std::fs::create_dir_all(out).map_err(|e| Error::io(out, e))?;
    let manifest = start_manifest(out, task, &spec, &demos)?;
    let mut run = Run {
        task,
        cfg,
        seed,
        out,
        env,
        spec,
        manifest,
        seconds: Metrics::new(),
        log,
    };
    let learner = run.task_policy_stage(&plan.task_policy, &demos)?;
    let policy = learner.policy().ok_or_else(|| Error::Unsupported {
        component: format!("offline learner `{}`", plan.task_policy.name),
        operation: "handing over a task policy after `fit`".into(),
    })?;
    let eval = run.evaluate_task_policy(policy)?;
    let (failure, collected_here) = run.failure_stage(&demos, policy)?;
    let data = offline_data(&demos, &failure, cfg.heldout_fraction)?;
    let built = run.components_stage(&plan.components, &data, policy)?;
    let critics = run.calibration_stage(built, &data, policy)?;
    run.manifest.complete = true;
    run.manifest.save(out)?;
    run.seconds.insert("total", t0.elapsed().as_secs_f64());
    let summary = run.summary(&demos, eval, &failure, collected_here, critics);
    save_json(&summary, &out.join(PRETRAIN_SUMMARY))?;
    Ok(summary)
}

/// Stage 1: the folder's demos for `task`, split by kind.
fn load_demos(data_dir: &Path, task: Task, log: &mut dyn FnMut(&str)) -> Result<Demos> {
    let all = load_data_dir(data_dir, task.name())?;
    let demos = Demos::split(&all, data_dir)?;
    log(&format!(
        "data: {} task transitions, {} recovery transitions ({} of {} recovery episodes avoided the failure and are cloned); task demos normalised return {:.1}",
        demos.task.len(),
        demos.recovery.len(),
        demos.recovery.episodes().len(),
        demos.recovery_episodes,
        mean_normalized_return(task, &demos.task)
    ));
    Ok(demos)
}

/// The folder's manifest when a killed run left one for the same task and data, else a new one.
fn start_manifest(out: &Path, task: Task, spec: &EnvSpec, demos: &Demos) -> Result<Manifest> {
    let fresh = Manifest::new(
        task.name(),
        spec.obs_dim,
        spec.act_dim,
        demos.normalizer.clone(),
        Some(expert_reference_return(task) as f32),
    );
    if !out.join(crate::artifacts::MANIFEST).exists() {
        return Ok(fresh);
    }
    let mut old = Manifest::load(out)?;
    old.check_task(task.name(), out)?;
    if old.normalizer != fresh.normalizer {
        return Err(Error::Config {
            context: out.display().to_string(),
            message: "holds a pre-training of other demos; pre-train into a new folder".into(),
        });
    }
    old.complete = false;
    Ok(old)
}

/// Task demos and the failure data split for training and calibration.
fn offline_data(demos: &Demos, failure: &Dataset, heldout_fraction: f32) -> Result<OfflineData> {
    let (failure_train, failure_heldout) = split_episodes(failure, heldout_fraction)?;
    let mut critic_training = demos.task.clone();
    critic_training.extend_from(&failure_train)?;
    Ok(OfflineData {
        task: demos.task.clone(),
        recovery: demos.recovery.clone(),
        failure_train,
        failure_heldout,
        critic_training,
        normalizer: demos.normalizer.clone(),
    })
}

impl Run<'_> {
    /// What a component's `fit` is given at this point of the run.
    fn fit_context<'c>(
        &'c mut self,
        data: &'c OfflineData,
        task_policy: Option<&'c dyn Policy>,
    ) -> FitContext<'c> {
        FitContext {
            spec: &self.spec,
            data,
            task_policy,
            seed: self.seed,
            artifacts: self.out,
            env: &self.env,
            log: self.log,
        }
    }

    /// Records a trained component and saves the manifest, so a killed run keeps it.
    fn record(&mut self, kind: PluginKind, record: ComponentRecord) -> Result<()> {
        self.manifest.set_record(kind, record);
        self.manifest.save(self.out)
    }

    /// Stage 2: the task policy's offline learner, trained or rebuilt from the folder.
    fn task_policy_stage(
        &mut self,
        p: &Planned,
        demos: &Demos,
    ) -> Result<Box<dyn farl_core::OfflineLearner>> {
        let t = Instant::now();
        let resumed = components::finished(&self.manifest, p, self.out)?.is_some();
        let data = OfflineData {
            task: demos.task.clone(),
            recovery: demos.recovery.clone(),
            failure_train: Dataset::new(demos.task.task(), self.spec.obs_dim, self.spec.act_dim),
            failure_heldout: Dataset::new(demos.task.task(), self.spec.obs_dim, self.spec.act_dim),
            critic_training: demos.task.clone(),
            normalizer: demos.normalizer.clone(),
        };
        let mut ctx = self.fit_context(&data, None);
        let (learner, record) = components::train_or_load_task_policy(p, resumed, &mut ctx)?;
        if let Some(r) = record {
            self.record(PluginKind::Offline, r)?;
        }
        self.seconds
            .insert("task_policy", t.elapsed().as_secs_f64());
        Ok(learner)
    }

    /// The pre-trained task policy in the task env: its mean actions, and its sampled actions
    /// on the same episodes (what online fine-tuning starts from).
    fn evaluate_task_policy(&mut self, policy: &dyn Policy) -> Result<PolicyEvals> {
        let t = Instant::now();
        let mut env = self.env.make(self.seed)?;
        let episodes = self.cfg.eval_episodes;
        let seed = Stream::PolicyEval.of(self.seed);
        let mean = evaluate(env.as_mut(), policy, 0.0, episodes, seed)?;
        let sampled = evaluate_episodes(env.as_mut(), policy, ActMode::Sample, episodes, seed)?;
        let sampled = RolloutStats::of(&sampled);
        let norm = |s: &RolloutStats| normalized_return(self.task, s.mean_return);
        (self.log)(&format!(
            "  pre-trained task policy: normalised return {:.1} (sampled actions {:.1}), success {:.2}, failure episodes {}/{episodes} (sampled {})",
            norm(&mean),
            norm(&sampled),
            mean.success_rate,
            mean.failure_episodes,
            sampled.failure_episodes,
        ));
        self.seconds
            .insert("task_policy_eval", t.elapsed().as_secs_f64());
        Ok(PolicyEvals { mean, sampled })
    }

    /// Failure demos from `policy` plus noise, seeded by `stream`, kept in `file` of the folder
    /// (a resumed run reads them back).
    fn collect_failures(
        &mut self,
        policy: &dyn Policy,
        transitions: usize,
        stream: Stream,
        file: &str,
    ) -> Result<Dataset> {
        let path = self.out.join(file);
        if path.exists() {
            (self.log)(&format!("  reusing {file} in the output folder"));
            let d = Dataset::load_mcap(&path)?;
            farl_envs::check_version(
                self.task.name(),
                d.benchmark_version(),
                &path,
                "pre-train into a new folder",
            )?;
            return Ok(d);
        }
        let demo_cfg = DemoConfig {
            failure_noise: self.cfg.failure_noise,
            ..DemoConfig::for_task(self.task)
        };
        let d = collect_failure_demos(
            self.task,
            policy,
            transitions,
            stream.of(self.seed),
            &demo_cfg,
        )?;
        d.save_mcap(&path)?;
        Ok(d)
    }

    /// Stage 3: the folder's failure demos, or ones collected with the pre-trained policy.
    fn failure_stage(&mut self, demos: &Demos, policy: &dyn Policy) -> Result<(Dataset, bool)> {
        let t = Instant::now();
        let collected = demos.failure.is_empty();
        let failure = if collected {
            (self.log)(&format!(
                "failure demos: pre-trained policy + noise {}, {} transitions",
                self.cfg.failure_noise, self.cfg.failure_transitions
            ));
            let n = self.cfg.failure_transitions;
            self.collect_failures(policy, n, Stream::FailureData, FAILURE_DATA)?
        } else {
            demos.failure.clone()
        };
        self.seconds
            .insert("failure_demos", t.elapsed().as_secs_f64());
        Ok((failure, collected))
    }

    /// Stage 4: every planned critic and recovery, trained (or rebuilt) in plan order.
    fn components_stage(
        &mut self,
        planned: &[Planned],
        data: &OfflineData,
        policy: &dyn Policy,
    ) -> Result<Vec<(Planned, Built)>> {
        let mut built = Vec::with_capacity(planned.len());
        for p in planned {
            let t = Instant::now();
            let resumed = components::finished(&self.manifest, p, self.out)?.is_some();
            let mut ctx = self.fit_context(data, Some(policy));
            let (component, record) = components::train_or_load(p, resumed, &mut ctx)?;
            if let Some(r) = record {
                self.record(p.kind, r)?;
            }
            self.seconds
                .insert(format!("{}/{}", p.kind, p.name), t.elapsed().as_secs_f64());
            built.push((p.clone(), component));
        }
        Ok(built)
    }

    /// Stage 5: each critic's ε_safe and judgement, its threshold recorded in the manifest.
    fn calibration_stage(
        &mut self,
        built: Vec<(Planned, Built)>,
        data: &OfflineData,
        policy: &dyn Policy,
    ) -> Result<Vec<CriticReport>> {
        let t = Instant::now();
        let mut fresh: Option<Dataset> = None;
        if self.cfg.critic_eval_transitions > 0
            && built.iter().any(|(p, _)| p.kind == PluginKind::Critic)
        {
            let n = self.cfg.critic_eval_transitions;
            fresh = Some(self.collect_failures(
                policy,
                n,
                Stream::FreshFailureData,
                CRITIC_EVAL_FAILURES,
            )?);
        }
        let mut reports = Vec::new();
        for (p, component) in built {
            let Built::Critic(mut critic) = component else {
                continue;
            };
            let report =
                self.judge_critic(&p.name, critic.as_mut(), data, fresh.as_ref(), policy)?;
            let mut record = self.manifest.record(PluginKind::Critic, &p.name)?.clone();
            record.threshold = Some(report.calibration.threshold);
            self.record(PluginKind::Critic, record)?;
            reports.push(report);
        }
        self.seconds
            .insert("calibration", t.elapsed().as_secs_f64());
        Ok(reports)
    }

    /// Calibrates and judges one critic on the held-out failure episodes, and on `fresh` data.
    fn judge_critic(
        &mut self,
        name: &str,
        critic: &mut dyn SafetyCritic,
        data: &OfflineData,
        fresh: Option<&Dataset>,
        policy: &dyn Policy,
    ) -> Result<CriticReport> {
        let horizon = critic.horizon().unwrap_or(self.cfg.label_horizon);
        let held = judge(
            critic,
            &data.failure_heldout,
            policy,
            horizon,
            Stream::HeldoutBootstrap.of(self.seed),
        )?;
        let calibration =
            calibrate(&held.scores, &held.labels, self.cfg.max_fpr).map_err(|e| Error::Config {
                context: format!("critic `{name}`"),
                message: e.to_string(),
            })?;
        let heldout = held.summary();
        (self.log)(&format!(
            "  critic `{name}` on held-out failure data: ROC-AUC {} over {} steps of {} episodes ({} steps precede one of {} failures within {horizon} steps); ε_safe {:.4} (TPR {:.2}, FPR {:.3})",
            fmt_auc(heldout.roc_auc, heldout.roc_auc_ci95),
            heldout.steps,
            data.failure_heldout.episodes().len(),
            heldout.positives,
            heldout.failures,
            calibration.threshold,
            calibration.tpr,
            calibration.fpr
        ));
        let fresh = match fresh {
            Some(d) => {
                let j = judge(
                    critic,
                    d,
                    policy,
                    horizon,
                    Stream::FreshBootstrap.of(self.seed),
                )?
                .summary();
                (self.log)(&format!(
                    "  critic `{name}` on {} fresh failure transitions ({} failures, collected only to judge it): ROC-AUC {}",
                    d.len(),
                    j.failures,
                    fmt_auc(j.roc_auc, j.roc_auc_ci95)
                ));
                Some(j)
            }
            None => None,
        };
        Ok(CriticReport {
            name: name.to_string(),
            calibration,
            label_horizon: horizon,
            heldout,
            fresh,
        })
    }

    /// Stage 6's summary of the run.
    fn summary(
        &self,
        demos: &Demos,
        eval: PolicyEvals,
        failure: &Dataset,
        collected_here: bool,
        critics: Vec<CriticReport>,
    ) -> PretrainSummary {
        let mut metrics = Metrics::new();
        let mut interaction = RealInteraction::default();
        let m = &self.manifest;
        let groups = [
            ("task_policy", m.task_policy.as_slice()),
            ("critic", &m.critics),
            ("recovery", &m.recoveries),
        ];
        for (prefix, records) in groups {
            for r in records {
                let prefix = if prefix == "task_policy" {
                    prefix.to_string()
                } else {
                    format!("{prefix}/{}", r.name)
                };
                metrics.extend_prefixed(&prefix, &r.metrics);
                interaction.add_metrics(&r.metrics);
            }
        }
        PretrainSummary {
            task: self.task.name().to_string(),
            task_demo_episodes: demos.task.episodes().len(),
            task_demo_normalized_return: mean_normalized_return(self.task, &demos.task),
            policy_normalized_return: normalized_return(self.task, eval.mean.mean_return),
            policy_success_rate: eval.mean.success_rate,
            policy_failure_episodes: eval.mean.failure_episodes,
            policy_sampled_normalized_return: normalized_return(
                self.task,
                eval.sampled.mean_return,
            ),
            policy_sampled_failure_episodes: eval.sampled.failure_episodes,
            eval_episodes: eval.mean.episodes,
            handover_interaction: interaction,
            recovery_transitions: demos.recovery.len(),
            failure_transitions: failure.len(),
            failure_collected_here: collected_here,
            critics,
            seconds: self.seconds.clone(),
            metrics,
        }
    }
}

/// The pre-trained task policy's evaluations, mean and sampled actions on the same episodes.
struct PolicyEvals {
    mean: RolloutStats,
    sampled: RolloutStats,
}

/// `0.912 (95% CI 0.890–0.931)`, or `n/a` when one class is empty.
pub fn fmt_auc(auc: Option<f64>, ci: Option<[f64; 2]>) -> String {
    match auc {
        None => "n/a".into(),
        Some(a) => format!(
            "{a:.3}{}",
            ci.map_or(String::new(), |[lo, hi]| format!(
                " (95% CI {lo:.3}–{hi:.3})"
            ))
        ),
    }
}
