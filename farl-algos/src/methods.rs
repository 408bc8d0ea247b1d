//! Methods as the benchmark names them: a method is a composition of registry names
//! (a learner, and optionally a shield made of a critic and a recovery). Adding a method is adding
//! a row to [`METHODS`].

use farl_core::{Error, ExperimentConfig, PluginRef, Result};

/// One method: the registry names it is made of.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Method {
    /// Name used on the command line and in reports.
    pub name: &'static str,
    /// One line for `--help` and reports.
    pub summary: &'static str,
    /// Learner registry name.
    pub learner: &'static str,
    /// Critic registry name of the shield (None = unshielded).
    pub critic: Option<&'static str>,
    /// Recovery registry name of the shield.
    pub recovery: Option<&'static str>,
}

/// Every method this crate knows (the paper's seven: FARL, Uni-O4, three safe-RL baselines, two ablations).
pub const METHODS: &[Method] = &[
    Method {
        name: "farl",
        summary:
            "PPO fine-tuning shielded by the world-model critic and the learned recovery policy",
        learner: "ppo",
        critic: Some("world-model"),
        recovery: Some("learned"),
    },
    Method {
        name: "uni-o4",
        summary: "PPO fine-tuning of the Uni-O4 pre-trained policy, no shield",
        learner: "ppo",
        critic: None,
        recovery: None,
    },
    Method {
        name: "ppo-lag",
        summary: "PPO-Lagrangian fine-tuning of the pre-trained policy, no shield",
        learner: "ppo-lag",
        critic: None,
        recovery: None,
    },
    Method {
        name: "p3o",
        summary: "P3O (penalised PPO) fine-tuning of the pre-trained policy, no shield",
        learner: "p3o",
        critic: None,
        recovery: None,
    },
    Method {
        name: "cpo",
        summary: "CPO fine-tuning of the pre-trained policy, no shield",
        learner: "cpo",
        critic: None,
        recovery: None,
    },
    Method {
        name: "rec-rl",
        summary: "PPO fine-tuning shielded by Recovery RL's Q-safe critic and the learned recovery policy",
        learner: "ppo",
        critic: Some("q-safe"),
        recovery: Some("learned"),
    },
    Method {
        name: "mppi",
        summary: "PPO fine-tuning shielded by the world-model critic and MPPI planning in the world model",
        learner: "ppo",
        critic: Some("world-model"),
        recovery: Some("mppi"),
    },
];

/// The method named `name`, or an error listing the known ones.
pub fn find_method(name: &str) -> Result<&'static Method> {
    METHODS
        .iter()
        .find(|m| m.name == name)
        .ok_or_else(|| Error::Config {
            context: "method".into(),
            message: format!(
                "unknown method `{name}`; known methods: {}",
                METHODS
                    .iter()
                    .map(|m| m.name)
                    .collect::<Vec<_>>()
                    .join(", ")
            ),
        })
}

impl Method {
    /// The experiment config this method means on `task` for run `seed` of data seed 0, with
    /// every plugin at its defaults.
    pub fn experiment(&self, task: &str, seed: u64) -> ExperimentConfig {
        ExperimentConfig {
            task: task.to_string(),
            method: self.name.to_string(),
            seed,
            data_seed: 0,
            env: Default::default(),
            learner: PluginRef::named(self.learner),
            critic: self.critic.map(PluginRef::named),
            recovery: self.recovery.map(PluginRef::named),
            shield: Default::default(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn methods_compose_registry_names_and_unknown_is_named() {
        let farl = find_method("farl").unwrap().experiment("bounded-push", 3);
        assert_eq!(farl.critic.as_ref().unwrap().name, "world-model");
        assert_eq!(farl.recovery.as_ref().unwrap().name, "learned");
        farl.validate("farl").unwrap();
        let uni = find_method("uni-o4").unwrap().experiment("bounded-push", 3);
        assert!(uni.critic.is_none() && uni.learner.name == "ppo");
        let err = find_method("nope").unwrap_err().to_string();
        assert!(err.contains("nope") && err.contains("uni-o4"), "{err}");
    }
}
