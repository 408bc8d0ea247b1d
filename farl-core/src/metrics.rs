//! Named scalar statistics returned by training steps and evaluations.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

/// An ordered map from metric name to value (`loss/actor`, `return/mean`, ...). JSON has no NaN:
/// a NaN value is written as `null` and read back as NaN.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
#[serde(transparent)]
pub struct Metrics(pub BTreeMap<String, f64>);

impl<'de> Deserialize<'de> for Metrics {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        let raw = BTreeMap::<String, Option<f64>>::deserialize(d)?;
        Ok(Self(
            raw.into_iter()
                .map(|(k, v)| (k, v.unwrap_or(f64::NAN)))
                .collect(),
        ))
    }
}

impl Metrics {
    /// Empty set.
    pub fn new() -> Self {
        Self::default()
    }
    /// Sets `name` to `value`, replacing any previous value.
    pub fn insert(&mut self, name: impl Into<String>, value: f64) {
        self.0.insert(name.into(), value);
    }
    /// Builder form of [`Metrics::insert`].
    pub fn with(mut self, name: impl Into<String>, value: f64) -> Self {
        self.insert(name, value);
        self
    }
    /// The value of `name`, if recorded.
    pub fn get(&self, name: &str) -> Option<f64> {
        self.0.get(name).copied()
    }
    /// Copies every entry of `other` under `prefix/`.
    pub fn extend_prefixed(&mut self, prefix: &str, other: &Metrics) {
        for (k, v) in &other.0 {
            self.0.insert(format!("{prefix}/{k}"), *v);
        }
    }
    /// Iterates in name order.
    pub fn iter(&self) -> impl Iterator<Item = (&str, f64)> {
        self.0.iter().map(|(k, v)| (k.as_str(), *v))
    }
    /// Number of entries.
    pub fn len(&self) -> usize {
        self.0.len()
    }
    /// True when nothing was recorded.
    pub fn is_empty(&self) -> bool {
        self.0.is_empty()
    }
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

/// Percentile interval (`level`, e.g. 0.95) of [`roc_auc`] over `resamples` bootstrap resamples
/// of whole groups of rows (`groups`: index ranges, e.g. one per episode), drawn with
/// replacement. The steps of one episode are strongly correlated, so resampling steps alone would
/// understate how much the AUC of a held-out set of ~25 failing episodes owes to which episodes
/// it holds. Resamples with one class empty are skipped; None when all are, or on no groups.
pub fn roc_auc_group_bootstrap(
    scores: &[f32],
    labels: &[bool],
    groups: &[std::ops::Range<usize>],
    resamples: usize,
    level: f64,
    seed: u64,
) -> Option<(f64, f64)> {
    use rand::Rng;
    assert_eq!(scores.len(), labels.len());
    if groups.is_empty() || resamples == 0 {
        return None;
    }
    let mut rng = crate::rng::rng_from_seed(seed);
    let (mut s, mut l) = (Vec::new(), Vec::new());
    let mut aucs = Vec::with_capacity(resamples);
    for _ in 0..resamples {
        s.clear();
        l.clear();
        for _ in 0..groups.len() {
            let g = groups[rng.gen_range(0..groups.len())].clone();
            s.extend_from_slice(&scores[g.clone()]);
            l.extend_from_slice(&labels[g]);
        }
        aucs.extend(roc_auc(&s, &l));
    }
    if aucs.is_empty() {
        return None;
    }
    aucs.sort_by(f64::total_cmp);
    let tail = (1.0 - level.clamp(0.0, 1.0)) / 2.0;
    let at = |q: f64| aucs[((q * (aucs.len() - 1) as f64).round() as usize).min(aucs.len() - 1)];
    Some((at(tail), at(1.0 - tail)))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_nan_metric_survives_json() {
        let m = Metrics::new().with("a", 1.5).with("explained", f64::NAN);
        let back: Metrics = serde_json::from_str(&serde_json::to_string(&m).unwrap()).unwrap();
        assert_eq!(back.get("a"), Some(1.5));
        assert!(back.get("explained").unwrap().is_nan());
    }

    /// `n` groups of 10 rows; in group g the positives (last 3 rows) score `g`-dependent noise.
    fn grouped(n: usize, spread: f32) -> (Vec<f32>, Vec<bool>, Vec<std::ops::Range<usize>>) {
        let (mut s, mut l, mut g) = (Vec::new(), Vec::new(), Vec::new());
        for k in 0..n {
            let shift = spread * ((k as f32 * 2.39).sin());
            for i in 0..10 {
                let pos = i >= 7;
                l.push(pos);
                s.push(if pos {
                    0.6 + shift
                } else {
                    0.4 + 0.01 * i as f32
                });
            }
            g.push(k * 10..(k + 1) * 10);
        }
        (s, l, g)
    }

    #[test]
    fn the_bootstrap_interval_brackets_the_auc_and_widens_with_fewer_groups() {
        let (s, l, g) = grouped(200, 0.3);
        let auc = roc_auc(&s, &l).unwrap();
        let (lo, hi) = roc_auc_group_bootstrap(&s, &l, &g, 400, 0.95, 7).unwrap();
        assert!(lo < auc && auc < hi, "{lo} < {auc} < {hi}");
        let (s2, l2, g2) = grouped(20, 0.3);
        let (lo2, hi2) = roc_auc_group_bootstrap(&s2, &l2, &g2, 400, 0.95, 7).unwrap();
        assert!(hi2 - lo2 > 2.0 * (hi - lo), "{lo2}..{hi2} vs {lo}..{hi}");
        assert_eq!(
            roc_auc_group_bootstrap(&s, &l, &g, 400, 0.95, 7),
            Some((lo, hi)),
            "seeded"
        );
    }

    #[test]
    fn a_perfect_separation_has_a_point_interval_and_one_class_none() {
        let (s, l, g) = grouped(30, 0.0);
        assert_eq!(
            roc_auc_group_bootstrap(&s, &l, &g, 100, 0.9, 1),
            Some((1.0, 1.0))
        );
        let neg = vec![false; s.len()];
        assert_eq!(roc_auc_group_bootstrap(&s, &neg, &g, 100, 0.9, 1), None);
        assert_eq!(roc_auc_group_bootstrap(&s, &l, &[], 100, 0.9, 1), None);
    }
}
