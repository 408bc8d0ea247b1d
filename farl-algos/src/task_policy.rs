//! The `uni-o4` offline learner: FARL's task policy, pre-trained by Uni-O4 ([`crate::uni_o4`]) on
//! the task demos, then handed over. Uni-O4 returns an ensemble; the member handed over is the
//! one with the best mean return over a short evaluation in the task env (off-policy evaluation
//! does not rank the members by their real return), and those episodes are reported as real
//! interaction spent outside fine-tuning. Online learners start from what it saves: the policy
//! ([`TASK_ACTOR`]) and V(s) ([`TASK_VALUE`]).

use std::path::Path;

use farl_core::fit::{INTERACTION_EPISODES, INTERACTION_FAILURE_EPISODES, INTERACTION_STEPS};
use farl_core::rng::Stream;
use farl_core::{BuildContext, Env, Error, FitContext, Metrics, OfflineLearner, Policy, Result};
use farl_envs::rollout::{evaluate, RolloutStats};
use farl_models::checkpoint::Checkpoint;
use farl_models::{GaussianPolicy, ValueNet};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::artifacts::{task_member_actor, Manifest, TASK_ACTOR, TASK_VALUE};
use crate::uni_o4::{self, UniO4Config};

/// Registry name of the Uni-O4 offline learner.
pub const UNI_O4: &str = "uni-o4";

/// Options of the `uni-o4` offline learner.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct UniO4TaskConfig {
    /// The Uni-O4 recipe. By default longer than Uni-O4's own defaults: 4000 BC steps and 5000
    /// improvement steps at 3e-4 with OPE every 250, which 100 noisy demos need.
    pub recipe: UniO4Config,
    /// Episodes of the real evaluation of each member that picks the one to hand over (30;
    /// 0: the best member by OPE, no interaction).
    pub handover_eval_episodes: usize,
    /// The policy does not read the observation's echo of the previous action
    /// (`farl_envs::action_echo_dims`; true): a clone of noisy demos that reads it copies its
    /// last move.
    pub ignore_action_echo: bool,
}

impl Default for UniO4TaskConfig {
    fn default() -> Self {
        Self {
            recipe: UniO4Config {
                bc_steps: 4000,
                improve_steps: 5000,
                improve_lr: 3e-4,
                ope_every: 250,
                ..UniO4Config::default()
            },
            handover_eval_episodes: 30,
            ignore_action_echo: true,
        }
    }
}

/// Real-env episodes spent outside fine-tuning, with their steps and failure episodes.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct RealInteraction {
    /// Episodes run.
    pub episodes: usize,
    /// Env steps taken.
    pub steps: usize,
    /// Episodes with a failure.
    pub failure_episodes: usize,
}

impl RealInteraction {
    /// Adds the episodes of one evaluation.
    pub fn add(&mut self, stats: &RolloutStats) {
        self.episodes += stats.episodes;
        self.steps += (stats.mean_length * stats.episodes as f64).round() as usize;
        self.failure_episodes += stats.failure_episodes;
    }

    /// Adds what a component reported under the `interaction/*` metrics.
    pub fn add_metrics(&mut self, m: &Metrics) {
        let count = |key| m.get(key).unwrap_or(0.0).max(0.0) as usize;
        self.episodes += count(INTERACTION_EPISODES);
        self.steps += count(INTERACTION_STEPS);
        self.failure_episodes += count(INTERACTION_FAILURE_EPISODES);
    }

    /// Writes itself under the `interaction/*` metrics.
    pub fn record(&self, m: &mut Metrics) {
        m.insert(INTERACTION_EPISODES, self.episodes as f64);
        m.insert(INTERACTION_STEPS, self.steps as f64);
        m.insert(INTERACTION_FAILURE_EPISODES, self.failure_episodes as f64);
    }
}

/// What Uni-O4 trained: the handed-over policy, V, and every member.
struct Trained {
    value: ValueNet,
    members: Vec<GaussianPolicy>,
}

/// The Uni-O4 offline learner behind the [`OfflineLearner`] trait.
pub struct UniO4Task {
    cfg: UniO4TaskConfig,
    policy: Option<GaussianPolicy>,
    trained: Option<Trained>,
}

impl OfflineLearner for UniO4Task {
    fn fit(&mut self, ctx: &mut FitContext<'_>) -> Result<Metrics> {
        ctx.log("task policy: Uni-O4 on task demos");
        let mut recipe = self.cfg.recipe.clone();
        if self.cfg.ignore_action_echo {
            if let Ok(task) = farl_envs::Task::from_name(&ctx.spec.name) {
                recipe
                    .policy_ignored_obs
                    .extend(farl_envs::action_echo_dims(task));
            }
        }
        let seed = ctx.seed(Stream::TaskPolicy);
        let log = &mut *ctx.log;
        let out = uni_o4::train(
            &ctx.data.task,
            &ctx.data.normalizer,
            &recipe,
            seed,
            &mut |m| log(&format!("  task: {m}")),
        )?;
        let mut metrics = out.metrics.clone();
        let env_seed = ctx.seed(Stream::HandoverEval);
        let env = ctx.env;
        let scored: Vec<(GaussianPolicy, f32)> = out.members;
        let (chosen, spent) = hand_over_by_eval(
            &mut || env.make(env_seed),
            &scored,
            out.policy,
            self.cfg.handover_eval_episodes,
            ctx.seed(Stream::HandoverEval),
            &mut metrics,
            ctx.log,
        )?;
        spent.record(&mut metrics);
        self.policy = Some(chosen);
        self.trained = Some(Trained {
            value: out.value,
            members: scored.into_iter().map(|(p, _)| p).collect(),
        });
        Ok(metrics)
    }

    fn policy(&self) -> Option<&dyn Policy> {
        self.policy.as_ref().map(|p| p as &dyn Policy)
    }

    fn save(&self, dir: &Path) -> Result<()> {
        let (Some(policy), Some(trained)) = (&self.policy, &self.trained) else {
            return Err(Error::Unsupported {
                component: format!("offline learner `{UNI_O4}`"),
                operation: "saving before `fit`".into(),
            });
        };
        std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
        trained.value.save(dir.join(TASK_VALUE))?;
        for (m, member) in trained.members.iter().enumerate() {
            member.save(dir.join(task_member_actor(m)))?;
        }
        Ok(policy.save(dir.join(TASK_ACTOR))?)
    }
}

/// The member to hand over: `by_ope` without evaluation episodes (or with one member), else the
/// one with the best mean return over `episodes` real episodes (the same seeds for each; the
/// first of equals), with the real interaction that evaluation took. The members play on the
/// cores, each in an env of its own from `make_env`.
fn hand_over_by_eval(
    make_env: &mut dyn FnMut() -> Result<Box<dyn Env>>,
    members: &[(GaussianPolicy, f32)],
    by_ope: GaussianPolicy,
    episodes: usize,
    seed: u64,
    metrics: &mut Metrics,
    log: &mut dyn FnMut(&str),
) -> Result<(GaussianPolicy, RealInteraction)> {
    let mut spent = RealInteraction::default();
    if episodes == 0 || members.len() < 2 {
        return Ok((by_ope, spent));
    }
    let games: Vec<(GaussianPolicy, Box<dyn Env>)> = members
        .iter()
        .map(|(member, _)| Ok((member.clone(), make_env()?)))
        .collect::<Result<_>>()?;
    let played: Vec<Result<RolloutStats>> = games
        .into_par_iter()
        .map(|(member, mut env)| evaluate(env.as_mut(), &member, 0.0, episodes, seed))
        .collect();
    let mut best: Option<(usize, f64)> = None;
    let mut reads = Vec::with_capacity(members.len());
    for (m, stats) in played.into_iter().enumerate() {
        let stats = stats?;
        spent.add(&stats);
        metrics.insert(format!("handover/eval_return_member{m}"), stats.mean_return);
        reads.push(format!("member {m} {:.1}", stats.mean_return));
        if best.is_none_or(|(_, r)| stats.mean_return > r) {
            best = Some((m, stats.mean_return));
        }
    }
    let (m, _) = best.expect("at least two members");
    metrics.insert("handover/member_by_eval", m as f64);
    log(&format!(
        "task policy hand-over: member {m} of {} by a {episodes}-episode real evaluation (mean returns: {}); it took {} real episodes, {} steps, {} with a failure",
        members.len(),
        reads.join(", "),
        spent.episodes,
        spent.steps,
        spent.failure_episodes
    ));
    Ok((members[m].0.clone(), spent))
}

fn build(cfg: UniO4TaskConfig, ctx: &BuildContext) -> Result<Box<dyn OfflineLearner>> {
    cfg.recipe.validate("offline learner `uni-o4` [recipe]")?;
    farl_core::validate::Checker::new("offline learner `uni-o4`").count(
        "handover_eval_episodes",
        cfg.handover_eval_episodes,
        0,
        100_000,
    )?;
    let policy = match &ctx.artifacts {
        Some(dir) => {
            let manifest = Manifest::load(dir)?;
            if let Some(spec) = &ctx.env_spec {
                manifest.check_dims(spec.obs_dim, spec.act_dim, "offline learner `uni-o4`")?;
            }
            Some(GaussianPolicy::load(dir.join(TASK_ACTOR))?)
        }
        None => None,
    };
    Ok(Box::new(UniO4Task {
        cfg,
        policy,
        trained: None,
    }))
}

farl_core::register_offline!(
    UNI_O4,
    "Uni-O4: ensemble BC with a diversity term, OPE-gated PPO improvement, hand-over by a short real evaluation",
    UniO4TaskConfig,
    build
);

#[cfg(test)]
mod tests {
    use super::*;
    use farl_core::rng::derive_seed;
    use farl_envs::{FailureBench, Task, TaskConfig};
    use farl_models::GaussianPolicyConfig;

    #[test]
    fn members_are_handed_over_by_their_real_return() {
        let task = Task::BoundedPush;
        let mut env = FailureBench::new(task, TaskConfig::default());
        let spec = env.spec().clone();
        let member = |seed| {
            GaussianPolicy::new(
                GaussianPolicyConfig::new(spec.obs_dim, spec.act_dim).hidden(&[16]),
                seed,
            )
        };
        let seed = derive_seed(7, 11);
        let returns: Vec<f64> = (1..=3)
            .map(|s| {
                evaluate(&mut env, &member(s), 0.0, 2, seed)
                    .unwrap()
                    .mean_return
            })
            .collect();
        assert!(returns[1] != returns[2], "members must differ: {returns:?}");
        let scored = || vec![(member(1), 1.0), (member(2), 4.0), (member(3), 3.9)];
        let obs = vec![0.1f32; spec.obs_dim];
        let act = |p: &GaussianPolicy| {
            let mut a = vec![0.0; spec.act_dim];
            p.act(
                &obs,
                farl_core::ActMode::Mean,
                &mut rand::rngs::mock::StepRng::new(0, 1),
                &mut a,
            )
            .unwrap();
            a
        };
        let mut metrics = Metrics::new();
        let mut make_env =
            || Ok(Box::new(FailureBench::new(task, TaskConfig::default())) as Box<dyn Env>);
        let (chosen, spent) = hand_over_by_eval(
            &mut make_env,
            &scored(),
            member(2),
            2,
            seed,
            &mut metrics,
            &mut |_| {},
        )
        .unwrap();
        // Every member, two episodes each, every step counted.
        assert_eq!(spent.episodes, 6);
        assert!(spent.steps >= 6 && spent.steps <= 6 * spec.max_episode_steps);
        let best = (0..3).fold(0, |b, m| if returns[m] > returns[b] { m } else { b });
        assert_eq!(metrics.get("handover/member_by_eval"), Some(best as f64));
        assert_eq!(act(&chosen), act(&member(best as u64 + 1)));
        // Without evaluation episodes OPE decides and nothing is spent.
        let mut make_env =
            || Ok(Box::new(FailureBench::new(task, TaskConfig::default())) as Box<dyn Env>);
        let (chosen, spent) = hand_over_by_eval(
            &mut make_env,
            &scored(),
            member(2),
            0,
            seed,
            &mut Metrics::new(),
            &mut |_| {},
        )
        .unwrap();
        assert_eq!(act(&chosen), act(&member(2)));
        assert_eq!(spent, RealInteraction::default());
        // The spent interaction round-trips through the metrics.
        let mut m = Metrics::new();
        let mut total = RealInteraction::default();
        RealInteraction {
            episodes: 4,
            steps: 900,
            failure_episodes: 1,
        }
        .record(&mut m);
        total.add_metrics(&m);
        total.add_metrics(&m);
        assert_eq!(
            total,
            RealInteraction {
                episodes: 8,
                steps: 1800,
                failure_episodes: 2
            }
        );
    }
}
