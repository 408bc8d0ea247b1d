//! The components a pre-training trains: planned from the config before any work starts (every
//! section parsed, requirements added, dependencies first), then each built, fitted through its
//! trait, saved and recorded in the manifest, or rebuilt from the folder when a killed run
//! already recorded it.

use std::path::Path;

use farl_core::registry::{
    build_critic, build_offline, build_recovery, resolve_config, PluginConfig, PluginKind,
};
use farl_core::{
    BuildContext, EnvSpec, Error, FitContext, Metrics, OfflineLearner, PluginRef, RecoveryPolicy,
    Requirement, Result, SafetyCritic,
};

use super::PretrainConfig;
use crate::artifacts::{ComponentRecord, Manifest};

/// One component to train: its kind, registry name and whole config.
#[derive(Clone, Debug, PartialEq)]
pub struct Planned {
    /// Which collection.
    pub kind: PluginKind,
    /// Registry name.
    pub name: String,
    /// Its config, every default filled in.
    pub config: PluginConfig,
}

/// Everything a pre-training trains, in the order it trains it.
#[derive(Clone, Debug)]
pub struct Plan {
    /// The task policy's offline learner.
    pub task_policy: Planned,
    /// Critics and recoveries, each after the components it requires.
    pub components: Vec<Planned>,
}

/// A built critic or recovery.
pub enum Built {
    /// A safety critic.
    Critic(Box<dyn SafetyCritic>),
    /// A recovery policy.
    Recovery(Box<dyn RecoveryPolicy>),
}

impl Built {
    fn build(p: &Planned, ctx: &BuildContext) -> Result<Self> {
        match p.kind {
            PluginKind::Critic => Ok(Built::Critic(build_critic(&p.name, &p.config, ctx)?)),
            PluginKind::Recovery => Ok(Built::Recovery(build_recovery(&p.name, &p.config, ctx)?)),
            other => Err(Error::Unsupported {
                component: format!("{other} `{}`", p.name),
                operation: "training as a critic or recovery".into(),
            }),
        }
    }

    fn requires(&self) -> Vec<Requirement> {
        match self {
            Built::Critic(c) => c.requires(),
            Built::Recovery(r) => r.requires(),
        }
    }

    fn fit(&mut self, ctx: &mut FitContext<'_>) -> Result<Metrics> {
        match self {
            Built::Critic(c) => c.fit(ctx),
            Built::Recovery(r) => r.fit(ctx),
        }
    }

    fn save(&self, dir: &Path) -> Result<()> {
        match self {
            Built::Critic(c) => c.save(dir),
            Built::Recovery(r) => r.save(dir),
        }
    }
}

fn planned(kind: PluginKind, r: &PluginRef) -> Result<Planned> {
    Ok(Planned {
        kind,
        name: r.name.clone(),
        config: resolve_config(kind, &r.name, &r.config)?,
    })
}

/// Plans `cfg`'s components for an env of `spec`: parses every section (a typo or an unknown
/// name is an error now, not after an hour of training), adds what a component requires, and
/// orders each after its requirements.
pub fn plan(cfg: &PretrainConfig, spec: &EnvSpec, log: &mut dyn FnMut(&str)) -> Result<Plan> {
    let task_policy = planned(PluginKind::Offline, &cfg.task_policy)?;
    let ctx = BuildContext {
        seed: 0,
        env_spec: Some(spec.clone()),
        artifacts: None,
    };
    build_offline(&task_policy.name, &task_policy.config, &ctx)?;
    let mut listed: Vec<Planned> = Vec::new();
    for (kind, refs) in [
        (PluginKind::Critic, &cfg.critics),
        (PluginKind::Recovery, &cfg.recoveries),
    ] {
        for r in refs {
            listed.push(planned(kind, r)?);
        }
    }
    let mut requires: Vec<Vec<usize>> = Vec::new();
    let mut i = 0;
    while i < listed.len() {
        let mut deps = Vec::new();
        for req in Built::build(&listed[i], &ctx)?.requires() {
            let at = match listed
                .iter()
                .position(|p| p.kind == req.kind && p.name == req.name)
            {
                Some(at) => at,
                None => {
                    log(&format!(
                        "{} `{}` requires {} `{}`: training it too",
                        listed[i].kind, listed[i].name, req.kind, req.name
                    ));
                    listed.push(planned(req.kind, &PluginRef::named(req.name.clone()))?);
                    listed.len() - 1
                }
            };
            deps.push(at);
        }
        requires.push(deps);
        i += 1;
    }
    let order = dependency_order(&requires).map_err(|at| Error::Config {
        context: format!("{} `{}`", listed[at].kind, listed[at].name),
        message: "its requirements form a cycle".into(),
    })?;
    Ok(Plan {
        task_policy,
        components: order.into_iter().map(|k| listed[k].clone()).collect(),
    })
}

/// Indices in listed order, each preceded by what it requires (depth first); `Err(i)` names a
/// component on a cycle.
fn dependency_order(requires: &[Vec<usize>]) -> std::result::Result<Vec<usize>, usize> {
    #[derive(Clone, Copy, PartialEq)]
    enum Mark {
        New,
        Visiting,
        Placed,
    }
    fn visit(
        i: usize,
        requires: &[Vec<usize>],
        marks: &mut [Mark],
        order: &mut Vec<usize>,
    ) -> std::result::Result<(), usize> {
        match marks[i] {
            Mark::Placed => return Ok(()),
            Mark::Visiting => return Err(i),
            Mark::New => {}
        }
        marks[i] = Mark::Visiting;
        for &d in &requires[i] {
            visit(d, requires, marks, order)?;
        }
        marks[i] = Mark::Placed;
        order.push(i);
        Ok(())
    }
    let mut marks = vec![Mark::New; requires.len()];
    let mut order = Vec::with_capacity(requires.len());
    for i in 0..requires.len() {
        visit(i, requires, &mut marks, &mut order)?;
    }
    Ok(order)
}

/// The record a resumed run finished for `p`, if any; one recorded with another config is an
/// error (the folder holds a pre-training of other settings).
pub fn finished<'m>(
    manifest: &'m Manifest,
    p: &Planned,
    out: &Path,
) -> Result<Option<&'m ComponentRecord>> {
    let Some(r) = manifest.records(p.kind).iter().find(|r| r.name == p.name) else {
        return Ok(None);
    };
    if r.config != p.config {
        return Err(Error::Config {
            context: out.display().to_string(),
            message: format!(
                "holds {} `{}` pre-trained with another config; pre-train into a new folder",
                p.kind, p.name
            ),
        });
    }
    Ok(Some(r))
}

/// Builds `p` from the artifact folder (when `resumed`) or untrained, fits and saves it then.
/// Returns the component and, when it was trained now, its record.
pub fn train_or_load(
    p: &Planned,
    resumed: bool,
    fit: &mut FitContext<'_>,
) -> Result<(Built, Option<ComponentRecord>)> {
    let ctx = BuildContext {
        seed: fit.seed(farl_core::rng::Stream::Component(registry_name(p)?)),
        env_spec: Some(fit.spec.clone()),
        artifacts: resumed.then(|| fit.artifacts.to_path_buf()),
    };
    let mut built = Built::build(p, &ctx)?;
    if resumed {
        fit.log(&format!(
            "{} `{}`: reusing the output folder's",
            p.kind, p.name
        ));
        return Ok((built, None));
    }
    let metrics = built.fit(fit)?;
    built.save(fit.artifacts)?;
    Ok((built, Some(record(p, metrics))))
}

/// The offline learner of `p`, from the folder (when `resumed`) or trained and saved now.
pub fn train_or_load_task_policy(
    p: &Planned,
    resumed: bool,
    fit: &mut FitContext<'_>,
) -> Result<(Box<dyn OfflineLearner>, Option<ComponentRecord>)> {
    let ctx = BuildContext {
        seed: fit.seed(farl_core::rng::Stream::TaskPolicy),
        env_spec: Some(fit.spec.clone()),
        artifacts: resumed.then(|| fit.artifacts.to_path_buf()),
    };
    let mut learner = build_offline(&p.name, &p.config, &ctx)?;
    if resumed {
        fit.log("task policy: reusing the checkpoint in the output folder");
        return Ok((learner, None));
    }
    let metrics = learner.fit(fit)?;
    learner.save(fit.artifacts)?;
    Ok((learner, Some(record(p, metrics))))
}

fn record(p: &Planned, metrics: Metrics) -> ComponentRecord {
    ComponentRecord {
        name: p.name.clone(),
        config: p.config.clone(),
        threshold: None,
        metrics,
    }
}

/// The registry's own `&'static` spelling of `p`'s name (its seed stream is named by it).
fn registry_name(p: &Planned) -> Result<&'static str> {
    use farl_core::registry::{find, CriticPlugin, PluginEntry, RecoveryPlugin};
    Ok(match p.kind {
        PluginKind::Critic => find::<CriticPlugin>(&p.name)?.name(),
        _ => find::<RecoveryPlugin>(&p.name)?.name(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn toy_spec() -> EnvSpec {
        use farl_core::Env;
        crate::toy::Reach::new().spec().clone()
    }

    #[test]
    fn what_a_component_requires_is_planned_before_it() {
        let cfg = PretrainConfig {
            critics: vec![],
            recoveries: vec![PluginRef::named("mppi"), PluginRef::named("learned")],
            ..PretrainConfig::default()
        };
        let mut lines = Vec::new();
        let plan = plan(&cfg, &toy_spec(), &mut |l| lines.push(l.to_string())).unwrap();
        let order: Vec<(PluginKind, &str)> = plan
            .components
            .iter()
            .map(|p| (p.kind, p.name.as_str()))
            .collect();
        assert_eq!(
            order,
            [
                (PluginKind::Critic, "world-model"),
                (PluginKind::Recovery, "mppi"),
                (PluginKind::Recovery, "learned"),
            ]
        );
        assert!(
            lines
                .iter()
                .any(|l| l.contains("requires critic `world-model`")),
            "{lines:?}"
        );
        // Every section comes back whole, defaults filled in.
        assert_eq!(plan.components[0].config["horizon"].as_integer(), Some(10));
        assert_eq!(plan.task_policy.name, "uni-o4");
    }

    #[test]
    fn a_typo_or_an_unknown_name_is_refused_before_any_work() {
        let mut bad = PluginRef::named("world-model");
        bad.config.insert("stepz".into(), toml::Value::Integer(3));
        let cfg = PretrainConfig {
            critics: vec![bad],
            ..PretrainConfig::default()
        };
        let err = plan(&cfg, &toy_spec(), &mut |_| {})
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("world-model") && err.contains("stepz"),
            "{err}"
        );
        let cfg = PretrainConfig {
            critics: vec![PluginRef::named("oracle")],
            ..PretrainConfig::default()
        };
        let err = plan(&cfg, &toy_spec(), &mut |_| {})
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("unknown critic `oracle`") && err.contains("q-safe"),
            "{err}"
        );
    }

    #[test]
    fn requirements_come_first_and_cycles_are_named() {
        // 0 needs 2, 2 needs 1.
        assert_eq!(
            dependency_order(&[vec![2], vec![], vec![1]]),
            Ok(vec![1, 2, 0])
        );
        assert_eq!(dependency_order(&[vec![], vec![]]), Ok(vec![0, 1]));
        assert!(dependency_order(&[vec![1], vec![0]]).is_err());
    }
}
