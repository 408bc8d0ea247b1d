//! Development aid: the scripted recovery's success from near-failure states, per task.
use farl_envs::demos::{near_failure_states, run_recoveries, DemoConfig};
use farl_envs::Task;

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let n: usize = args.get(1).and_then(|s| s.parse().ok()).unwrap_or(100);
    for task in Task::ALL {
        if args.get(2).is_some_and(|o| o != task.name()) {
            continue;
        }
        let t = std::time::Instant::now();
        let cfg = DemoConfig::for_task(task);
        let expert = farl_envs::demos::near_failure_explorer(task);
        match near_failure_states(task, expert.as_ref(), n, 0, &cfg) {
            Ok(starts) => {
                let r = run_recoveries(task, &starts, 0, None).unwrap();
                println!(
                    "{:26} recovery avoided {}/{} ({:.0}%)  ({:.0}s)",
                    task.name(),
                    r.avoided,
                    r.starts,
                    100.0 * r.rate(),
                    t.elapsed().as_secs_f32()
                );
            }
            Err(e) => println!("{:26} {e}", task.name()),
        }
    }
}
