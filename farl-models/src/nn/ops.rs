//! Fused tape ops with hand-written backward passes: the weight product, bias + activation,
//! LayerNorm + activation, SimNorm, column concatenation and row stacking. dfdx records them like its own ops (`Tape::add_backward_op`),
//! so they compose with `matmul`, losses and `backward()`. One pass over memory each, instead of
//! dfdx's chain of scalar element-wise kernels.

use dfdx::prelude::*;

use super::activation::Activation;
use super::gemm::{gemm, Lhs, PackedMatrix, Store};
use super::{Dev, Grads, Mat, Tp};

type DResult<T> = std::result::Result<T, CpuError>;

/// Takes the gradient buffer of `t` out of `grads` (allocating zeros if nothing flowed into it).
fn take_grad(grads: &mut Grads, t: &Mat) -> DResult<Vec<f32>> {
    let g = grads.get_or_alloc_mut(t)?;
    Ok(std::mem::take(&mut **g))
}

/// Puts a buffer taken with [`take_grad`] back.
fn restore_grad(grads: &mut Grads, t: &Mat, v: Vec<f32>) -> DResult<()> {
    let g = grads.get_or_alloc_mut(t)?;
    **g = v;
    Ok(())
}

fn grad_mut<'a>(grads: &'a mut Grads, t: &Mat) -> DResult<&'a mut Vec<f32>> {
    Ok(&mut **grads.get_or_alloc_mut(t)?)
}

fn read(m: &Mat) -> Vec<f32> {
    let mut v = vec![0.0; m.shape().0 * m.shape().1];
    m.copy_into(&mut v);
    v
}

/// `x · w` for a `(k, n)` parameter `w`, through farl's packed GEMM (AVX-512 where available)
/// for the forward product and both backward ones (`dx += dy·wᵀ`, `dw += xᵀ·dy`). dfdx's matmul
/// reaches only AVX2 on stable Rust and was over half of a policy training step.
pub fn matmul_w<T: Tape<f32, Dev>>(x: Mat<T>, w: &Mat) -> Mat<T> {
    let (rows, k) = *x.shape();
    let (wk, n) = *w.shape();
    assert_eq!(k, wk, "matmul_w: input width {k} vs weight rows {wk}");
    let (x, mut tape) = x.split_tape();
    let xv = read(&x);
    let wv = read(w);
    let mut y = vec![0.0f32; rows * n];
    gemm(
        Lhs::rows(&xv, rows, k),
        &PackedMatrix::pack(&wv, k, n),
        &mut y,
        Store::Overwrite,
    );
    let y = x.device().tensor_from_vec(y, (rows, n));
    if T::OWNS_TAPE {
        let (xg, wg, yg) = (x.clone(), w.clone(), y.clone());
        tape.add_backward_op(move |grads| {
            let gy = take_grad(grads, &yg)?;
            gemm(
                Lhs::rows(&gy, rows, n),
                &PackedMatrix::pack_transposed(&wv, k, n),
                grad_mut(grads, &xg)?,
                Store::Accumulate,
            );
            gemm(
                Lhs::transposed(&xv, rows, k),
                &PackedMatrix::pack(&gy, rows, n),
                grad_mut(grads, &wg)?,
                Store::Accumulate,
            );
            restore_grad(grads, &yg, gy)
        });
    }
    y.put_tape(tape)
}

/// `act(x + b)` with `b` a `(1, cols)` row broadcast over the rows of `x`.
pub fn bias_act<T: Tape<f32, Dev>>(x: Mat<T>, b: &Mat, act: Activation) -> Mat<T> {
    let (rows, cols) = *x.shape();
    assert_eq!(*b.shape(), (1, cols), "bias shape");
    let (x, mut tape) = x.split_tape();
    let mut v = read(&x);
    let bias = read(b);
    for r in v.chunks_exact_mut(cols) {
        for (u, bb) in r.iter_mut().zip(&bias) {
            *u += bb;
        }
    }
    let deriv = if T::OWNS_TAPE && act != Activation::Identity {
        let mut d = vec![0.0; v.len()];
        act.apply(&mut v, Some(&mut d));
        Some(d)
    } else {
        act.apply(&mut v, None);
        None
    };
    let y = x.device().tensor_from_vec(v, (rows, cols));
    if T::OWNS_TAPE {
        let (xg, bg, yg) = (x.clone(), b.clone(), y.clone());
        tape.add_backward_op(move |grads| {
            let mut gy = take_grad(grads, &yg)?;
            if let Some(d) = &deriv {
                gy.iter_mut().zip(d).for_each(|(g, d)| *g *= d);
            }
            let gx = grad_mut(grads, &xg)?;
            gx.iter_mut().zip(&gy).for_each(|(a, g)| *a += g);
            let gb = grad_mut(grads, &bg)?;
            for r in gy.chunks_exact(cols) {
                gb.iter_mut().zip(r).for_each(|(a, g)| *a += g);
            }
            restore_grad(grads, &yg, gy)
        });
    }
    y.put_tape(tape)
}

/// `act(γ ⊙ (u − μ)/σ + β)` per row with `u = x + bias` (bias broadcast over rows): a layer's
/// bias, LayerNorm over columns and the activation in one pass. (The per-unit bias is not
/// cancelled by LayerNorm, which only subtracts the row mean; without it LN(xW) would be blind
/// to the scale of x.)
pub fn layer_norm_act<T: Tape<f32, Dev>>(
    x: Mat<T>,
    bias: &Mat,
    gamma: &Mat,
    beta: &Mat,
    eps: f32,
    act: Activation,
) -> Mat<T> {
    let (rows, cols) = *x.shape();
    assert_eq!(*bias.shape(), (1, cols), "bias shape");
    assert_eq!(*gamma.shape(), (1, cols), "LayerNorm gamma shape");
    assert_eq!(*beta.shape(), (1, cols), "LayerNorm beta shape");
    let (x, mut tape) = x.split_tape();
    let mut v = read(&x);
    let bias_v = read(bias);
    for r in v.chunks_exact_mut(cols) {
        r.iter_mut().zip(&bias_v).for_each(|(u, b)| *u += b);
    }
    let g = read(gamma);
    let bt = read(beta);
    let mut inv_std = vec![0.0f32; rows];
    let mut xhat = if T::OWNS_TAPE {
        vec![0.0f32; v.len()]
    } else {
        Vec::new()
    };
    for (r, row) in v.chunks_exact_mut(cols).enumerate() {
        let mean = row.iter().sum::<f32>() / cols as f32;
        let var = row.iter().map(|u| (u - mean) * (u - mean)).sum::<f32>() / cols as f32;
        let is = 1.0 / (var + eps).sqrt();
        inv_std[r] = is;
        for (c, u) in row.iter_mut().enumerate() {
            let h = (*u - mean) * is;
            if T::OWNS_TAPE {
                xhat[r * cols + c] = h;
            }
            *u = h * g[c] + bt[c];
        }
    }
    let deriv = if T::OWNS_TAPE {
        let mut d = vec![0.0; v.len()];
        act.apply(&mut v, Some(&mut d));
        Some(d)
    } else {
        act.apply(&mut v, None);
        None
    };
    let y = x.device().tensor_from_vec(v, (rows, cols));
    if let Some(d) = deriv {
        let (xg, biasg, gg, bg, yg) = (
            x.clone(),
            bias.clone(),
            gamma.clone(),
            beta.clone(),
            y.clone(),
        );
        tape.add_backward_op(move |grads| {
            let mut gu = take_grad(grads, &yg)?;
            gu.iter_mut().zip(&d).for_each(|(a, d)| *a *= d);
            {
                let ggam = grad_mut(grads, &gg)?;
                for (gr, hr) in gu.chunks_exact(cols).zip(xhat.chunks_exact(cols)) {
                    for c in 0..cols {
                        ggam[c] += gr[c] * hr[c];
                    }
                }
            }
            {
                let gbet = grad_mut(grads, &bg)?;
                for gr in gu.chunks_exact(cols) {
                    gbet.iter_mut().zip(gr).for_each(|(a, g)| *a += g);
                }
            }
            // Local gradient w.r.t. u = x + bias, row by row; it goes to both x and the bias.
            let mut gin = vec![0.0f32; rows * cols];
            let n = cols as f32;
            for r in 0..rows {
                let gr = &gu[r * cols..(r + 1) * cols];
                let hr = &xhat[r * cols..(r + 1) * cols];
                // dx = (1/σ)(dx̂ − mean(dx̂) − x̂·mean(dx̂ ⊙ x̂)), with dx̂ = γ ⊙ du.
                let mut m1 = 0.0;
                let mut m2 = 0.0;
                for c in 0..cols {
                    let dh = gr[c] * g[c];
                    m1 += dh;
                    m2 += dh * hr[c];
                }
                m1 /= n;
                m2 /= n;
                let is = inv_std[r];
                let out = &mut gin[r * cols..(r + 1) * cols];
                for c in 0..cols {
                    out[c] = is * (gr[c] * g[c] - m1 - hr[c] * m2);
                }
            }
            {
                let gx = grad_mut(grads, &xg)?;
                gx.iter_mut().zip(&gin).for_each(|(a, g)| *a += g);
            }
            {
                let gb = grad_mut(grads, &biasg)?;
                for r in gin.chunks_exact(cols) {
                    gb.iter_mut().zip(r).for_each(|(a, g)| *a += g);
                }
            }
            restore_grad(grads, &yg, gu)
        });
    }
    y.put_tape(tape)
}

/// SimNorm (TD-MPC2): a softmax within each group of `group` consecutive columns, so the latent is
/// a set of simplices.
pub fn simnorm<T: Tape<f32, Dev>>(x: Mat<T>, group: usize) -> Mat<T> {
    let (rows, cols) = *x.shape();
    assert!(
        group > 0 && cols % group == 0,
        "SimNorm: {cols} columns not divisible by group {group}"
    );
    let (x, mut tape) = x.split_tape();
    let mut v = read(&x);
    simnorm_in_place(&mut v, group);
    let y = x.device().tensor_from_vec(v.clone(), (rows, cols));
    if T::OWNS_TAPE {
        let (xg, yg) = (x.clone(), y.clone());
        tape.add_backward_op(move |grads| {
            let gy = take_grad(grads, &yg)?;
            let gx = grad_mut(grads, &xg)?;
            for ((gyc, yc), gxc) in gy
                .chunks_exact(group)
                .zip(v.chunks_exact(group))
                .zip(gx.chunks_exact_mut(group))
            {
                let dot: f32 = gyc.iter().zip(yc).map(|(a, b)| a * b).sum();
                for i in 0..group {
                    gxc[i] += yc[i] * (gyc[i] - dot);
                }
            }
            restore_grad(grads, &yg, gy)
        });
    }
    y.put_tape(tape)
}

#[inline(always)]
fn simnorm_body(v: &mut [f32], group: usize) {
    if group == 8 {
        // TD-MPC2's group size: fixed-width arrays let the compiler keep each group in one
        // vector register (the generic loop below carries a serial max and sum).
        for g in v.chunks_exact_mut(8) {
            let g: &mut [f32; 8] = g.try_into().expect("group of 8");
            let m = g.iter().copied().fold(f32::NEG_INFINITY, f32::max);
            let mut e = [0.0f32; 8];
            for i in 0..8 {
                e[i] = super::activation::fast_exp(g[i] - m);
            }
            let inv = 1.0 / e.iter().sum::<f32>();
            for i in 0..8 {
                g[i] = e[i] * inv;
            }
        }
        return;
    }
    for g in v.chunks_exact_mut(group) {
        let m = g.iter().copied().fold(f32::NEG_INFINITY, f32::max);
        let mut s = 0.0;
        for u in g.iter_mut() {
            *u = super::activation::fast_exp(*u - m);
            s += *u;
        }
        let inv = 1.0 / s;
        g.iter_mut().for_each(|u| *u *= inv);
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn simnorm_avx2(v: &mut [f32], group: usize) {
    simnorm_body(v, group)
}

/// SimNorm on a row-major buffer (shared by the tape op and the fast inference path).
pub fn simnorm_in_place(v: &mut [f32], group: usize) {
    #[cfg(target_arch = "x86_64")]
    if super::activation::has_avx2() {
        // SAFETY: features detected at run time.
        unsafe { simnorm_avx2(v, group) };
        return;
    }
    simnorm_body(v, group)
}

/// `[a | b]`: columns of `a` then columns of `b` (same rows). Both tapes are merged, so gradients
/// flow into both (pass data as a [`NoneTape`] matrix).
pub fn concat_cols<T: Tape<f32, Dev> + Merge<R>, R: Tape<f32, Dev>>(
    a: Mat<T>,
    b: Mat<R>,
) -> Mat<T> {
    let (rows, ca) = *a.shape();
    let (rb, cb) = *b.shape();
    assert_eq!(rows, rb, "concat_cols rows");
    let (a, tape_a) = a.split_tape();
    let (b, tape_b) = b.split_tape();
    let mut tape = tape_a.merge(tape_b);
    let va = read(&a);
    let vb = read(&b);
    let c = ca + cb;
    let mut v = vec![0.0; rows * c];
    for r in 0..rows {
        v[r * c..r * c + ca].copy_from_slice(&va[r * ca..(r + 1) * ca]);
        v[r * c + ca..(r + 1) * c].copy_from_slice(&vb[r * cb..(r + 1) * cb]);
    }
    let y = a.device().tensor_from_vec(v, (rows, c));
    if T::OWNS_TAPE {
        let (ag, bg, yg) = (a.clone(), b.clone(), y.clone());
        tape.add_backward_op(move |grads| {
            let gy = take_grad(grads, &yg)?;
            {
                let ga = grad_mut(grads, &ag)?;
                for r in 0..rows {
                    for (x, g) in ga[r * ca..(r + 1) * ca]
                        .iter_mut()
                        .zip(&gy[r * c..r * c + ca])
                    {
                        *x += g;
                    }
                }
            }
            {
                let gb = grad_mut(grads, &bg)?;
                for r in 0..rows {
                    for (x, g) in gb[r * cb..(r + 1) * cb]
                        .iter_mut()
                        .zip(&gy[r * c + ca..(r + 1) * c])
                    {
                        *x += g;
                    }
                }
            }
            restore_grad(grads, &yg, gy)
        });
    }
    y.put_tape(tape)
}

/// The rows of every matrix of `parts` in turn (same columns): one matrix for work that treats
/// rows alike, such as a head applied at every step of a latent rollout. The parts' tapes are
/// merged, and the gradient of each block of rows flows back into its part.
pub fn stack_rows(parts: Vec<Mat<Tp>>) -> Mat<Tp> {
    assert!(!parts.is_empty(), "stack_rows of no matrices");
    let cols = parts[0].shape().1;
    let mut tape: Option<Tp> = None;
    let mut inputs = Vec::with_capacity(parts.len());
    let mut v = Vec::new();
    for part in parts {
        assert_eq!(part.shape().1, cols, "stack_rows columns");
        let (x, t) = part.split_tape();
        tape = Some(match tape {
            Some(acc) => acc.merge(t),
            None => t,
        });
        v.extend_from_slice(&read(&x));
        inputs.push(x);
    }
    let mut tape = tape.expect("at least one part");
    let rows = v.len() / cols.max(1);
    let y = inputs[0].device().tensor_from_vec(v, (rows, cols));
    let yg = y.clone();
    tape.add_backward_op(move |grads| {
        let gy = take_grad(grads, &yg)?;
        let mut at = 0;
        for x in &inputs {
            let n = x.shape().0 * cols;
            let gx = grad_mut(grads, x)?;
            gx.iter_mut()
                .zip(&gy[at..at + n])
                .for_each(|(a, g)| *a += g);
            at += n;
        }
        restore_grad(grads, &yg, gy)
    });
    y.put_tape(tape)
}

/// Columns `start..end` of `x`, differentiable.
pub fn slice_cols<T: Tape<f32, Dev>>(x: Mat<T>, start: usize, end: usize) -> Mat<T> {
    let (rows, cols) = *x.shape();
    assert!(
        start < end && end <= cols,
        "slice_cols {start}..{end} of {cols}"
    );
    let w = end - start;
    let (x, mut tape) = x.split_tape();
    let vx = read(&x);
    let mut v = vec![0.0; rows * w];
    for r in 0..rows {
        v[r * w..(r + 1) * w].copy_from_slice(&vx[r * cols + start..r * cols + end]);
    }
    let y = x.device().tensor_from_vec(v, (rows, w));
    if T::OWNS_TAPE {
        let (xg, yg) = (x.clone(), y.clone());
        tape.add_backward_op(move |grads| {
            let gy = take_grad(grads, &yg)?;
            let gx = grad_mut(grads, &xg)?;
            for r in 0..rows {
                for (a, g) in gx[r * cols + start..r * cols + end]
                    .iter_mut()
                    .zip(&gy[r * w..(r + 1) * w])
                {
                    *a += g;
                }
            }
            restore_grad(grads, &yg, gy)
        });
    }
    y.put_tape(tape)
}

/// Sum over columns: `(rows, cols) -> (rows, 1)`, differentiable.
pub fn sum_cols<T: Tape<f32, Dev>>(x: Mat<T>) -> Mat<T> {
    let (rows, cols) = *x.shape();
    let (x, mut tape) = x.split_tape();
    let vx = read(&x);
    let v: Vec<f32> = vx.chunks_exact(cols).map(|r| r.iter().sum()).collect();
    let y = x.device().tensor_from_vec(v, (rows, 1));
    if T::OWNS_TAPE {
        let (xg, yg) = (x.clone(), y.clone());
        tape.add_backward_op(move |grads| {
            let gy = take_grad(grads, &yg)?;
            let gx = grad_mut(grads, &xg)?;
            for (r, row) in gx.chunks_exact_mut(cols).enumerate() {
                row.iter_mut().for_each(|a| *a += gy[r]);
            }
            restore_grad(grads, &yg, gy)
        });
    }
    y.put_tape(tape)
}

/// A `(1, cols)` parameter row repeated over the rows of `like`, which only lends its row count and
/// its tape (pass `h.with_empty_tape()`); the gradient flows into `row`.
pub fn repeat_rows<T: Tape<f32, Dev>>(like: Mat<T>, row: &Mat) -> Mat<T> {
    let rows = like.shape().0;
    let (one, cols) = *row.shape();
    assert_eq!(one, 1, "repeat_rows takes a (1, n) row");
    let (like, mut tape) = like.split_tape();
    let vr = read(row);
    let mut v = Vec::with_capacity(rows * cols);
    for _ in 0..rows {
        v.extend_from_slice(&vr);
    }
    let y = like.device().tensor_from_vec(v, (rows, cols));
    if T::OWNS_TAPE {
        let (rg, yg) = (row.clone(), y.clone());
        tape.add_backward_op(move |grads| {
            let gy = take_grad(grads, &yg)?;
            let gr = grad_mut(grads, &rg)?;
            for r in gy.chunks_exact(cols) {
                gr.iter_mut().zip(r).for_each(|(a, g)| *a += g);
            }
            restore_grad(grads, &yg, gy)
        });
    }
    y.put_tape(tape)
}
