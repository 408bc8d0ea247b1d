//! Plugins registered from a downstream crate (this test crate) with one macro call each (a
//! critic, a recovery, a learner) are found and built by name, and lookups of unknown names list
//! what exists.

use farl::core::registry::{self, BuildContext, CriticPlugin};
use farl::core::{Policy, Result, SafetyCritic};
use ndarray::ArrayView2;

#[derive(serde::Deserialize, serde::Serialize, Default)]
#[serde(deny_unknown_fields, default)]
struct ConstCfg {
    risk: f32,
}

struct ConstCritic(f32);

impl SafetyCritic for ConstCritic {
    fn threshold(&self) -> f32 {
        0.5
    }
    fn set_threshold(&mut self, _: f32) {}
    fn risk_batch(
        &mut self,
        _: ArrayView2<'_, f32>,
        _: ArrayView2<'_, f32>,
        _: &dyn Policy,
        out: &mut [f32],
    ) -> Result<()> {
        out.fill(self.0);
        Ok(())
    }
}

farl::core::register_critic!(
    "downstream-const",
    "constant risk (test)",
    ConstCfg,
    |c: ConstCfg, _: &BuildContext| -> Result<Box<dyn SafetyCritic>> {
        Ok(Box::new(ConstCritic(c.risk)))
    }
);

#[test]
fn downstream_plugin_is_registered_and_configurable() {
    farl::link_all();
    assert!(registry::names::<CriticPlugin>().contains(&"downstream-const".to_string()));
    let cfg: toml::Table = toml::from_str("risk = 0.75").unwrap();
    let mut c = registry::build_critic("downstream-const", &cfg, &BuildContext::default()).unwrap();
    let o = ndarray::Array2::<f32>::zeros((3, 2));
    let a = ndarray::Array2::<f32>::zeros((3, 1));
    struct P;
    impl Policy for P {
        fn obs_dim(&self) -> usize {
            2
        }
        fn act_dim(&self) -> usize {
            1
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
    let mut r = [0.0; 3];
    c.risk_batch(o.view(), a.view(), &P, &mut r).unwrap();
    assert_eq!(r, [0.75; 3]);
}

#[test]
fn unknown_critic_lists_known_ones() {
    let err = registry::build_critic("wrold-model", &toml::Table::new(), &BuildContext::default())
        .err()
        .expect("unknown name is an error")
        .to_string();
    assert!(err.contains("unknown critic `wrold-model`"), "{err}");
    assert!(err.contains("downstream-const"), "{err}");
}

/// A recovery registered downstream: steers every action dimension towards `target`.
#[derive(serde::Deserialize, serde::Serialize, Default)]
#[serde(deny_unknown_fields, default)]
struct TowardsCfg {
    target: f32,
}

struct Towards(f32);

impl farl::core::RecoveryPolicy for Towards {
    fn recover_batch(
        &mut self,
        _obs: ArrayView2<'_, f32>,
        _task_policy: &dyn Policy,
        mut act_out: ndarray::ArrayViewMut2<'_, f32>,
    ) -> Result<()> {
        act_out.fill(self.0);
        Ok(())
    }
}

farl::core::register_recovery!(
    "downstream-towards",
    "constant recovery action (test)",
    TowardsCfg,
    |c: TowardsCfg, _: &BuildContext| -> Result<Box<dyn farl::core::RecoveryPolicy>> {
        Ok(Box::new(Towards(c.target)))
    }
);

/// A learner registered downstream: a fixed zero policy that counts what it observes.
#[derive(serde::Deserialize, serde::Serialize, Default)]
#[serde(deny_unknown_fields, default)]
struct CountingCfg {
    batch: usize,
}

struct Zero(usize, usize);

impl Policy for Zero {
    fn obs_dim(&self) -> usize {
        self.0
    }
    fn act_dim(&self) -> usize {
        self.1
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

struct Counting {
    policy: Zero,
    batch: usize,
    seen: usize,
}

impl farl::core::Learner for Counting {
    fn policy(&self) -> &dyn Policy {
        &self.policy
    }
    fn observe(&mut self, batch: &farl::core::StepBatch<'_>) -> Result<()> {
        self.seen += batch.rewards.len();
        Ok(())
    }
    fn ready(&self) -> bool {
        self.seen >= self.batch
    }
    fn update(&mut self) -> Result<farl::core::Metrics> {
        let mut m = farl::core::Metrics::new();
        m.insert("seen", self.seen as f64);
        self.seen = 0;
        Ok(m)
    }
    fn save(&self, _dir: &std::path::Path) -> Result<()> {
        Ok(())
    }
}

farl::core::register_learner!(
    "downstream-counting",
    "a zero policy that counts transitions (test)",
    CountingCfg,
    |c: CountingCfg, ctx: &BuildContext| -> Result<Box<dyn farl::core::Learner>> {
        let spec = ctx.require_spec("learner `downstream-counting`")?;
        Ok(Box::new(Counting {
            policy: Zero(spec.obs_dim, spec.act_dim),
            batch: c.batch.max(1),
            seen: 0,
        }))
    }
);

#[test]
fn downstream_recovery_and_learner_are_built_by_name() {
    farl::link_all();
    let cfg: toml::Table = toml::from_str("target = -0.5").unwrap();
    let mut r =
        registry::build_recovery("downstream-towards", &cfg, &BuildContext::default()).unwrap();
    let obs = ndarray::Array2::<f32>::zeros((2, 3));
    let mut act = ndarray::Array2::<f32>::zeros((2, 4));
    r.recover_batch(obs.view(), &Zero(3, 4), act.view_mut())
        .unwrap();
    assert!(act.iter().all(|&a| a == -0.5));

    let env = registry::build_env(
        "bounded-push",
        &toml::Table::new(),
        &BuildContext::default(),
    )
    .unwrap();
    let ctx = BuildContext {
        env_spec: Some(env.spec().clone()),
        ..BuildContext::default()
    };
    let cfg: toml::Table = toml::from_str("batch = 2").unwrap();
    let learner = registry::build_learner("downstream-counting", &cfg, &ctx).unwrap();
    assert_eq!(learner.policy().act_dim(), env.spec().act_dim);
    assert!(!learner.ready());
    let err = registry::build_learner(
        "downstream-counting",
        &toml::from_str("bach = 2").unwrap(),
        &ctx,
    )
    .err()
    .expect("a misspelt key is refused")
    .to_string();
    assert!(err.contains("bach"), "{err}");
}
