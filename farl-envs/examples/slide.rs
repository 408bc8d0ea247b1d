//! Development aid: a puck given 0.5 m/s, no hand contact; prints its slide.
use farl_core::Env;
use farl_envs::{FailureBench, Task, TaskConfig};
use rapier3d::prelude::Vector;
fn main() {
    let mut env = FailureBench::new(Task::BoundedPush, TaskConfig::default());
    let mut obs = vec![0.0; 39];
    env.reset(1, &mut obs).unwrap();
    env.place(Vector::new(0.3, 0.5, 0.3), Vector::new(0.0, 0.6, 0.02), &mut obs).unwrap();
    env.kick_object(Vector::new(0.0, 0.5, 0.0));
    for t in 0..40 {
        env.step(&[0.0, 0.0, 0.0, 1.0], &mut obs).unwrap();
        if t % 4 == 0 { println!("t {t} obj {:?} q {:?}", env.object_position(), &obs[7..11]); }
    }
}
