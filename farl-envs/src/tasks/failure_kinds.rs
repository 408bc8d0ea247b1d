//! The failure kinds of the built-in tasks ([`TaskDef::failure_kind`](super::TaskDef::failure_kind)),
//! and [`OFF_TABLE`], which every task has: the env checks it after the task's own rule.

pub use farl_core::FailureKind;

/// The object left the boundary rectangle (bounded-push, bounded-soccer, franka-bounded-soccer).
pub const BOUNDARY: FailureKind = FailureKind::from_static("boundary");
/// The fragile puck touched the wall (fragile-push-wall, franka-fragile-push-wall).
pub const WALL_CONTACT: FailureKind = FailureKind::from_static("wall_contact");
/// Anything touched the vase (obstructed-push).
pub const VASE_CONTACT: FailureKind = FailureKind::from_static("vase_contact");
/// Anything touched the block the person moves (franka-disturbed-push).
pub const BLOCK_CONTACT: FailureKind = FailureKind::from_static("block_contact");
/// The object left the table or dropped below its top, in any task: a person has to fetch it.
pub const OFF_TABLE: FailureKind = FailureKind::OFF_TABLE;
