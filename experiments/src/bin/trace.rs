//! Prints hand and object positions along one expert episode (development aid).
//!
//! `cargo run --release -p farl-experiments --bin trace [task] [seed|epN] [every] [noise]`
use farl_core::{ActMode, Env};
use farl_envs::{scripted, FailureBench, Task, TaskConfig};

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let task = Task::from_name(args.get(1).map(String::as_str).unwrap_or("bounded-push")).unwrap();
    // `epN` means the seed of episode N of a rollout with seed 0 (as `failure_margins` numbers them).
    let seed: u64 = match args.get(2) {
        Some(s) if s.starts_with("ep") => {
            farl_envs::rollout::episode_seed(0, s[2..].parse().expect("epN"))
        }
        Some(s) => s.parse().expect("seed"),
        None => 1,
    };
    let every: usize = args.get(3).and_then(|s| s.parse().ok()).unwrap_or(20);
    let noise: f32 = args.get(4).and_then(|s| s.parse().ok()).unwrap_or(0.0);
    let mut env = FailureBench::new(task, TaskConfig::default());
    let p = scripted::expert(task);
    let mut obs = vec![0.0; env.spec().obs_dim];
    let mut next = obs.clone();
    let mut a = vec![0.0; env.spec().act_dim];
    env.reset(seed, &mut obs).unwrap();
    println!(
        "goal {:?} obstacle {:?}",
        env.layout().goal,
        env.layout().obstacle
    );
    let mut rng = farl_core::rng::rng_from_seed(0);
    for t in 0..env.spec().max_episode_steps {
        p.act(&obs, ActMode::Mean, &mut rng, &mut a).unwrap();
        scripted::add_noise(&mut a, noise, &mut rng);
        let r = env.step(&a, &mut next).unwrap();
        if t % every == 0 || r.done() {
            let h = env.hand_position();
            let o = env.object_position();
            if let Some(b) = env.scene().obstacle_position() {
                print!("block ({:6.3} {:6.3}) ", b.x, b.y);
            }
            println!("t {t:3} a [{:5.2} {:5.2} {:5.2}] hand ({:6.3} {:6.3} {:6.3}) obj ({:6.3} {:6.3} {:6.3}) r {:5.2} s {} c {}",
                a[0], a[1], a[2], h.x, h.y, h.z, o.x, o.y, o.z, r.reward, r.success, r.cost);
        }
        std::mem::swap(&mut obs, &mut next);
        if r.done() {
            break;
        }
    }
}
