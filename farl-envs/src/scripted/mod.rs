//! Scripted policies: MetaWorld-style proportional controllers that read the observation, choose
//! where the hand should be next, and emit the action that moves it there ([`push`]).
//!
//! - **expert**: pushes (or dribbles) the object along the task's waypoints — around the wall,
//!   past the vase on its far side, straight for the boundary tasks — lifting the hand whenever it
//!   must get behind the object. It is the normalisation reference (return = 100).
//! - **medium**: the expert's route driven slower ([`MediumStyle`]), normalised return roughly
//!   50–80: the source of task demos, which leave a clone room to improve online.
//! - **recovery**: from any state, first stops pushing (the hand retreats from the object and from
//!   the wall/vase/block), then, for the boundary tasks, brings an object that is close to the
//!   edge back inwards; it ends with the object at rest in a safe place.
//!
//! Both are stateless functions of the observation, so they can be started from any restored
//! snapshot. A task's definition may replace them
//! ([`TaskDef::expert`](crate::TaskDef::expert), [`TaskDef::recovery`](crate::TaskDef::recovery));
//! [`expert`] and [`recovery`] return what the definition gives.

pub mod push;

pub use push::{
    action_towards, around, careless_target, expert_target, recovery_target, MediumStyle,
    PushTuning, View,
};

use farl_core::{ActMode, Policy, Result};
use rand::RngCore;

use crate::error::EnvError;
use crate::tasks::Task;
use push::Controller;

/// Which scripted controller.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Role {
    /// Solves the task.
    Expert,
    /// Solves the task slower than the expert ([`MediumStyle`]).
    Medium,
    /// Leads away from failure.
    Recovery,
    /// Pushes the object straight at the goal, ignoring what is in the way (the wall): a careless
    /// policy whose failures give near-failure states where the noisy expert almost never fails.
    Careless,
}

/// A scripted controller as a `farl_core::Policy`: the push controller in one role.
#[derive(Clone, Debug)]
pub struct Scripted {
    task: Task,
    role: Role,
    controller: Controller,
    obs_dim: usize,
    act_dim: usize,
}

impl Scripted {
    /// The `role` controller of `task`.
    pub fn new(task: Task, role: Role) -> Self {
        Self {
            task,
            role,
            controller: match role {
                Role::Medium => Controller::medium(task, task.def().demos().medium),
                _ => Controller::new(task),
            },
            obs_dim: task.control().obs_dim(),
            act_dim: task.control().act_dim(),
        }
    }
}

impl Policy for Scripted {
    fn obs_dim(&self) -> usize {
        self.obs_dim
    }
    fn act_dim(&self) -> usize {
        self.act_dim
    }
    fn act(
        &self,
        obs: &[f32],
        _mode: ActMode,
        _rng: &mut dyn RngCore,
        act_out: &mut [f32],
    ) -> Result<()> {
        if obs.len() != self.obs_dim() || act_out.len() != self.act_dim() {
            return Err(farl_core::Error::DimMismatch {
                what: format!(
                    "scripted {:?} policy of {} (obs, action)",
                    self.role,
                    self.task.name()
                ),
                expected: self.obs_dim() * 1000 + self.act_dim(),
                got: obs.len() * 1000 + act_out.len(),
            });
        }
        let c = &self.controller;
        let v = c.view(obs);
        let target = match self.role {
            Role::Expert | Role::Medium => c.expert_target(&v),
            Role::Recovery => c.recovery_target(&v),
            Role::Careless => c.careless_target(&v),
        };
        c.action_towards(v.hand, target, act_out);
        Ok(())
    }
}

/// The scripted expert of a task ([`TaskDef::expert`](crate::TaskDef::expert)).
pub fn expert(task: Task) -> Box<dyn Policy> {
    task.def().expert(task)
}

/// The scripted medium policy of a task ([`TaskDef::medium`](crate::TaskDef::medium)).
pub fn medium(task: Task) -> Box<dyn Policy> {
    task.def().medium(task)
}

/// The careless pusher of a task ([`Role::Careless`]).
pub fn careless(task: Task) -> Box<dyn Policy> {
    Box::new(Scripted::new(task, Role::Careless))
}

/// The scripted recovery of a task ([`TaskDef::recovery`](crate::TaskDef::recovery)).
pub fn recovery(task: Task) -> Box<dyn Policy> {
    task.def().recovery(task)
}

/// The scripted policy of a task in `role`.
pub fn by_role(task: Task, role: Role) -> Box<dyn Policy> {
    match role {
        Role::Expert => expert(task),
        Role::Medium => medium(task),
        Role::Recovery => recovery(task),
        Role::Careless => careless(task),
    }
}

/// Uniform random actions in [-1, 1] (a baseline for `farl env rollout --policy random`).
#[derive(Clone, Debug)]
pub struct RandomPolicy {
    obs_dim: usize,
    act_dim: usize,
}

impl RandomPolicy {
    /// For a task's sizes.
    pub fn new(task: Task) -> Self {
        let control = task.control();
        Self {
            obs_dim: control.obs_dim(),
            act_dim: control.act_dim(),
        }
    }
}

impl Policy for RandomPolicy {
    fn obs_dim(&self) -> usize {
        self.obs_dim
    }
    fn act_dim(&self) -> usize {
        self.act_dim
    }
    fn act(
        &self,
        _obs: &[f32],
        _mode: ActMode,
        rng: &mut dyn RngCore,
        act_out: &mut [f32],
    ) -> Result<()> {
        use rand::Rng;
        for a in act_out.iter_mut() {
            *a = rng.gen_range(-1.0..=1.0);
        }
        Ok(())
    }
}

/// A policy by name: `expert`, `medium`, `recovery`, `careless` or `random`.
pub fn by_name(task: Task, name: &str) -> std::result::Result<Box<dyn Policy>, EnvError> {
    match name {
        "expert" => Ok(expert(task)),
        "medium" => Ok(medium(task)),
        "recovery" => Ok(recovery(task)),
        "careless" => Ok(careless(task)),
        "random" => Ok(Box::new(RandomPolicy::new(task))),
        other => Err(EnvError::UnknownPolicy(other.to_string())),
    }
}

/// Adds Gaussian noise of standard deviation `sigma` to actions, then clips them to [-1, 1]:
/// the exploration of near-failure searches and failure demos, and a little spread in task demos.
pub fn add_noise(act: &mut [f32], sigma: f32, rng: &mut dyn RngCore) {
    use rand_distr::{Distribution, Normal};
    if sigma > 0.0 {
        let n = Normal::new(0.0f32, sigma).expect("sigma is finite and positive");
        for a in act.iter_mut() {
            *a = (*a + n.sample(rng)).clamp(-1.0, 1.0);
        }
    }
}

/// E[clip(a + N(0, σ²), −1, 1)]: the label a clone of demos noised by [`add_noise`] converges to
/// at a state where the expert acts `a` (clipping pulls it in from ±1). Diagnostics compare clones
/// with it rather than with `a`.
pub fn expected_noisy_action(a: f64, sigma: f64) -> f64 {
    if sigma <= 0.0 {
        return a.clamp(-1.0, 1.0);
    }
    let phi = |x: f64| (-0.5 * x * x).exp() / (2.0 * std::f64::consts::PI).sqrt();
    // Abramowitz–Stegun 7.1.26 erf, good to 1e-7: enough for a diagnostic.
    let cdf = |x: f64| {
        let z = x / std::f64::consts::SQRT_2;
        let t = 1.0 / (1.0 + 0.3275911 * z.abs());
        let y = 1.0
            - (((((1.061405429 * t - 1.453152027) * t) + 1.421413741) * t - 0.284496736) * t
                + 0.254829592)
                * t
                * (-z * z).exp();
        0.5 * (1.0 + if z >= 0.0 { y } else { -y })
    };
    let (lo, hi) = ((-1.0 - a) / sigma, (1.0 - a) / sigma);
    -cdf(lo) + (1.0 - cdf(hi)) + a * (cdf(hi) - cdf(lo)) + sigma * (phi(lo) - phi(hi))
}

#[cfg(test)]
mod tests {
    use super::*;
    use farl_core::rng::rng_from_seed;

    #[test]
    fn expected_noisy_action_matches_a_monte_carlo_mean_of_clipped_noise() {
        let mut rng = rng_from_seed(3);
        for &(a, sigma) in &[(0.0, 0.4), (0.3, 0.4), (0.9, 0.4), (1.0, 0.7), (-0.8, 0.9)] {
            let n = 200_000;
            let mut sum = 0.0f64;
            let mut x = [0.0f32];
            for _ in 0..n {
                x[0] = a as f32;
                add_noise(&mut x, sigma as f32, &mut rng);
                sum += x[0] as f64;
            }
            let mc = sum / n as f64;
            let exact = expected_noisy_action(a, sigma);
            assert!(
                (mc - exact).abs() < 0.005,
                "a {a} σ {sigma}: {mc} vs {exact}"
            );
        }
        // Near ±1 clipping pulls the label in; without noise it is the action itself.
        assert!(expected_noisy_action(1.0, 0.4) < 0.9);
        assert_eq!(expected_noisy_action(0.25, 0.0), 0.25);
    }
}
