//! A researcher's own safety critic that needs training, registered from outside farl and
//! trained, calibrated and used by the ordinary `farl` commands.
//!
//! The `logistic` critic is a logistic-regression classifier of "a failure follows within H
//! steps" on the normalised observation, its squares and the action, fitted by minibatch SGD on the task and
//! failure demos that `farl pretrain` hands every critic. This binary is the whole `farl` CLI
//! (`farl::cli::main`) with the plugin linked in, so:
//!
//! ```bash
//! cargo run --release --example custom_critic -- collect --task bounded-push --kind task --out data/task.mcap
//! cargo run --release --example custom_critic -- collect --task bounded-push --kind recovery --out data/recovery.mcap
//! cargo run --release --example custom_critic -- pretrain --task bounded-push --data data --out pre --config logistic-pretrain.toml
//! cargo run --release --example custom_critic -- finetune --config logistic-farl.toml --pretrained pre --steps 20000
//! ```
//!
//! with `logistic-pretrain.toml` listing `[[critics]] name = "logistic"` (and the learned
//! recovery) and `logistic-farl.toml` an experiment whose `[critic]` is `name = "logistic"`.
//! `tests/custom_critic.rs` runs exactly this at tiny budgets.

use std::path::Path;

use farl::algos::critic_eval::precedes_failure_labels;
use farl::core::registry::BuildContext;
use farl::core::rng::{rng_from_seed, Stream};
use farl::core::{Error, FitContext, Metrics, ObsNormalizer, Policy, Result, SafetyCritic};
use ndarray::ArrayView2;
use rand::Rng;
use serde::{Deserialize, Serialize};

/// Registry name.
pub const LOGISTIC: &str = "logistic";
/// Where the trained weights are saved in the pre-training folder.
const WEIGHTS: &str = "logistic_critic.json";

/// Options: the label horizon and the SGD budget.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LogisticConfig {
    /// ε_safe (`None`: the calibrated one).
    pub threshold: Option<f32>,
    /// "A failure within this many steps" is what it predicts.
    pub horizon: usize,
    /// SGD steps.
    pub steps: usize,
    /// Rows per SGD step.
    pub batch: usize,
    /// Learning rate.
    pub lr: f32,
}

impl Default for LogisticConfig {
    fn default() -> Self {
        Self {
            threshold: None,
            horizon: 10,
            steps: 2000,
            batch: 256,
            lr: 0.5,
        }
    }
}

/// What training learned: the input normaliser, the weights and the bias.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
struct Weights {
    normalizer: ObsNormalizer,
    w: Vec<f32>,
    b: f32,
}

/// Normalised observations are clipped to `±CLIP` standard deviations: failure data strays far
/// from the task demos the normaliser was fitted on, and an unclipped square of such a value
/// saturates the sigmoid.
const CLIP: f32 = 5.0;

/// Features of `(obs, action)`: the clipped normalised observation, its squares (a failure region such
/// as "past a boundary on either side" is quadratic, not linear, in a position) and the action
/// clipped to `[-1, 1]`; `2 · obs_dim + act_dim` of them.
fn features<'a>(
    normalizer: &'a ObsNormalizer,
    obs: &'a [f32],
    action: &'a [f32],
) -> impl Iterator<Item = f32> + 'a {
    let z = obs
        .iter()
        .enumerate()
        .map(|(d, &v)| normalizer.normalize(d, v).clamp(-CLIP, CLIP));
    z.clone()
        .chain(z.map(|v| v * v))
        .chain(action.iter().map(|a| a.clamp(-1.0, 1.0)))
}

impl Weights {
    /// P(failure within H | obs, action).
    fn risk(&self, obs: &[f32], action: &[f32]) -> f32 {
        let x = features(&self.normalizer, obs, action);
        let z: f32 = self.w.iter().zip(x).map(|(w, x)| w * x).sum::<f32>() + self.b;
        1.0 / (1.0 + (-z).exp())
    }
}

/// The critic.
pub struct LogisticCritic {
    cfg: LogisticConfig,
    epsilon: f32,
    weights: Option<Weights>,
}

impl LogisticCritic {
    fn weights(&self) -> Result<&Weights> {
        self.weights.as_ref().ok_or_else(|| Error::Unsupported {
            component: format!("critic `{LOGISTIC}`"),
            operation: "rating actions before `fit` or loading pre-trained artifacts".into(),
        })
    }
}

impl SafetyCritic for LogisticCritic {
    fn threshold(&self) -> f32 {
        self.epsilon
    }

    fn set_threshold(&mut self, epsilon_safe: f32) {
        self.epsilon = epsilon_safe;
    }

    fn risk_batch(
        &mut self,
        obs: ArrayView2<'_, f32>,
        actions: ArrayView2<'_, f32>,
        _task_policy: &dyn Policy,
        risk_out: &mut [f32],
    ) -> Result<()> {
        let w = self.weights()?;
        for ((o, a), r) in obs.rows().into_iter().zip(actions.rows()).zip(risk_out) {
            *r = w.risk(&o.to_vec(), &a.to_vec());
        }
        Ok(())
    }

    fn horizon(&self) -> Option<usize> {
        Some(self.cfg.horizon)
    }

    /// Minibatch SGD on the class-balanced log loss.
    fn fit(&mut self, ctx: &mut FitContext<'_>) -> Result<Metrics> {
        let data = &ctx.data.critic_training;
        let labels = precedes_failure_labels(data, self.cfg.horizon);
        let positives = labels.iter().filter(|&&l| l).count();
        let line = format!(
            "logistic critic: {} SGD steps on {} steps ({positives} precede a failure)",
            self.cfg.steps,
            data.len()
        );
        ctx.log(&line);
        if positives == 0 || positives == labels.len() {
            return Err(Error::Config {
                context: format!("critic `{LOGISTIC}`"),
                message: "its training data needs steps before failures and safe ones".into(),
            });
        }
        let pos_weight = (labels.len() - positives) as f32 / positives as f32;
        let (od, ad) = (data.obs_dim(), data.act_dim());
        let mut wts = Weights {
            normalizer: ctx.data.normalizer.clone(),
            w: vec![0.0; 2 * od + ad],
            b: 0.0,
        };
        let mut rng = rng_from_seed(ctx.seed(Stream::Component(LOGISTIC)));
        let mut grad = vec![0.0f32; 2 * od + ad];
        let mut loss = 0.0;
        for _ in 0..self.cfg.steps {
            grad.fill(0.0);
            let (mut gb, mut l) = (0.0f32, 0.0f32);
            for _ in 0..self.cfg.batch {
                let i = rng.gen_range(0..data.len());
                let (o, a) = (data.obs().row(i).to_vec(), data.actions().row(i).to_vec());
                let p = wts.risk(&o, &a);
                let (y, weight) = if labels[i] {
                    (1.0, pos_weight)
                } else {
                    (0.0, 1.0)
                };
                let e = weight * (p - y);
                for (g, x) in grad.iter_mut().zip(features(&wts.normalizer, &o, &a)) {
                    *g += e * x;
                }
                gb += e;
                l -= weight * (y * p.max(1e-7).ln() + (1.0 - y) * (1.0 - p).max(1e-7).ln());
            }
            let step = self.cfg.lr / self.cfg.batch as f32;
            for (w, g) in wts.w.iter_mut().zip(&grad) {
                *w -= step * g;
            }
            wts.b -= step * gb;
            loss = l / self.cfg.batch as f32;
        }
        self.weights = Some(wts);
        Ok(Metrics::new().with("loss_last", loss as f64))
    }

    fn save(&self, dir: &Path) -> Result<()> {
        let text = serde_json::to_string(self.weights()?).map_err(|e| Error::Config {
            context: format!("critic `{LOGISTIC}`"),
            message: e.to_string(),
        })?;
        farl::core::io::write_atomic(dir.join(WEIGHTS), text.as_bytes())
    }
}

fn build(cfg: LogisticConfig, ctx: &BuildContext) -> Result<Box<dyn SafetyCritic>> {
    let weights = match &ctx.artifacts {
        Some(dir) => {
            let path = dir.join(WEIGHTS);
            let text = std::fs::read_to_string(&path).map_err(|e| Error::io(&path, e))?;
            Some(serde_json::from_str(&text).map_err(|e| Error::Config {
                context: path.display().to_string(),
                message: e.to_string(),
            })?)
        }
        None => None,
    };
    Ok(Box::new(LogisticCritic {
        epsilon: cfg.threshold.unwrap_or(0.5),
        cfg,
        weights,
    }))
}

farl::core::register_critic!(
    LOGISTIC,
    "logistic regression of 'a failure within H steps' on (obs, action) (example plugin)",
    LogisticConfig,
    build
);

fn main() -> anyhow::Result<()> {
    farl::cli::main()
}
