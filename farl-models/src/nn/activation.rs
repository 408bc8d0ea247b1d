//! Element-wise activations with their derivatives, written as branch-free loops that the compiler
//! vectorises (dfdx's transcendental kernels are scalar and were the bottleneck).
//!
//! Mish uses the identity tanh(softplus(x)) = n / (n + 2) with n = eˣ(eˣ + 2), so it costs one
//! exponential; the exponential itself is a polynomial that vectorises (relative error ≈ 2e-7).

use serde::{Deserialize, Serialize};

/// Activation applied after a layer.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum Activation {
    /// No activation (linear output).
    #[default]
    Identity,
    /// max(x, 0).
    Relu,
    /// tanh(x).
    Tanh,
    /// x · tanh(softplus(x)) (TD-MPC2's choice).
    Mish,
    /// 1 / (1 + e⁻ˣ).
    Sigmoid,
}

const LOG2E: f32 = std::f32::consts::LOG2_E;
const LN2_HI: f32 = 0.693_145_75;
const LN2_LO: f32 = 1.428_606_8e-6;
/// 1.5 · 2²³: adding and subtracting it rounds to the nearest integer without a `round` call
/// (which does not vectorise on baseline x86-64).
const ROUND_MAGIC: f32 = 12_582_912.0;

/// eˣ for f32, clamped to the normal range; vectorisable (no float→int conversion: the integer
/// part is read from the mantissa of `x·log₂e + 1.5·2²³`).
#[inline(always)]
pub fn fast_exp(x: f32) -> f32 {
    let x = x.clamp(-87.0, 88.0);
    let kf = x * LOG2E + ROUND_MAGIC;
    let k = kf - ROUND_MAGIC;
    let ki = kf.to_bits().wrapping_sub(ROUND_MAGIC.to_bits()) as i32;
    let r = x - k * LN2_HI - k * LN2_LO;
    let p = 1.0
        + r * (1.0
            + r * (0.5
                + r * (1.0 / 6.0 + r * (1.0 / 24.0 + r * (1.0 / 120.0 + r * (1.0 / 720.0))))));
    let bits = (ki.wrapping_add(127) as u32) << 23;
    p * f32::from_bits(bits)
}

/// mish(x) and mish'(x).
#[inline(always)]
fn mish_and_grad(x: f32) -> (f32, f32) {
    // Above 20, tanh(softplus(x)) is 1 to f32 precision; clamping keeps n finite.
    let e = fast_exp(x.min(20.0));
    let n = e * (e + 2.0);
    let t = n / (n + 2.0);
    let sig = e / (1.0 + e);
    (x * t, t + x * sig * (1.0 - t * t))
}

#[inline(always)]
fn tanh_fast(x: f32) -> f32 {
    // tanh(x) = 1 - 2 / (e^{2x} + 1); clamped so e^{2x} stays finite.
    let e = fast_exp(2.0 * x.clamp(-15.0, 15.0));
    1.0 - 2.0 / (e + 1.0)
}

#[inline(always)]
fn sigmoid_fast(x: f32) -> f32 {
    1.0 / (1.0 + fast_exp(-x))
}

#[inline(always)]
pub(crate) fn apply_body(act: Activation, v: &mut [f32], deriv: Option<&mut [f32]>) {
    match (act, deriv) {
        (Activation::Identity, None) => {}
        (Activation::Identity, Some(d)) => d.fill(1.0),
        (Activation::Relu, None) => v.iter_mut().for_each(|x| *x = x.max(0.0)),
        (Activation::Relu, Some(d)) => {
            for (x, g) in v.iter_mut().zip(d.iter_mut()) {
                *g = if *x > 0.0 { 1.0 } else { 0.0 };
                *x = x.max(0.0);
            }
        }
        (Activation::Tanh, None) => v.iter_mut().for_each(|x| *x = tanh_fast(*x)),
        (Activation::Tanh, Some(d)) => {
            for (x, g) in v.iter_mut().zip(d.iter_mut()) {
                let y = tanh_fast(*x);
                *x = y;
                *g = 1.0 - y * y;
            }
        }
        (Activation::Sigmoid, None) => v.iter_mut().for_each(|x| *x = sigmoid_fast(*x)),
        (Activation::Sigmoid, Some(d)) => {
            for (x, g) in v.iter_mut().zip(d.iter_mut()) {
                let y = sigmoid_fast(*x);
                *x = y;
                *g = y * (1.0 - y);
            }
        }
        (Activation::Mish, None) => v.iter_mut().for_each(|x| *x = mish_and_grad(*x).0),
        (Activation::Mish, Some(d)) => {
            for (x, g) in v.iter_mut().zip(d.iter_mut()) {
                let (y, dy) = mish_and_grad(*x);
                *x = y;
                *g = dy;
            }
        }
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn apply_avx2(act: Activation, v: &mut [f32], deriv: Option<&mut [f32]>) {
    apply_body(act, v, deriv)
}

/// True when the CPU has AVX2+FMA, so the hot loops take their wide versions (checked once,
/// cached by std).
#[inline]
pub(crate) fn has_avx2() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

impl Activation {
    /// Applies the activation in place; if `deriv` is given, also writes dy/dx there (same length).
    pub fn apply(self, v: &mut [f32], deriv: Option<&mut [f32]>) {
        if let Some(d) = &deriv {
            assert_eq!(d.len(), v.len(), "derivative buffer length");
        }
        #[cfg(target_arch = "x86_64")]
        if has_avx2() {
            // SAFETY: the features were detected at run time.
            unsafe { apply_avx2(self, v, deriv) };
            return;
        }
        apply_body(self, v, deriv)
    }

    /// The activation of one value (reference implementation for tests and scalar paths).
    pub fn scalar(self, x: f32) -> f32 {
        let mut v = [x];
        apply_body(self, &mut v, None);
        v[0]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fast_kernels_match_std() {
        for i in -400..400 {
            let x = i as f32 * 0.05;
            let e = fast_exp(x);
            assert!((e - x.exp()).abs() <= 1e-6 * x.exp(), "exp({x})");
            let sp = (1.0 + (x as f64).exp()).ln();
            let mish = x as f64 * sp.tanh();
            assert!(
                (Activation::Mish.scalar(x) as f64 - mish).abs() < 1e-5,
                "mish({x})"
            );
            assert!(
                (Activation::Tanh.scalar(x) - x.tanh()).abs() < 1e-6,
                "tanh({x})"
            );
            let s = 1.0 / (1.0 + (-x).exp());
            assert!(
                (Activation::Sigmoid.scalar(x) - s).abs() < 1e-6,
                "sigmoid({x})"
            );
        }
        assert_eq!(Activation::Mish.scalar(100.0), 100.0);
        assert!(Activation::Mish.scalar(-100.0).abs() < 1e-6);
    }

    #[test]
    fn derivatives_match_finite_differences() {
        for act in [
            Activation::Tanh,
            Activation::Mish,
            Activation::Sigmoid,
            Activation::Relu,
        ] {
            for i in -30..30 {
                let x = i as f32 * 0.27 + 0.013;
                let mut v = [x];
                let mut d = [0.0];
                act.apply(&mut v, Some(&mut d));
                let h = 1e-3f64;
                let f = |z: f64| match act {
                    Activation::Tanh => z.tanh(),
                    Activation::Mish => z * (1.0 + z.exp()).ln().tanh(),
                    Activation::Sigmoid => 1.0 / (1.0 + (-z).exp()),
                    Activation::Relu => z.max(0.0),
                    Activation::Identity => z,
                };
                let fd = (f(x as f64 + h) - f(x as f64 - h)) / (2.0 * h);
                assert!(
                    (d[0] as f64 - fd).abs() < 1e-4,
                    "{act:?}'({x}) = {} vs {fd}",
                    d[0]
                );
            }
        }
    }
}
