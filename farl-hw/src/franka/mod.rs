//! The Franka Panda over the FCI-style research interface: the wire [`protocol`], the `franka`
//! robot [`adapter`] and the 1 kHz loop benchmark ([`mod@bench`]).

pub mod adapter;
pub mod bench;
pub mod protocol;

pub use adapter::{Franka, FrankaConfig, FrankaMotion, LoopTiming};
