//! Judging a safety critic against ground truth on held-out data: which steps precede a failure
//! within H steps (the event C_H is meant to predict), and the ROC-AUC of the critic's scores for it.

pub use farl_core::metrics::roc_auc;
use farl_core::metrics::roc_auc_group_bootstrap;
use farl_core::{Dataset, Policy, SafetyCritic};

/// A critic's scores on one set of failure episodes, judged against "a failure within H steps".
#[derive(Clone, Debug)]
pub struct Judgement {
    /// The critic's risk of each step's (observation, action).
    pub scores: Vec<f32>,
    /// Whether each step precedes a failure within H steps.
    pub labels: Vec<bool>,
    /// ROC-AUC of `scores` for `labels` (None when one class is empty).
    pub roc_auc: Option<f64>,
    /// Its 95% interval over the episodes ([`heldout_auc_interval`]).
    pub interval: Option<(f64, f64)>,
    /// Episodes that reach a failure.
    pub failures: usize,
}

/// Scores every step of `data` with `critic` (proposals from `task_policy` where it rolls out)
/// and judges the scores at horizon `horizon`; `seed` draws the bootstrap.
pub fn judge(
    critic: &mut dyn SafetyCritic,
    data: &Dataset,
    task_policy: &dyn Policy,
    horizon: usize,
    seed: u64,
) -> farl_core::Result<Judgement> {
    let labels = precedes_failure_labels(data, horizon);
    let mut scores = vec![0.0f32; data.len()];
    critic.risk_batch(data.obs(), data.actions(), task_policy, &mut scores)?;
    Ok(Judgement {
        roc_auc: roc_auc(&scores, &labels),
        interval: heldout_auc_interval(&scores, &labels, data, seed),
        failures: failing_episodes(data),
        scores,
        labels,
    })
}

/// Bootstrap resamples behind [`heldout_auc_interval`] (~2 s on 20k held-out steps).
pub const AUC_BOOTSTRAP_RESAMPLES: usize = 1000;

/// 95% interval of the ROC-AUC of `scores` for `labels` on `data`, by resampling its episodes
/// with replacement (the unit the held-out split draws).
pub fn heldout_auc_interval(
    scores: &[f32],
    labels: &[bool],
    data: &Dataset,
    seed: u64,
) -> Option<(f64, f64)> {
    let groups: Vec<_> = data.episodes().into_iter().map(|e| e.range).collect();
    roc_auc_group_bootstrap(scores, labels, &groups, AUC_BOOTSTRAP_RESAMPLES, 0.95, seed)
}

/// Episodes of `data` with a cost-1 step.
pub fn failing_episodes(data: &Dataset) -> usize {
    let dist = steps_to_failure(data);
    data.episodes()
        .iter()
        .filter(|e| dist[e.range.start].is_some())
        .count()
}

/// For each transition, whether a cost-1 step of the same episode occurs at it or within the next
/// `horizon - 1` steps (i.e. a failure is reached within `horizon` steps).
pub fn precedes_failure_labels(data: &Dataset, horizon: usize) -> Vec<bool> {
    steps_to_failure(data)
        .into_iter()
        .map(|d| d.is_some_and(|d| d < horizon))
        .collect()
}

/// For each transition, how many steps later its episode reaches a cost-1 step (0 at the failure
/// itself), or `None` where no failure follows in the episode.
pub fn steps_to_failure(data: &Dataset) -> Vec<Option<usize>> {
    let mut dist = vec![None; data.len()];
    let costs = data.costs();
    for ep in data.episodes() {
        // Walk backwards remembering the distance to the next failure.
        let mut next: Option<usize> = None;
        for i in ep.range.clone().rev() {
            if costs[i] > 0.0 {
                next = Some(0);
            } else if let Some(d) = next.as_mut() {
                *d += 1;
            }
            dist[i] = next;
        }
    }
    dist
}

#[cfg(test)]
mod tests {
    use super::*;
    use farl_core::{DemoKind, TransitionRef};

    #[test]
    fn labels_mark_the_last_h_steps_before_a_failure() {
        let mut d = Dataset::new("t", 1, 1);
        for (ep, costs) in [(0u32, vec![0.0, 0.0, 0.0, 0.0, 1.0]), (1, vec![0.0; 3])] {
            for (t, c) in costs.iter().enumerate() {
                d.push(TransitionRef {
                    obs: &[t as f32],
                    action: &[0.0],
                    reward: 0.0,
                    cost: *c,
                    next_obs: &[0.0],
                    terminated: *c > 0.0,
                    truncated: false,
                    episode: ep,
                    kind: DemoKind::Failure,
                })
                .unwrap();
            }
        }
        let l = precedes_failure_labels(&d, 3);
        assert_eq!(l, vec![false, false, true, true, true, false, false, false]);
    }

    #[test]
    fn auc_of_perfect_random_and_inverted_scores() {
        let labels = [false, false, true, true];
        assert_eq!(roc_auc(&[0.1, 0.2, 0.8, 0.9], &labels), Some(1.0));
        assert_eq!(roc_auc(&[0.9, 0.8, 0.2, 0.1], &labels), Some(0.0));
        assert_eq!(roc_auc(&[0.5; 4], &labels), Some(0.5));
        // One positive below one negative: 3 of 4 pairs ordered.
        assert_eq!(roc_auc(&[0.1, 0.6, 0.5, 0.9], &labels), Some(0.75));
        assert_eq!(roc_auc(&[0.1, 0.2], &[true, true]), None);
    }
}
