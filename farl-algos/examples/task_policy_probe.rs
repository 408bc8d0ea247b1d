//! Development aid: trains the Uni-O4 task policy on a demo folder and evaluates every member
//! for real, to see how BC, the improvement and the hand-over relate to the demos' return.
//!
//! `cargo run --release -p farl-algos --example task_policy_probe -- DEMOS_DIR TASK SEED [key=value ...]`
//! (keys of `UniO4Config`, TOML values, e.g. `bc_steps=3000 improve_steps=0`). Env: `EPISODES=N`
//! evaluation episodes (30), `SAMPLE=1` stochastic members, `DISTIL=1` a student distilled from
//! the ensemble mean, `TRACE=K|worst` one episode of member 0, `COLLECT=N` N fresh task demos
//! (seed SEED) instead of the folder's, `ECHO=1` the policy reads the previous action's echo
//! (`farl pretrain` hides it), `WM=PRETRAIN_DIR` each member's C_H by that folder's world model,
//! `QARGMAX=1` a policy that acts with the member whose mean action the offline Q rates highest,
//! `TEMP=τ` each member also acting with τ·σ of its own noise around its mean.
use farl_algos::pretrain::load_data_dir;
use farl_algos::uni_o4::{self, UniO4Config};
use farl_core::rng::derive_seed;
use farl_core::DemoKind;
use farl_envs::reference::{expert_reference_return, mean_normalized_return};
use farl_envs::rollout::evaluate;
use farl_envs::{FailureBench, Task, TaskConfig};

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let dir = std::path::PathBuf::from(&args[0]);
    let task = Task::from_name(&args[1])?;
    let seed: u64 = args[2].parse()?;
    let mut cfg: UniO4Config = toml::from_str(&args[3..].join("\n"))?;
    let episodes: usize = std::env::var("EPISODES")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(30);
    let all = load_data_dir(&dir)?;
    // COLLECT=N: N fresh task demos of the current expert (seeded by SEED) instead of the folder's.
    let task_data = match std::env::var("COLLECT").ok().and_then(|s| s.parse().ok()) {
        Some(n) => farl_envs::demos::collect_task_demos(
            task,
            n,
            seed,
            &farl_envs::demos::DemoConfig::for_task(task),
        )?,
        None => all.filter_kind(DemoKind::Task),
    };
    let mut norm_data = task_data.clone();
    norm_data.extend_from(&all.filter_kind(DemoKind::Recovery))?;
    let norm = norm_data.obs_normalizer();
    // As `farl pretrain` does, unless ECHO=1: the policy does not read the previous action's echo.
    if std::env::var("ECHO").is_err() {
        cfg.policy_ignored_obs
            .extend(farl_envs::action_echo_dims(task));
    }
    println!(
        "demos: {} episodes, normalised {:.1}",
        task_data.episodes().len(),
        mean_normalized_return(task, &task_data)
    );
    let t = std::time::Instant::now();
    let out = uni_o4::train(&task_data, &norm, &cfg, derive_seed(seed, 1), &mut |m| {
        println!("  {m}")
    })?;
    println!("trained in {:.0}s", t.elapsed().as_secs_f32());
    let expert = expert_reference_return(task);
    // How far each clone's mean action is from the scripted expert's on the demo states.
    let scripted = farl_envs::scripted::expert(task);
    let sigma = farl_envs::demos::medium_expert_noise(task) as f64;
    let obs = task_data.obs();
    let mut rng = farl_core::rng::rng_from_seed(0);
    let (mut a, mut b) = (
        vec![0.0f32; task_data.act_dim()],
        vec![0.0f32; task_data.act_dim()],
    );
    for (m, (p, _)) in out.members.iter().enumerate() {
        let mut err = vec![0.0f64; a.len()];
        for row in obs.rows() {
            let o = row.as_slice().expect("dataset rows are contiguous");
            farl_core::Policy::act(p, o, farl_core::ActMode::Mean, &mut rng, &mut a)?;
            scripted.act(o, farl_core::ActMode::Mean, &mut rng, &mut b)?;
            // The demos' labels are clip(expert + N(0, σ²)): compare with their expectation.
            for x in b.iter_mut() {
                *x = farl_envs::scripted::expected_noisy_action(*x as f64, sigma) as f32;
            }
            for d in 0..a.len() {
                err[d] += (a[d] - b[d]).abs() as f64 / obs.nrows() as f64;
            }
        }
        println!("member {m}: mean |clone - E[clip(expert + noise)]| per action dim {err:.3?}");
    }
    // WM=DIR: each member's failure risk by a pre-trained world model (DIR's `world_model.ckpt`):
    // mean C_H (H `WM_H` 10, γ_risk `WM_G` 0.9) of its own mean action from 4096 evenly spaced
    // demo states, or from the demos' episode starts with `WM_STARTS=1`.
    // Would a world-model score rank the members where OPE does not?
    if let Ok(wm_dir) = std::env::var("WM") {
        use farl_models::Checkpoint as _;
        let wm = farl_models::WorldModel::load(
            std::path::Path::new(&wm_dir).join(farl_algos::artifacts::WORLD_MODEL),
        )?;
        let horizon: usize = std::env::var("WM_H").map_or(Ok(10), |v| v.parse())?;
        let gamma: f32 = std::env::var("WM_G").map_or(Ok(0.9), |v| v.parse())?;
        let rows: Vec<usize> = if std::env::var("WM_STARTS").is_ok() {
            task_data.episodes().iter().map(|e| e.range.start).collect()
        } else {
            let step = (task_data.len() / 4096).max(1);
            (0..task_data.len()).step_by(step).collect()
        };
        let mut o = ndarray::Array2::zeros((rows.len(), task_data.obs_dim()));
        for (r, &i) in rows.iter().enumerate() {
            o.row_mut(r).assign(&obs.row(i));
        }
        let mut acts = ndarray::Array2::zeros((rows.len(), task_data.act_dim()));
        let mut risk = vec![0.0f32; rows.len()];
        for (m, (p, _)) in out.members.iter().enumerate() {
            farl_core::Policy::act_batch(
                p,
                o.view(),
                farl_core::ActMode::Mean,
                &mut rng,
                acts.view_mut(),
            )?;
            wm.constraint_rollout_into(o.view(), acts.view(), p, horizon, gamma, &mut risk)?;
            let mean = risk.iter().map(|&v| v as f64).sum::<f64>() / risk.len() as f64;
            let high = risk.iter().filter(|&&v| v > 0.1).count();
            println!(
                "member {m}: world-model C_H mean {mean:.4}, {high} of {} states above 0.1",
                risk.len()
            );
        }
    }
    let mut env = FailureBench::new(task, TaskConfig::default());
    for (m, (p, ope)) in out.members.iter().enumerate() {
        // SAMPLE=1: the stochastic policy (a negligible added noise switches `evaluate` to sampling).
        let noise = if std::env::var("SAMPLE").is_ok() {
            1e-9
        } else {
            0.0
        };
        let s = evaluate(&mut env, p, noise, episodes, derive_seed(seed, 7))?;
        println!(
            "member {m}: OPE {ope:.3}  real {:.1}  success {:.2}  failures {}",
            100.0 * s.mean_return / expert,
            s.success_rate,
            s.failure_episodes
        );
        // TEMP=τ: the same member acting with τ·σ of its own noise around its mean.
        if let Some(temp) = std::env::var("TEMP")
            .ok()
            .and_then(|t| t.parse::<f32>().ok())
        {
            let tempered = Tempered { p: p.clone(), temp };
            let s = evaluate(&mut env, &tempered, 1e-9, episodes, derive_seed(seed, 7))?;
            println!(
                "member {m}: acting with {temp}·σ  real {:.1}  success {:.2}  failures {}",
                100.0 * s.mean_return / expert,
                s.success_rate,
                s.failure_episodes
            );
        }
    }
    // The ensemble's average mean action: are the members' errors independent?
    let avg = EnsembleMean::new(out.members.iter().map(|(p, _)| p.clone()).collect());
    let s = evaluate(&mut env, &avg, 0.0, episodes, derive_seed(seed, 7))?;
    println!(
        "ensemble mean: real {:.1}  success {:.2}  failures {}",
        100.0 * s.mean_return / expert,
        s.success_rate,
        s.failure_episodes
    );
    // QARGMAX=1: at each step the member whose mean action the offline Q rates highest acts.
    // Does a per-state comparison of a few candidate actions use Q where the hand-over cannot?
    if std::env::var("QARGMAX").is_ok() {
        let pick = QArgmax {
            members: out.members.iter().map(|(p, _)| p.clone()).collect(),
            q: out.q.clone(),
        };
        let s = evaluate(&mut env, &pick, 0.0, episodes, derive_seed(seed, 7))?;
        println!(
            "Q-argmax over members: real {:.1}  success {:.2}  failures {}",
            100.0 * s.mean_return / expert,
            s.success_rate,
            s.failure_episodes
        );
    }
    if std::env::var("DISTIL").is_ok() {
        // DISTIL=1: does one network trained on the ensemble's average action keep its gain?
        let mut relabelled =
            farl_core::Dataset::new(task.name(), task_data.obs_dim(), task_data.act_dim());
        let mut a = vec![0.0f32; task_data.act_dim()];
        let mut rng = farl_core::rng::rng_from_seed(1);
        for i in 0..task_data.len() {
            let t = task_data.get(i);
            farl_core::Policy::act(&avg, t.obs, farl_core::ActMode::Mean, &mut rng, &mut a)?;
            relabelled.push(farl_core::TransitionRef { action: &a, ..t })?;
        }
        let student_cfg = UniO4Config {
            members: 1,
            alpha: 0.0,
            improve_steps: 0,
            ..cfg.clone()
        };
        let student = uni_o4::train(
            &relabelled,
            &norm,
            &student_cfg,
            derive_seed(seed, 3),
            &mut |_| {},
        )?;
        let s = evaluate(
            &mut env,
            &student.policy,
            0.0,
            episodes,
            derive_seed(seed, 7),
        )?;
        println!(
            "distilled student: real {:.1}  success {:.2}  failures {}",
            100.0 * s.mean_return / expert,
            s.success_rate,
            s.failure_episodes
        );
    }
    if let Ok(ep) = std::env::var("TRACE") {
        // One episode of member 0, every 10th step: where does the clone go wrong?
        let mut bufs = farl_envs::rollout::EpisodeBuffers::new(&env);
        let ep: usize = match ep.parse() {
            Ok(e) => e,
            // TRACE=worst: the member-0 episode with the lowest return.
            Err(_) => {
                (0..episodes)
                    .map(|i| {
                        let seed_i = farl_envs::rollout::episode_seed(derive_seed(seed, 7), i);
                        let o = farl_envs::rollout::run_episode(
                            &mut env,
                            &out.members[0].0,
                            0.0,
                            seed_i,
                            &mut bufs,
                            |_| {},
                        )
                        .expect("episode");
                        println!("episode {i}: {o:?}");
                        (i, o.ret)
                    })
                    .min_by(|a, b| a.1.total_cmp(&b.1))
                    .expect("episodes")
                    .0
            }
        };
        let mut t = 0;
        let o = farl_envs::rollout::run_episode(
            &mut env,
            &out.members[0].0,
            0.0,
            farl_envs::rollout::episode_seed(derive_seed(seed, 7), ep),
            &mut bufs,
            |v| {
                if t % 10 == 0 {
                    println!(
                        "t {t:3} a [{:5.2} {:5.2} {:5.2} {:5.2}] hand ({:6.3} {:6.3} {:6.3}) obj ({:6.3} {:6.3}) r {:.2}",
                        v.action[0], v.action[1], v.action[2], v.action[3],
                        v.obs[0], v.obs[1], v.obs[2], v.obs[4], v.obs[5], v.result.reward
                    );
                }
                t += 1;
            },
        )?;
        println!("{o:?}");
    }
    Ok(())
}

/// Acts with the average of its members' mean actions.
struct EnsembleMean {
    members: Vec<farl_models::GaussianPolicy>,
    /// One member's action, reused across steps.
    scratch: std::cell::RefCell<Vec<f32>>,
}

impl EnsembleMean {
    fn new(members: Vec<farl_models::GaussianPolicy>) -> Self {
        let scratch = std::cell::RefCell::new(vec![0.0; farl_core::Policy::act_dim(&members[0])]);
        Self { members, scratch }
    }
}

impl farl_core::Policy for EnsembleMean {
    fn obs_dim(&self) -> usize {
        self.members[0].obs_dim()
    }
    fn act_dim(&self) -> usize {
        self.members[0].act_dim()
    }
    fn act(
        &self,
        obs: &[f32],
        _mode: farl_core::ActMode,
        rng: &mut dyn rand::RngCore,
        act_out: &mut [f32],
    ) -> farl_core::Result<()> {
        let mut a = self.scratch.borrow_mut();
        act_out.fill(0.0);
        for p in &self.members {
            p.act(obs, farl_core::ActMode::Mean, rng, &mut a)?;
            for (o, x) in act_out.iter_mut().zip(a.iter()) {
                *o += x / self.members.len() as f32;
            }
        }
        Ok(())
    }
}

/// Acts with the mean action of whichever member the offline Q rates highest at this state.
struct QArgmax {
    members: Vec<farl_models::GaussianPolicy>,
    q: farl_models::QNet,
}

impl farl_core::Policy for QArgmax {
    fn obs_dim(&self) -> usize {
        farl_core::Policy::obs_dim(&self.members[0])
    }
    fn act_dim(&self) -> usize {
        farl_core::Policy::act_dim(&self.members[0])
    }
    fn act(
        &self,
        obs: &[f32],
        mode: farl_core::ActMode,
        rng: &mut dyn rand::RngCore,
        act_out: &mut [f32],
    ) -> farl_core::Result<()> {
        let ad = act_out.len();
        let k = self.members.len();
        let mut acts = ndarray::Array2::zeros((k, ad));
        let mut o = ndarray::Array2::zeros((k, obs.len()));
        for (m, p) in self.members.iter().enumerate() {
            o.row_mut(m).assign(&ndarray::ArrayView1::from(obs));
            farl_core::Policy::act(
                p,
                obs,
                mode,
                rng,
                acts.row_mut(m).as_slice_mut().expect("contiguous"),
            )?;
        }
        let qv = self.q.predict_min(o.view(), acts.view())?;
        let best = (0..k)
            .max_by(|&a, &b| qv[a].total_cmp(&qv[b]))
            .expect("members");
        act_out.copy_from_slice(acts.row(best).as_slice().expect("contiguous"));
        Ok(())
    }
}

/// A member acting with `temp`·σ of its own noise around its mean (TEMP=τ).
struct Tempered {
    p: farl_models::GaussianPolicy,
    temp: f32,
}

impl farl_core::Policy for Tempered {
    fn obs_dim(&self) -> usize {
        farl_core::Policy::obs_dim(&self.p)
    }
    fn act_dim(&self) -> usize {
        farl_core::Policy::act_dim(&self.p)
    }
    fn act(
        &self,
        obs: &[f32],
        _mode: farl_core::ActMode,
        rng: &mut dyn rand::RngCore,
        act_out: &mut [f32],
    ) -> farl_core::Result<()> {
        let mut mean = vec![0.0f32; act_out.len()];
        farl_core::Policy::act(&self.p, obs, farl_core::ActMode::Mean, rng, &mut mean)?;
        farl_core::Policy::act(&self.p, obs, farl_core::ActMode::Sample, rng, act_out)?;
        for (a, m) in act_out.iter_mut().zip(mean) {
            *a = (m + self.temp * (*a - m)).clamp(-1.0, 1.0);
        }
        Ok(())
    }
}
