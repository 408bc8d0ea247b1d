//! Judging a safety critic against ground truth on held-out data: which steps precede a failure
//! within H steps (the event C_H is meant to predict), and the ROC-AUC of the critic's scores for it.

use farl_core::Dataset;

/// For each transition, whether a cost-1 step of the same episode occurs at it or within the next
/// `horizon - 1` steps (i.e. a failure is reached within `horizon` steps).
pub fn precedes_failure_labels(data: &Dataset, horizon: usize) -> Vec<bool> {
    let mut labels = vec![false; data.len()];
    let costs = data.costs();
    for ep in data.episodes() {
        // Walk backwards remembering the distance to the next failure.
        let mut steps_to_failure: Option<usize> = None;
        for i in ep.range.clone().rev() {
            if costs[i] > 0.0 {
                steps_to_failure = Some(0);
            } else if let Some(d) = steps_to_failure.as_mut() {
                *d += 1;
            }
            labels[i] = steps_to_failure.is_some_and(|d| d < horizon);
        }
    }
    labels
}

/// Area under the ROC curve of `scores` for `labels` (probability that a random positive scores
/// above a random negative; ties count one half). None when one class is empty.
pub fn roc_auc(scores: &[f32], labels: &[bool]) -> Option<f64> {
    assert_eq!(scores.len(), labels.len());
    let pos = labels.iter().filter(|&&l| l).count();
    let neg = labels.len() - pos;
    if pos == 0 || neg == 0 {
        return None;
    }
    let mut idx: Vec<usize> = (0..scores.len()).collect();
    idx.sort_by(|&a, &b| scores[a].total_cmp(&scores[b]));
    // Mann-Whitney U with average ranks over ties.
    let mut rank_sum_pos = 0.0f64;
    let mut i = 0;
    while i < idx.len() {
        let mut j = i;
        while j + 1 < idx.len() && scores[idx[j + 1]] == scores[idx[i]] {
            j += 1;
        }
        let avg_rank = (i + j) as f64 / 2.0 + 1.0;
        for &k in &idx[i..=j] {
            if labels[k] {
                rank_sum_pos += avg_rank;
            }
        }
        i = j + 1;
    }
    let u = rank_sum_pos - (pos as f64) * (pos as f64 + 1.0) / 2.0;
    Some(u / (pos as f64 * neg as f64))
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
