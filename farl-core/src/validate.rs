//! Checks of configuration values where they enter: every config type of farl validates its
//! values on load with these, so a bad value is an error that names the key and the allowed
//! range before any work starts, never a panic, an abort or a run that is silently wrong.
//!
//! ```
//! use farl_core::validate::Checker;
//! # fn main() -> farl_core::Result<()> {
//! let check = Checker::new("learner `ppo`");
//! check.count("epochs", 10, 1, 1000)?;
//! check.positive("lr_actor", 2e-5)?;
//! check.in_range("gamma", 0.99, 0.0, 1.0)?;
//! assert!(check.count("minibatch", 0, 1, 1 << 20).is_err());
//! # Ok(())
//! # }
//! ```

use crate::error::{Error, Result};

/// The longest observation or action a dataset, manifest or network may declare.
pub const MAX_DIM: usize = 1 << 16;
/// The largest layer width a config accepts.
pub const MAX_WIDTH: usize = 16_384;
/// The most layers a config accepts.
pub const MAX_LAYERS: usize = 64;
/// The longest horizon (H-step rollouts, plans) a config accepts.
pub const MAX_HORIZON: usize = 1_000;
/// The largest step, batch or episode count a config accepts.
pub const MAX_COUNT: usize = 1 << 32;

/// Validates the values of one config section, naming it (`context`) and the key in errors.
#[derive(Clone, Debug)]
pub struct Checker {
    context: String,
}

impl Checker {
    /// Checks for the section `context` (e.g. "learner `ppo`", "pretrain config").
    pub fn new(context: impl Into<String>) -> Self {
        Self {
            context: context.into(),
        }
    }

    /// The error for `key`: `message` says what it must be and what it was.
    pub fn error(&self, key: &str, message: impl std::fmt::Display) -> Error {
        Error::Config {
            context: self.context.clone(),
            message: format!("`{key}` {message}"),
        }
    }

    /// `value` is a finite number.
    pub fn finite(&self, key: &str, value: impl Into<f64>) -> Result<()> {
        let v = value.into();
        if v.is_finite() {
            Ok(())
        } else {
            Err(self.error(key, format_args!("must be a finite number, got {v}")))
        }
    }

    /// `value` is finite and in `[lo, hi]`.
    pub fn in_range(&self, key: &str, value: impl Into<f64>, lo: f64, hi: f64) -> Result<()> {
        let v = value.into();
        if v.is_finite() && (lo..=hi).contains(&v) {
            Ok(())
        } else {
            Err(self.error(key, format_args!("must be in [{lo}, {hi}], got {v}")))
        }
    }

    /// `value` is finite and in `(lo, hi]`.
    pub fn in_half_open(&self, key: &str, value: impl Into<f64>, lo: f64, hi: f64) -> Result<()> {
        let v = value.into();
        if v.is_finite() && v > lo && v <= hi {
            Ok(())
        } else {
            Err(self.error(key, format_args!("must be in ({lo}, {hi}], got {v}")))
        }
    }

    /// `value` is finite and > 0.
    pub fn positive(&self, key: &str, value: impl Into<f64>) -> Result<()> {
        let v = value.into();
        if v.is_finite() && v > 0.0 {
            Ok(())
        } else {
            Err(self.error(key, format_args!("must be a finite number > 0, got {v}")))
        }
    }

    /// `value` is finite and ≥ 0.
    pub fn non_negative(&self, key: &str, value: impl Into<f64>) -> Result<()> {
        let v = value.into();
        if v.is_finite() && v >= 0.0 {
            Ok(())
        } else {
            Err(self.error(key, format_args!("must be a finite number ≥ 0, got {v}")))
        }
    }

    /// `value` is a whole number in `[min, max]`.
    pub fn count(&self, key: &str, value: usize, min: usize, max: usize) -> Result<()> {
        if (min..=max).contains(&value) {
            Ok(())
        } else {
            Err(self.error(key, format_args!("must be in {min}..={max}, got {value}")))
        }
    }

    /// `widths` are the hidden layers of a network: at most [`MAX_LAYERS`], each in
    /// 1..=[`MAX_WIDTH`].
    pub fn widths(&self, key: &str, widths: &[usize]) -> Result<()> {
        if widths.len() > MAX_LAYERS {
            return Err(self.error(
                key,
                format_args!("has {} layers, at most {MAX_LAYERS}", widths.len()),
            ));
        }
        match widths.iter().position(|&w| !(1..=MAX_WIDTH).contains(&w)) {
            Some(i) => Err(self.error(
                key,
                format_args!("layer {i} must be 1..={MAX_WIDTH} wide, got {}", widths[i]),
            )),
            None => Ok(()),
        }
    }

    /// `value`, when set, passes `check`.
    pub fn optional<T: Copy>(
        &self,
        value: Option<T>,
        check: impl FnOnce(T) -> Result<()>,
    ) -> Result<()> {
        value.map_or(Ok(()), check)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn each_check_names_the_section_the_key_and_the_range() {
        let c = Checker::new("learner `ppo`");
        let msg = |r: Result<()>| r.unwrap_err().to_string();
        let e = msg(c.count("epochs", 0, 1, 100));
        assert!(
            e.contains("learner `ppo`") && e.contains("`epochs` must be in 1..=100, got 0"),
            "{e}"
        );
        assert!(msg(c.positive("lr", -1e-3)).contains("> 0, got -0.001"));
        assert!(msg(c.positive("lr", f32::NAN)).contains("got NaN"));
        assert!(msg(c.non_negative("ent", f64::INFINITY)).contains("got inf"));
        assert!(msg(c.in_range("gamma", 1.5, 0.0, 1.0)).contains("[0, 1], got 1.5"));
        assert!(msg(c.in_half_open("rho", 0.0, 0.0, 1.0)).contains("(0, 1], got 0"));
        assert!(msg(c.finite("x", f32::NEG_INFINITY)).contains("finite"));
        assert!(msg(c.widths("hidden", &[64, 0])).contains("layer 1 must be 1..=16384 wide, got 0"));
        assert!(msg(c.widths("hidden", &[1; 65])).contains("65 layers"));
        c.widths("hidden", &[]).unwrap();
        c.in_range("gamma", 1.0, 0.0, 1.0).unwrap();
        c.in_half_open("rho", 1.0, 0.0, 1.0).unwrap();
        c.optional(None::<f32>, |v| c.positive("kl", v)).unwrap();
        assert!(c.optional(Some(-1.0f32), |v| c.positive("kl", v)).is_err());
    }
}
