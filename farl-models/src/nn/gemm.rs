//! `y = A·W` with W packed into column panels of `NR` (32) floats per inner index, so the kernel
//! reads each panel front to back. The inference path (shield, C_H rollouts, MPPI) packs its
//! weights once, when a frozen network is copied; the training op [`super::ops::matmul_w`] packs
//! per call (a `k × n` copy against `2·m·k·n` flops) and uses the strided left operand and the
//! accumulating store for its two backward products. dfdx's own gemm has only AVX2 kernels on
//! stable Rust and packs on every call, which dominates at the shield's batch sizes (1–64 rows).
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
        // Row slices copy as blocks (the training op packs every call).
        let strips = n.div_ceil(NR);
        let mut data = vec![0.0; strips * k * NR];
        for s in 0..strips {
            let cols = (n - s * NR).min(NR);
            for kk in 0..k {
                let (dst, src) = ((s * k + kk) * NR, kk * n + s * NR);
                data[dst..dst + cols].copy_from_slice(&w[src..src + cols]);
            }
        }
        Self { k, n, data }
    }

    /// Packs the transpose of a row-major `n × k` matrix `w` (so the result is `k × n`: the
    /// backward product `dY·Wᵀ` without materialising Wᵀ).
    pub fn pack_transposed(w: &[f32], n: usize, k: usize) -> Self {
        assert_eq!(w.len(), k * n, "PackedMatrix::pack_transposed sizes");
        if n == 1 {
            return Self {
                k,
                n,
                data: w.to_vec(),
            };
        }
        let strips = n.div_ceil(NR);
        let mut data = vec![0.0; strips * k * NR];
        // Walk w row by row (its rows are W's columns), scattering into the panels.
        for (j, wr) in w.chunks_exact(k).enumerate() {
            let (s, c) = (j / NR, j % NR);
            for (kk, &v) in wr.iter().enumerate() {
                data[(s * k + kk) * NR + c] = v;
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

/// The left operand of [`gemm`]: a `rows × k` view whose element `(r, kk)` is
/// `data[r · rs + kk · cs]`.
#[derive(Clone, Copy, Debug)]
pub struct Lhs<'a> {
    data: &'a [f32],
    rows: usize,
    k: usize,
    rs: usize,
    cs: usize,
}

impl<'a> Lhs<'a> {
    /// A row-major `rows × k` matrix.
    pub fn rows(data: &'a [f32], rows: usize, k: usize) -> Self {
        Self::strided(data, rows, k, k, 1)
    }

    /// The transpose of a row-major `m × k` matrix, i.e. a `k × m` view.
    pub fn transposed(data: &'a [f32], m: usize, k: usize) -> Self {
        Self::strided(data, k, m, 1, k)
    }

    fn strided(data: &'a [f32], rows: usize, k: usize, rs: usize, cs: usize) -> Self {
        if rows > 0 && k > 0 {
            assert!(
                data.len() > (rows - 1) * rs + (k - 1) * cs,
                "gemm: left operand too short"
            );
        }
        Self {
            data,
            rows,
            k,
            rs,
            cs,
        }
    }
}

/// Whether [`gemm`] overwrites `y` or adds to it (gradient accumulation).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Store {
    /// `y = A·W`.
    Overwrite,
    /// `y += A·W`.
    Accumulate,
}

/// `y (rows × n) = x (rows × k) · W`, row-major, W packed.
pub fn matmul_packed(x: &[f32], rows: usize, w: &PackedMatrix, y: &mut [f32]) {
    gemm(Lhs::rows(x, rows, w.k), w, y, Store::Overwrite)
}

/// `y (a.rows × n) = A · W` (or `+=`), `y` row-major.
pub fn gemm(a: Lhs<'_>, w: &PackedMatrix, y: &mut [f32], store: Store) {
    assert_eq!(a.k, w.k, "gemm inner sizes");
    assert!(y.len() >= a.rows * w.n, "gemm output too short");
    if a.rows == 0 || w.n == 0 {
        return;
    }
    let acc = store == Store::Accumulate;
    if w.n == 1 {
        column(a, &w.data, y, acc);
        return;
    }
    #[cfg(target_arch = "x86_64")]
    {
        if has_avx512() {
            // SAFETY: the features were detected at run time; sizes checked above.
            unsafe { avx512::gemm(a, w, y, acc) };
            return;
        }
        if super::activation::has_avx2() {
            // SAFETY: as above.
            unsafe { avx2::gemm(a, w, y, acc) };
            return;
        }
    }
    portable(a, w, y, acc)
}

#[cfg(target_arch = "x86_64")]
fn has_avx512() -> bool {
    std::is_x86_feature_detected!("avx512f") && std::is_x86_feature_detected!("fma")
}

/// A single output column: dot products when A's rows are contiguous, otherwise (A transposed)
/// one scaled column of A added per inner index.
#[inline(always)]
fn column_body(a: Lhs<'_>, w: &[f32], y: &mut [f32], acc: bool) {
    let y = &mut y[..a.rows];
    if !acc {
        y.fill(0.0);
    }
    if a.cs == 1 {
        for (r, yr) in y.iter_mut().enumerate() {
            let xr = &a.data[r * a.rs..r * a.rs + a.k];
            let mut part = [0.0f32; 16];
            let (xc, wc) = (xr.chunks_exact(16), w.chunks_exact(16));
            let rest: f32 = xc
                .remainder()
                .iter()
                .zip(wc.remainder())
                .map(|(p, q)| p * q)
                .sum();
            for (p, q) in xc.zip(wc) {
                for i in 0..16 {
                    part[i] = p[i].mul_add(q[i], part[i]);
                }
            }
            *yr += part.iter().sum::<f32>() + rest;
        }
    } else {
        assert_eq!(a.rs, 1, "gemm: unsupported left-operand strides");
        for (kk, &wk) in w.iter().enumerate() {
            let xc = &a.data[kk * a.cs..kk * a.cs + a.rows];
            for (yr, &xv) in y.iter_mut().zip(xc) {
                *yr = xv.mul_add(wk, *yr);
            }
        }
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn column_avx2(a: Lhs<'_>, w: &[f32], y: &mut [f32], acc: bool) {
    column_body(a, w, y, acc)
}

fn column(a: Lhs<'_>, w: &[f32], y: &mut [f32], acc: bool) {
    #[cfg(target_arch = "x86_64")]
    if super::activation::has_avx2() {
        // SAFETY: features detected at run time.
        unsafe { column_avx2(a, w, y, acc) };
        return;
    }
    column_body(a, w, y, acc)
}

/// One `R × 32` tile of the portable kernel over a packed panel, rows starting at `r0`.
#[inline(always)]
fn tile<const R: usize>(
    a: Lhs<'_>,
    r0: usize,
    panel: &[f32],
    y: &mut [f32],
    n: usize,
    j0: usize,
    acc: bool,
) {
    let mut t = [[0.0f32; NR]; R];
    for (kk, wr) in panel.chunks_exact(NR).enumerate() {
        for (r, tr) in t.iter_mut().enumerate() {
            let xv = a.data[(r0 + r) * a.rs + kk * a.cs];
            for j in 0..NR {
                tr[j] = xv.mul_add(wr[j], tr[j]);
            }
        }
    }
    let cols = (n - j0).min(NR);
    for (r, tr) in t.iter().enumerate() {
        let dst = &mut y[(r0 + r) * n + j0..(r0 + r) * n + j0 + cols];
        if acc {
            dst.iter_mut().zip(tr).for_each(|(d, v)| *d += v);
        } else {
            dst.copy_from_slice(&tr[..cols]);
        }
    }
}

#[inline(always)]
fn portable_body(a: Lhs<'_>, w: &PackedMatrix, y: &mut [f32], acc: bool) {
    let n = w.n;
    for s in 0..n.div_ceil(NR) {
        let (panel, j0) = (w.panel(s), s * NR);
        let mut r = 0;
        while r + MR_PORTABLE <= a.rows {
            tile::<MR_PORTABLE>(a, r, panel, y, n, j0, acc);
            r += MR_PORTABLE;
        }
        while r < a.rows {
            tile::<1>(a, r, panel, y, n, j0, acc);
            r += 1;
        }
    }
}

fn portable(a: Lhs<'_>, w: &PackedMatrix, y: &mut [f32], acc: bool) {
    portable_body(a, w, y, acc)
}

/// Pointers and strides of one product, shared by every tile of the SIMD kernels.
#[cfg(target_arch = "x86_64")]
#[derive(Clone, Copy)]
struct Job {
    x: *const f32,
    rs: usize,
    cs: usize,
    k: usize,
    y: *mut f32,
    n: usize,
    acc: bool,
}

#[cfg(target_arch = "x86_64")]
impl Job {
    fn new(a: Lhs<'_>, w: &PackedMatrix, y: &mut [f32], acc: bool) -> Self {
        Self {
            x: a.data.as_ptr(),
            rs: a.rs,
            cs: a.cs,
            k: a.k,
            y: y.as_mut_ptr(),
            n: w.n,
            acc,
        }
    }
}

/// The AVX2 micro-kernel: a `6 × 16` output tile in 12 ymm registers (2 panel loads and 6
/// broadcasts per 12 FMAs), each 32-column panel taken as two 16-column halves. The portable
/// `4 × 32` tile compiled with AVX2 needs all 16 ymm registers for its accumulators alone, so
/// it spilled them on every FMA: 33.8 ms per fwd+bwd+Adam step of the 39-256-256-8 MLP at
/// batch 256 on an AVX2-only EPYC, against ~2 ms for this kernel (`cargo bench -p farl-models`).
#[cfg(target_arch = "x86_64")]
mod avx2 {
    use super::{Job, Lhs, PackedMatrix, NR};
    use std::arch::x86_64::*;

    /// Rows per tile.
    const MR: usize = 6;

    /// One `R × (8·V)` tile at rows `r0..r0 + R`, output columns `j0..j0 + cols` (`cols ≤ 8·V`),
    /// reading the panel columns that start at `p` (a row of the panel every [`NR`] floats).
    ///
    /// # Safety
    /// AVX2 and FMA available; the job's pointers cover the rows, columns and panel.
    #[inline(always)]
    unsafe fn tile<const R: usize, const V: usize>(
        job: Job,
        r0: usize,
        p: *const f32,
        j0: usize,
        cols: usize,
    ) {
        let mut acc = [[_mm256_setzero_ps(); V]; R];
        let x = job.x.add(r0 * job.rs);
        let mut pp = p;
        for kk in 0..job.k {
            let mut wv = [_mm256_setzero_ps(); V];
            for (v, w) in wv.iter_mut().enumerate() {
                *w = _mm256_loadu_ps(pp.add(8 * v));
            }
            let xk = x.add(kk * job.cs);
            for (r, row) in acc.iter_mut().enumerate() {
                let xv = _mm256_set1_ps(*xk.add(r * job.rs));
                for v in 0..V {
                    row[v] = _mm256_fmadd_ps(xv, wv[v], row[v]);
                }
            }
            pp = pp.add(NR);
        }
        for (r, row) in acc.iter().enumerate() {
            for (v, a) in row.iter().enumerate() {
                let c = cols.saturating_sub(8 * v).min(8);
                if c == 0 {
                    continue;
                }
                let dst = job.y.add((r0 + r) * job.n + j0 + 8 * v);
                if c == 8 {
                    let val = if job.acc {
                        _mm256_add_ps(*a, _mm256_loadu_ps(dst))
                    } else {
                        *a
                    };
                    _mm256_storeu_ps(dst, val);
                } else {
                    let mut part = [0.0f32; 8];
                    _mm256_storeu_ps(part.as_mut_ptr(), *a);
                    for (i, &pv) in part.iter().enumerate().take(c) {
                        let d = dst.add(i);
                        *d = if job.acc { *d + pv } else { pv };
                    }
                }
            }
        }
    }

    /// Every row of one 16-column half panel: full `MR` tiles, then one of the leftover rows.
    #[inline(always)]
    unsafe fn half<const V: usize>(job: Job, rows: usize, p: *const f32, j0: usize, cols: usize) {
        let mut r = 0;
        while r + MR <= rows {
            tile::<MR, V>(job, r, p, j0, cols);
            r += MR;
        }
        match rows - r {
            0 => {}
            1 => tile::<1, V>(job, r, p, j0, cols),
            2 => tile::<2, V>(job, r, p, j0, cols),
            3 => tile::<3, V>(job, r, p, j0, cols),
            4 => tile::<4, V>(job, r, p, j0, cols),
            _ => tile::<5, V>(job, r, p, j0, cols),
        }
    }

    /// # Safety
    /// AVX2 and FMA available; sizes checked by the caller.
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn gemm(a: Lhs<'_>, w: &PackedMatrix, y: &mut [f32], acc: bool) {
        let job = Job::new(a, w, y, acc);
        for s in 0..w.n.div_ceil(NR) {
            let p = w.panel(s).as_ptr();
            for h in 0..NR / 16 {
                let j0 = s * NR + 16 * h;
                if j0 >= w.n {
                    break;
                }
                let cols = (w.n - j0).min(16);
                if cols > 8 {
                    half::<2>(job, a.rows, p.add(16 * h), j0, cols);
                } else {
                    half::<1>(job, a.rows, p.add(16 * h), j0, cols);
                }
            }
        }
    }
}

#[cfg(target_arch = "x86_64")]
mod avx512 {
    use super::{Job, Lhs, PackedMatrix, MR, NR};
    use std::arch::x86_64::*;

    /// One `R × (16·V)` tile at rows `r0..r0 + R`, columns `j0..j0 + cols`: `V` = 2 for a full
    /// 32-column panel, 1 for a last panel of ≤ 16 columns (half the FMAs); partial columns
    /// store through a mask.
    ///
    /// # Safety
    /// AVX-512F and FMA available; the job's pointers cover the rows, columns and panel `p`.
    #[inline(always)]
    unsafe fn tile<const R: usize, const V: usize>(
        job: Job,
        r0: usize,
        p: *const f32,
        j0: usize,
        cols: usize,
    ) {
        let mut acc = [[_mm512_setzero_ps(); V]; R];
        let x = job.x.add(r0 * job.rs);
        let mut pp = p;
        for kk in 0..job.k {
            let mut wv = [_mm512_setzero_ps(); V];
            for (v, w) in wv.iter_mut().enumerate() {
                *w = _mm512_loadu_ps(pp.add(16 * v));
            }
            let xk = x.add(kk * job.cs);
            for (r, row) in acc.iter_mut().enumerate() {
                let xv = _mm512_set1_ps(*xk.add(r * job.rs));
                for v in 0..V {
                    row[v] = _mm512_fmadd_ps(xv, wv[v], row[v]);
                }
            }
            pp = pp.add(NR);
        }
        for (r, row) in acc.iter().enumerate() {
            for (v, a) in row.iter().enumerate() {
                let c = cols.saturating_sub(16 * v).min(16);
                if c == 0 {
                    continue;
                }
                let dst = job.y.add((r0 + r) * job.n + j0 + 16 * v);
                let mask = if c == 16 {
                    0xffff
                } else {
                    ((1u32 << c) - 1) as u16
                };
                let val = if job.acc {
                    _mm512_add_ps(*a, _mm512_maskz_loadu_ps(mask, dst))
                } else {
                    *a
                };
                _mm512_mask_storeu_ps(dst, mask, val);
            }
        }
    }

    /// Every row of one panel: full `MR` tiles, then one tile of the leftover rows.
    #[inline(always)]
    unsafe fn panel<const V: usize>(job: Job, rows: usize, p: *const f32, j0: usize, cols: usize) {
        let mut r = 0;
        while r + MR <= rows {
            tile::<MR, V>(job, r, p, j0, cols);
            r += MR;
        }
        match rows - r {
            0 => {}
            1 => tile::<1, V>(job, r, p, j0, cols),
            2 => tile::<2, V>(job, r, p, j0, cols),
            3 => tile::<3, V>(job, r, p, j0, cols),
            4 => tile::<4, V>(job, r, p, j0, cols),
            5 => tile::<5, V>(job, r, p, j0, cols),
            6 => tile::<6, V>(job, r, p, j0, cols),
            _ => tile::<7, V>(job, r, p, j0, cols),
        }
    }

    /// # Safety
    /// AVX-512F and FMA available; sizes checked by the caller.
    #[target_feature(enable = "avx512f,fma")]
    pub(super) unsafe fn gemm(a: Lhs<'_>, w: &PackedMatrix, y: &mut [f32], acc: bool) {
        let job = Job::new(a, w, y, acc);
        for s in 0..w.n.div_ceil(NR) {
            let j0 = s * NR;
            let cols = (w.n - j0).min(NR);
            let p = w.panel(s).as_ptr();
            if cols > 16 {
                panel::<2>(job, a.rows, p, j0, cols);
            } else {
                panel::<1>(job, a.rows, p, j0, cols);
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

    fn data(len: usize, a: usize, b: usize, off: f32, scale: f32) -> Vec<f32> {
        (0..len)
            .map(|i| ((i * a % b) as f32 - off) * scale)
            .collect()
    }

    fn check(
        rows: usize,
        k: usize,
        n: usize,
        f: impl Fn(Lhs<'_>, &PackedMatrix, &mut [f32], Store),
    ) {
        let x = data(rows * k, 37, 11, 5.0, 0.1);
        let w = data(k * n, 53, 17, 8.0, 0.05);
        let e = naive(&x, rows, k, &w, n);
        let close = |y: &[f32], e: &[f32], what: &str| {
            for i in 0..rows * n {
                assert!(
                    (y[i] - e[i]).abs() < 1e-4,
                    "{what} ({rows},{k},{n}) [{}, {}]: {} vs {}",
                    i / n,
                    i % n,
                    y[i],
                    e[i]
                );
            }
        };
        // One extra row of sentinels: nothing may be written past rows × n.
        let mut y = vec![f32::NAN; rows * n + n];
        f(
            Lhs::rows(&x, rows, k),
            &PackedMatrix::pack(&w, k, n),
            &mut y,
            Store::Overwrite,
        );
        close(&y, &e, "overwrite");
        assert!(
            y[rows * n..].iter().all(|v| v.is_nan()),
            "wrote past the end"
        );
        // Accumulate onto a known base.
        let base = data(rows * n, 7, 5, 2.0, 0.5);
        let mut y = base.clone();
        f(
            Lhs::rows(&x, rows, k),
            &PackedMatrix::pack(&w, k, n),
            &mut y,
            Store::Accumulate,
        );
        let want: Vec<f32> = e.iter().zip(&base).map(|(a, b)| a + b).collect();
        close(&y, &want, "accumulate");
        // Both operands given transposed: (xᵀ)ᵀ · (wᵀ)ᵀ.
        let xt: Vec<f32> = (0..k * rows)
            .map(|i| x[(i % rows) * k + i / rows])
            .collect();
        let wt: Vec<f32> = (0..n * k).map(|i| w[(i % k) * n + i / k]).collect();
        let mut y = vec![f32::NAN; rows * n];
        f(
            Lhs::transposed(&xt, k, rows),
            &PackedMatrix::pack_transposed(&wt, n, k),
            &mut y,
            Store::Overwrite,
        );
        close(&y, &e, "transposed");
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
        (10, 300, 40),
        (6, 256, 64),
    ];

    #[test]
    fn matches_naive_product_for_odd_shapes() {
        for &(rows, k, n) in SHAPES {
            check(rows, k, n, gemm);
        }
        // Every leftover-row count of the 8-row tile.
        for rows in 0..=17 {
            check(rows, 21, 45, gemm);
        }
    }

    /// `gemm` takes AVX-512 where the CPU has it, so the AVX2 kernel is checked on its own.
    #[cfg(target_arch = "x86_64")]
    #[test]
    fn avx2_kernel_matches_naive_product() {
        if !crate::nn::activation::has_avx2() {
            return;
        }
        let kernel = |a: Lhs<'_>, w: &PackedMatrix, y: &mut [f32], s: Store| {
            // SAFETY: AVX2 and FMA detected above.
            unsafe { avx2::gemm(a, w, y, s == Store::Accumulate) }
        };
        for &(rows, k, n) in SHAPES {
            if n > 1 {
                check(rows, k, n, kernel);
            }
        }
        // Every leftover-row count of the 6-row tile; column counts around the 8- and 16-wide
        // halves of a panel.
        for rows in 0..=13 {
            for n in [2, 8, 9, 16, 17, 24, 31, 32, 40, 47] {
                check(rows, 21, n, kernel);
            }
        }
    }

    #[test]
    fn portable_kernel_matches_naive_product() {
        for &(rows, k, n) in SHAPES {
            if n > 1 {
                check(rows, k, n, |a, w, y, s| {
                    portable(a, w, y, s == Store::Accumulate)
                });
            }
        }
    }
}
