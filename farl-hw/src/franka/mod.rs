//! The Franka Panda over the FCI-style research interface: the wire [`protocol`] and the
//! `franka` robot [`adapter`].

pub mod adapter;
pub mod protocol;

pub use adapter::{Franka, FrankaConfig, FrankaMotion, LoopTiming};
