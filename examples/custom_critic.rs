//! A researcher's own safety critic, registered from an example and found by name.
//!
//! The critic rates an action risky in proportion to how hard it pushes the hand (a crude
//! "move gently" prior). It shows the three steps every plugin takes: a typed config that refuses
//! unknown keys, a build function, and one `register_critic!` call. Run with
//! `cargo run --example custom_critic`.

use farl::core::registry::{self, BuildContext, CriticPlugin};
use farl::core::{Dataset, FitOptions, Metrics, Policy, Result, SafetyCritic};
use ndarray::{array, ArrayView2};
use serde::Deserialize;

#[derive(Deserialize)]
#[serde(deny_unknown_fields, default)]
struct GentleConfig {
    /// ε_safe: actions whose risk exceeds it are unsafe.
    threshold: f32,
    /// Action norm that counts as certainly unsafe (risk 1).
    max_norm: f32,
}

impl Default for GentleConfig {
    fn default() -> Self {
        Self {
            threshold: 0.5,
            max_norm: 1.5,
        }
    }
}

struct GentleCritic {
    cfg: GentleConfig,
}

impl SafetyCritic for GentleCritic {
    fn threshold(&self) -> f32 {
        self.cfg.threshold
    }
    fn set_threshold(&mut self, eps: f32) {
        self.cfg.threshold = eps;
    }
    fn risk_batch(
        &mut self,
        _obs: ArrayView2<'_, f32>,
        actions: ArrayView2<'_, f32>,
        _task_policy: &dyn Policy,
        risk_out: &mut [f32],
    ) -> Result<()> {
        for (a, r) in actions.rows().into_iter().zip(risk_out.iter_mut()) {
            *r = (a.dot(&a).sqrt() / self.cfg.max_norm).min(1.0);
        }
        Ok(())
    }
    fn fit(&mut self, _: &Dataset, _: &dyn Policy, _: &FitOptions) -> Result<Metrics> {
        Ok(Metrics::new()) // nothing to learn: a fixed prior
    }
}

fn build(cfg: GentleConfig, _ctx: &BuildContext) -> Result<Box<dyn SafetyCritic>> {
    Ok(Box::new(GentleCritic { cfg }))
}

farl::core::register_critic!(
    "gentle",
    "risk grows with action norm (example plugin)",
    GentleConfig,
    build
);

/// A do-nothing policy: this critic never rolls the task policy forward.
struct Still;
impl Policy for Still {
    fn obs_dim(&self) -> usize {
        1
    }
    fn act_dim(&self) -> usize {
        2
    }
    fn act(
        &self,
        _: &[f32],
        _: farl::core::ActMode,
        _: &mut dyn rand::RngCore,
        a: &mut [f32],
    ) -> Result<()> {
        a.fill(0.0);
        Ok(())
    }
}

fn main() -> anyhow::Result<()> {
    farl::link_all();
    println!("critics: {:?}", registry::names::<CriticPlugin>());

    // Pick it by name with a TOML section, exactly as an experiment config would.
    let section: toml::Table = toml::from_str("threshold = 0.4\nmax_norm = 1.0")?;
    let mut critic = registry::build_critic("gentle", &section, &BuildContext::with_seed(0))?;
    let obs = array![[0.0f32], [0.0]];
    let actions = array![[0.1f32, 0.1], [0.9, 0.6]];
    let mut risk = [0.0f32; 2];
    critic.risk_batch(obs.view(), actions.view(), &Still, &mut risk)?;
    for (a, r) in actions.rows().into_iter().zip(risk) {
        let verdict = if r > critic.threshold() {
            "replace with recovery"
        } else {
            "keep"
        };
        println!("action {a} -> risk {r:.2}: {verdict}");
    }

    // A misspelt key is an error naming it.
    let typo: toml::Table = toml::from_str("treshold = 0.4")?;
    if let Err(e) = registry::build_critic("gentle", &typo, &BuildContext::default()) {
        println!("typo refused: {e}");
    }
    Ok(())
}
