//! A FARL variant composed from registry names in code: the `world-model` critic with a stricter
//! ε_safe and a shorter horizon (8, the default is 10), the `learned` recovery, a `ppo` learner
//! with a short rollout and a 5-step shield hold, then a tiny online fine-tune on `bounded-push`.
//! Any registered critic, recovery or learner, built-in or your own, is picked the same way.
//!
//! `cargo run --release --example farl_variant -- [PRETRAINED_DIR]`. Without a folder it first
//! collects small demo sets and pre-trains on them with tiny budgets (about a minute), so the
//! numbers it prints only show that the pieces fit together.

use std::path::PathBuf;

use farl::algos::finetune::{finetune, FinetuneRequest, SessionMode};
use farl::algos::learned_recovery::LearnedRecoveryConfig;
use farl::algos::pretrain::{pretrain, PretrainConfig};
use farl::algos::task_policy::UniO4TaskConfig;
use farl::algos::uni_o4::UniO4Config;
use farl::algos::world_model_critic::WorldModelCriticConfig;
use farl::core::{ExperimentConfig, PluginRef, ShieldConfig};
use farl::envs::demos::{collect_recovery_demos, collect_task_demos, DemoConfig};
use farl::envs::Task;

fn tiny_pretrain(dir: &std::path::Path) -> anyhow::Result<PathBuf> {
    let data = dir.join("data");
    std::fs::create_dir_all(&data)?;
    let cfg = DemoConfig::for_task(Task::BoundedPush);
    collect_task_demos(Task::BoundedPush, 5, 0, &cfg)?.save_mcap(data.join("task.mcap"))?;
    collect_recovery_demos(Task::BoundedPush, 20, 0, &cfg)?
        .0
        .save_mcap(data.join("recovery.mcap"))?;
    let tiny = UniO4Config {
        policy_hidden: vec![64, 64],
        value_hidden: vec![64, 64],
        members: 2,
        value_steps: 100,
        q_steps: 100,
        bc_steps: 200,
        dyn_steps: 50,
        improve_steps: 20,
        ..UniO4Config::default()
    };
    let task_policy = UniO4TaskConfig {
        recipe: tiny.clone(),
        handover_eval_episodes: 2,
        ..UniO4TaskConfig::default()
    };
    let world_model = WorldModelCriticConfig {
        steps: 100,
        ..WorldModelCriticConfig::default()
    };
    let cfg = PretrainConfig {
        task_policy: PluginRef::with_config("uni-o4", &task_policy)?,
        critics: vec![PluginRef::with_config("world-model", &world_model)?],
        recoveries: vec![PluginRef::with_config(
            "learned",
            &LearnedRecoveryConfig { uni_o4: tiny },
        )?],
        failure_transitions: 2_000,
        critic_eval_transitions: 2_000,
        eval_episodes: 2,
        ..PretrainConfig::default()
    };
    let out = dir.join("pretrained");
    pretrain("bounded-push", &data, &out, &cfg, 0, &mut |m| {
        println!("  {m}")
    })?;
    Ok(out)
}

fn main() -> anyhow::Result<()> {
    farl::link_all();
    let tmp = tempfile::tempdir()?;
    let pretrained = match std::env::args().nth(1) {
        Some(p) => PathBuf::from(p),
        None => tiny_pretrain(tmp.path())?,
    };

    // The variant: every part is a registry name plus its TOML options.
    let critic: toml::Table = toml::from_str("threshold = 0.2\nhorizon = 8")?;
    let learner: toml::Table = toml::from_str("rollout_steps = 1024\nepochs = 4")?;
    let cfg = ExperimentConfig {
        task: "bounded-push".into(),
        method: "farl-strict-h8".into(),
        seed: 0,
        data_seed: 0,
        env: Default::default(),
        learner: PluginRef {
            name: "ppo".into(),
            config: learner,
        },
        critic: Some(PluginRef {
            name: "world-model".into(),
            config: critic,
        }),
        recovery: Some(PluginRef::named("learned")),
        // The recovery keeps control 5 steps after each alarm (the default is 0, the paper's
        // per-step rule).
        shield: ShieldConfig {
            hold_steps: 5,
            ..ShieldConfig::default()
        },
    };
    println!("{}", cfg.to_toml_string());
    let envs = cfg.env_plugin()?;
    let run = FinetuneRequest {
        cfg: &cfg,
        pretrained: &pretrained,
        envs: &envs,
        n_envs: Some(8),
        steps: 4_096,
        episodes: None,
        stop: None,
        eval_episodes: Some(0),
        periodic_eval: None,
        session: SessionMode::Off,
    };
    let outcome = finetune(&run, None, |_, _| {})?;
    let s = outcome.report.summary(10);
    println!(
        "{}: {} episodes, {} failure episodes, {} shield interventions, {:.0} env steps/s",
        cfg.method, s.episodes, s.failure_episodes, s.interventions, s.steps_per_sec
    );
    Ok(())
}
