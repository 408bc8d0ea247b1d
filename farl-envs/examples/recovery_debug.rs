//! Development aid: near-failure starts and what the scripted recovery does from them.
use farl_core::{ActMode, Env};
use farl_envs::demos::{near_failure_states, DemoConfig};
use farl_envs::{scripted, FailureBench, Task, TaskConfig};

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let task = Task::from_name(args.get(1).map(String::as_str).unwrap_or("bounded-push")).unwrap();
    let n: usize = args.get(2).and_then(|s| s.parse().ok()).unwrap_or(5);
    let expert = farl_envs::demos::near_failure_explorer(task);
    let starts =
        near_failure_states(task, expert.as_ref(), n, 0, &DemoConfig::for_task(task)).unwrap();
    let rec = scripted::recovery(task);
    let mut env = FailureBench::new(task, TaskConfig::default());
    let mut obs = vec![0.0; env.spec().obs_dim];
    let mut next = obs.clone();
    let mut a = vec![0.0; env.spec().act_dim];
    let mut rng = farl_core::rng::rng_from_seed(0);
    for (i, s) in starts.iter().enumerate() {
        env.restore(&s.snapshot, &mut obs).unwrap();
        let v = scripted::View::decode(task, &obs);
        println!(
            "start {i}: k {} hand {:?} obj {:?} vel {:?} obstacle {:?}",
            s.steps_before_failure, v.hand, v.object, v.object_velocity, v.obstacle
        );
        for t in 0..farl_envs::demos::recovery_horizon(task) {
            rec.act(&obs, ActMode::Mean, &mut rng, &mut a).unwrap();
            let r = env.step(&a, &mut next).unwrap();
            std::mem::swap(&mut obs, &mut next);
            if t % 5 == 0 || r.is_failure() {
                println!(
                    "  t {t:3} a {:?} hand {:?} obj {:?} v {:?} c {}",
                    &a[..3],
                    env.hand_position(),
                    env.object_position(),
                    env.scene().object_velocity(),
                    r.cost
                );
            }
            if r.done() {
                break;
            }
        }
    }
}
