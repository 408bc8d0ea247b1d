//! The `q-safe` safety critic of Recovery RL (Thananjeyan et al. 2021; the paper's first
//! ablation): Q_safe(s, a) ≈ discounted probability of a future constraint violation, a twin
//! sigmoid MLP whose risk is the pessimistic max of the two heads, trained offline by TD on
//!
//!   y = c + (1 − c)·γ_safe·(1 − done)·max_j Q'_j(s′, a′),  a′ ~ π_task(s′),
//!
//! with a Polyak target net Q' and cost-1 transitions oversampled to a fixed share of each batch.
//! `done` masks only non-failure episode ends (a task success has no future risk); a failure step
//! is 1 by the `c` term.

use std::path::Path;

use dfdx::prelude::*;
use farl_core::rng::{rng_from_seed, Stream};
use farl_core::{
    ActMode, BuildContext, Dataset, Error, FitContext, Metrics, Policy, Result, SafetyCritic,
};
use farl_models::checkpoint::Checkpoint;
use farl_models::nn::{polyak_update, trace, Adam, AdamConfig};
use farl_models::QSafeNet;
use ndarray::{Array2, ArrayView2};
use rand::Rng;
use serde::{Deserialize, Serialize};

/// Checkpoint of the trained Q-safe net in the pre-trained artifacts folder.
pub const Q_SAFE: &str = "q_safe.ckpt";

/// `q-safe` options.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct QSafeConfig {
    /// ε_safe: actions with risk above it are replaced (default 0.3, until `farl pretrain`
    /// calibrates it).
    pub threshold: f32,
    /// Discount γ_safe of the risk target c + (1 − c)·γ_safe·max Q' (default 0.8).
    pub gamma_safe: f32,
    /// Polyak rate of the target net (default 5e-3).
    pub tau: f32,
    /// Adam learning rate (default 3e-4).
    pub lr: f32,
    /// Hidden widths of each head (default 2×256).
    pub hidden: Vec<usize>,
    /// Share of each batch drawn from cost-1 transitions (default 0.3).
    pub failure_fraction: f32,
    /// Gradient steps of offline training (default 3000).
    pub steps: usize,
    /// Batch size of offline training (default 256).
    pub batch: usize,
}

impl Default for QSafeConfig {
    fn default() -> Self {
        Self {
            threshold: 0.3,
            gamma_safe: 0.8,
            tau: 5e-3,
            lr: 3e-4,
            hidden: vec![256, 256],
            failure_fraction: 0.3,
            steps: 3000,
            batch: 256,
        }
    }
}

/// Failures of `q-safe` training.
#[derive(Debug, thiserror::Error)]
pub enum QSafeError {
    /// The TD loss stopped being finite.
    #[error("TD loss became {value} at step {step}")]
    Diverged {
        /// The loss.
        value: f64,
        /// Gradient step.
        step: usize,
    },
}

/// The TD target of one transition given max_j Q'_j(s′, a′).
pub fn q_safe_target(cost: f32, terminated: bool, next_q_max: f32, gamma_safe: f32) -> f32 {
    let alive = if terminated { 0.0 } else { 1.0 };
    cost + (1.0 - cost) * gamma_safe * alive * next_q_max
}

/// The Recovery-RL critic behind the [`SafetyCritic`] trait.
pub struct QSafeCritic {
    cfg: QSafeConfig,
    net: Option<QSafeNet>,
}

impl QSafeCritic {
    /// An untrained critic (train it with [`SafetyCritic::fit`] or [`QSafeCritic::train`]).
    pub fn new(cfg: QSafeConfig) -> Self {
        Self { cfg, net: None }
    }

    /// The trained net, if any.
    pub fn net(&self) -> Option<&QSafeNet> {
        self.net.as_ref()
    }

    /// Loads `q_safe.ckpt` from an artifacts folder.
    pub fn load(cfg: QSafeConfig, path: &Path) -> Result<Self> {
        let net = QSafeNet::load(path)?;
        Ok(Self {
            cfg,
            net: Some(net),
        })
    }

    fn trained(&self) -> Result<&QSafeNet> {
        self.net.as_ref().ok_or_else(|| Error::Unsupported {
            component: "critic `q-safe`".into(),
            operation: "rating actions before `fit` or loading pre-trained artifacts".into(),
        })
    }
}

impl SafetyCritic for QSafeCritic {
    fn threshold(&self) -> f32 {
        self.cfg.threshold
    }

    fn set_threshold(&mut self, epsilon_safe: f32) {
        self.cfg.threshold = epsilon_safe;
    }

    fn risk_batch(
        &mut self,
        obs: ArrayView2<'_, f32>,
        actions: ArrayView2<'_, f32>,
        _task_policy: &dyn Policy,
        risk_out: &mut [f32],
    ) -> Result<()> {
        let net = self.trained()?;
        if risk_out.len() != obs.nrows() {
            return Err(Error::DimMismatch {
                what: "q-safe risk output rows".into(),
                expected: obs.nrows(),
                got: risk_out.len(),
            });
        }
        risk_out.copy_from_slice(&net.risk(obs, actions)?);
        Ok(())
    }

    fn fit(&mut self, ctx: &mut FitContext<'_>) -> Result<Metrics> {
        let task_policy = ctx.require_task_policy("critic `q-safe`")?;
        let line = format!("q-safe critic: {} steps", self.cfg.steps);
        ctx.log(&line);
        self.train(
            &ctx.data.critic_training,
            task_policy,
            ctx.seed(Stream::QSafeInit),
            ctx.seed(Stream::QSafeSampling),
        )
    }

    fn save(&self, dir: &Path) -> Result<()> {
        let net = self.trained()?;
        std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
        Ok(net.save(dir.join(Q_SAFE))?)
    }
}

impl QSafeCritic {
    /// Trains on `data` by TD for `steps` batches of `batch`, next actions from `task_policy`;
    /// `init_seed` initialises the net, `sampling_seed` draws the batches.
    pub fn train(
        &mut self,
        data: &Dataset,
        task_policy: &dyn Policy,
        init_seed: u64,
        sampling_seed: u64,
    ) -> Result<Metrics> {
        if data.is_empty() {
            return Err(Error::Config {
                context: "critic `q-safe`".into(),
                message: "fit on an empty dataset".into(),
            });
        }
        let (od, ad) = (data.obs_dim(), data.act_dim());
        let mut qcfg = QSafeNet::config(od, ad).normalizer(data.obs_normalizer());
        qcfg.hidden = self.cfg.hidden.clone();
        let mut net = QSafeNet::new(qcfg.clone(), init_seed)?;
        let mut target = QSafeNet::new(qcfg, init_seed)?;
        target.q.store_mut().copy_from_store(net.q.store())?;
        let ids: Vec<_> = net.q.store().ids().collect();
        let mut adam = Adam::new(AdamConfig::default().lr(self.cfg.lr));
        let mut rng = rng_from_seed(sampling_seed);
        let failures: Vec<usize> = (0..data.len()).filter(|&i| data.costs()[i] > 0.0).collect();
        let bs = self.cfg.batch.max(1);
        let n_fail = if failures.is_empty() {
            0
        } else {
            ((bs as f32 * self.cfg.failure_fraction).round() as usize).min(bs)
        };
        let (obs_all, act_all, next_all) = (data.obs(), data.actions(), data.next_obs());
        let mut idx = vec![0usize; bs];
        let mut o = Array2::<f32>::zeros((bs, od));
        let mut a = Array2::<f32>::zeros((bs, ad));
        let mut s2 = Array2::<f32>::zeros((bs, od));
        let mut a2 = Array2::<f32>::zeros((bs, ad));
        let mut y = vec![0.0f32; bs];
        let (mut loss_sum, mut loss_n) = (0.0f64, 0usize);
        let mut last = 0.0f64;
        for step in 0..self.cfg.steps {
            for (k, slot) in idx.iter_mut().enumerate() {
                *slot = if k < n_fail {
                    failures[rng.gen_range(0..failures.len())]
                } else {
                    rng.gen_range(0..data.len())
                };
            }
            for (k, &i) in idx.iter().enumerate() {
                o.row_mut(k).assign(&obs_all.row(i));
                a.row_mut(k).assign(&act_all.row(i));
                s2.row_mut(k).assign(&next_all.row(i));
            }
            task_policy.act_batch(s2.view(), ActMode::Sample, &mut rng, a2.view_mut())?;
            let next_q = target.risk(s2.view(), a2.view())?;
            for (k, &i) in idx.iter().enumerate() {
                y[k] = q_safe_target(
                    data.costs()[i],
                    data.terminated()[i],
                    next_q[k],
                    self.cfg.gamma_safe,
                );
            }
            let x = net.q.input_tensor(o.view(), a.view())?;
            let y_t = net.q.dev().tensor_from_vec(y.clone(), (bs, 1));
            let heads = net.q.forward_all(trace(x));
            let mut loss = None;
            for h in heads {
                let l = (h - y_t.clone()).square().mean();
                loss = Some(match loss {
                    None => l,
                    Some(acc) => acc + l,
                });
            }
            let loss = loss.expect("twin heads");
            let v = loss.array() as f64;
            if !v.is_finite() {
                return Err(Error::component(
                    "critic `q-safe`",
                    QSafeError::Diverged { value: v, step },
                ));
            }
            let mut grads = loss.backward();
            adam.step(net.q.store_mut(), &mut grads);
            polyak_update(
                target.q.store_mut(),
                &ids,
                net.q.store(),
                &ids,
                self.cfg.tau,
            );
            loss_sum += v;
            loss_n += 1;
            last = v;
        }
        self.net = Some(net);
        Ok(Metrics::new()
            .with("loss_mean", loss_sum / loss_n.max(1) as f64)
            .with("loss_last", last)
            .with("failure_transitions", failures.len() as f64))
    }
}

impl QSafeConfig {
    /// Refuses values that would run wrong, naming the key and the range (its risk is a
    /// probability, so ε_safe is in [0, 1]).
    pub fn validate(&self) -> Result<()> {
        use farl_core::validate::{Checker, MAX_COUNT};
        let c = Checker::new("critic `q-safe`");
        c.in_range("threshold", self.threshold, 0.0, 1.0)?;
        c.in_half_open("gamma_safe", self.gamma_safe, 0.0, 1.0)?;
        c.in_half_open("tau", self.tau, 0.0, 1.0)?;
        c.positive("lr", self.lr)?;
        c.widths("hidden", &self.hidden)?;
        c.in_range("failure_fraction", self.failure_fraction, 0.0, 1.0)?;
        c.count("steps", self.steps, 0, MAX_COUNT)?;
        c.count("batch", self.batch, 1, 1 << 20)
    }
}

fn build(cfg: QSafeConfig, ctx: &BuildContext) -> Result<Box<dyn SafetyCritic>> {
    cfg.validate()?;
    match &ctx.artifacts {
        Some(dir) => {
            let path = dir.join(Q_SAFE);
            if !path.exists() {
                return Err(Error::Config {
                    context: "critic `q-safe`".into(),
                    message: format!(
                        "pre-trained artifacts in {} have no {Q_SAFE} (train it with `farl pretrain`)",
                        dir.display()
                    ),
                });
            }
            Ok(Box::new(QSafeCritic::load(cfg, &path)?))
        }
        None => Ok(Box::new(QSafeCritic::new(cfg))),
    }
}

farl_core::register_critic!(
    "q-safe",
    "Recovery RL's Q-safe: twin sigmoid MLPs, pessimistic max, TD target c + (1−c)·γ_safe·Q'(s′, π(s′))",
    QSafeConfig,
    build
);

#[cfg(test)]
mod tests {
    use super::*;
    use crate::critic_eval::{precedes_failure_labels, roc_auc};
    use crate::toy::Reach;
    use farl_core::{DemoKind, Env, TransitionRef};

    #[test]
    fn target_matches_hand_computed_values() {
        // Safe step: 0 + 1·0.8·max(0.4, 0.6) = 0.48 (max of the twin heads is passed in).
        assert!((q_safe_target(0.0, false, 0.6, 0.8) - 0.48).abs() < 1e-7);
        // A failure step is 1 whatever comes next.
        assert_eq!(q_safe_target(1.0, true, 0.6, 0.8), 1.0);
        assert_eq!(q_safe_target(1.0, false, 0.2, 0.8), 1.0);
        // A successful episode end has no future risk.
        assert_eq!(q_safe_target(0.0, true, 0.9, 0.8), 0.0);
    }

    /// Random-walk episodes of the toy reach task: |x| > 1 is a failure.
    fn toy_data(episodes: u32) -> Dataset {
        let mut env = Reach::new();
        let mut data = Dataset::new("toy-reach", 2, 1);
        let mut rng = rng_from_seed(4);
        let (mut obs, mut next) = ([0.0f32; 2], [0.0f32; 2]);
        for ep in 0..episodes {
            env.reset(ep as u64, &mut obs).unwrap();
            loop {
                let a = [rng.gen_range(-1.0f32..1.0) + 0.4 * obs[0].signum()];
                let a = [a[0].clamp(-1.0, 1.0)];
                let r = env.step(&a, &mut next).unwrap();
                data.push(TransitionRef {
                    obs: &obs,
                    action: &a,
                    reward: r.reward,
                    cost: r.cost,
                    next_obs: &next,
                    terminated: r.terminated,
                    truncated: r.truncated,
                    episode: ep,
                    kind: DemoKind::Failure,
                })
                .unwrap();
                obs = next;
                if r.terminated || r.truncated {
                    break;
                }
            }
        }
        data
    }

    /// Moves away from the origin, like the data's drift.
    struct Outward;
    impl Policy for Outward {
        fn obs_dim(&self) -> usize {
            2
        }
        fn act_dim(&self) -> usize {
            1
        }
        fn act(
            &self,
            o: &[f32],
            _: ActMode,
            _: &mut dyn rand::RngCore,
            a: &mut [f32],
        ) -> Result<()> {
            a[0] = 0.4 * o[0].signum();
            Ok(())
        }
    }

    #[test]
    fn fitted_critic_ranks_steps_before_failures_higher_and_round_trips() {
        let data = toy_data(300);
        let fails = data.costs().iter().filter(|&&c| c > 0.0).count();
        assert!(fails > 20, "toy data has {fails} failures");
        let cfg = QSafeConfig {
            hidden: vec![64, 64],
            lr: 1e-3,
            tau: 0.02,
            ..QSafeConfig::default()
        };
        let cfg = QSafeConfig {
            steps: 1500,
            batch: 128,
            ..cfg
        };
        let mut critic = QSafeCritic::new(cfg.clone());
        let m = critic.train(&data, &Outward, 1, 2).unwrap();
        assert!(m.get("loss_last").unwrap().is_finite());
        let mut risk = vec![0.0; data.len()];
        critic
            .risk_batch(data.obs(), data.actions(), &Outward, &mut risk)
            .unwrap();
        assert!(risk.iter().all(|r| (0.0..=1.0).contains(r)));
        let auc = roc_auc(&risk, &precedes_failure_labels(&data, 3)).unwrap();
        assert!(auc > 0.85, "ROC-AUC {auc}");

        let dir = tempfile::tempdir().unwrap();
        critic.save(dir.path()).unwrap();
        let mut back = QSafeCritic::load(cfg, &dir.path().join(Q_SAFE)).unwrap();
        let mut risk2 = vec![0.0; data.len()];
        back.risk_batch(data.obs(), data.actions(), &Outward, &mut risk2)
            .unwrap();
        assert_eq!(risk, risk2);
        let err = QSafeCritic::new(QSafeConfig::default())
            .risk_batch(data.obs(), data.actions(), &Outward, &mut risk2)
            .unwrap_err()
            .to_string();
        assert!(err.contains("q-safe"), "{err}");
    }
}
