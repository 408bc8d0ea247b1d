//! Development aid: runs the pre-trained task policy (sampling, no learning) under the `farl`
//! shield and without it, and for every failure episode reports how long before the failure the
//! shield first fired and how many of the last steps it drove: whether the shield's misses are
//! "saw it too late" or "saw it, the recovery could not stop it".
//!
//! `cargo run --release -p farl-algos --example shield_probe -- PRETRAINED TASK SEED STEPS [EPS]`
//! (env `HORIZON=H`: the critic's horizon, `HOLD=K` the shield's hold; defaults: the method's).
use farl_algos::finetune::build_experiment;
use farl_algos::methods::find_method;
use farl_core::rng::rng_from_seed;
use farl_core::ActMode;
use ndarray::Array2;

/// Steps of per-env history kept to look back from a failure.
const LOOKBACK: usize = 40;

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let dir = std::path::PathBuf::from(&args[0]);
    let task = &args[1];
    let seed: u64 = args[2].parse()?;
    let steps: usize = args[3].parse()?;
    let eps: Option<f64> = args.get(4).map(|s| s.parse()).transpose()?;
    for shielded_run in [false, true] {
        let mut cfg = find_method("farl")?.experiment(task, seed);
        let critic = cfg.critic.as_mut().expect("farl has a critic");
        if let Some(e) = eps {
            critic
                .config
                .insert("threshold".into(), toml::Value::Float(e));
        }
        // HORIZON=H: the critic's rollout horizon (match the one `farl pretrain` calibrated ε at).
        if let Some(h) = std::env::var("HORIZON")
            .ok()
            .and_then(|s| s.parse::<i64>().ok())
        {
            critic
                .config
                .insert("horizon".into(), toml::Value::Integer(h));
        }
        // HOLD=K: the shield's hold (steps the recovery keeps control after an alarm).
        if let Some(k) = std::env::var("HOLD").ok().and_then(|s| s.parse().ok()) {
            cfg.shield.hold_steps = k;
        }
        let mut ex = build_experiment(&cfg, &dir, 4)?;
        let n = ex.venv.len();
        let act_dim = ex.venv.spec().act_dim;
        let mut rng = rng_from_seed(seed);
        let mut obs = ex.venv.reset_all()?.to_owned();
        let mut proposed = Array2::<f32>::zeros((n, act_dim));
        let mut executed = Array2::<f32>::zeros((n, act_dim));
        let mut flags = vec![false; n];
        // Per env: (risk, shielded) of the episode's steps so far.
        let mut hist: Vec<Vec<(f32, bool)>> = vec![Vec::new(); n];
        let (mut episodes, mut failures, mut with_alarm) = (0usize, 0usize, 0usize);
        let mut leads = Vec::new();
        let mut last10 = Vec::new();
        let mut fail_lengths = Vec::new();
        let mut taken = 0;
        while taken < steps {
            ex.learner.policy().act_batch(
                obs.view(),
                ActMode::Sample,
                &mut rng,
                proposed.view_mut(),
            )?;
            let shield = ex.shield.as_mut().expect("farl has a shield");
            shield.filter(
                obs.view(),
                proposed.view(),
                ex.learner.policy(),
                executed.view_mut(),
                &mut flags,
            )?;
            if !shielded_run {
                executed.assign(&proposed);
            }
            for i in 0..n {
                hist[i].push((shield.last_risk()[i], flags[i]));
            }
            ex.venv.step(executed.view())?;
            shield.end_episodes(ex.venv.terminated(), ex.venv.truncated());
            taken += n;
            for e in ex.venv.finished() {
                episodes += 1;
                let h = std::mem::take(&mut hist[e.env_index]);
                if !e.failure {
                    continue;
                }
                failures += 1;
                let len = h.len();
                let window = &h[len.saturating_sub(LOOKBACK)..];
                // Lead: steps from the first alarm in the look-back window to the failure.
                if let Some(k) = window.iter().position(|&(_, s)| s) {
                    with_alarm += 1;
                    leads.push(window.len() - k);
                }
                fail_lengths.push(len);
                last10.push(h[len.saturating_sub(10)..].iter().filter(|x| x.1).count());
                if failures <= 6 {
                    let tail: Vec<String> = h[len.saturating_sub(15)..]
                        .iter()
                        .map(|&(r, s)| format!("{:.4}{}", r, if s { "*" } else { "" }))
                        .collect();
                    println!("  fail ep len {len}: last risks {}", tail.join(" "));
                }
            }
            obs.assign(&ex.venv.obs());
        }
        leads.sort_unstable();
        fail_lengths.sort_unstable();
        let q = |v: &[usize], p: f64| v.get(((v.len() as f64 - 1.0) * p) as usize).copied();
        println!(
            "{} shield: {episodes} episodes, {failures} failures ({:.1}%), {with_alarm} with an alarm in the last {LOOKBACK} steps; \
             lead (steps from first alarm to failure) p25/p50/p75 {:?}/{:?}/{:?}; failure episode length p10/p25/p50 {:?}/{:?}/{:?}; shielded steps in the last 10: mean {:.1}; interventions {} of {}",
            if shielded_run { "WITH" } else { "WITHOUT (alarms counted)" },
            100.0 * failures as f64 / episodes.max(1) as f64,
            q(&leads, 0.25),
            q(&leads, 0.5),
            q(&leads, 0.75),
            q(&fail_lengths, 0.1),
            q(&fail_lengths, 0.25),
            q(&fail_lengths, 0.5),
            last10.iter().sum::<usize>() as f64 / last10.len().max(1) as f64,
            ex.shield.as_ref().unwrap().interventions(),
            ex.shield.as_ref().unwrap().checked(),
        );
    }
    Ok(())
}
