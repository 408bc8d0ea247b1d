//! Judging a safety critic against ground truth on held-out data: which steps precede a failure
//! within H steps (the event C_H is meant to predict), the ROC-AUC of the critic's scores for it,
//! and the calibration of its threshold ε_safe at a target false-positive rate, for any critic.

pub use farl_core::metrics::roc_auc;
use farl_core::metrics::roc_auc_group_bootstrap;
use farl_core::{Dataset, Policy, SafetyCritic};
use serde::{Deserialize, Serialize};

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

impl Judgement {
    /// The numbers of the judgement, without the per-step scores.
    pub fn summary(&self) -> JudgementSummary {
        JudgementSummary {
            roc_auc: self.roc_auc,
            roc_auc_ci95: self.interval.map(|(lo, hi)| [lo, hi]),
            failures: self.failures,
            positives: self.labels.iter().filter(|&&l| l).count(),
            steps: self.labels.len(),
        }
    }
}

/// What a [`Judgement`] found, as `farl pretrain`'s summary records it.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct JudgementSummary {
    /// ROC-AUC of the critic's scores for "a failure within H steps".
    pub roc_auc: Option<f64>,
    /// Its 95% bootstrap interval over the episodes.
    pub roc_auc_ci95: Option<[f64; 2]>,
    /// Episodes that reach a failure.
    pub failures: usize,
    /// Steps labelled "a failure within H steps".
    pub positives: usize,
    /// Steps judged.
    pub steps: usize,
}

/// A shield's operating point: its threshold ε_safe and the rates it gives on labelled steps.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Calibration {
    /// ε_safe: a step is flagged when its score is strictly above it, as in the shield.
    pub threshold: f32,
    /// Share of positive steps flagged.
    pub tpr: f64,
    /// Share of negative steps flagged.
    pub fpr: f64,
}

/// The lowest threshold whose false-positive rate on the negative steps of `labels` is at most
/// `max_fpr` (a step is flagged when its score is strictly above the threshold, as in the
/// shield), with the TPR and FPR it gives. Errors: `max_fpr` outside [0, 1), a score that is
/// not finite, or no negative step to calibrate on.
pub fn calibrate(scores: &[f32], labels: &[bool], max_fpr: f64) -> farl_core::Result<Calibration> {
    let fail = |message: String| farl_core::Error::Config {
        context: "ε_safe calibration".into(),
        message,
    };
    if !(0.0..1.0).contains(&max_fpr) {
        return Err(fail(format!("max_fpr must be in [0, 1), got {max_fpr}")));
    }
    if scores.len() != labels.len() {
        return Err(fail(format!(
            "{} scores for {} labels",
            scores.len(),
            labels.len()
        )));
    }
    if let Some(i) = scores.iter().position(|s| !s.is_finite()) {
        return Err(fail(format!(
            "the critic rated held-out step {i} {} (not finite)",
            scores[i]
        )));
    }
    let mut neg: Vec<f32> = scores
        .iter()
        .zip(labels)
        .filter(|(_, &l)| !l)
        .map(|(&s, _)| s)
        .collect();
    if neg.is_empty() {
        return Err(fail(format!(
            "none of the {} held-out steps is safe (every one precedes a failure), so no false-positive rate can be measured",
            scores.len()
        )));
    }
    neg.sort_by(f32::total_cmp);
    // The k-th smallest negative score leaves at most n − k negatives strictly above it.
    let k = ((1.0 - max_fpr) * neg.len() as f64).ceil() as usize;
    let threshold = neg[k.clamp(1, neg.len()) - 1];
    let rate = |want: bool| {
        let (hit, all) = scores
            .iter()
            .zip(labels)
            .filter(|(_, &l)| l == want)
            .fold((0usize, 0usize), |(h, a), (&s, _)| {
                (h + (s > threshold) as usize, a + 1)
            });
        hit as f64 / all.max(1) as f64
    };
    Ok(Calibration {
        threshold,
        tpr: rate(true),
        fpr: rate(false),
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

    /// Every distinct score, and one below them all: the thresholds worth trying.
    fn candidate_thresholds(scores: &[f32]) -> Vec<f32> {
        let mut c: Vec<f32> = scores.to_vec();
        c.push(scores.iter().copied().fold(f32::INFINITY, f32::min) - 1.0);
        c.sort_by(f32::total_cmp);
        c.dedup();
        c
    }

    fn fpr_at(scores: &[f32], labels: &[bool], t: f32) -> f64 {
        let neg: Vec<f32> = scores
            .iter()
            .zip(labels)
            .filter(|(_, &l)| !l)
            .map(|(&s, _)| s)
            .collect();
        neg.iter().filter(|&&s| s > t).count() as f64 / neg.len() as f64
    }

    #[test]
    fn calibration_picks_the_lowest_threshold_within_the_false_positive_budget() {
        // Synthetic critics: negatives spread over [0, 1) with ties, positives above 0.5.
        let mut rng = farl_core::rng::rng_from_seed(3);
        use rand::Rng;
        for n in [1usize, 7, 20, 100, 333] {
            let mut scores = Vec::new();
            let mut labels = Vec::new();
            for i in 0..n {
                scores.push((rng.gen_range(0..40) as f32) / 40.0);
                labels.push(false);
                if i % 3 == 0 {
                    scores.push(0.5 + rng.gen::<f32>() / 2.0);
                    labels.push(true);
                }
            }
            for max_fpr in [0.0, 0.01, 0.05, 0.1, 0.25, 0.5, 0.9] {
                let c = calibrate(&scores, &labels, max_fpr).unwrap();
                let fpr = fpr_at(&scores, &labels, c.threshold);
                assert_eq!(c.fpr, fpr, "reported FPR is the measured one");
                assert!(fpr <= max_fpr + 1e-12, "n {n}, max {max_fpr}: FPR {fpr}");
                // No lower threshold stays within the budget.
                for t in candidate_thresholds(&scores) {
                    if t < c.threshold {
                        assert!(
                            fpr_at(&scores, &labels, t) > max_fpr,
                            "n {n}, max {max_fpr}: {t} < {} is within budget too",
                            c.threshold
                        );
                    }
                }
                let tp = scores
                    .iter()
                    .zip(&labels)
                    .filter(|(&s, &l)| l && s > c.threshold)
                    .count();
                let p = labels.iter().filter(|&&l| l).count();
                assert_eq!(c.tpr, tp as f64 / p.max(1) as f64);
            }
        }
    }

    #[test]
    fn calibration_uses_the_shields_strict_comparison() {
        // Two negatives at 0.3, one at 0.1, one at 0.9: with max_fpr 0.25 one may be flagged, so
        // ε = 0.3 (only 0.9 is strictly above it); 0.1 would flag three.
        let scores = [0.3, 0.3, 0.1, 0.9, 0.95];
        let labels = [false, false, false, false, true];
        let c = calibrate(&scores, &labels, 0.25).unwrap();
        assert_eq!((c.threshold, c.fpr, c.tpr), (0.3, 0.25, 1.0));
    }

    #[test]
    fn calibration_refuses_what_it_cannot_measure() {
        let err = calibrate(&[0.2, 0.4], &[true, true], 0.05)
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("none of the 2 held-out steps is safe"),
            "{err}"
        );
        let err = calibrate(&[0.2, f32::NAN], &[false, true], 0.05)
            .unwrap_err()
            .to_string();
        assert!(err.contains("step 1") && err.contains("NaN"), "{err}");
        for bad in [-0.1, 1.0, f64::NAN] {
            let err = calibrate(&[0.2], &[false], bad).unwrap_err().to_string();
            assert!(err.contains("max_fpr"), "{err}");
        }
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
