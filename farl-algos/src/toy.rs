//! A 1-D reaching task for the crate's own tests: fast, with a failure region, so learners and the
//! runner can be tested in seconds without physics.

use farl_core::rng::rng_from_seed;
use farl_core::{Env, EnvSnapshot, EnvSpec, Result, StepResult};
use rand::Rng;

/// obs = [x, goal]; x += 0.1·clip(a); reward 1 − 2|x − goal|; |x| > 1 is a failure that ends the
/// episode; 25 steps per episode.
pub struct Reach {
    spec: EnvSpec,
    x: f32,
    goal: f32,
    t: usize,
}

impl Reach {
    pub fn new() -> Self {
        Self {
            spec: EnvSpec {
                name: "toy-reach".into(),
                obs_dim: 2,
                act_dim: 1,
                action_low: vec![-1.0],
                action_high: vec![1.0],
                max_episode_steps: 25,
                control_hz: 10.0,
            },
            x: 0.0,
            goal: 0.0,
            t: 0,
        }
    }
}

impl Env for Reach {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }
    fn reset(&mut self, seed: u64, obs: &mut [f32]) -> Result<()> {
        let mut r = rng_from_seed(seed);
        self.x = r.gen_range(-0.8..0.8);
        self.goal = r.gen_range(-0.6..0.6);
        self.t = 0;
        obs.copy_from_slice(&[self.x, self.goal]);
        Ok(())
    }
    fn step(&mut self, a: &[f32], obs: &mut [f32]) -> Result<StepResult> {
        self.spec.check_action(a)?;
        self.x += 0.1 * a[0].clamp(-1.0, 1.0);
        self.t += 1;
        obs.copy_from_slice(&[self.x, self.goal]);
        let fail = self.x.abs() > 1.0;
        Ok(StepResult {
            reward: 1.0 - 2.0 * (self.x - self.goal).abs(),
            cost: fail as u8 as f32,
            failure_kind: None,
            terminated: fail,
            truncated: self.t >= self.spec.max_episode_steps,
            success: (self.x - self.goal).abs() < 0.05,
        })
    }
    fn snapshot(&self) -> Result<EnvSnapshot> {
        Ok(EnvSnapshot::new("toy-reach", (self.x, self.goal, self.t)))
    }
    fn restore(&mut self, s: &EnvSnapshot, obs: &mut [f32]) -> Result<()> {
        let &(x, g, t) = s.state::<(f32, f32, usize)>("toy-reach")?;
        (self.x, self.goal, self.t) = (x, g, t);
        obs.copy_from_slice(&[x, g]);
        Ok(())
    }
}

/// A VecEnv of `n` reach envs.
pub fn reach_vec(n: usize, seed: u64) -> farl_core::VecEnv {
    let envs: Vec<Box<dyn Env>> = (0..n)
        .map(|_| Box::new(Reach::new()) as Box<dyn Env>)
        .collect();
    farl_core::VecEnv::new(envs, seed).unwrap()
}
