//! Generalised advantage estimation (Schulman et al. 2016) over a time-major rollout of N envs,
//! with the two ways an episode ends kept apart: *termination* has no future value, *truncation*
//! (time limit) bootstraps from V(s_final), because the state itself was not terminal.

use farl_core::Result;
use farl_models::nets::ValueNet;

use crate::rollout::RolloutBuffer;

/// Discount and GAE λ.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct GaeParams {
    /// γ
    pub gamma: f32,
    /// λ
    pub lambda: f32,
}

impl Default for GaeParams {
    fn default() -> Self {
        Self {
            gamma: 0.99,
            lambda: 0.95,
        }
    }
}

/// Writes advantages and λ-returns for a rollout stored time-major: index `t * n_envs + i`.
///
/// `next_values[k]` is V(s_{t+1}) of the state the step *reached* (before any auto-reset), so a
/// truncated step bootstraps correctly; `terminated` masks it, and any episode end (terminated or
/// truncated) stops the λ-recursion so advantages never leak across episodes.
#[allow(clippy::too_many_arguments)]
pub fn compute_gae(
    params: GaeParams,
    n_envs: usize,
    rewards: &[f32],
    values: &[f32],
    next_values: &[f32],
    terminated: &[bool],
    truncated: &[bool],
    adv_out: &mut [f32],
    ret_out: &mut [f32],
) {
    let len = rewards.len();
    debug_assert!(n_envs > 0 && len.is_multiple_of(n_envs));
    for s in [
        values.len(),
        next_values.len(),
        terminated.len(),
        truncated.len(),
    ] {
        debug_assert_eq!(s, len);
    }
    debug_assert!(adv_out.len() == len && ret_out.len() == len);
    let steps = len / n_envs;
    for i in 0..n_envs {
        let mut next_adv = 0.0f32;
        for t in (0..steps).rev() {
            let k = t * n_envs + i;
            let alive = if terminated[k] { 0.0 } else { 1.0 };
            let delta = rewards[k] + params.gamma * alive * next_values[k] - values[k];
            let cont = if terminated[k] || truncated[k] {
                0.0
            } else {
                1.0
            };
            next_adv = delta + params.gamma * params.lambda * cont * next_adv;
            adv_out[k] = next_adv;
            ret_out[k] = next_adv + values[k];
        }
    }
}

/// GAE over a full rollout: `signal` per stored step (scaled rewards, or costs), critic `c`'s
/// values at collection time, and V of the reached states from `critic`, batched once. Returns
/// the advantages and the λ-returns.
pub fn rollout_gae(
    params: GaeParams,
    buf: &RolloutBuffer,
    signal: &[f32],
    c: usize,
    critic: &ValueNet,
) -> Result<(Vec<f32>, Vec<f32>)> {
    let n = buf.len();
    let next_values = critic.predict(buf.next_obs_view())?;
    let (mut adv, mut ret) = (vec![0.0; n], vec![0.0; n]);
    compute_gae(
        params,
        buf.n_envs(),
        signal,
        buf.values(c),
        &next_values,
        &buf.terminated[..n],
        &buf.truncated[..n],
        &mut adv,
        &mut ret,
    );
    Ok((adv, ret))
}

/// Normalises advantages to zero mean and unit std (PPO's advantage normalisation).
pub fn normalize_advantages(adv: &mut [f32]) {
    let n = adv.len().max(1) as f64;
    let mean = adv.iter().map(|&a| a as f64).sum::<f64>() / n;
    let var = adv.iter().map(|&a| (a as f64 - mean).powi(2)).sum::<f64>() / n;
    let std = var.sqrt().max(1e-8);
    for a in adv.iter_mut() {
        *a = ((*a as f64 - mean) / std) as f32;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Two envs, three steps, γ = 0.9, λ = 0.5. Env 0 terminates at t = 1 then starts again;
    /// env 1 is truncated at t = 0 (bootstrap from V(s_final) = 2.0), then runs on.
    #[test]
    fn matches_hand_computed_example() {
        let p = GaeParams {
            gamma: 0.9,
            lambda: 0.5,
        };
        // Layout t * 2 + i.
        let rewards = [1.0, 0.5, 2.0, 0.0, 1.0, 1.0];
        let values = [0.5, 1.0, 1.0, 0.2, 0.4, 0.3];
        let next_values = [1.0, 2.0, 9.9, 0.3, 0.7, 0.6];
        let terminated = [false, false, true, false, false, false];
        let truncated = [false, true, false, false, false, false];
        let mut adv = [0.0; 6];
        let mut ret = [0.0; 6];
        compute_gae(
            p,
            2,
            &rewards,
            &values,
            &next_values,
            &terminated,
            &truncated,
            &mut adv,
            &mut ret,
        );
        // Env 0:
        //  t=2: δ = 1 + 0.9*0.7 - 0.4 = 1.23;                      A = 1.23
        //  t=1: terminated: δ = 2 - 1 = 1.0; recursion cut;         A = 1.0
        //  t=0: δ = 1 + 0.9*1.0 - 0.5 = 1.4; A = 1.4 + 0.45*1.0   = 1.85
        // Env 1:
        //  t=2: δ = 1 + 0.9*0.6 - 0.3 = 1.24;                      A = 1.24
        //  t=1: δ = 0 + 0.9*0.3 - 0.2 = 0.07; A = 0.07 + 0.45*1.24 = 0.628
        //  t=0: truncated: δ = 0.5 + 0.9*2.0 - 1.0 = 1.3; cut;     A = 1.3
        let expected = [1.85, 1.3, 1.0, 0.628, 1.23, 1.24];
        for k in 0..6 {
            assert!(
                (adv[k] - expected[k]).abs() < 1e-5,
                "k={k}: {} vs {}",
                adv[k],
                expected[k]
            );
            assert!((ret[k] - (expected[k] + values[k])).abs() < 1e-5);
        }
    }

    #[test]
    fn normalised_advantages_have_zero_mean_unit_std() {
        let mut a = [1.0, 2.0, 3.0, 10.0];
        normalize_advantages(&mut a);
        let m: f32 = a.iter().sum::<f32>() / 4.0;
        let v: f32 = a.iter().map(|x| (x - m) * (x - m)).sum::<f32>() / 4.0;
        assert!(m.abs() < 1e-6 && (v - 1.0).abs() < 1e-4);
    }
}
