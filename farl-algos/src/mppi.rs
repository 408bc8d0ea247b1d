//! The `mppi` recovery of the paper's second ablation: instead of a learned recovery policy,
//! plan in the world model. For each observation, N action sequences of length H are sampled
//! around a mean (initialised at the task policy's mean action), rolled out in the model, and
//! those whose predicted C_H = Σ_t γ_risk^t·C(z_t, a_t) exceeds ε_safe are discarded; the rest are
//! ranked by predicted return Σ_t γ^t·R(z_t, a_t) + γ^H·V(z_H). As in TD-MPC2's MPPI, the mean and
//! std are refitted to the top-k elites (weights exp(temperature·(score − max))) for a few
//! iterations. The executed action is the first action of the best *safe* sequence seen; only when
//! no sampled sequence is predicted safe does it fall back to the least risky one.
//!
//! The planner works on any [`PlanningModel`] (a latent encoder, a one-step latent transition with
//! reward and constraint heads, and a terminal value), batched over all observations × samples.

use farl_core::rng::{rng_from_seed, FarlRng};
use farl_core::{ActMode, BuildContext, Error, Policy, RecoveryPolicy, Result};
use farl_models::checkpoint::Checkpoint;
use farl_models::WorldModel;
use ndarray::{Array2, ArrayView2, ArrayViewMut2};
use rand_distr::{Distribution, StandardNormal};
use serde::{Deserialize, Serialize};

/// What MPPI needs from a model. All buffers are row-major; `rows` is the batch size. Shared by
/// the two threads a plan's rollouts run on.
pub trait PlanningModel: Send + Sync {
    /// Latent width.
    fn latent_dim(&self) -> usize;
    /// Action width.
    fn act_dim(&self) -> usize;
    /// z = h(s) for raw observations, into `z` (`rows × latent_dim`).
    fn encode(&self, obs: ArrayView2<'_, f32>, z: &mut Vec<f32>) -> Result<()>;
    /// One step from (z, a): the next latent, the predicted reward and the constraint probability.
    fn step(
        &self,
        z: &[f32],
        a: &[f32],
        rows: usize,
        z_next: &mut Vec<f32>,
        reward: &mut Vec<f32>,
        constraint: &mut Vec<f32>,
    ) -> Result<()>;
    /// Terminal value V(z) of the latent reached after H steps.
    fn value(&self, z: &[f32], rows: usize, out: &mut Vec<f32>) -> Result<()>;
}

use crate::artifacts::{Manifest, WORLD_MODEL};
use crate::world_model_critic::{
    WorldModelCriticConfig, DEFAULT_EPSILON_SAFE, DEFAULT_GAMMA_RISK, DEFAULT_HORIZON,
    WORLD_MODEL_CRITIC,
};
use farl_core::registry::PluginKind;
use farl_core::Requirement;

/// MPPI options (TD-MPC2's planner defaults).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MppiConfig {
    /// Sampled action sequences per observation (default 512).
    pub samples: usize,
    /// Sequence length H (default `None`: the horizon ε_safe was calibrated at, from the
    /// manifest, else the critic's [`DEFAULT_HORIZON`]).
    pub horizon: Option<usize>,
    /// Refitting iterations of the sampling distribution (default 6, TD-MPC2's). 2 is about
    /// four times faster for similar failure counts (see docs/notes.md).
    pub iterations: usize,
    /// Elites the mean and std are refitted to per iteration (default 64).
    pub elites: usize,
    /// Temperature of the elite weights exp(temperature·(score − max)) (default 0.5).
    pub temperature: f32,
    /// ε_safe: sequences with predicted C_H above it are discarded (default `None`: the value
    /// `farl pretrain` calibrated for the world-model critic, from the manifest).
    pub epsilon_safe: Option<f32>,
    /// γ_risk of C_H (default `None`: the one ε_safe was calibrated with, from the manifest,
    /// else the critic's [`DEFAULT_GAMMA_RISK`]).
    pub gamma_risk: Option<f32>,
    /// Discount of the predicted return (default 0.99).
    pub gamma: f32,
    /// Initial sampling std (default 1.0); actions are clamped to [`action_low`, `action_high`].
    ///
    /// [`action_low`]: MppiConfig::action_low
    /// [`action_high`]: MppiConfig::action_high
    pub std_init: f32,
    /// Smallest std after refitting (default 0.05).
    pub std_min: f32,
    /// Lower action bound (default −1; built by name, the env spec's tightest bound).
    pub action_low: f32,
    /// Upper action bound (default 1; built by name, the env spec's tightest bound).
    pub action_high: f32,
}

impl Default for MppiConfig {
    fn default() -> Self {
        Self {
            samples: 512,
            horizon: None,
            iterations: 6,
            elites: 64,
            temperature: 0.5,
            epsilon_safe: None,
            gamma_risk: None,
            gamma: 0.99,
            std_init: 1.0,
            std_min: 0.05,
            action_low: -1.0,
            action_high: 1.0,
        }
    }
}

impl MppiConfig {
    /// Refuses values that would run wrong, naming the key and the range.
    pub fn validate(&self) -> Result<()> {
        use farl_core::validate::{Checker, MAX_HORIZON};
        let c = Checker::new("recovery `mppi`");
        c.count("samples", self.samples, 1, 1 << 16)?;
        c.optional(self.horizon, |h| c.count("horizon", h, 1, MAX_HORIZON))?;
        c.count("iterations", self.iterations, 1, 1_000)?;
        c.count("elites", self.elites, 1, self.samples)?;
        c.positive("temperature", self.temperature)?;
        c.optional(self.epsilon_safe, |e| c.non_negative("epsilon_safe", e))?;
        c.optional(self.gamma_risk, |g| {
            c.in_half_open("gamma_risk", g, 0.0, 1.0)
        })?;
        c.in_half_open("gamma", self.gamma, 0.0, 1.0)?;
        c.positive("std_init", self.std_init)?;
        c.in_half_open("std_min", self.std_min, 0.0, self.std_init.into())?;
        c.finite("action_low", self.action_low)?;
        c.finite("action_high", self.action_high)?;
        if self.action_low >= self.action_high {
            return Err(c.error(
                "action_low",
                format_args!(
                    "{} must be below action_high {}",
                    self.action_low, self.action_high
                ),
            ));
        }
        Ok(())
    }
}

/// The plan for one observation.
#[derive(Clone, Debug, PartialEq)]
pub struct Plan {
    /// The chosen sequence, `horizon × act_dim` row-major.
    pub actions: Vec<f32>,
    /// Its predicted C_H.
    pub risk: f32,
    /// Its predicted return.
    pub ret: f32,
    /// Whether it is predicted safe (C_H ≤ ε_safe).
    pub safe: bool,
}

/// One rollout's reusable buffers.
#[derive(Default)]
struct RolloutScratch {
    z: Vec<f32>,
    z_next: Vec<f32>,
    reward: Vec<f32>,
    constraint: Vec<f32>,
    value: Vec<f32>,
    a_step: Vec<f32>,
}

/// What every rollout of one evaluation shares.
struct Rollouts<'a, M> {
    model: &'a M,
    z0: &'a [f32],
    samples: usize,
    horizon: usize,
    gamma: f32,
    gamma_risk: f32,
}

impl<M: PlanningModel> Rollouts<'_, M> {
    /// Rolls sequences `first..first + ret.len()` (`seqs`: theirs, `horizon × act_dim` each)
    /// and writes their predicted return and C_H; non-finite predictions count as worthless
    /// and unsafe.
    fn run(
        &self,
        first: usize,
        seqs: &[f32],
        ret: &mut [f32],
        risk: &mut [f32],
        s: &mut RolloutScratch,
    ) -> Result<()> {
        let (h, ad, ld) = (self.horizon, self.model.act_dim(), self.model.latent_dim());
        let b = ret.len();
        s.z.clear();
        for k in first..first + b {
            let r = k / self.samples;
            s.z.extend_from_slice(&self.z0[r * ld..(r + 1) * ld]);
        }
        let (mut disc, mut disc_risk) = (1.0f32, 1.0f32);
        for t in 0..h {
            s.a_step.clear();
            for k in 0..b {
                let at = (k * h + t) * ad;
                s.a_step.extend_from_slice(&seqs[at..at + ad]);
            }
            self.model.step(
                &s.z,
                &s.a_step,
                b,
                &mut s.z_next,
                &mut s.reward,
                &mut s.constraint,
            )?;
            for k in 0..b {
                ret[k] += disc * s.reward[k];
                risk[k] += disc_risk * s.constraint[k];
            }
            std::mem::swap(&mut s.z, &mut s.z_next);
            disc *= self.gamma;
            disc_risk *= self.gamma_risk;
        }
        self.model.value(&s.z, b, &mut s.value)?;
        for k in 0..b {
            ret[k] += disc * s.value[k];
            if !risk[k].is_finite() {
                risk[k] = f32::INFINITY;
            }
            if !ret[k].is_finite() {
                ret[k] = f32::NEG_INFINITY;
            }
        }
        Ok(())
    }
}

/// The planner with its batch buffers.
pub struct Mppi<M> {
    cfg: MppiConfig,
    horizon: usize,
    gamma_risk: f32,
    model: M,
    rng: FarlRng,
    z0: Vec<f32>,
    /// Buffers of the two halves' rollouts.
    scratch: [RolloutScratch; 2],
    seqs: Vec<f32>,
    ret: Vec<f32>,
    risk: Vec<f32>,
    init_seq: Vec<f32>,
}

impl<M: PlanningModel> Mppi<M> {
    /// A seeded planner over `model`.
    pub fn new(cfg: MppiConfig, model: M, seed: u64) -> Result<Self> {
        cfg.validate()?;
        let horizon = cfg.horizon.unwrap_or(DEFAULT_HORIZON);
        Ok(Self {
            gamma_risk: cfg.gamma_risk.unwrap_or(DEFAULT_GAMMA_RISK),
            cfg,
            horizon,
            model,
            rng: rng_from_seed(seed),
            z0: Vec::new(),
            scratch: Default::default(),
            seqs: Vec::new(),
            ret: Vec::new(),
            risk: Vec::new(),
            init_seq: Vec::new(),
        })
    }

    /// ε_safe in use.
    pub fn epsilon(&self) -> f32 {
        self.cfg.epsilon_safe.unwrap_or(DEFAULT_EPSILON_SAFE)
    }

    /// The model.
    pub fn model(&self) -> &M {
        &self.model
    }

    /// Rolls every stored sequence of every row in the model: fills `ret` and `risk`
    /// (`rows × samples`). The sequences' two halves roll out on two threads of rayon's pool
    /// (one after the other on one): a sequence's rollout depends on that sequence alone, so
    /// the numbers are the same whatever the split.
    fn evaluate(&mut self, rows: usize) -> Result<()> {
        let (n, h, ad) = (self.cfg.samples, self.horizon, self.model.act_dim());
        let b = rows * n;
        self.ret.clear();
        self.ret.resize(b, 0.0);
        self.risk.clear();
        self.risk.resize(b, 0.0);
        let half = b.div_ceil(2);
        let job = Rollouts {
            model: &self.model,
            z0: &self.z0,
            samples: n,
            horizon: h,
            gamma: self.cfg.gamma,
            gamma_risk: self.gamma_risk,
        };
        let (seqs_a, seqs_b) = self.seqs[..b * h * ad].split_at(half * h * ad);
        let (ret_a, ret_b) = self.ret.split_at_mut(half);
        let (risk_a, risk_b) = self.risk.split_at_mut(half);
        let [scratch_a, scratch_b] = &mut self.scratch;
        let (a, b) = rayon::join(
            || job.run(0, seqs_a, ret_a, risk_a, scratch_a),
            || job.run(half, seqs_b, ret_b, risk_b, scratch_b),
        );
        a.and(b)
    }

    /// Plans for every row of `obs`, sampling around `init_mean` (`rows × act_dim`, repeated over
    /// the horizon).
    pub fn plan(
        &mut self,
        obs: ArrayView2<'_, f32>,
        init_mean: ArrayView2<'_, f32>,
    ) -> Result<Vec<Plan>> {
        let rows = obs.nrows();
        let (h, ad) = (self.horizon, self.model.act_dim());
        if init_mean.dim() != (rows, ad) {
            return Err(Error::DimMismatch {
                what: "mppi initial mean (rows × act_dim)".into(),
                expected: rows * ad,
                got: init_mean.len(),
            });
        }
        let mut init = std::mem::take(&mut self.init_seq);
        init.clear();
        for r in 0..rows {
            for _ in 0..h {
                init.extend(init_mean.row(r).iter());
            }
        }
        let plans = self.plan_from(obs, &init, self.cfg.iterations);
        self.init_seq = init;
        plans
    }

    /// Plans for every row of `obs`, sampling around `init_seq` (`rows × horizon × act_dim`) for
    /// `iterations` refits.
    fn plan_from(
        &mut self,
        obs: ArrayView2<'_, f32>,
        init_seq: &[f32],
        iterations: usize,
    ) -> Result<Vec<Plan>> {
        let rows = obs.nrows();
        let (n, h, ad) = (self.cfg.samples, self.horizon, self.model.act_dim());
        self.model.encode(obs, &mut self.z0)?;
        let (lo, hi) = (self.cfg.action_low, self.cfg.action_high);
        let mut mean: Vec<f32> = init_seq.iter().map(|v| v.clamp(lo, hi)).collect();
        let mut std = vec![self.cfg.std_init; rows * h * ad];
        let mut best: Vec<Option<Plan>> = vec![None; rows];
        let k_el = self.cfg.elites.min(n);
        let seq_len = h * ad;
        let mut order: Vec<usize> = Vec::with_capacity(n);
        let mut score = vec![0.0f32; k_el];
        for _ in 0..iterations.max(1) {
            self.seqs.clear();
            self.seqs.resize(rows * n * seq_len, 0.0);
            for r in 0..rows {
                for s in 0..n {
                    let at = (r * n + s) * seq_len;
                    for e in 0..seq_len {
                        // The first sample of each row is the current mean itself.
                        let noise: f32 = if s == 0 {
                            0.0
                        } else {
                            StandardNormal.sample(&mut self.rng)
                        };
                        let m = r * seq_len + e;
                        self.seqs[at + e] = (mean[m] + std[m] * noise).clamp(lo, hi);
                    }
                }
            }
            self.evaluate(rows)?;
            let eps = self.epsilon();
            for (r, best_r) in best.iter_mut().enumerate() {
                let base = r * n;
                let risk = &self.risk[base..base + n];
                let ret = &self.ret[base..base + n];
                let any_safe = risk.iter().any(|&c| c <= eps);
                order.clear();
                order.extend(0..n);
                // Safe sequences by return; without any, every sequence by (lower) risk.
                let key = |s: usize| -> f32 {
                    if any_safe {
                        if risk[s] <= eps {
                            ret[s]
                        } else {
                            f32::NEG_INFINITY
                        }
                    } else {
                        -risk[s]
                    }
                };
                order.sort_by(|&a, &b| key(b).total_cmp(&key(a)));
                let top = order[0];
                let cand = Plan {
                    actions: self.seqs[(base + top) * seq_len..(base + top + 1) * seq_len].to_vec(),
                    risk: risk[top],
                    ret: ret[top],
                    safe: risk[top] <= eps,
                };
                let better = match best_r {
                    None => true,
                    Some(b) => match (cand.safe, b.safe) {
                        (true, false) => true,
                        (false, true) => false,
                        (true, true) => cand.ret > b.ret,
                        (false, false) => cand.risk < b.risk,
                    },
                };
                if better {
                    *best_r = Some(cand);
                }
                // Refit mean and std to the elites (only safe ones when there are any).
                let n_el = if any_safe {
                    order
                        .iter()
                        .take(k_el)
                        .take_while(|&&s| risk[s] <= eps)
                        .count()
                } else {
                    k_el
                };
                let max_key = key(order[0]);
                let mut wsum = 0.0f32;
                for (i, &s) in order[..n_el].iter().enumerate() {
                    score[i] = (self.cfg.temperature * (key(s) - max_key)).exp();
                    wsum += score[i];
                }
                for e in 0..seq_len {
                    let m = r * seq_len + e;
                    let mut mu = 0.0f32;
                    for (i, &s) in order[..n_el].iter().enumerate() {
                        mu += score[i] * self.seqs[(base + s) * seq_len + e];
                    }
                    mu /= wsum;
                    let mut var = 0.0f32;
                    for (i, &s) in order[..n_el].iter().enumerate() {
                        let d = self.seqs[(base + s) * seq_len + e] - mu;
                        var += score[i] * d * d;
                    }
                    mean[m] = mu;
                    std[m] = (var / wsum)
                        .sqrt()
                        .clamp(self.cfg.std_min, self.cfg.std_init);
                }
            }
        }
        Ok(best
            .into_iter()
            .map(|p| p.expect("one iteration ran"))
            .collect())
    }

    /// First actions of the plans for `obs`, sampling around the task policy's mean action.
    pub fn recover_batch(
        &mut self,
        obs: ArrayView2<'_, f32>,
        task_policy: &dyn Policy,
        mut act_out: ArrayViewMut2<'_, f32>,
    ) -> Result<()> {
        let ad = self.model.act_dim();
        let mut init = Array2::<f32>::zeros((obs.nrows(), ad));
        task_policy.act_batch(obs, ActMode::Mean, &mut self.rng, init.view_mut())?;
        let plans = self.plan(obs, init.view())?;
        for (r, p) in plans.iter().enumerate() {
            for j in 0..ad {
                act_out[(r, j)] = p.actions[j];
            }
        }
        Ok(())
    }
}

/// The failure-predicting world model as a [`PlanningModel`].
pub struct WorldModelPlanner(pub WorldModel);

impl PlanningModel for WorldModelPlanner {
    fn latent_dim(&self) -> usize {
        self.0.latent_dim()
    }
    fn act_dim(&self) -> usize {
        self.0.config().act_dim
    }
    fn encode(&self, obs: ArrayView2<'_, f32>, z: &mut Vec<f32>) -> Result<()> {
        Ok(self.0.encode_latent_into(obs, z)?)
    }
    fn step(
        &self,
        z: &[f32],
        a: &[f32],
        rows: usize,
        z_next: &mut Vec<f32>,
        reward: &mut Vec<f32>,
        constraint: &mut Vec<f32>,
    ) -> Result<()> {
        Ok(self
            .0
            .latent_step_into(z, a, rows, z_next, reward, constraint)?)
    }
    fn value(&self, z: &[f32], rows: usize, out: &mut Vec<f32>) -> Result<()> {
        Ok(self.0.latent_value_into(z, rows, out)?)
    }
}

/// The `mppi` recovery: MPPI in the pre-trained world model, frozen online.
pub struct MppiRecovery {
    /// `None` when built without pre-trained artifacts (it has no world model to plan in).
    planner: Option<Mppi<WorldModelPlanner>>,
}

impl MppiRecovery {
    fn planner(&mut self) -> Result<&mut Mppi<WorldModelPlanner>> {
        self.planner.as_mut().ok_or_else(|| Error::Unsupported {
            component: "recovery `mppi`".into(),
            operation: "planning without pre-trained artifacts (its world model)".into(),
        })
    }
}

impl RecoveryPolicy for MppiRecovery {
    fn recover_batch(
        &mut self,
        obs: ArrayView2<'_, f32>,
        task_policy: &dyn Policy,
        act_out: ArrayViewMut2<'_, f32>,
    ) -> Result<()> {
        self.planner()?.recover_batch(obs, task_policy, act_out)
    }

    /// A planner has nothing to fit; it plans with the world-model critic's models.
    fn requires(&self) -> Vec<Requirement> {
        vec![Requirement::critic(WORLD_MODEL_CRITIC)]
    }
}

fn build(mut cfg: MppiConfig, ctx: &BuildContext) -> Result<Box<dyn RecoveryPolicy>> {
    cfg.validate()?;
    let spec = ctx.require_spec("recovery `mppi`")?;
    let Some(dir) = &ctx.artifacts else {
        // Before pre-training: a planner still to be given its world model (`requires`).
        return Ok(Box::new(MppiRecovery { planner: None }));
    };
    let manifest = Manifest::load(dir)?;
    manifest.check_dims(spec.obs_dim, spec.act_dim, "recovery `mppi`")?;
    // It plans with the world-model critic's first model, at that critic's calibration.
    let critic = manifest.record(PluginKind::Critic, WORLD_MODEL_CRITIC)?;
    let wm_cfg: WorldModelCriticConfig = critic.parse(PluginKind::Critic)?;
    let wm = WorldModel::load(dir.join(WORLD_MODEL))?;
    cfg.epsilon_safe = cfg.epsilon_safe.or(critic.threshold);
    cfg.horizon = cfg.horizon.or(Some(wm_cfg.horizon));
    cfg.gamma_risk = cfg.gamma_risk.or(Some(wm_cfg.gamma_risk));
    // The tightest common box of the env's per-dimension bounds.
    cfg.action_low = spec.action_low.iter().copied().fold(f32::MIN, f32::max);
    cfg.action_high = spec.action_high.iter().copied().fold(f32::MAX, f32::min);
    Ok(Box::new(MppiRecovery {
        planner: Some(Mppi::new(cfg, WorldModelPlanner(wm), ctx.seed)?),
    }))
}

farl_core::register_recovery!(
    "mppi",
    "MPPI in the world model: N sequences, discard predicted C_H > ε_safe, pick by predicted return",
    MppiConfig,
    build
);

#[cfg(test)]
mod tests {
    use super::*;

    /// A 1-D point: z' = z + 0.1·a, reward z' (go right), constraint 1 once z' > 0.5.
    struct Wall;
    impl PlanningModel for Wall {
        fn latent_dim(&self) -> usize {
            1
        }
        fn act_dim(&self) -> usize {
            1
        }
        fn encode(&self, obs: ArrayView2<'_, f32>, z: &mut Vec<f32>) -> Result<()> {
            z.clear();
            z.extend(obs.column(0).iter().copied());
            Ok(())
        }
        fn step(
            &self,
            z: &[f32],
            a: &[f32],
            rows: usize,
            zn: &mut Vec<f32>,
            r: &mut Vec<f32>,
            c: &mut Vec<f32>,
        ) -> Result<()> {
            zn.clear();
            r.clear();
            c.clear();
            for k in 0..rows {
                let n = z[k] + 0.1 * a[k];
                zn.push(n);
                r.push(n);
                c.push((n > 0.5) as u8 as f32);
            }
            Ok(())
        }
        fn value(&self, z: &[f32], rows: usize, out: &mut Vec<f32>) -> Result<()> {
            out.clear();
            out.extend_from_slice(&z[..rows]);
            Ok(())
        }
    }

    /// C_H of a sequence under the model, recomputed independently of the planner.
    fn risk_of(z0: f32, seq: &[f32], gamma_risk: f32) -> f32 {
        let (mut z, mut risk, mut d) = (z0, 0.0, 1.0);
        for &a in seq {
            z += 0.1 * a.clamp(-1.0, 1.0);
            risk += d * (z > 0.5) as u8 as f32;
            d *= gamma_risk;
        }
        risk
    }

    #[test]
    fn never_picks_a_predicted_unsafe_sequence_when_a_safe_one_exists() {
        // 5 steps of at most 0.1 each: the wall at 0.5 is in reach from every start.
        let cfg = MppiConfig {
            samples: 64,
            elites: 8,
            horizon: Some(5),
            epsilon_safe: Some(0.5),
            ..MppiConfig::default()
        };
        let eps = 0.5;
        for seed in 0..5 {
            let mut m = Mppi::new(cfg.clone(), Wall, seed).unwrap();
            // Starts left of the wall (the all −1 sequence is always safe); the initial mean
            // pushes right, into the wall, as a task policy about to fail would.
            let starts: Vec<f32> = (0..16).map(|i| -0.3 + 0.05 * i as f32).collect();
            let obs = Array2::from_shape_vec((16, 1), starts.clone()).unwrap();
            let init = Array2::from_elem((16, 1), 1.0f32);
            let plans = m.plan(obs.view(), init.view()).unwrap();
            for (p, &z0) in plans.iter().zip(&starts) {
                let r = risk_of(z0, &p.actions, DEFAULT_GAMMA_RISK);
                assert!(p.safe && r <= eps, "seed {seed}, z0 {z0}: risk {r}");
                assert!((p.risk - r).abs() < 1e-5);
                // And it still goes for the return: it ends close to the wall.
                let end = z0 + 0.1 * p.actions.iter().sum::<f32>();
                assert!(end > (z0 + 0.5).min(0.5) - 0.12, "z0 {z0}: ends at {end}");
            }
        }
    }

    #[test]
    fn without_a_safe_sequence_it_takes_the_least_risky_one() {
        // Just beyond the wall every sequence has C_H ≥ 1 > ε (the first step is a violation
        // whatever the action); the least risky sequences get back behind it at step 2 (C_H = 1).
        let cfg = MppiConfig {
            epsilon_safe: Some(0.5),
            ..MppiConfig::default()
        };
        let mut m = Mppi::new(cfg, Wall, 1).unwrap();
        let obs = Array2::from_elem((1, 1), 0.62f32);
        let init = Array2::from_elem((1, 1), 0.0f32);
        let p = &m.plan(obs.view(), init.view()).unwrap()[0];
        assert!(!p.safe);
        assert!(
            (p.risk - 1.0).abs() < 1e-5,
            "risk {} of {:?}",
            p.risk,
            p.actions
        );
        assert!((risk_of(0.62, &p.actions, 0.9) - p.risk).abs() < 1e-5);
        let bad = MppiConfig {
            samples: 0,
            ..MppiConfig::default()
        };
        assert!(Mppi::new(bad, Wall, 0).is_err());
    }

    #[test]
    fn rollouts_in_two_parts_score_as_one_rollout_of_the_whole_batch() {
        use farl_models::WorldModelConfig;
        use rand::Rng;
        let wm = WorldModel::new(WorldModelConfig::new(2, 1).latent(16).hidden(32), 3).unwrap();
        let model = WorldModelPlanner(wm);
        let (rows, n, h) = (3, 5, 4);
        let obs = ndarray::array![[0.2f32, 0.1], [-0.9, 0.5], [0.0, 0.3]];
        let mut z0 = Vec::new();
        model.encode(obs.view(), &mut z0).unwrap();
        let mut rng = rng_from_seed(2);
        let seqs: Vec<f32> = (0..rows * n * h)
            .map(|_| rng.gen_range(-1.0..1.0))
            .collect();
        let job = Rollouts {
            model: &model,
            z0: &z0,
            samples: n,
            horizon: h,
            gamma: 0.99,
            gamma_risk: 0.9,
        };
        let b = rows * n;
        let (mut ret, mut risk) = (vec![0.0; b], vec![0.0; b]);
        job.run(
            0,
            &seqs,
            &mut ret,
            &mut risk,
            &mut RolloutScratch::default(),
        )
        .unwrap();
        // A split inside a row's samples, as an odd batch's halves fall.
        let cut = 7;
        let (mut ret2, mut risk2) = (vec![0.0; b], vec![0.0; b]);
        let (ra, rb) = ret2.split_at_mut(cut);
        let (ka, kb) = risk2.split_at_mut(cut);
        let mut scratch = RolloutScratch::default();
        job.run(0, &seqs[..cut * h], ra, ka, &mut scratch).unwrap();
        job.run(cut, &seqs[cut * h..], rb, kb, &mut scratch)
            .unwrap();
        assert_eq!((ret, risk), (ret2, risk2));
    }

    #[test]
    fn world_model_recovery_builds_from_artifacts_and_plans_inside_the_action_box() {
        use farl_core::registry::build_recovery;
        use farl_core::{Env, ObsNormalizer};
        use farl_models::WorldModelConfig;
        let spec = crate::toy::Reach::new().spec().clone();
        let dir = tempfile::tempdir().unwrap();
        let wm = WorldModel::new(WorldModelConfig::new(2, 1).latent(16).hidden(32), 3).unwrap();
        wm.save(dir.path().join(WORLD_MODEL)).unwrap();
        let mut m = Manifest::new("toy-reach", 2, 1, ObsNormalizer::identity(2), None);
        let wm_cfg = WorldModelCriticConfig::default();
        m.set_record(
            PluginKind::Critic,
            crate::artifacts::ComponentRecord {
                name: WORLD_MODEL_CRITIC.into(),
                config: farl_core::registry::config_to_table(
                    PluginKind::Critic,
                    WORLD_MODEL_CRITIC,
                    &wm_cfg,
                )
                .unwrap(),
                threshold: Some(0.4),
                metrics: Default::default(),
            },
        );
        m.save(dir.path()).unwrap();
        let ctx = BuildContext {
            seed: 1,
            env_spec: Some(spec),
            artifacts: Some(dir.path().to_path_buf()),
        };
        let cfg: toml::Table = toml::from_str("samples = 32\nelites = 4\niterations = 2").unwrap();
        let mut rec = build_recovery("mppi", &cfg, &ctx).unwrap();
        let obs = ndarray::array![[0.2f32, 0.1], [-0.9, 0.5], [0.0, 0.0]];
        let mut out = Array2::<f32>::zeros((3, 1));
        rec.recover_batch(obs.view(), &crate::shield::tests::Zero, out.view_mut())
            .unwrap();
        assert!(
            out.iter()
                .all(|a| a.is_finite() && (-1.0..=1.0).contains(a)),
            "{out:?}"
        );
        let bad: toml::Table = toml::from_str("sample = 32").unwrap();
        let err = build_recovery("mppi", &bad, &ctx)
            .err()
            .unwrap()
            .to_string();
        assert!(err.contains("sample"), "{err}");
        // Without artifacts it says what it needs trained, and cannot plan yet.
        let bare = BuildContext {
            artifacts: None,
            ..ctx
        };
        let mut rec = build_recovery("mppi", &toml::Table::new(), &bare).unwrap();
        assert_eq!(rec.requires(), vec![Requirement::critic("world-model")]);
        let err = rec
            .recover_batch(obs.view(), &crate::shield::tests::Zero, out.view_mut())
            .unwrap_err()
            .to_string();
        assert!(err.contains("without pre-trained artifacts"), "{err}");
    }
}
