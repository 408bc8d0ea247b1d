//! A small register-blocked `y = x·W` for the inference path. matrixmultiply and dfdx's gemm pack
//! the weight matrix on every call, which dominates at the shield's batch sizes (1–64 rows);
//! weights here are already row-major `(k, n)`, so the kernel streams each weight row once per
//! block of rows and keeps a `ROWS × 32` output tile in registers. Compiled for AVX-512 and AVX2
//! (chosen at run time), with a portable fallback.

const ROWS: usize = 6;
const COLS: usize = 64;

#[inline(always)]
fn tile<const R: usize>(x: &[f32], k: usize, w: &[f32], n: usize, j0: usize, y: &mut [f32]) {
    let mut acc = [[0.0f32; COLS]; R];
    for kk in 0..k {
        let wr: &[f32; COLS] = w[kk * n + j0..kk * n + j0 + COLS].try_into().expect("tile");
        for r in 0..R {
            let xv = x[r * k + kk];
            for j in 0..COLS {
                acc[r][j] = xv.mul_add(wr[j], acc[r][j]);
            }
        }
    }
    for r in 0..R {
        y[r * n + j0..r * n + j0 + COLS].copy_from_slice(&acc[r]);
    }
}

#[inline(always)]
fn tail_cols(x: &[f32], rows: usize, k: usize, w: &[f32], n: usize, j0: usize, y: &mut [f32]) {
    for r in 0..rows {
        let yr = &mut y[r * n + j0..(r + 1) * n];
        yr.fill(0.0);
        for kk in 0..k {
            let xv = x[r * k + kk];
            let wr = &w[kk * n + j0..(kk + 1) * n];
            for (a, b) in yr.iter_mut().zip(wr) {
                *a = xv.mul_add(*b, *a);
            }
        }
    }
}

#[inline(always)]
fn body(x: &[f32], rows: usize, k: usize, w: &[f32], n: usize, y: &mut [f32]) {
    let full = n / COLS * COLS;
    let blocks = rows / ROWS * ROWS;
    // Column strips outermost: a k × 32 strip of W (32 KiB at k = 256) stays in L1 while every
    // block of rows uses it.
    for j0 in (0..full).step_by(COLS) {
        for r in (0..blocks).step_by(ROWS) {
            tile::<ROWS>(
                &x[r * k..(r + ROWS) * k],
                k,
                w,
                n,
                j0,
                &mut y[r * n..(r + ROWS) * n],
            );
        }
        // Leftover rows in blocks of 4, 2, 1 (a one-row tile reloads W for every row).
        let mut r = blocks;
        while r + 4 <= rows {
            tile::<4>(
                &x[r * k..(r + 4) * k],
                k,
                w,
                n,
                j0,
                &mut y[r * n..(r + 4) * n],
            );
            r += 4;
        }
        while r + 2 <= rows {
            tile::<2>(
                &x[r * k..(r + 2) * k],
                k,
                w,
                n,
                j0,
                &mut y[r * n..(r + 2) * n],
            );
            r += 2;
        }
        if r < rows {
            tile::<1>(
                &x[r * k..(r + 1) * k],
                k,
                w,
                n,
                j0,
                &mut y[r * n..(r + 1) * n],
            );
        }
    }
    if full < n {
        tail_cols(x, rows, k, w, n, full, y);
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,fma")]
unsafe fn body_avx512(x: &[f32], rows: usize, k: usize, w: &[f32], n: usize, y: &mut [f32]) {
    body(x, rows, k, w, n, y)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn body_avx2(x: &[f32], rows: usize, k: usize, w: &[f32], n: usize, y: &mut [f32]) {
    body(x, rows, k, w, n, y)
}

/// `y (rows × n) = x (rows × k) · w (k × n)`, all row-major.
pub fn matmul(x: &[f32], rows: usize, k: usize, w: &[f32], n: usize, y: &mut [f32]) {
    assert!(
        x.len() >= rows * k && w.len() >= k * n && y.len() >= rows * n,
        "matmul sizes"
    );
    #[cfg(target_arch = "x86_64")]
    {
        if std::is_x86_feature_detected!("avx512f") && std::is_x86_feature_detected!("fma") {
            // SAFETY: features detected at run time.
            unsafe { body_avx512(x, rows, k, w, n, y) };
            return;
        }
        if super::activation::has_avx2() {
            // SAFETY: features detected at run time.
            unsafe { body_avx2(x, rows, k, w, n, y) };
            return;
        }
    }
    body(x, rows, k, w, n, y)
}

#[cfg(test)]
mod tests {
    #[test]
    fn matches_naive_product_for_odd_shapes() {
        for &(rows, k, n) in &[
            (1, 39, 256),
            (7, 13, 33),
            (64, 132, 128),
            (5, 256, 1),
            (4, 3, 64),
            (11, 20, 130),
            (9, 8, 64),
        ] {
            let x: Vec<f32> = (0..rows * k)
                .map(|i| ((i * 37 % 11) as f32 - 5.0) * 0.1)
                .collect();
            let w: Vec<f32> = (0..k * n)
                .map(|i| ((i * 53 % 17) as f32 - 8.0) * 0.05)
                .collect();
            let mut y = vec![f32::NAN; rows * n];
            super::matmul(&x, rows, k, &w, n, &mut y);
            for r in 0..rows {
                for j in 0..n {
                    let e: f32 = (0..k).map(|kk| x[r * k + kk] * w[kk * n + j]).sum();
                    assert!(
                        (y[r * n + j] - e).abs() < 1e-4,
                        "({rows},{k},{n}) [{r},{j}]"
                    );
                }
            }
        }
    }
}
