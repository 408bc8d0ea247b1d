//! Input and reward scaling for the online phase: observations are normalised with the statistics
//! of the *offline* data (so the pre-trained networks see the inputs they were trained on), and
//! rewards are multiplied by a fixed scale (0.1), which keeps value targets O(1).

use farl_core::ObsNormalizer;
use ndarray::{ArrayView2, ArrayViewMut2};

/// Writes `(src - mean) / std`, clamped as `ObsNormalizer::normalize` does, row by row into
/// `dst` (same shape).
pub fn normalize_rows(
    norm: &ObsNormalizer,
    src: ArrayView2<'_, f32>,
    mut dst: ArrayViewMut2<'_, f32>,
) {
    debug_assert_eq!(src.dim(), dst.dim());
    for (s, mut d) in src.rows().into_iter().zip(dst.rows_mut()) {
        for (j, (sv, dv)) in s.iter().zip(d.iter_mut()).enumerate() {
            *dv = norm.normalize(j, *sv);
        }
    }
}

/// Inverse of [`normalize_rows`] for one row, in place (decoder outputs back to raw observations).
pub fn denormalize_in_place(norm: &ObsNormalizer, row: &mut [f32]) {
    for (j, v) in row.iter_mut().enumerate() {
        *v = *v * norm.std[j] + norm.mean[j];
    }
}

/// A fixed reward scale applied before GAE.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct RewardScale(pub f32);

impl Default for RewardScale {
    fn default() -> Self {
        Self(0.1)
    }
}

impl RewardScale {
    /// Scales `rewards` into `out`.
    pub fn apply(self, rewards: &[f32], out: &mut [f32]) {
        for (o, r) in out.iter_mut().zip(rewards) {
            *o = r * self.0;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use ndarray::{array, Array2};

    #[test]
    fn normalize_then_denormalize_is_identity() {
        let norm = ObsNormalizer {
            mean: vec![1.0, -2.0],
            std: vec![2.0, 0.5],
        };
        let x = array![[3.0f32, -2.5], [1.0, 0.0]];
        let mut y = Array2::zeros((2, 2));
        normalize_rows(&norm, x.view(), y.view_mut());
        assert_eq!(y, array![[1.0, -1.0], [0.0, 4.0]]);
        let mut row = y.row(1).to_vec();
        denormalize_in_place(&norm, &mut row);
        assert_eq!(row, vec![1.0, 0.0]);
        let mut out = [0.0; 2];
        RewardScale::default().apply(&[10.0, -5.0], &mut out);
        assert_eq!(out, [1.0, -0.5]);
    }
}
