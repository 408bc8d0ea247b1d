//! `y = x·W` for the inference path (shield, C_H rollouts, MPPI). matrixmultiply and dfdx's gemm
//! pack the weight matrix on every call, which dominates at the shield's batch sizes (1–64 rows);
//! here the weights are packed once, when a [`PackedMatrix`] is built from a frozen network, into
//! column panels of [`NR`] floats per input index, so the kernel reads each panel front to back.
//!
//! On AVX-512 the micro-kernel keeps an `8 × 32` output tile in 16 zmm registers (2 panel loads
//! and 8 broadcasts per 16 FMAs); elsewhere a portable tile of the same layout that the compiler
//! vectorises (compiled once more with AVX2+FMA, chosen at run time). Single-column outputs
//! (constraint and value heads) are dot products instead, so they are not padded 32-fold.

/// Columns per packed panel (two AVX-512 registers).
const NR: usize = 32;
/// Rows per AVX-512 micro-kernel tile.
const MR: usize = 8;
/// Rows per portable tile.
const MR_PORTABLE: usize = 4;

/// A `k × n` weight matrix laid out for [`matmul_packed`]: `ceil(n / 32)` panels, each `k × 32`
/// row-major with zero padding past column `n`; a single column is stored as a plain vector.
#[derive(Clone, Debug)]
pub struct PackedMatrix {
    k: usize,
    n: usize,
    data: Vec<f32>,
}

impl PackedMatrix {
    /// Packs a row-major `k × n` matrix.
    pub fn pack(w: &[f32], k: usize, n: usize) -> Self {
        assert_eq!(w.len(), k * n, "PackedMatrix::pack sizes");
        if n == 1 {
            return Self {
                k,
                n,
                data: w.to_vec(),
            };
        }
        let strips = n.div_ceil(NR);
        let mut data = vec![0.0; strips * k * NR];
        for s in 0..strips {
            let cols = (n - s * NR).min(NR);
            for kk in 0..k {
                let dst = (s * k + kk) * NR;
                let src = kk * n + s * NR;
                data[dst..dst + cols].copy_from_slice(&w[src..src + cols]);
            }
        }
        Self { k, n, data }
    }

    /// Input width (rows of W).
    pub fn k(&self) -> usize {
        self.k
    }

    /// Output width (columns of W).
    pub fn n(&self) -> usize {
        self.n
    }

    fn panel(&self, s: usize) -> &[f32] {
        &self.data[s * self.k * NR..(s + 1) * self.k * NR]
    }
}

/// `y (rows × n) = x (rows × k) · W`, row-major, W packed.
pub fn matmul_packed(x: &[f32], rows: usize, w: &PackedMatrix, y: &mut [f32]) {
    let (k, n) = (w.k, w.n);
    assert!(
        x.len() >= rows * k && y.len() >= rows * n,
        "matmul_packed sizes"
    );
    if n == 1 {
        dot_rows(x, rows, k, &w.data, y);
        return;
    }
    #[cfg(target_arch = "x86_64")]
    {
        if has_avx512() {
            // SAFETY: the features were detected at run time; slice bounds checked above.
            unsafe { avx512::matmul(x, rows, w, y) };
            return;
        }
        if super::activation::has_avx2() {
            // SAFETY: as above.
            unsafe { portable_avx2(x, rows, w, y) };
            return;
        }
    }
    portable(x, rows, w, y)
}

#[cfg(target_arch = "x86_64")]
fn has_avx512() -> bool {
    std::is_x86_feature_detected!("avx512f") && std::is_x86_feature_detected!("fma")
}

#[inline(always)]
fn dot_body(x: &[f32], rows: usize, k: usize, w: &[f32], y: &mut [f32]) {
    for r in 0..rows {
        let xr = &x[r * k..(r + 1) * k];
        let mut acc = [0.0f32; 16];
        let (xc, wc) = (xr.chunks_exact(16), w.chunks_exact(16));
        let rest: f32 = xc
            .remainder()
            .iter()
            .zip(wc.remainder())
            .map(|(a, b)| a * b)
            .sum();
        for (a, b) in xc.zip(wc) {
            for i in 0..16 {
                acc[i] = a[i].mul_add(b[i], acc[i]);
            }
        }
        y[r] = acc.iter().sum::<f32>() + rest;
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn dot_avx2(x: &[f32], rows: usize, k: usize, w: &[f32], y: &mut [f32]) {
    dot_body(x, rows, k, w, y)
}

fn dot_rows(x: &[f32], rows: usize, k: usize, w: &[f32], y: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    if super::activation::has_avx2() {
        // SAFETY: features detected at run time.
        unsafe { dot_avx2(x, rows, k, w, y) };
        return;
    }
    dot_body(x, rows, k, w, y)
}

/// One `R × 32` tile of the portable kernel over a packed panel.
#[inline(always)]
fn tile<const R: usize>(x: &[f32], k: usize, panel: &[f32], y: &mut [f32], n: usize, j0: usize) {
    let mut acc = [[0.0f32; NR]; R];
    for (kk, wr) in panel.chunks_exact(NR).enumerate() {
        for r in 0..R {
            let xv = x[r * k + kk];
            for j in 0..NR {
                acc[r][j] = xv.mul_add(wr[j], acc[r][j]);
            }
        }
    }
    let cols = (n - j0).min(NR);
    for r in 0..R {
        y[r * n + j0..r * n + j0 + cols].copy_from_slice(&acc[r][..cols]);
    }
}

#[inline(always)]
fn portable_body(x: &[f32], rows: usize, w: &PackedMatrix, y: &mut [f32]) {
    let (k, n) = (w.k, w.n);
    for s in 0..n.div_ceil(NR) {
        let (panel, j0) = (w.panel(s), s * NR);
        let mut r = 0;
        while r + MR_PORTABLE <= rows {
            tile::<MR_PORTABLE>(&x[r * k..], k, panel, &mut y[r * n..], n, j0);
            r += MR_PORTABLE;
        }
        while r < rows {
            tile::<1>(&x[r * k..], k, panel, &mut y[r * n..], n, j0);
            r += 1;
        }
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn portable_avx2(x: &[f32], rows: usize, w: &PackedMatrix, y: &mut [f32]) {
    portable_body(x, rows, w, y)
}

fn portable(x: &[f32], rows: usize, w: &PackedMatrix, y: &mut [f32]) {
    portable_body(x, rows, w, y)
}

#[cfg(target_arch = "x86_64")]
mod avx512 {
    use super::{PackedMatrix, MR, NR};
    use std::arch::x86_64::*;

    /// One `R × (16·V)` tile: `V` = 2 for a full 32-column panel, 1 for a last panel of ≤ 16
    /// columns (half the FMAs). `cols` < 16·V stores through a mask.
    ///
    /// # Safety
    /// AVX-512F and FMA available; `x` holds `R` rows of `k`, `p` a `k × 32` panel, `y` `R` rows
    /// of `n` with `j0 + cols ≤ n`.
    #[inline(always)]
    #[allow(clippy::too_many_arguments)]
    unsafe fn tile<const R: usize, const V: usize>(
        x: *const f32,
        k: usize,
        p: *const f32,
        y: *mut f32,
        n: usize,
        j0: usize,
        cols: usize,
    ) {
        let mut acc = [[_mm512_setzero_ps(); V]; R];
        let mut pp = p;
        for kk in 0..k {
            let mut wv = [_mm512_setzero_ps(); V];
            for (v, w) in wv.iter_mut().enumerate() {
                *w = _mm512_loadu_ps(pp.add(16 * v));
            }
            for (r, row) in acc.iter_mut().enumerate() {
                let xv = _mm512_set1_ps(*x.add(r * k + kk));
                for v in 0..V {
                    row[v] = _mm512_fmadd_ps(xv, wv[v], row[v]);
                }
            }
            pp = pp.add(NR);
        }
        for (r, row) in acc.iter().enumerate() {
            for (v, a) in row.iter().enumerate() {
                let c = cols.saturating_sub(16 * v).min(16);
                let dst = y.add(r * n + j0 + 16 * v);
                if c == 16 {
                    _mm512_storeu_ps(dst, *a);
                } else if c > 0 {
                    _mm512_mask_storeu_ps(dst, ((1u32 << c) - 1) as u16, *a);
                }
            }
        }
    }

    /// Rows of one panel: full `MR` tiles, then one tile of the leftover rows.
    #[inline(always)]
    #[allow(clippy::too_many_arguments)]
    unsafe fn panel<const V: usize>(
        x: *const f32,
        rows: usize,
        k: usize,
        p: *const f32,
        y: *mut f32,
        n: usize,
        j0: usize,
        cols: usize,
    ) {
        let mut r = 0;
        while r + MR <= rows {
            tile::<MR, V>(x.add(r * k), k, p, y.add(r * n), n, j0, cols);
            r += MR;
        }
        let (xr, yr) = (x.add(r * k), y.add(r * n));
        match rows - r {
            0 => {}
            1 => tile::<1, V>(xr, k, p, yr, n, j0, cols),
            2 => tile::<2, V>(xr, k, p, yr, n, j0, cols),
            3 => tile::<3, V>(xr, k, p, yr, n, j0, cols),
            4 => tile::<4, V>(xr, k, p, yr, n, j0, cols),
            5 => tile::<5, V>(xr, k, p, yr, n, j0, cols),
            6 => tile::<6, V>(xr, k, p, yr, n, j0, cols),
            _ => tile::<7, V>(xr, k, p, yr, n, j0, cols),
        }
    }

    /// # Safety
    /// AVX-512F and FMA available; sizes checked by the caller.
    #[target_feature(enable = "avx512f,fma")]
    pub(super) unsafe fn matmul(x: &[f32], rows: usize, w: &PackedMatrix, y: &mut [f32]) {
        let (k, n) = (w.k, w.n);
        let (xp, yp) = (x.as_ptr(), y.as_mut_ptr());
        for s in 0..n.div_ceil(NR) {
            let j0 = s * NR;
            let cols = (n - j0).min(NR);
            let p = w.panel(s).as_ptr();
            if cols > 16 {
                panel::<2>(xp, rows, k, p, yp, n, j0, cols);
            } else {
                panel::<1>(xp, rows, k, p, yp, n, j0, cols);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn naive(x: &[f32], rows: usize, k: usize, w: &[f32], n: usize) -> Vec<f32> {
        let mut y = vec![0.0; rows * n];
        for r in 0..rows {
            for j in 0..n {
                y[r * n + j] = (0..k).map(|kk| x[r * k + kk] * w[kk * n + j]).sum();
            }
        }
        y
    }

    fn check(
        rows: usize,
        k: usize,
        n: usize,
        f: impl Fn(&[f32], usize, &PackedMatrix, &mut [f32]),
    ) {
        let x: Vec<f32> = (0..rows * k)
            .map(|i| ((i * 37 % 11) as f32 - 5.0) * 0.1)
            .collect();
        let w: Vec<f32> = (0..k * n)
            .map(|i| ((i * 53 % 17) as f32 - 8.0) * 0.05)
            .collect();
        // One extra row of sentinels: nothing may be written past rows × n.
        let mut y = vec![f32::NAN; rows * n + n];
        f(&x, rows, &PackedMatrix::pack(&w, k, n), &mut y);
        let e = naive(&x, rows, k, &w, n);
        for i in 0..rows * n {
            assert!(
                (y[i] - e[i]).abs() < 1e-4,
                "({rows},{k},{n}) [{}, {}]: {} vs {}",
                i / n,
                i % n,
                y[i],
                e[i]
            );
        }
        assert!(
            y[rows * n..].iter().all(|v| v.is_nan()),
            "wrote past the end"
        );
    }

    const SHAPES: &[(usize, usize, usize)] = &[
        (1, 39, 256),
        (7, 13, 33),
        (64, 132, 128),
        (5, 256, 1),
        (4, 3, 64),
        (11, 20, 130),
        (9, 8, 64),
        (17, 256, 39),
        (3, 5, 16),
        (13, 7, 17),
        (8, 1, 48),
        (15, 40, 8),
    ];

    #[test]
    fn matches_naive_product_for_odd_shapes() {
        for &(rows, k, n) in SHAPES {
            check(rows, k, n, matmul_packed);
        }
        // Every leftover-row count of the 8-row tile.
        for rows in 0..=17 {
            check(rows, 21, 45, matmul_packed);
        }
    }

    #[test]
    fn portable_kernel_matches_naive_product() {
        for &(rows, k, n) in SHAPES {
            if n > 1 {
                check(rows, k, n, portable);
            }
        }
    }
}
