//! The FCI-style wire protocol, version 5, encoded by hand over fixed offsets,
//! little endian. [`service`] is the TCP request/response channel, [`realtime`] the 1 kHz UDP
//! `RobotState`/`RobotCommand` pair. Decoding never trusts the peer: sizes, enum values, bools and
//! the protocol version are all checked and reported as a typed [`CodecError`].

pub mod realtime;
pub mod service;
pub(crate) mod wire;

pub use realtime::{
    ControllerModeState, MotionGeneratorModeState, RobotCommand, RobotMode, RobotState,
    ERROR_NAMES, NUM_ERRORS, ROBOT_COMMAND_SIZE, ROBOT_STATE_SIZE,
};
pub use service::{
    CollisionBehavior, Command, ConnectStatus, ControllerMode, Header, MotionGeneratorMode,
    MoveDeviation, MoveRequest, MoveStatus, Request, Response, SetterStatus, HEADER_SIZE,
};

/// The protocol version this codec speaks.
pub const PROTOCOL_VERSION: u16 = 5;

impl From<ControllerMode> for ControllerModeState {
    /// The controller the state reports while a Move requested with `mode` runs.
    fn from(mode: ControllerMode) -> Self {
        match mode {
            ControllerMode::JointImpedance => ControllerModeState::JointImpedance,
            ControllerMode::CartesianImpedance => ControllerModeState::CartesianImpedance,
            ControllerMode::ExternalController => ControllerModeState::ExternalController,
        }
    }
}

/// What can be wrong with bytes received from a peer. Every variant names the message or field.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
pub enum CodecError {
    /// A message whose length is not the one its type fixes.
    #[error("{what}: expected {expected} bytes, got {got}")]
    WrongSize {
        /// Which message.
        what: &'static str,
        /// Length the protocol fixes.
        expected: usize,
        /// Length received.
        got: usize,
    },
    /// An enum field holding a value the protocol does not define.
    #[error("{what}: unknown value {value}")]
    UnknownEnum {
        /// Which field.
        what: &'static str,
        /// The raw value.
        value: u32,
    },
    /// A bool byte that is neither 0 nor 1.
    #[error("{field}: invalid bool byte {value}")]
    InvalidBool {
        /// Which field.
        field: &'static str,
        /// The raw byte.
        value: u8,
    },
    /// The peer speaks another protocol version.
    #[error("protocol version mismatch: peer {peer}, ours {ours}")]
    VersionMismatch {
        /// The peer's version.
        peer: u16,
        /// [`PROTOCOL_VERSION`].
        ours: u16,
    },
    /// A response whose command or id is not the one awaited.
    #[error("unexpected message: {0}")]
    Unexpected(&'static str),
}

impl From<CodecError> for farl_core::RobotError {
    fn from(e: CodecError) -> Self {
        match e {
            CodecError::VersionMismatch { peer, ours } => {
                farl_core::RobotError::IncompatibleVersion {
                    server: peer,
                    client: ours,
                }
            }
            other => farl_core::RobotError::Protocol(other.to_string()),
        }
    }
}

/// Declares a wire enum with explicit discriminants, a checked `from_wire` and a `name`.
macro_rules! wire_enum {
    ($(#[$doc:meta])* $name:ident : $repr:ty { $($(#[$vdoc:meta])* $variant:ident = $value:expr),+ $(,)? }) => {
        $(#[$doc])*
        #[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
        #[repr($repr)]
        pub enum $name {
            $($(#[$vdoc])* $variant = $value),+
        }
        impl $name {
            /// Every value, in wire order.
            pub const ALL: &'static [$name] = &[$($name::$variant),+];
            /// Decodes a raw value, refusing values the protocol does not define.
            pub fn from_wire(value: $repr) -> Result<Self, $crate::franka::protocol::CodecError> {
                match value {
                    $($value => Ok($name::$variant),)+
                    other => Err($crate::franka::protocol::CodecError::UnknownEnum {
                        what: stringify!($name),
                        value: other as u32,
                    }),
                }
            }
            /// The raw value.
            pub fn to_wire(self) -> $repr {
                self as $repr
            }
            /// The variant's name, for messages.
            pub fn name(self) -> &'static str {
                match self {
                    $($name::$variant => stringify!($variant)),+
                }
            }
        }
    };
}
pub(crate) use wire_enum;
