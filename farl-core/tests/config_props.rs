//! Property tests of experiment configs: whatever values a file holds, parsing either gives
//! back exactly the config that was written, or refuses it naming the key out of range, and
//! the validation helper accepts exactly the values inside its stated ranges.

use farl_core::validate::Checker;
use farl_core::{ExperimentConfig, PluginRef, ShieldConfig};
use proptest::prelude::*;

fn plain_name() -> impl Strategy<Value = String> {
    "[a-z][a-z0-9-]{0,15}"
}

fn any_f32() -> impl Strategy<Value = f32> {
    prop_oneof![
        -2.0f32..3.0,
        Just(f32::NAN),
        Just(f32::INFINITY),
        Just(f32::NEG_INFINITY),
        any::<f32>(),
    ]
}

fn experiment() -> impl Strategy<Value = ExperimentConfig> {
    (
        plain_name(),
        plain_name(),
        any::<u64>(),
        any::<u64>(),
        prop::option::of(plain_name()),
        0usize..2_000_000,
        any_f32(),
    )
        .prop_map(
            |(task, method, seed, data_seed, critic, hold_steps, release)| ExperimentConfig {
                task,
                method,
                seed,
                data_seed,
                env: Default::default(),
                learner: PluginRef::named("ppo"),
                critic: critic.clone().map(PluginRef::named),
                recovery: critic.map(|_| PluginRef::named("learned")),
                shield: ShieldConfig {
                    hold_steps,
                    release_fraction: release,
                },
            },
        )
}

proptest! {
    #[test]
    fn a_written_config_reads_back_or_is_refused_by_name(cfg in experiment()) {
        let text = cfg.to_toml_string();
        let in_range = (0.0..=1.0).contains(&cfg.shield.release_fraction)
            && cfg.shield.hold_steps <= 1_000_000;
        match ExperimentConfig::from_toml_str(&text, "prop.toml") {
            Ok(back) => {
                prop_assert!(in_range, "accepted {:?}", cfg.shield);
                prop_assert_eq!(back, cfg);
            }
            Err(e) => {
                let msg = e.to_string();
                prop_assert!(!in_range, "refused a valid config: {}", msg);
                prop_assert!(
                    msg.contains("release_fraction") || msg.contains("hold_steps"),
                    "{}", msg
                );
            }
        }
    }

    #[test]
    fn in_range_accepts_exactly_the_finite_values_inside(
        v in any::<f64>(),
        lo in -10.0f64..10.0,
        width in 0.0f64..10.0,
    ) {
        let hi = lo + width;
        let ok = Checker::new("prop").in_range("key", v, lo, hi).is_ok();
        prop_assert_eq!(ok, v.is_finite() && v >= lo && v <= hi);
    }

    #[test]
    fn count_accepts_exactly_the_counts_inside(
        v in any::<usize>(),
        lo in 0usize..100,
        hi in 0usize..1_000_000,
    ) {
        let r = Checker::new("prop").count("n", v, lo, hi);
        prop_assert_eq!(r.is_ok(), v >= lo && v <= hi);
        if let Err(e) = r {
            prop_assert!(e.to_string().contains("`n`"));
        }
    }

    #[test]
    fn any_text_parses_or_errors_without_panicking(text in "\\PC{0,200}") {
        let _ = ExperimentConfig::from_toml_str(&text, "prop.toml");
    }
}
