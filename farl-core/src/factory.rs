//! How an experiment makes its envs: an [`EnvFactory`], so the same shielded loop runs on a
//! vector of simulated tasks or on a robot. [`RegistryEnvs`] builds a registered env plugin by
//! name; [`make_envs`] builds the copies a run asks for, within what the env allows.

use crate::env::Env;
use crate::error::{Error, Result};
use crate::registry::{build_env, BuildContext, PluginConfig};

/// Makes the envs of a run.
pub trait EnvFactory {
    /// Builds one env; `seed` seeds whatever its construction randomises.
    fn make(&self, seed: u64) -> Result<Box<dyn Env>>;
    /// The env's name, for messages.
    fn name(&self) -> &str;
}

/// An env plugin of the registry, built by name from its config section.
#[derive(Clone, Debug, PartialEq)]
pub struct RegistryEnvs {
    /// Registry name (a FailureBench task, `robot`, ...).
    pub name: String,
    /// The plugin's config section.
    pub config: PluginConfig,
}

impl RegistryEnvs {
    /// The env plugin `name` with options `config`.
    pub fn new(name: impl Into<String>, config: PluginConfig) -> Self {
        Self {
            name: name.into(),
            config,
        }
    }
}

impl EnvFactory for RegistryEnvs {
    fn make(&self, seed: u64) -> Result<Box<dyn Env>> {
        build_env(&self.name, &self.config, &BuildContext::with_seed(seed))
    }

    fn name(&self) -> &str {
        &self.name
    }
}

/// `n` envs from `factory`, all built with `seed`; `None` takes as many as the env allows side
/// by side, at most `default_n` ([`Env::max_parallel`]: one for a physical robot). Asking for
/// more than the env allows, or for none, is an error that says so.
pub fn make_envs(
    factory: &dyn EnvFactory,
    n: Option<usize>,
    default_n: usize,
    seed: u64,
) -> Result<Vec<Box<dyn Env>>> {
    let first = factory.make(seed)?;
    let limit = first.max_parallel();
    let n = match n {
        Some(0) => {
            return Err(Error::Config {
                context: format!("env `{}`", factory.name()),
                message: "a run needs at least 1 env, got 0".into(),
            })
        }
        Some(n) => n,
        None => limit.map_or(default_n, |l| l.min(default_n)).max(1),
    };
    if let Some(limit) = limit.filter(|&l| n > l) {
        return Err(Error::Config {
            context: format!("env `{}`", factory.name()),
            message: format!("runs at most {limit} at a time (asked for {n}); use --envs {limit}"),
        });
    }
    let mut envs = Vec::with_capacity(n);
    envs.push(first);
    for _ in 1..n {
        envs.push(factory.make(seed)?);
    }
    Ok(envs)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::env::tests::LineEnv;

    struct Lines {
        limit: Option<usize>,
    }

    /// A line env that allows `limit` copies.
    struct Limited(LineEnv, Option<usize>);
    impl Env for Limited {
        fn spec(&self) -> &crate::EnvSpec {
            self.0.spec()
        }
        fn reset(&mut self, seed: u64, obs: &mut [f32]) -> Result<()> {
            self.0.reset(seed, obs)
        }
        fn step(&mut self, a: &[f32], obs: &mut [f32]) -> Result<crate::StepResult> {
            self.0.step(a, obs)
        }
        fn snapshot(&self) -> Result<crate::EnvSnapshot> {
            self.0.snapshot()
        }
        fn restore(&mut self, s: &crate::EnvSnapshot, obs: &mut [f32]) -> Result<()> {
            self.0.restore(s, obs)
        }
        fn max_parallel(&self) -> Option<usize> {
            self.1
        }
    }

    impl EnvFactory for Lines {
        fn make(&self, _seed: u64) -> Result<Box<dyn Env>> {
            Ok(Box::new(Limited(LineEnv::new(), self.limit)))
        }
        fn name(&self) -> &str {
            "line"
        }
    }

    #[test]
    fn envs_are_made_within_what_the_env_allows() {
        let any = Lines { limit: None };
        assert_eq!(make_envs(&any, None, 16, 0).unwrap().len(), 16);
        assert_eq!(make_envs(&any, Some(3), 16, 0).unwrap().len(), 3);
        let one = Lines { limit: Some(1) };
        assert_eq!(make_envs(&one, None, 16, 0).unwrap().len(), 1);
        let err = make_envs(&one, Some(4), 16, 0).err().unwrap().to_string();
        assert!(
            err.contains("at most 1") && err.contains("--envs 1"),
            "{err}"
        );
        let err = make_envs(&any, Some(0), 16, 0).err().unwrap().to_string();
        assert!(err.contains("at least 1"), "{err}");
    }
}
