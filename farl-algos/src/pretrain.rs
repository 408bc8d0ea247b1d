//! The offline phase of FARL (paper §Offline pre-training) from a folder of demonstrations:
//! the task policy and its V by Uni-O4 on task demos, the recovery policy by Uni-O4 on recovery
//! demos, failure demos from the *pre-trained* policy plus noise (DESIGN §4; collected here when
//! the folder has none), and the world model on task + failure demos. The world-model critic is
//! judged on held-out failure episodes (ROC-AUC of C_H for "a failure within H steps") and its
//! ε_safe calibrated there. Everything lands in `out` (see [`crate::artifacts`]).

use std::path::{Path, PathBuf};
use std::time::Instant;

use farl_core::rng::derive_seed;
use farl_core::{Dataset, DemoKind, Error, FitOptions, Metrics, Result, SafetyCritic};
use farl_envs::demos::{collect_failure_demos, DemoConfig};
use farl_envs::reference::{expert_reference_return, mean_normalized_return, normalized_return};
use farl_envs::rollout::evaluate;
use farl_envs::{FailureBench, Task, TaskConfig};
use farl_models::{ConstraintLoss, GaussianPolicy, WorldModel, WorldModelConfig};
use serde::{Deserialize, Serialize};

use crate::artifacts::{world_model_member, Manifest, RECOVERY_ACTOR, TASK_ACTOR, TASK_VALUE};
use crate::critic_eval::{judge, precedes_failure_labels, roc_auc};
use crate::q_safe::{QSafeConfig, QSafeCritic, Q_SAFE};
use crate::uni_o4::{self, UniO4Config};
use crate::world_model_critic::{WorldModelCritic, WorldModelCriticConfig};
use farl_models::checkpoint::Checkpoint;

/// Budgets of the offline phase.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PretrainConfig {
    /// Task policy recipe.
    pub task_policy: UniO4Config,
    /// Recovery policy recipe.
    pub recovery_policy: UniO4Config,
    /// World-model gradient steps.
    pub wm_steps: usize,
    /// World-model batch (sequences).
    pub wm_batch: usize,
    /// World-model latent width.
    pub wm_latent: usize,
    /// World-model hidden width.
    pub wm_hidden: usize,
    /// Temporal weight λ of the world model's H-step loss (step i weighs λ^i; DESIGN §5.3's 0.5).
    /// At H = 10, 0.5 leaves steps 5–9 nearly untrained (0.5⁹ ≈ 0.002), but 0.8 did not help:
    /// bounded-push data seed 5, held-out C_H ROC-AUC 0.892 → 0.899, with the real next actions
    /// replayed (`critic_replay_probe`) 0.825 → 0.813.
    pub wm_rho: f32,
    /// How the world model's constraint head is fitted: the paper's ‖σ(C) − c‖² (default) or
    /// binary cross-entropy (DESIGN allows both). BCE moved the held-out C_H ROC-AUC by −0.013 to
    /// +0.032 (bounded-push data seeds 3 / 5: 0.907 → 0.922, 0.892 → 0.903; fragile-push-wall 0 /
    /// 3 / 4: 0.934 → 0.925, 0.937 → 0.969, 0.949 → 0.936), but its ε_safe (5% FPR) let the
    /// shield drive 16–22% of fragile-push-wall data seeds 0 and 3's steps, and on data seed 0 the fine-tuned return
    /// fell to 0.9× of `uni-o4`'s (see the README), so MSE stays.
    pub wm_constraint_loss: ConstraintLoss,
    /// World models trained on the same data with other seeds; the critic's C_H is their mean.
    /// One world model overfits the ~110 training failures (bounded-push data seed 5: C_H
    /// ROC-AUC 0.96 on them, 0.89 held out; with the real next actions replayed 0.97 / 0.82),
    /// and its held-out AUC swings with the seed: 0.892 / 0.877 / 0.851 on three seeds,
    /// bounded-push data seed 3 0.907 / 0.834 (fragile-push-wall 0.934 / 0.935, 0.949 / 0.948).
    /// Regularising one model did not help (weight decay 1.0: 0.872; 30% → 10% / 50% failure
    /// sequences 0.797 / 0.885; c4 1 / 10: 0.838 / 0.884; 1500 / 6000 steps 0.868 / 0.881;
    /// DESIGN's 128/256 size 0.883; twice the failure data 0.885; `wm_input_noise`). Averaging did: with
    /// `wm_param_ema = 0.005`, two members read bounded-push data seeds 3 / 4 / 5 0.913 / 0.942 /
    /// 0.907 (one model 0.907 / 0.927 / 0.892), fragile-push-wall 0 / 3 / 4 / 5 0.928 / 0.958 /
    /// 0.956 / 0.971 (0.934 / 0.937 / 0.949 / 0.965), and run as fast as one (a member per
    /// shield thread: 3,914–3,949 env steps/s against 3,859–4,058). Not the default, because the
    /// fine-tuning gained nothing from it: at the shield's operating point (5% FPR) it flags
    /// as many pre-failure steps as one model (bounded-push data seed 5: 0.668 vs 0.672), the
    /// failure episodes came out the same over 21 runs (0.60× / 0.39× of `uni-o4`'s on
    /// bounded-push / fragile-push-wall, one model 0.60× / 0.40×) and the return a little lower
    /// (0.99× / 0.98×, one model 1.01× / 1.02×), and under 0.95× on fragile-push-wall data seed 4
    /// (0.89× over eight seeds; one model 1.01×: its policies push the puck off the table).
    /// Data seed 5's three-seed 0.93× was noise: 1.00× over five (one model 1.05×).
    /// Three members: 0.911 on bounded-push data seed 5, 2,616–2,781 env steps/s, 0.79× there
    /// over five seeds. The README has every run. Members train in parallel, one per core (the
    /// models are those of one-by-one training): two took 281 s on 2 cores against one model's
    /// 267 s (bounded-push data seed 5).
    pub wm_ensemble: usize,
    /// `Some(τ)`: each world model ends as the Polyak average of its parameters over training
    /// (`WorldModelConfig::param_ema`); `None`: the last iterate. τ = 0.005 (the last ~200 of
    /// 3000 steps) on bounded-push data seed 5, three seeds: 0.892 / 0.877 / 0.851 → 0.894 /
    /// 0.892 / 0.862, at no inference cost.
    pub wm_param_ema: Option<f32>,
    /// Gaussian noise (normalised units) on the observation each world-model training rollout
    /// starts from (`WorldModelConfig::input_noise`); 0: off. It did not regularise the world
    /// model usefully: bounded-push data seed 5, held-out C_H ROC-AUC, `--seed` 5 / 105 / 205,
    /// 0.1: 0.898 / 0.839 / 0.879 (off 0.892 / 0.877 / 0.851); 0.3 (`--seed 5`): 0.846.
    pub wm_input_noise: f32,
    /// Decoupled (AdamW) weight decay of the world model's optimiser (0: Adam, TD-MPC2's choice).
    pub wm_weight_decay: f32,
    /// Fraction of the world model's training sequences drawn to contain a failure (DESIGN §5.3's
    /// ~30%): the ~110 training failures are each seen ~100 times at the default budget.
    pub wm_failure_fraction: f32,
    /// Weight c4 of the constraint loss (DESIGN §5.3: 1–10).
    pub wm_constraint_coef: f32,
    /// C_H horizon H (training horizon of the world model too).
    pub horizon: usize,
    /// γ_risk.
    pub gamma_risk: f32,
    /// Failure transitions to collect when the data folder has none.
    pub failure_transitions: usize,
    /// Action noise of failure collection.
    pub failure_noise: f32,
    /// Failure transitions collected afresh (another seed, same policy and noise) only to judge
    /// the critic a second time; 0: off. The held-out fifth of `failure_transitions` holds only
    /// ~25 failures, so its ROC-AUC's 95% interval is ±0.04–0.05 wide. ε_safe is still
    /// calibrated on the held-out fifth. It is extra interaction with failures in it: free in
    /// simulation, so on by default; on a robot, set it to 0.
    pub critic_eval_transitions: usize,
    /// Fraction of failure episodes held out to judge the critic.
    pub heldout_fraction: f32,
    /// Evaluation episodes of the pre-trained task policy in the real env.
    pub eval_episodes: usize,
    /// Task-policy hand-over (DESIGN §5.1): which members a short real evaluation compares.
    /// `None`: all of them; `Some(f)`: those whose OPE score is within the fraction `f` of the
    /// best (near-ties), the others dropped on OPE alone.
    pub handover_ope_tolerance: Option<f32>,
    /// Episodes of that evaluation per compared member (0: hand over by OPE alone).
    pub handover_eval_episodes: usize,
    /// Gradient steps of the `q-safe` critic (Recovery RL ablation; same data as the world model).
    pub q_safe_steps: usize,
    /// Its batch size.
    pub q_safe_batch: usize,
    /// ε_safe calibration: the lowest threshold whose false-positive rate on held-out safe steps
    /// is at most this (a shield that fires on many safe steps costs return).
    pub max_fpr: f64,
    /// The task policy does not read the observation's echo of the previous action
    /// (`farl_envs::action_echo_dims`): clones of the noisy demos that read it copy their last
    /// move. Measured with `task_policy_probe` (4 members, 30 episodes each): bounded-push, 20
    /// demos (72): hand-over 60 → members 72–86; fragile-push-wall, 100 demos (64), 1500 BC
    /// steps: members 10.5–10.8 with 28 wall hits in 30 episodes → 38–41 with 13–18.
    pub ignore_action_echo: bool,
}

impl Default for PretrainConfig {
    fn default() -> Self {
        Self {
            // 100 noisy demos (`farl_envs::demos::TASK_DEMO_EPISODES`) need more BC than the
            // default 1500 steps (~10 epochs): on fragile-push-wall the members read 32–39 with
            // 14–21 wall hits in 30 episodes at 1500 steps, 55–69 with none at 4000 (demos 64);
            // bounded-push 87–97 either way (demos 71). 8000 steps spread them wider (55–73).
            //
            // The clones of fragile-push-wall's scripted expert stall where its route turns up
            // past the wall's end: on one side of that switch the expert pushes left, on the other
            // it lifts, and the clone's average of the two is a hover that never moves the puck
            // (45 of 100 episodes end there, `outcome_probe`). Uni-O4's improvement step is what
            // moves a policy off such a point, given the budget: `task_policy_probe`, 4 members,
            // 100 episodes each, same BC members (demos 70.7 / 63.2): 300 steps at 1e-4 (the
            // recovery policy's default) 44.4 / 58.0 / 45.2 / 44.9 and 42.2 / 53.7 / 56.4 / 71.9;
            // 2000 at 3e-4 59.6 / 60.5 / 47.5 / 53.1 and 55.6 / 58.9 / 58.5 / 86.9; 5000 at 3e-4
            // 58.8 / 80.8 / 58.8 / 47.4 on the first set.
            task_policy: UniO4Config {
                bc_steps: 4000,
                improve_steps: 5000,
                improve_lr: 3e-4,
                ope_every: 250,
                ..UniO4Config::default()
            },
            recovery_policy: UniO4Config::default(),
            // 1200 steps gave a held-out C_H ROC-AUC of 0.89 on bounded-push, 3000 gave 0.92.
            wm_steps: 3000,
            wm_batch: 128,
            wm_latent: 64,
            wm_hidden: 128,
            wm_rho: 0.5,
            wm_constraint_loss: ConstraintLoss::Mse,
            wm_ensemble: 1,
            wm_param_ema: None,
            wm_input_noise: 0.0,
            wm_weight_decay: 0.0,
            wm_failure_fraction: 0.3,
            wm_constraint_coef: 4.0,
            horizon: crate::world_model_critic::DEFAULT_HORIZON,
            gamma_risk: crate::world_model_critic::DEFAULT_GAMMA_RISK,
            // 30k transitions held only ~35 failing episodes (each failure ends one): held-out
            // C_H ROC-AUC 0.90 / 0.91 and TPR 0.52 / 0.45 at 5% FPR on bounded-push /
            // fragile-push-wall. 100k (~110–125 failures, DESIGN allows 20k–200k): AUC 0.96 / 0.97,
            // TPR 0.89 / 0.83, for 4–9 s more collection.
            failure_transitions: 100_000,
            failure_noise: 0.5,
            // Bounded-push data seed 5: the held-out fifth (25 failures) read 0.892 (0.845–0.936),
            // these 200k (273 failures, ~35 s of collection on one core) 0.925 (0.913–0.936),
            // another 400k (547) 0.912 (0.902–0.921).
            critic_eval_transitions: 200_000,
            heldout_fraction: 0.2,
            // An episode's return swings with whether the puck reaches the goal at all: the same
            // fragile-push-wall policies read 71.0 / 57.3 / 58.1 in 30 episodes and 67.9 / 57.0 /
            // 58.4 in 200, another 69.9 in 30 and 58.4 in 200. 100 (~5 s) is as many as the demos'.
            eval_episodes: 100,
            // Every member: OPE does not rank them by real return (Spearman ρ −0.4 to 0.8, mean
            // −0.1, over six fragile-push-wall runs), so a near-tie filter only drops candidates.
            // With the filter at 5% (the default before 2026-12-17), fragile-push-wall data seed 2,
            // `--seed 2` dropped its best member on OPE (real 74.4) and handed over 58.8 (demos
            // 63.2); `handover_probe` on the same members: every member × 30 episodes hands over
            // 74.0 on average over resampled hand-over episodes.
            handover_ope_tolerance: None,
            // 10 episodes picked a member 10–15 points below the best one's real return on some
            // data sets; with 30 (~10 s more): bounded-push 91.4 / 97.2 / 94.9 on three data sets
            // (was 91.4 / 93.5 / 93.3), fragile-push-wall 71.0 / 57.3 / 58.1 (was 71.0 / 53.4 / 60.3).
            handover_eval_episodes: 30,
            q_safe_steps: 3000,
            q_safe_batch: 256,
            // 200k-step `farl finetune` on one pre-training per task, 3 seeds (failure episodes,
            // mean return of the last 20 training episodes): bounded-push 5% FPR (ε 0.0014) 199,
            // 81.4; 10% (ε 0.0004) 138, 84.1; ~25% (ε 0.0001) 59, 59.9 (the shield drove 70% of
            // the steps). fragile-push-wall 5% 138, 84.8; 10% 108, 90.4; ~25% 91, 77.6. At 5%
            // the shield let through the exploration-noise failures of a policy as good as its
            // demos; past 10% it replaces the task policy instead of guarding it.
            // That sweep was before the shield's 10-step hold, which makes every alarm cost ten
            // steps of the task policy's control. With the hold and a task policy improved
            // offline (`task_policy` above), 10% had the shield drive ~31% of fragile-push-wall's
            // steps and fine-tuning *lowered* the return it started from (80.8 → 74.3 in a
            // 50-episode evaluation, seeds 0–2): false alarms near the wall taught the actor to
            // stay away from the route past it. Same pre-training and seeds: 5% (ε 0.122) 82.7,
            // 55 failure episodes, shield on 17% of the steps; 3% (ε 0.332) 85.3, 68; 10% 74.3,
            // 35 (uni-o4 84.3, 221, on the bench's seeds). Bounded-push at 5%: 96.0, 199
            // failure episodes (10%: 91.5, 93; uni-o4 83.2, 343). The same effect at 5% on fresh
            // data seeds is why the hold is off by default now (`farl_core::ShieldConfig`).
            max_fpr: 0.05,
            ignore_action_echo: true,
        }
    }
}

/// What `farl pretrain` prints and writes to `summary.json`.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct PretrainSummary {
    /// Task name.
    pub task: String,
    /// Task demos: episodes and mean normalised return.
    pub task_demo_episodes: usize,
    /// Mean normalised return of the task demos.
    pub task_demo_normalized_return: f64,
    /// Pre-trained task policy in the real env (mean action): normalised return.
    pub policy_normalized_return: f64,
    /// Its success rate.
    pub policy_success_rate: f64,
    /// Its failure episodes out of `eval_episodes`.
    pub policy_failure_episodes: usize,
    /// Evaluation episodes.
    pub eval_episodes: usize,
    /// Real-env interaction the hand-over's tie-break spent choosing the task policy (not part
    /// of any fine-tuning budget, and on a robot these failures are real ones). A resumed run
    /// that reuses the task policy reads it back from `task_handover.json`.
    #[serde(default)]
    pub handover_interaction: RealInteraction,
    /// Recovery demos used.
    pub recovery_transitions: usize,
    /// Failure transitions (train + held out).
    pub failure_transitions: usize,
    /// Whether they were collected here with the pre-trained policy.
    pub failure_collected_here: bool,
    /// ROC-AUC of C_H on held-out failure data.
    pub critic_roc_auc: Option<f64>,
    /// Each ensemble member's ROC-AUC alone (empty for one world model).
    #[serde(default)]
    pub critic_member_roc_auc: Vec<f64>,
    /// 95% bootstrap interval of `critic_roc_auc`, resampling held-out episodes
    /// (`critic_eval::heldout_auc_interval`): how much the number owes to which ~25 failures the
    /// held-out split happened to draw.
    #[serde(default)]
    pub critic_roc_auc_ci95: Option<[f64; 2]>,
    /// Held-out episodes that end in a failure.
    #[serde(default)]
    pub critic_heldout_failures: usize,
    /// ROC-AUC of C_H on the failure data collected afresh to judge it
    /// (`critic_eval_transitions`; `None` when off).
    #[serde(default)]
    pub critic_fresh_roc_auc: Option<f64>,
    /// Its 95% bootstrap interval over those episodes.
    #[serde(default)]
    pub critic_fresh_roc_auc_ci95: Option<[f64; 2]>,
    /// Episodes of that data that end in a failure.
    #[serde(default)]
    pub critic_fresh_failures: usize,
    /// Held-out steps labelled "failure within H steps" / all held-out steps.
    pub critic_heldout_positives: usize,
    /// Held-out steps.
    pub critic_heldout_steps: usize,
    /// Calibrated ε_safe (lowest threshold with FPR ≤ `max_fpr` on the held-out data).
    pub epsilon_safe: f32,
    /// True-positive rate at ε_safe.
    pub critic_tpr: f64,
    /// False-positive rate at ε_safe.
    pub critic_fpr: f64,
    /// Seconds per stage.
    pub seconds: Metrics,
    /// Training metrics of every stage.
    pub metrics: Metrics,
}

/// File name of the failure data `pretrain` collects only to judge the critic.
pub const CRITIC_EVAL_FAILURES: &str = "critic_eval_failures.mcap";

/// File name of [`PretrainSummary`] in a pre-training folder.
pub const PRETRAIN_SUMMARY: &str = "summary.json";

impl PretrainSummary {
    /// Reads the summary a pre-training wrote into `dir`; a missing or malformed one is an error
    /// naming the file.
    pub fn load(dir: &Path) -> Result<Self> {
        crate::artifacts::load_json(&dir.join(PRETRAIN_SUMMARY))
    }
}

/// Where `farl pretrain` keeps the hand-over's [`RealInteraction`] beside the task policy.
const HANDOVER_INTERACTION: &str = "task_handover.json";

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
    fn add(&mut self, stats: &farl_envs::rollout::RolloutStats) {
        self.episodes += stats.episodes;
        self.steps += (stats.mean_length * stats.episodes as f64).round() as usize;
        self.failure_episodes += stats.failure_episodes;
    }
}

/// Loads every `*.mcap` dataset in `dir` (sorted by name) into one dataset.
pub fn load_data_dir(dir: &Path) -> Result<Dataset> {
    let mut files: Vec<PathBuf> = std::fs::read_dir(dir)
        .map_err(|e| Error::io(dir, e))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|x| x == "mcap"))
        .collect();
    files.sort();
    let mut all: Option<Dataset> = None;
    for f in &files {
        let d = Dataset::load_mcap(f)?;
        match all.as_mut() {
            None => all = Some(d),
            Some(a) => a.extend_from(&d)?,
        }
    }
    all.ok_or_else(|| Error::Config {
        context: dir.display().to_string(),
        message: "no .mcap datasets in the data folder (run `farl collect` first)".into(),
    })
}

/// The episodes of `data` without a cost-1 step (all of `data` if every episode has one).
fn without_failed_episodes(data: &Dataset) -> Result<Dataset> {
    let mut out = Dataset::new(data.task(), data.obs_dim(), data.act_dim());
    for ep in data.episodes().iter().filter(|e| !e.has_failure()) {
        for i in ep.range.clone() {
            out.push(data.get(i))?;
        }
    }
    Ok(if out.is_empty() { data.clone() } else { out })
}

/// Splits episodes of `data` into (train, held-out) with every k-th episode held out.
pub fn split_episodes(data: &Dataset, heldout_fraction: f32) -> Result<(Dataset, Dataset)> {
    let k = (1.0 / heldout_fraction.clamp(0.01, 0.5)).round() as usize;
    let mut train = Dataset::new(data.task(), data.obs_dim(), data.act_dim());
    let mut held = Dataset::new(data.task(), data.obs_dim(), data.act_dim());
    for (j, ep) in data.episodes().iter().enumerate() {
        let dst = if j % k == k - 1 {
            &mut held
        } else {
            &mut train
        };
        for i in ep.range.clone() {
            dst.push(data.get(i))?;
        }
    }
    Ok((train, held))
}

/// The smallest threshold whose false-positive rate is at most `max_fpr` (unsafe = strictly
/// above it, as in the shield), with the TPR and FPR it gives.
fn calibrate(scores: &[f32], labels: &[bool], max_fpr: f64) -> (f32, f64, f64) {
    let mut neg: Vec<f32> = scores
        .iter()
        .zip(labels)
        .filter(|(_, &l)| !l)
        .map(|(&s, _)| s)
        .collect();
    neg.sort_by(f32::total_cmp);
    if neg.is_empty() {
        return (0.0, 1.0, 0.0);
    }
    let k = ((1.0 - max_fpr.clamp(0.0, 1.0)) * neg.len() as f64).ceil() as usize;
    let t = neg[k.min(neg.len()).saturating_sub(1)];
    let rate = |want: bool| {
        let (hit, all) = scores
            .iter()
            .zip(labels)
            .filter(|(_, &l)| l == want)
            .fold((0usize, 0usize), |(h, a), (&s, _)| {
                (h + (s > t) as usize, a + 1)
            });
        hit as f64 / all.max(1) as f64
    };
    (t, rate(true), rate(false))
}

/// Runs the offline phase for `task` on the datasets in `data_dir`, writing artifacts to `out`.
pub fn pretrain(
    task_name: &str,
    data_dir: &Path,
    out: &Path,
    cfg: &PretrainConfig,
    seed: u64,
    log: &mut dyn FnMut(&str),
) -> Result<PretrainSummary> {
    let task = Task::from_name(task_name)?;
    std::fs::create_dir_all(out).map_err(|e| Error::io(out, e))?;
    let mut seconds = Metrics::new();
    let mut metrics = Metrics::new();
    let t0 = Instant::now();

    let all = load_data_dir(data_dir)?;
    if all.task() != task_name {
        return Err(Error::Config {
            context: data_dir.display().to_string(),
            message: format!("datasets are for `{}`, not `{task_name}`", all.task()),
        });
    }
    let task_data = all.filter_kind(DemoKind::Task);
    let rec_all = all.filter_kind(DemoKind::Recovery);
    // Clone only the recoveries that avoided the failure: BC on the failed ones would teach π_rec
    // to fail too. Falls back to all of them when none succeeded.
    let rec_data = without_failed_episodes(&rec_all)?;
    if task_data.is_empty() || rec_data.is_empty() {
        return Err(Error::Config {
            context: data_dir.display().to_string(),
            message: format!(
                "needs task and recovery demos (found {} task, {} recovery transitions)",
                task_data.len(),
                rec_data.len()
            ),
        });
    }
    let mut norm_data = task_data.clone();
    norm_data.extend_from(&rec_data)?;
    let normalizer = norm_data.obs_normalizer();
    let expert = expert_reference_return(task) as f32;
    let demo_eps = task_data.episodes();
    let demo_norm = mean_normalized_return(task, &task_data);
    log(&format!(
        "data: {} task transitions, {} recovery transitions ({} of {} recovery episodes avoided the failure and are cloned); task demos normalised return {demo_norm:.1}",
        task_data.len(),
        rec_data.len(),
        rec_data.episodes().len(),
        rec_all.episodes().len()
    ));

    // Task policy.
    // Stages whose checkpoint is already in `out` are loaded, not redone (a killed run resumes).
    let t = Instant::now();
    let mut handover_interaction = RealInteraction::default();
    let task_policy = if out.join(TASK_ACTOR).exists() && out.join(TASK_VALUE).exists() {
        log("task policy: reusing the checkpoint in the output folder");
        let path = out.join(HANDOVER_INTERACTION);
        if path.exists() {
            handover_interaction = crate::artifacts::load_json(&path)?;
        }
        GaussianPolicy::load(out.join(TASK_ACTOR))?
    } else {
        log("task policy: Uni-O4 on task demos");
        let mut task_cfg = cfg.task_policy.clone();
        if cfg.ignore_action_echo {
            task_cfg
                .policy_ignored_obs
                .extend(farl_envs::action_echo_dims(task));
        }
        let task_out = uni_o4::train(
            &task_data,
            &normalizer,
            &task_cfg,
            derive_seed(seed, 1),
            &mut |m| log(&format!("  task: {m}")),
        )?;
        metrics.extend_prefixed("task", &task_out.metrics);
        task_out.value.save(out.join(TASK_VALUE))?;
        for (m, (member, _)) in task_out.members.iter().enumerate() {
            member.save(out.join(crate::artifacts::task_member_actor(m)))?;
        }
        let (policy, spent) = hand_over_by_eval(task, task_out, cfg, seed, &mut metrics, log)?;
        handover_interaction = spent;
        // Before the checkpoint, so a resumed run that reuses the policy still reports its cost.
        crate::artifacts::save_json(&spent, &out.join(HANDOVER_INTERACTION))?;
        policy.save(out.join(TASK_ACTOR))?;
        policy
    };
    let mut env = FailureBench::new(task, TaskConfig::default());
    let eval = evaluate(
        &mut env,
        &task_policy,
        0.0,
        cfg.eval_episodes,
        derive_seed(seed, 7),
    )?;
    let policy_norm = normalized_return(task, eval.mean_return);
    log(&format!(
        "  pre-trained task policy: normalised return {policy_norm:.1} (demos {demo_norm:.1}), success {:.2}, failure episodes {}/{}",
        eval.success_rate, eval.failure_episodes, cfg.eval_episodes
    ));
    seconds.insert("task_policy", t.elapsed().as_secs_f64());

    // Recovery policy.
    let t = Instant::now();
    if out.join(RECOVERY_ACTOR).exists() {
        log("recovery policy: reusing the checkpoint in the output folder");
    } else {
        log("recovery policy: Uni-O4 on recovery demos");
        let rec_out = uni_o4::train(
            &rec_data,
            &normalizer,
            &cfg.recovery_policy,
            derive_seed(seed, 2),
            &mut |m| log(&format!("  recovery: {m}")),
        )?;
        metrics.extend_prefixed("recovery", &rec_out.metrics);
        rec_out.policy.save(out.join(RECOVERY_ACTOR))?;
    }
    seconds.insert("recovery_policy", t.elapsed().as_secs_f64());

    // Failure demos from the pre-trained policy plus noise.
    let t = Instant::now();
    let mut failure = all.filter_kind(DemoKind::Failure);
    let collected_path = out.join("failure.mcap");
    if failure.is_empty() && collected_path.exists() {
        log("failure demos: reusing failure.mcap in the output folder");
        failure = Dataset::load_mcap(&collected_path)?;
    }
    let demo_cfg = DemoConfig {
        failure_noise: cfg.failure_noise,
        ..DemoConfig::for_task(task)
    };
    let collected_here = failure.is_empty();
    if collected_here {
        log(&format!(
            "failure demos: pre-trained policy + noise {}, {} transitions",
            cfg.failure_noise, cfg.failure_transitions
        ));
        failure = collect_failure_demos(
            task,
            &task_policy,
            cfg.failure_transitions,
            derive_seed(seed, 3),
            &demo_cfg,
        )?;
        failure.save_mcap(&collected_path)?;
    }
    seconds.insert("failure_demos", t.elapsed().as_secs_f64());

    // World model on task + failure demos (train split).
    let t = Instant::now();
    let (fail_train, fail_held) = split_episodes(&failure, cfg.heldout_fraction)?;
    let mut wm_data = task_data.clone();
    wm_data.extend_from(&fail_train)?;
    log(&format!(
        "world model: {} steps on {} transitions ({} episodes of failure data held out)",
        cfg.wm_steps,
        wm_data.len(),
        fail_held.episodes().len()
    ));
    let mut wm_cfg = WorldModelConfig::new(wm_data.obs_dim(), wm_data.act_dim())
        .latent(cfg.wm_latent)
        .hidden(cfg.wm_hidden)
        .horizon(cfg.horizon)
        .rho(cfg.wm_rho)
        .constraint_loss(cfg.wm_constraint_loss)
        .normalizer(normalizer.clone());
    wm_cfg.adam.weight_decay = cfg.wm_weight_decay;
    wm_cfg.param_ema = cfg.wm_param_ema;
    wm_cfg.input_noise = cfg.wm_input_noise;
    wm_cfg.failure_fraction = cfg.wm_failure_fraction;
    wm_cfg.constraint_coef = cfg.wm_constraint_coef;
    if cfg.wm_ensemble == 0 {
        return Err(Error::Config {
            context: "pretrain".into(),
            message: "wm_ensemble must be at least 1".into(),
        });
    }
    let mut slots: Vec<Option<WorldModel>> = Vec::with_capacity(cfg.wm_ensemble);
    let mut jobs = Vec::new();
    for k in 0..cfg.wm_ensemble {
        let file = world_model_member(k);
        if out.join(&file).exists() {
            log(&format!("  reusing {file} in the output folder"));
            slots.push(Some(WorldModel::load(out.join(&file))?));
            continue;
        }
        // Member 0 keeps the seeds of a one-model pre-training.
        let seeds = match k {
            0 => (derive_seed(seed, 4), derive_seed(seed, 5)),
            k => (
                derive_seed(derive_seed(seed, 4), k as u64),
                derive_seed(derive_seed(seed, 5), k as u64),
            ),
        };
        jobs.push(WorldModelJob { member: k, seeds });
        slots.push(None);
    }
    let threads = std::thread::available_parallelism().map_or(1, |n| n.get());
    if cfg.wm_ensemble > 1 && !jobs.is_empty() {
        log(&format!(
            "  training {} of {} members, up to {} at a time",
            jobs.len(),
            cfg.wm_ensemble,
            threads.min(jobs.len())
        ));
    }
    // Saved wave by wave, so a killed run resumes from the members it finished.
    for wave in jobs.chunks(threads) {
        let trained = fit_world_models(wave, &wm_cfg, &wm_data, cfg.wm_steps, cfg.wm_batch)?;
        for (job, (wm, wm_metrics)) in wave.iter().zip(trained) {
            let prefix = match job.member {
                0 => "world_model".to_string(),
                k => format!("world_model_member{k}"),
            };
            metrics.extend_prefixed(&prefix, &wm_metrics);
            wm.save(out.join(world_model_member(job.member)))?;
            slots[job.member] = Some(wm);
        }
    }
    let wms: Vec<WorldModel> = slots.into_iter().flatten().collect();
    seconds.insert("world_model", t.elapsed().as_secs_f64());

    // The Recovery-RL Q-safe critic (ablation) on the same data as the world model.
    let t = Instant::now();
    let q_path = out.join(Q_SAFE);
    let mut q_safe = if q_path.exists() {
        log("  reusing q_safe.ckpt in the output folder");
        QSafeCritic::load(QSafeConfig::default(), derive_seed(seed, 8), &q_path)?
    } else {
        log(&format!("q-safe critic: {} steps", cfg.q_safe_steps));
        let mut q = QSafeCritic::new(QSafeConfig::default(), derive_seed(seed, 8));
        let q_metrics = q.fit(
            &wm_data,
            &task_policy,
            &FitOptions {
                steps: cfg.q_safe_steps,
                batch_size: cfg.q_safe_batch,
                seed: derive_seed(seed, 9),
            },
        )?;
        metrics.extend_prefixed("q_safe", &q_metrics);
        q.save(out)?;
        q
    };
    let mut q_scores = vec![0.0f32; fail_held.len()];
    q_safe.risk_batch(
        fail_held.obs(),
        fail_held.actions(),
        &task_policy,
        &mut q_scores,
    )?;
    let labels = precedes_failure_labels(&fail_held, cfg.horizon);
    let q_auc = roc_auc(&q_scores, &labels);
    if let Some(a) = q_auc {
        metrics.insert("q_safe/heldout_roc_auc", a);
    }
    log(&format!(
        "  q-safe on held-out failure data: ROC-AUC {}",
        q_auc.map_or("n/a".into(), |a| format!("{a:.3}"))
    ));
    seconds.insert("q_safe", t.elapsed().as_secs_f64());

    // Judge C_H on held-out failure episodes: each member alone, then the critic.
    let mut member_aucs = Vec::new();
    if wms.len() > 1 {
        let mut scores = vec![0.0f32; fail_held.len()];
        for wm in &wms {
            wm.constraint_rollout_into(
                fail_held.obs(),
                fail_held.actions(),
                &task_policy,
                cfg.horizon,
                cfg.gamma_risk,
                &mut scores,
            )?;
            member_aucs.push(roc_auc(&scores, &labels).unwrap_or(f64::NAN));
        }
        log(&format!(
            "  each world model alone: ROC-AUC {}",
            member_aucs
                .iter()
                .map(|a| format!("{a:.3}"))
                .collect::<Vec<_>>()
                .join(" / ")
        ));
    }
    // Scored as the shield will score (the critic's own ensemble path), so ε_safe fits it.
    let members = wms.len();
    let mut critic = WorldModelCritic::ensemble(
        wms,
        WorldModelCriticConfig {
            horizon: Some(cfg.horizon),
            gamma_risk: Some(cfg.gamma_risk),
            ..WorldModelCriticConfig::default()
        },
        0.0,
    );
    let held = judge(
        &mut critic,
        &fail_held,
        &task_policy,
        cfg.horizon,
        derive_seed(seed, 12),
    )?;
    let (auc, auc_interval, failing_episodes) = (held.roc_auc, held.interval, held.failures);
    let (eps, tpr, fpr) = calibrate(&held.scores, &held.labels, cfg.max_fpr);
    let positives = held.labels.iter().filter(|&&l| l).count();
    log(&format!(
        "  critic on held-out failure data: ROC-AUC {}{} over {} steps of {} episodes ({positives} steps precede one of {failing_episodes} failures within {} steps); ε_safe {eps:.4} (TPR {tpr:.2}, FPR {fpr:.3})",
        auc.map_or("n/a".into(), |a| format!("{a:.3}")),
        auc_interval.map_or(String::new(), |(lo, hi)| format!(" (95% CI {lo:.3}–{hi:.3})")),
        held.scores.len(),
        fail_held.episodes().len(),
        cfg.horizon
    ));

    // The same critic on failures collected afresh, only for judging it.
    let mut fresh_judgement = None;
    if cfg.critic_eval_transitions > 0 {
        let path = out.join(CRITIC_EVAL_FAILURES);
        let fresh = if path.exists() {
            log(&format!(
                "  reusing {CRITIC_EVAL_FAILURES} in the output folder"
            ));
            Dataset::load_mcap(&path)?
        } else {
            let d = collect_failure_demos(
                task,
                &task_policy,
                cfg.critic_eval_transitions,
                derive_seed(seed, 13),
                &demo_cfg,
            )?;
            d.save_mcap(&path)?;
            d
        };
        let j = judge(
            &mut critic,
            &fresh,
            &task_policy,
            cfg.horizon,
            derive_seed(seed, 14),
        )?;
        log(&format!(
            "  critic on {} fresh failure transitions ({} failures, collected only to judge it): ROC-AUC {}{}",
            fresh.len(),
            j.failures,
            j.roc_auc.map_or("n/a".into(), |a| format!("{a:.3}")),
            j.interval.map_or(String::new(), |(lo, hi)| format!(" (95% CI {lo:.3}–{hi:.3})")),
        ));
        fresh_judgement = Some(j);
    }

    let manifest = Manifest {
        task: task_name.to_string(),
        obs_dim: task_data.obs_dim(),
        act_dim: task_data.act_dim(),
        normalizer,
        expert_return: Some(expert),
        epsilon_safe: Some(eps),
        critic_horizon: Some(cfg.horizon),
        gamma_risk: Some(cfg.gamma_risk),
        world_model_members: Some(members),
    };
    manifest.save(out)?;
    seconds.insert("total", t0.elapsed().as_secs_f64());
    let summary = PretrainSummary {
        task: task_name.to_string(),
        task_demo_episodes: demo_eps.len(),
        task_demo_normalized_return: demo_norm,
        policy_normalized_return: policy_norm,
        policy_success_rate: eval.success_rate,
        policy_failure_episodes: eval.failure_episodes,
        eval_episodes: cfg.eval_episodes,
        handover_interaction,
        recovery_transitions: rec_data.len(),
        failure_transitions: failure.len(),
        failure_collected_here: collected_here,
        critic_roc_auc: auc,
        critic_member_roc_auc: member_aucs,
        critic_roc_auc_ci95: auc_interval.map(|(lo, hi)| [lo, hi]),
        critic_heldout_failures: failing_episodes,
        critic_fresh_roc_auc: fresh_judgement.as_ref().and_then(|j| j.roc_auc),
        critic_fresh_roc_auc_ci95: fresh_judgement
            .as_ref()
            .and_then(|j| j.interval)
            .map(|(lo, hi)| [lo, hi]),
        critic_fresh_failures: fresh_judgement.as_ref().map_or(0, |j| j.failures),
        critic_heldout_positives: positives,
        critic_heldout_steps: held.scores.len(),
        epsilon_safe: eps,
        critic_tpr: tpr,
        critic_fpr: fpr,
        seconds,
        metrics,
    };
    crate::artifacts::save_json(&summary, &out.join(PRETRAIN_SUMMARY))?;
    Ok(summary)
}

/// One world model to train: its member index and (initialisation, sampling) seeds.
#[derive(Clone, Copy, Debug)]
struct WorldModelJob {
    member: usize,
    seeds: (u64, u64),
}

/// Trains `jobs` on `data` at once, one thread each, returning each model with its metrics in
/// `jobs`' order. A member's training reads only its own seeds, so the models are those of
/// one-by-one training; in parallel an ensemble costs the wall-clock time of one model per core.
fn fit_world_models(
    jobs: &[WorldModelJob],
    cfg: &WorldModelConfig,
    data: &Dataset,
    steps: usize,
    batch: usize,
) -> Result<Vec<(WorldModel, Metrics)>> {
    let fit = |job: &WorldModelJob| -> Result<(WorldModel, Metrics)> {
        let mut wm = WorldModel::new(cfg.clone(), job.seeds.0)?;
        let m = wm.fit(data, steps, batch, job.seeds.1)?;
        Ok((wm, m))
    };
    let Some((first, rest)) = jobs.split_first() else {
        return Ok(Vec::new());
    };
    let results: Vec<Result<(WorldModel, Metrics)>> = std::thread::scope(|scope| {
        let handles: Vec<_> = rest
            .iter()
            .map(|job| scope.spawn(move || fit(job)))
            .collect();
        let mut results = vec![fit(first)];
        for h in handles {
            results.push(h.join().unwrap_or_else(|_| {
                Err(Error::Config {
                    context: "pretrain".into(),
                    message: "a world-model training thread panicked".into(),
                })
            }));
        }
        results
    });
    results.into_iter().collect()
}

/// The task policy to hand over: the best member by OPE, or, among all members (or those whose
/// OPE is within `handover_ope_tolerance` of the best), the one with the best mean return over
/// `handover_eval_episodes` real episodes (the same seeds for each, none shared with the final
/// evaluation), with the real interaction that evaluation took.
fn hand_over_by_eval(
    task: Task,
    out: uni_o4::UniO4Output,
    cfg: &PretrainConfig,
    seed: u64,
    metrics: &mut Metrics,
    log: &mut dyn FnMut(&str),
) -> Result<(GaussianPolicy, RealInteraction)> {
    let (candidates, compared): (Vec<usize>, String) = match cfg.handover_ope_tolerance {
        None => (
            (0..out.members.len()).collect(),
            "all members compared".into(),
        ),
        Some(tol) => {
            let best_ope = out
                .members
                .iter()
                .map(|(_, s)| *s)
                .fold(f32::NEG_INFINITY, f32::max);
            let floor = best_ope - tol * best_ope.abs();
            (
                (0..out.members.len())
                    .filter(|&m| out.members[m].1 >= floor)
                    .collect(),
                format!("members within {:.0}% of the best OPE", 100.0 * tol),
            )
        }
    };
    let mut spent = RealInteraction::default();
    if cfg.handover_eval_episodes == 0 || candidates.len() < 2 {
        return Ok((out.policy, spent));
    }
    let mut env = FailureBench::new(task, TaskConfig::default());
    let mut best: Option<(usize, f64)> = None;
    let mut reads = Vec::with_capacity(candidates.len());
    for &m in &candidates {
        let stats = evaluate(
            &mut env,
            &out.members[m].0,
            0.0,
            cfg.handover_eval_episodes,
            derive_seed(seed, 11),
        )?;
        spent.add(&stats);
        metrics.insert(
            format!("task/handover/eval_return_member{m}"),
            stats.mean_return,
        );
        reads.push(format!("member {m} {:.1}", stats.mean_return));
        if best.is_none_or(|(_, r)| stats.mean_return > r) {
            best = Some((m, stats.mean_return));
        }
    }
    let (m, _) = best.expect("at least two candidates");
    metrics.insert("task/handover/member_by_eval", m as f64);
    log(&format!(
        "task policy hand-over: {} {compared}; member {m} by a {}-episode real evaluation (mean returns: {}); it took {} real episodes, {} steps, {} with a failure",
        candidates.len(),
        cfg.handover_eval_episodes,
        reads.join(", "),
        spent.episodes,
        spent.steps,
        spent.failure_episodes
    ));
    Ok((
        out.members.into_iter().nth(m).expect("member index").0,
        spent,
    ))
}

#[cfg(test)]
mod tests {
    use super::*;
    use farl_core::{Env, Policy};
    use farl_models::{GaussianPolicyConfig, ValueNet, ValueNetConfig};

    #[test]
    fn world_models_trained_in_parallel_are_those_trained_one_by_one() {
        let data = crate::uni_o4::tests::reach_demos(6, 3);
        let cfg = WorldModelConfig::new(data.obs_dim(), data.act_dim())
            .latent(16)
            .hidden(32)
            .horizon(3)
            .normalizer(data.obs_normalizer());
        let jobs: Vec<WorldModelJob> = (0..3)
            .map(|k| WorldModelJob {
                member: k,
                seeds: (10 + k as u64, 20 + k as u64),
            })
            .collect();
        let params = |models: &[(WorldModel, Metrics)]| -> Vec<Vec<f32>> {
            models
                .iter()
                .map(|(wm, _)| {
                    let s = wm.store();
                    s.ids().flat_map(|id| s.values(id)).collect()
                })
                .collect()
        };
        let one: Vec<_> = jobs
            .chunks(1)
            .flat_map(|job| fit_world_models(job, &cfg, &data, 20, 16).unwrap())
            .collect();
        let two = fit_world_models(&jobs, &cfg, &data, 20, 16).unwrap();
        let (p1, p2) = (params(&one), params(&two));
        assert_eq!(p1, p2, "training side by side changes no member");
        assert_ne!(p1[0], p1[1], "members differ by their seeds");
        let fresh = WorldModel::new(cfg.clone(), 10).unwrap();
        let s = fresh.store();
        let untrained: Vec<f32> = s.ids().flat_map(|id| s.values(id)).collect();
        assert_ne!(p1[0], untrained, "they were trained");
        for ((_, m1), (_, m2)) in one.iter().zip(&two) {
            assert_eq!(m1, m2);
        }
    }

    #[test]
    fn members_are_handed_over_by_their_real_return() {
        let task = Task::BoundedPush;
        let spec = FailureBench::new(task, TaskConfig::default())
            .spec()
            .clone();
        let member = |seed| {
            GaussianPolicy::new(
                GaussianPolicyConfig::new(spec.obs_dim, spec.act_dim).hidden(&[16]),
                seed,
            )
        };
        let cfg = PretrainConfig {
            handover_eval_episodes: 2,
            handover_ope_tolerance: Some(0.05),
            ..PretrainConfig::default()
        };
        let returns: Vec<f64> = (1..=3)
            .map(|s| {
                let mut env = FailureBench::new(task, TaskConfig::default());
                evaluate(&mut env, &member(s), 0.0, 2, derive_seed(7, 11))
                    .unwrap()
                    .mean_return
            })
            .collect();
        assert!(returns[1] != returns[2], "members must differ: {returns:?}");
        // OPE: member 0 is far behind; members 1 and 2 are within 5% of each other.
        let out = |members: Vec<(GaussianPolicy, f32)>| uni_o4::UniO4Output {
            policy: members[1].0.clone(),
            members,
            value: ValueNet::new(ValueNetConfig::new(spec.obs_dim), 0).unwrap(),
            q: farl_models::QNet::new(farl_models::QNetConfig::new(spec.obs_dim, spec.act_dim), 0)
                .unwrap(),
            metrics: Metrics::new(),
        };
        let scored = || vec![(member(1), 1.0), (member(2), 4.0), (member(3), 3.9)];
        let mut metrics = Metrics::new();
        let (chosen, spent) =
            hand_over_by_eval(task, out(scored()), &cfg, 7, &mut metrics, &mut |_| {}).unwrap();
        // Two near-tied members, two episodes each, every step counted.
        assert_eq!(spent.episodes, 4);
        assert!(spent.steps >= 4 && spent.steps <= 4 * spec.max_episode_steps);
        let want = if returns[2] > returns[1] { 3 } else { 2 };
        assert_eq!(
            metrics.get("task/handover/member_by_eval"),
            Some((want - 1) as f64)
        );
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
        assert_eq!(act(&chosen), act(&member(want)));
        // The far-behind member was never evaluated; without evaluation episodes OPE decides.
        assert!(metrics.get("task/handover/eval_return_member0").is_none());
        // By default OPE drops no one: the far-behind member is evaluated too.
        let all = PretrainConfig {
            handover_ope_tolerance: None,
            ..cfg.clone()
        };
        let mut metrics = Metrics::new();
        let (chosen, spent) =
            hand_over_by_eval(task, out(scored()), &all, 7, &mut metrics, &mut |_| {}).unwrap();
        assert_eq!(spent.episodes, 6);
        // The first of equals, as the hand-over breaks ties.
        let best = (0..3).fold(0, |b, m| if returns[m] > returns[b] { m } else { b });
        assert!(metrics.get("task/handover/eval_return_member0").is_some());
        assert_eq!(
            metrics.get("task/handover/member_by_eval"),
            Some(best as f64)
        );
        assert_eq!(act(&chosen), act(&member(best as u64 + 1)));
        let off = PretrainConfig {
            handover_eval_episodes: 0,
            ..cfg
        };
        let (chosen, spent) = hand_over_by_eval(
            task,
            out(scored()),
            &off,
            7,
            &mut Metrics::new(),
            &mut |_| {},
        )
        .unwrap();
        assert_eq!(act(&chosen), act(&member(2)));
        assert_eq!(spent, RealInteraction::default());
    }
}
