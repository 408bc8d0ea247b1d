//! A plugin registered from a downstream crate (this test crate) with one macro call is found by
//! name, and lookups of unknown names list what exists.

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
