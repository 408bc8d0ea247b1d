//! Online PPO (DESIGN §5.2, Uni-O4's online phase), CleanRL-style: the whole algorithm reads top to
//! bottom here, its hyperparameters in [`PpoConfig`] with the design's defaults.
//!
//! Actor and critic start from the offline Uni-O4 networks (loaded from the pre-trained artifacts),
//! observations are normalised with the offline statistics (inside the networks), rewards are
//! scaled by 0.1, advantages come from GAE with truncation bootstrapping and are normalised, and
//! the clipped surrogate is optimised for a few epochs of minibatches per rollout.
//! PPO trains on the *executed* transitions: where the shield swapped in a recovery action, the
//! log-probability is that of the recovery action under the task policy.

use std::path::Path;

use dfdx::prelude::*;
use farl_core::rng::{rng_from_seed, FarlRng};
use farl_core::{BuildContext, Error, Learner, Metrics, Policy, Result, StepBatch};
use farl_models::nets::{GaussianPolicy, GaussianPolicyConfig, StdMode, ValueNet, ValueNetConfig};
use farl_models::nn::{trace, Adam, AdamConfig};
use ndarray::ArrayView2;
use rand::seq::SliceRandom;
use serde::{Deserialize, Serialize};

use crate::artifacts::{require_artifacts, Manifest, TASK_ACTOR, TASK_VALUE};
use crate::gae::{compute_gae, normalize_advantages, GaeParams};
use crate::normalize::RewardScale;
use crate::rollout::RolloutBuffer;
use farl_models::checkpoint::Checkpoint;

/// Bound on |log π/π_old| before exponentiation.
pub const MAX_LOG_RATIO: f32 = 20.0;

/// PPO hyperparameters (DESIGN §5.2 defaults).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PpoConfig {
    /// Transitions per rollout, summed over envs (rounded up to a multiple of the env count).
    pub rollout_steps: usize,
    /// Minibatch size.
    pub minibatch: usize,
    /// Passes over each rollout.
    pub epochs: usize,
    /// Clip range ε of the ratio.
    pub clip: f32,
    /// Actor learning rate.
    pub lr_actor: f32,
    /// Critic learning rate.
    pub lr_critic: f32,
    /// Discount γ.
    pub gamma: f32,
    /// GAE λ.
    pub lambda: f32,
    /// Multiplier on rewards before GAE.
    pub reward_scale: f32,
    /// Global gradient-norm clip.
    pub max_grad_norm: f32,
    /// Entropy bonus coefficient.
    pub ent_coef: f32,
    /// Stop the epochs of an update early when the approximate KL exceeds this.
    pub target_kl: Option<f32>,
    /// Hidden widths of fresh networks (used only without pre-trained artifacts).
    pub hidden: Vec<usize>,
    /// Leave the steps a shield drove out of the actor's surrogate (the critic still learns from
    /// them, and their outcome reaches the task policy's own steps through GAE). A recovery
    /// action is no sample of the task policy: it often sits far in its tail, where the
    /// surrogate's gradient is large and says nothing about the task. 200k-step `farl`, 3 seeds
    /// (H 10, hold 10; 50-episode evaluation after): bounded-push 89 → 80 failure episodes,
    /// return 93.9 → 94.6; fragile-push-wall 81 → 71, 90.7 → 95.1 (uni-o4 86.0 / 87.0).
    pub actor_skips_shielded: bool,
    /// On shielded steps the actor learns from the action it proposed, with what followed the
    /// recovery's action as its outcome (Recovery RL's task transitions: the shield is part of
    /// the environment). The proposal is a sample of the policy, so the surrogate stays
    /// on-policy, and a proposal the shield replaces is credited with the take-over's return,
    /// so the task policy itself learns to stop proposing it. Overrides
    /// `actor_skips_shielded`. Off by default, measured no better: fragile-push-wall data seed
    /// 4, 200k steps, mean-action return over `--seed 0`–`2` 83.8 / 28.9 / 87.7 (off: 89.4 /
    /// 91.9 / 78.1); with the two-world-model critic, seeds 0–4, 51.1 / 76.7 / 91.7 / 86.8 /
    /// 49.8 (off: 80.6 / 93.2 / 55.0 / 75.4 / 83.5), the same 192 failure episodes.
    pub actor_learns_proposed: bool,
    /// Let the critic learn the task policy's own value rather than the shielded system's:
    /// shielded steps leave its loss, and a task step after which the shield takes over
    /// bootstraps from V of the state it reached, as at a time limit, instead of from the
    /// recovery's returns. Without it, a step into a (possibly false) alarm is valued by what
    /// the recovery policy then does. Off by default, measured worse: fragile-push-wall data seeds 4
    /// and 5, `--seed 0` and `1`, 200k steps: failure episodes 49 / 63 / 42 / 53 (38 / 38 /
    /// 24 / 20 off) and mean-action return 58.2 / 45.3 / 81.3 / 82.6 (75.2 / 52.3 / 79.9 / 79.7)
    /// with 17–57 of 100 evaluation episodes failing: without the take-overs in its returns
    /// the critic stops telling the actor where the wall is.
    pub critic_skips_shielded: bool,
}

impl Default for PpoConfig {
    fn default() -> Self {
        Self {
            rollout_steps: 2048,
            minibatch: 256,
            epochs: 10,
            clip: 0.1,
            lr_actor: 2e-5,
            lr_critic: 2e-4,
            gamma: 0.99,
            lambda: 0.95,
            reward_scale: 0.1,
            max_grad_norm: 0.5,
            ent_coef: 0.0,
            target_kl: None,
            hidden: vec![64, 64],
            actor_skips_shielded: true,
            actor_learns_proposed: false,
            critic_skips_shielded: false,
        }
    }
}

/// The PPO learner: actor, critic, their optimisers and the rollout buffer.
pub struct PpoLearner {
    cfg: PpoConfig,
    actor: GaussianPolicy,
    critic: ValueNet,
    adam_actor: Adam,
    adam_critic: Adam,
    buf: Option<RolloutBuffer>,
    rng: FarlRng,
    updates: u64,
}

impl PpoLearner {
    /// A learner around given networks (e.g. the offline Uni-O4 actor and V).
    pub fn new(cfg: PpoConfig, actor: GaussianPolicy, critic: ValueNet, seed: u64) -> Self {
        let adam = |lr| Adam::new(AdamConfig::default().lr(lr).clip(cfg.max_grad_norm));
        Self {
            adam_actor: adam(cfg.lr_actor),
            adam_critic: adam(cfg.lr_critic),
            cfg,
            actor,
            critic,
            buf: None,
            rng: rng_from_seed(seed),
            updates: 0,
        }
    }

    /// Fresh, randomly initialised networks for an env of these sizes (tests, PPO from scratch).
    pub fn from_scratch(cfg: PpoConfig, obs_dim: usize, act_dim: usize, seed: u64) -> Result<Self> {
        let actor = GaussianPolicy::try_new(
            GaussianPolicyConfig::new(obs_dim, act_dim)
                .hidden(&cfg.hidden)
                .std_mode(StdMode::Parameter),
            farl_core::rng::derive_seed(seed, 1),
        )?;
        let critic = ValueNet::new(
            ValueNetConfig::new(obs_dim).hidden(&cfg.hidden),
            farl_core::rng::derive_seed(seed, 2),
        )?;
        Ok(Self::new(cfg, actor, critic, seed))
    }

    /// The actor.
    pub fn actor(&self) -> &GaussianPolicy {
        &self.actor
    }

    /// The critic.
    pub fn critic(&self) -> &ValueNet {
        &self.critic
    }

    /// The actor and critic, consuming the learner (the safe-RL learners start from PPO's
    /// networks, built the same way).
    pub fn into_networks(self) -> (GaussianPolicy, ValueNet) {
        (self.actor, self.critic)
    }

    /// log π(a|s) of every row under the current actor, without a tape.
    fn log_probs(
        &self,
        obs: ArrayView2<'_, f32>,
        actions: ArrayView2<'_, f32>,
    ) -> Result<Vec<f32>> {
        let x = self.actor.obs_tensor(obs)?;
        let a = farl_models::nn::mat_from_view(self.actor.dev(), actions);
        Ok(self.actor.dist(x).log_prob(&a).as_vec())
    }

    fn update_inner(&mut self) -> Result<Metrics> {
        let buf = self.buf.as_ref().expect("update only after observe");
        let n = buf.len();
        let (od, ad) = (self.actor.obs_dim(), self.actor.act_dim());
        // Values of the reached states, batched once per rollout (truncation bootstrap, last step).
        let next_values = self.critic.predict(buf.next_obs_view())?;
        let mut rewards = vec![0.0; n];
        RewardScale(self.cfg.reward_scale).apply(&buf.rewards[..n], &mut rewards);
        let mut adv = vec![0.0; n];
        let mut ret = vec![0.0; n];
        let cut = self.cfg.critic_skips_shielded;
        let cut_truncated;
        let truncated: &[bool] = if cut {
            cut_truncated = buf.truncated_at_takeovers();
            &cut_truncated
        } else {
            &buf.truncated[..n]
        };
        compute_gae(
            GaeParams {
                gamma: self.cfg.gamma,
                lambda: self.cfg.lambda,
            },
            buf.n_envs(),
            &rewards,
            &buf.values[..n],
            &next_values,
            &buf.terminated[..n],
            truncated,
            &mut adv,
            &mut ret,
        );
        normalize_advantages(&mut adv);

        let mb = self.cfg.minibatch.clamp(1, n);
        let mut idx: Vec<usize> = (0..n).collect();
        let (mut sum_pl, mut sum_vl, mut sum_ent, mut sum_kl, mut sum_cf) =
            (0.0, 0.0, 0.0, 0.0, 0.0);
        let mut batches = 0usize;
        let (mut o, mut a, mut lp, mut av) = (vec![], vec![], vec![], vec![]);
        let mut own = Vec::new();
        let mut critic_scratch = CriticScratch::default();
        let dev = self.actor.dev().clone();
        let clip = self.cfg.clip;
        let skip_actor = self.cfg.actor_skips_shielded && !self.cfg.actor_learns_proposed;
        let ent_coef = self.cfg.ent_coef;
        let Self {
            actor,
            critic,
            adam_actor,
            adam_critic,
            rng,
            ..
        } = self;
        'epochs: for _ in 0..self.cfg.epochs {
            idx.shuffle(rng);
            let mut epoch_kl = 0.0f32;
            let mut epoch_batches = 0usize;
            // Actor and critic share the minibatches but no parameters, so the critic's epoch runs
            // on the second core while the actor's runs here: the same updates in the same order
            // as one after the other, bit for bit, in about half the time.
            let epoch_vl = std::thread::scope(|scope| -> Result<f32> {
                let critic_job = scope.spawn(|| {
                    critic_epoch(
                        critic,
                        adam_critic,
                        buf,
                        &ret,
                        &idx,
                        mb,
                        cut,
                        &mut critic_scratch,
                    )
                });
                for chunk in idx.chunks(mb) {
                    let rows = chunk.len();
                    gather(&buf.obs, od, chunk, &mut o);
                    gather(&buf.actions, ad, chunk, &mut a);
                    gather(&buf.log_probs, 1, chunk, &mut lp);
                    gather(&adv, 1, chunk, &mut av);
                    let own_rows = learn_mask(chunk, &buf.shielded, skip_actor, &mut own);
                    let obs_v = ArrayView2::from_shape((rows, od), &o[..]).expect("gathered");

                    // Actor: clipped surrogate  −E[min(r·A, clip(r, 1±ε)·A)] − c_ent·H.
                    let x = actor.obs_tensor(obs_v)?;
                    let act_t = dev.tensor_from_vec(a.clone(), (rows, ad));
                    let old_t = dev.tensor_from_vec(lp.clone(), (rows, 1));
                    let adv_t = dev.tensor_from_vec(av.clone(), (rows, 1));
                    let (new_lp, ent) = actor.dist(trace(x)).log_prob_and_entropy(&act_t);
                    // Recovery actions can sit far in the task policy's tail, where a small change
                    // of σ moves log π by thousands; clamping log r keeps exp finite (outside the
                    // clip range the surrogate has no gradient anyway).
                    let log_ratio = (new_lp - old_t).clamp(-MAX_LOG_RATIO, MAX_LOG_RATIO);
                    let lr_vals = log_ratio.as_vec();
                    let ratio = log_ratio.exp();
                    let surr1 = ratio.with_empty_tape() * adv_t.clone();
                    let surr2 = ratio.clamp(1.0 - clip, 1.0 + clip) * adv_t;
                    // Mean over the rows the actor learns from (all, unless it skips shielded ones).
                    let own_t = dev.tensor_from_vec(own.clone(), (rows, 1));
                    let policy_loss = (surr1.minimum(surr2) * own_t).mean().negate()
                        * (rows as f32 / own_rows.max(1.0));
                    let ent_mean = ent.mean();
                    let ent_val = ent_mean.array();
                    let pl_val = policy_loss.array();
                    let loss = policy_loss - ent_mean * ent_coef;
                    let mut grads = loss.backward();
                    adam_actor.step(actor.store_mut(), &mut grads);

                    // Diagnostics: KL(old‖new) ≈ E[(r − 1) − log r], clip fraction.
                    let kl = lr_vals.iter().map(|&l| l.exp() - 1.0 - l).sum::<f32>() / rows as f32;
                    let cf = lr_vals
                        .iter()
                        .filter(|&&l| (l.exp() - 1.0).abs() > clip)
                        .count() as f32
                        / rows as f32;
                    sum_pl += pl_val;
                    sum_ent += ent_val;
                    sum_kl += kl;
                    sum_cf += cf;
                    batches += 1;
                    epoch_kl += kl;
                    epoch_batches += 1;
                }
                critic_job.join().expect("critic update thread panicked")
            })?;
            sum_vl += epoch_vl;
            if let Some(t) = self.cfg.target_kl {
                if epoch_kl / epoch_batches.max(1) as f32 > t {
                    break 'epochs;
                }
            }
        }
        let b = batches.max(1) as f64;
        let shielded = buf.shielded_fraction();
        let mean_target = ret.iter().sum::<f32>() / n as f32;
        self.updates += 1;
        self.buf.as_mut().expect("present").clear();
        Ok(Metrics::new()
            .with("loss/actor", sum_pl as f64 / b)
            .with("loss/critic", sum_vl as f64 / b)
            .with("policy/entropy", sum_ent as f64 / b)
            .with("policy/approx_kl", sum_kl as f64 / b)
            .with("policy/clip_frac", sum_cf as f64 / b)
            .with("rollout/shielded_frac", shielded as f64)
            .with("rollout/mean_return_target", mean_target as f64)
            .with("updates", self.updates as f64))
    }
}

/// Gather buffers of [`critic_epoch`], kept across epochs.
#[derive(Default)]
struct CriticScratch {
    obs: Vec<f32>,
    ret: Vec<f32>,
    own: Vec<f32>,
}

/// One epoch of critic minibatches, ½·E[(V(s) − R)²] over the rows it learns from (all, unless it
/// skips shielded ones); returns the sum of the minibatch losses.
#[allow(clippy::too_many_arguments)]
fn critic_epoch(
    critic: &mut ValueNet,
    adam: &mut Adam,
    buf: &RolloutBuffer,
    ret: &[f32],
    idx: &[usize],
    mb: usize,
    skip_shielded: bool,
    s: &mut CriticScratch,
) -> Result<f32> {
    let od = critic.config().obs_dim;
    let dev = critic.dev().clone();
    let mut sum = 0.0;
    for chunk in idx.chunks(mb) {
        let rows = chunk.len();
        gather(&buf.obs, od, chunk, &mut s.obs);
        gather(ret, 1, chunk, &mut s.ret);
        let own_rows = learn_mask(chunk, &buf.shielded, skip_shielded, &mut s.own);
        let obs_v = ArrayView2::from_shape((rows, od), &s.obs[..]).expect("gathered");
        let xv = critic.obs_tensor(obs_v)?;
        let ret_t = dev.tensor_from_vec(s.ret.clone(), (rows, 1));
        let own_t = dev.tensor_from_vec(s.own.clone(), (rows, 1));
        let v = critic.forward(trace(xv));
        let vloss = ((v - ret_t).square() * own_t).mean() * (0.5 * rows as f32 / own_rows.max(1.0));
        sum += vloss.array();
        let mut grads = vloss.backward();
        adam.step(critic.store_mut(), &mut grads);
    }
    Ok(sum)
}

/// Fills `mask` with 1 for the rows of `chunk` a loss learns from (0 for shielded rows when
/// `skip_shielded`) and returns how many there are.
fn learn_mask(chunk: &[usize], shielded: &[bool], skip_shielded: bool, mask: &mut Vec<f32>) -> f32 {
    mask.clear();
    mask.extend(
        chunk
            .iter()
            .map(|&i| (!(skip_shielded && shielded[i])) as u8 as f32),
    );
    mask.iter().sum()
}

/// Copies rows `idx` of a flat `(?, width)` buffer into `out`.
fn gather(src: &[f32], width: usize, idx: &[usize], out: &mut Vec<f32>) {
    out.clear();
    for &i in idx {
        out.extend_from_slice(&src[i * width..(i + 1) * width]);
    }
}

impl Learner for PpoLearner {
    fn policy(&self) -> &dyn Policy {
        &self.actor
    }

    fn observe(&mut self, b: &StepBatch<'_>) -> Result<()> {
        let n = b.obs.nrows();
        if self.buf.as_ref().is_none_or(|buf| buf.n_envs() != n) {
            let steps = self.cfg.rollout_steps.div_ceil(n.max(1)).max(1);
            self.buf = Some(RolloutBuffer::new(
                n,
                steps,
                self.actor.obs_dim(),
                self.actor.act_dim(),
            ));
        }
        let b = if self.cfg.actor_learns_proposed {
            StepBatch {
                actions: b.proposed,
                ..*b
            }
        } else {
            *b
        };
        let lp = self.log_probs(b.obs, b.actions)?;
        let v = self.critic.predict(b.obs)?;
        self.buf.as_mut().expect("just made").push(&b, &lp, &v)
    }

    fn ready(&self) -> bool {
        self.buf.as_ref().is_some_and(|b| b.is_full())
    }

    fn update(&mut self) -> Result<Metrics> {
        if !self.ready() {
            return Err(Error::Unsupported {
                component: "ppo".into(),
                operation: "update before a full rollout".into(),
            });
        }
        self.update_inner()
    }

    fn save(&self, dir: &Path) -> Result<()> {
        std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
        self.actor.save(dir.join(TASK_ACTOR))?;
        Ok(self.critic.save(dir.join(TASK_VALUE))?)
    }
}

fn build(cfg: PpoConfig, ctx: &BuildContext) -> Result<Box<dyn Learner>> {
    let spec = ctx.require_spec("learner `ppo`")?;
    match &ctx.artifacts {
        Some(_) => {
            let dir = require_artifacts(ctx, "learner `ppo`")?;
            let m = Manifest::load(&dir)?;
            m.check_dims(spec.obs_dim, spec.act_dim, "learner `ppo`")?;
            let actor = GaussianPolicy::load(dir.join(TASK_ACTOR))?;
            let critic = ValueNet::load(dir.join(TASK_VALUE))?;
            Ok(Box::new(PpoLearner::new(cfg, actor, critic, ctx.seed)))
        }
        None => Ok(Box::new(PpoLearner::from_scratch(
            cfg,
            spec.obs_dim,
            spec.act_dim,
            ctx.seed,
        )?)),
    }
}

farl_core::register_learner!(
    "ppo",
    "online PPO-clip with GAE, initialised from the offline actor and critic (DESIGN §5.2)",
    PpoConfig,
    build
);

#[cfg(test)]
mod tests {
    use super::*;
    use crate::runner::{run_online, RunOptions};
    use crate::toy::reach_vec;
    use farl_core::ActMode;

    fn cfg() -> PpoConfig {
        PpoConfig {
            rollout_steps: 512,
            minibatch: 128,
            epochs: 4,
            clip: 0.2,
            lr_actor: 1e-3,
            lr_critic: 1e-3,
            reward_scale: 1.0,
            ..PpoConfig::default()
        }
    }

    #[test]
    fn ppo_improves_return_on_a_simple_task() {
        let mut venv = reach_vec(8, 1);
        let mut ppo = PpoLearner::from_scratch(cfg(), 2, 1, 3).unwrap();
        let opts = RunOptions {
            steps: 30_000,
            seed: 4,
            expert_return: None,
        };
        let report = run_online(&mut venv, &mut ppo, None, &opts, |_, _| {}).unwrap();
        let eps = &report.episodes;
        let mean = |e: &[crate::runner::EpisodeRecord]| {
            e.iter().map(|x| x.ret).sum::<f32>() / e.len() as f32
        };
        let first = mean(&eps[..50]);
        let last = mean(&eps[eps.len() - 50..]);
        assert!(report.updates.len() >= 50, "{}", report.updates.len());
        assert!(
            last > first + 3.0,
            "return did not improve enough: first {first:.2}, last {last:.2}"
        );
    }

    #[test]
    fn update_before_full_rollout_is_refused_and_checkpoint_round_trips() {
        let mut ppo = PpoLearner::from_scratch(cfg(), 2, 1, 3).unwrap();
        assert!(!ppo.ready());
        assert!(ppo.update().is_err());
        let dir = tempfile::tempdir().unwrap();
        ppo.save(dir.path()).unwrap();
        let actor = GaussianPolicy::load(dir.path().join(TASK_ACTOR)).unwrap();
        let critic = ValueNet::load(dir.path().join(TASK_VALUE)).unwrap();
        assert_eq!(actor.store().flat(), ppo.actor().store().flat());
        assert_eq!(critic.store().flat(), ppo.critic().store().flat());
    }

    /// Observes one two-env step, both envs shielded, rewards +1 / −1, until a rollout is full.
    fn fill_with_shielded_step(
        ppo: &mut PpoLearner,
        obs: &ndarray::Array2<f32>,
        executed: &ndarray::Array2<f32>,
        proposed: &ndarray::Array2<f32>,
        terminated: &[bool],
    ) {
        while !ppo.ready() {
            ppo.observe(&StepBatch {
                obs: obs.view(),
                actions: executed.view(),
                proposed: proposed.view(),
                rewards: &[1.0, -1.0],
                costs: &[0.0, 0.0],
                terminated,
                truncated: &[false, false],
                next_obs: obs.view(),
                shielded: &[true, true],
            })
            .unwrap();
        }
    }

    #[test]
    fn learners_that_skip_shielded_steps_do_not_move_on_a_fully_shielded_rollout() {
        let run = |actor_skips: bool, critic_skips: bool| {
            let cfg = PpoConfig {
                rollout_steps: 64,
                actor_skips_shielded: actor_skips,
                critic_skips_shielded: critic_skips,
                ..cfg()
            };
            let mut ppo = PpoLearner::from_scratch(cfg, 2, 1, 3).unwrap();
            let (actor0, critic0) = (ppo.actor().store().flat(), ppo.critic().store().flat());
            let obs = ndarray::array![[0.5f32, -0.5], [-0.3, 0.2]];
            let actions = ndarray::array![[0.9f32], [-0.9]];
            fill_with_shielded_step(&mut ppo, &obs, &actions, &actions, &[false, true]);
            ppo.update().unwrap();
            (
                ppo.actor().store().flat() != actor0,
                ppo.critic().store().flat() != critic0,
            )
        };
        // (actor moved, critic moved) for each choice.
        assert_eq!(run(true, false), (false, true));
        assert_eq!(run(false, false), (true, true));
        assert_eq!(run(true, true), (false, false));
        assert_eq!(run(false, true), (true, false));
    }

    #[test]
    fn an_actor_learning_proposals_moves_towards_the_proposal_that_paid_not_the_executed_action() {
        // Two envs, every step shielded and one step long: env 0 proposed +0.9, the shield
        // executed −0.9, and it paid +1; env 1 the mirror image, paying −1. Learning the
        // proposals raises the mean at env 0's state; learning the executed actions lowers it.
        let mean_change = |learns_proposed: bool| {
            let cfg = PpoConfig {
                rollout_steps: 64,
                actor_skips_shielded: false,
                actor_learns_proposed: learns_proposed,
                ..cfg()
            };
            let mut ppo = PpoLearner::from_scratch(cfg, 2, 1, 3).unwrap();
            let obs = ndarray::array![[0.5f32, -0.5], [-0.3, 0.2]];
            let executed = ndarray::array![[-0.9f32], [0.9]];
            let proposed = ndarray::array![[0.9f32], [-0.9]];
            let mean = |ppo: &PpoLearner| {
                let mut out = ndarray::Array2::<f32>::zeros((2, 1));
                let mut rng = rng_from_seed(0);
                ppo.policy()
                    .act_batch(obs.view(), ActMode::Mean, &mut rng, out.view_mut())
                    .unwrap();
                out[(0, 0)]
            };
            let before = mean(&ppo);
            fill_with_shielded_step(&mut ppo, &obs, &executed, &proposed, &[true, true]);
            ppo.update().unwrap();
            mean(&ppo) - before
        };
        let (proposals, executed) = (mean_change(true), mean_change(false));
        assert!(
            proposals > 0.0,
            "learning proposals moved the mean by {proposals}"
        );
        assert!(
            executed < 0.0,
            "learning executed actions moved the mean by {executed}"
        );
    }
}
