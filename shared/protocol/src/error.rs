//! The one error type of the protocol crate: every message names the thing
//! that was wrong and what was expected, so a caller can print it as is.

use thiserror::Error;

#[derive(Debug, Error, Clone, PartialEq)]
pub enum ProtocolError {
    #[error("run id {run_id:?}: {reason}")]
    InvalidRunId { run_id: String, reason: String },

    #[error("{what}: {len} exceeds the capacity of {capacity}")]
    Capacity {
        what: &'static str,
        len: usize,
        capacity: usize,
    },

    #[error("{what}: {detail}")]
    Shape { what: &'static str, detail: String },

    #[error("{what}: index {index} is out of range (length {len})")]
    OutOfRange {
        what: &'static str,
        index: usize,
        len: usize,
    },

    #[error("suite '{name}' has no wire id: expected one of {known}")]
    UnknownSuite { name: String, known: String },

    #[error("{what}: unknown value {value}")]
    UnknownValue { what: &'static str, value: u32 },

    #[error(
        "{service}: this process and the one that created {service} were built from different \
         protocol layouts (this build sends {this_build}): rebuild both from the same source"
    )]
    IncompatibleBuild { service: String, this_build: String },

    #[error(
        "{service}: the existing service was created with smaller QoS than this build needs \
         ({detail}); stop every process of this run and start them again from one build"
    )]
    IncompatibleQos { service: String, detail: String },

    #[error("{service}: {operation} failed: {detail}")]
    Iceoryx {
        service: String,
        operation: &'static str,
        detail: String,
    },

    #[error(
        "wait strategy {value:?}: expected spin, block or spin-then-block:<microseconds> (e.g. spin-then-block:50)"
    )]
    InvalidWaitStrategy { value: String },

    #[error("interrupted by a termination signal")]
    Interrupted,
}

impl ProtocolError {
    pub(crate) fn iceoryx(
        service: &str,
        operation: &'static str,
        detail: impl std::fmt::Debug,
    ) -> Self {
        Self::Iceoryx {
            service: service.to_string(),
            operation,
            detail: format!("{detail:?}"),
        }
    }
}

pub type Result<T, E = ProtocolError> = std::result::Result<T, E>;
