//! Service names: every one derived from a run id, so two runs on one machine
//! never cross, and every file iceoryx2 makes for a run carries the run id in
//! its name (see [`RunId::file_prefix`]), so a run's leftovers can be found.

use iceoryx2::prelude::{FileName, SemanticString, ServiceName};

use crate::error::{ProtocolError, Result};

/// Longest run id: it goes into every service name (iceoryx2 allows 255
/// bytes) and into the file-name prefix of every iceoryx2 file of the run,
/// where the rest of the name is a hash, so keep it short.
pub const MAX_RUN_ID_LEN: usize = 32;

/// A run's identity: 1 to [`MAX_RUN_ID_LEN`] of `a-z`, `0-9`, `-`, `_`,
/// starting with a letter or digit (it is a path segment and part of a file name).
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct RunId(String);

impl RunId {
    pub fn new(run_id: &str) -> Result<Self> {
        let invalid = |reason: String| {
            Err(ProtocolError::InvalidRunId {
                run_id: run_id.to_string(),
                reason,
            })
        };
        if run_id.is_empty() {
            return invalid("is empty; use 1 to 32 of a-z, 0-9, '-', '_'".into());
        }
        if run_id.len() > MAX_RUN_ID_LEN {
            return invalid(format!(
                "has {} characters, at most {MAX_RUN_ID_LEN} are allowed",
                run_id.len()
            ));
        }
        if let Some(c) = run_id
            .chars()
            .find(|c| !matches!(c, 'a'..='z' | '0'..='9' | '-' | '_'))
        {
            return invalid(format!(
                "contains {c:?}; only a-z, 0-9, '-' and '_' are allowed"
            ));
        }
        if !run_id.starts_with(|c: char| c.is_ascii_alphanumeric()) {
            return invalid("must start with a letter or a digit".into());
        }
        Ok(Self(run_id.to_string()))
    }

    pub fn as_str(&self) -> &str {
        &self.0
    }

    /// The prefix of every file iceoryx2 makes for this run, in /dev/shm and
    /// /tmp/iceoryx2 (`Config::global.prefix`; iceoryx2's own is `iox2_`).
    pub fn file_prefix(&self) -> String {
        format!("pd_{}_", self.0)
    }

    pub(crate) fn file_prefix_name(&self) -> Result<FileName> {
        FileName::new(self.file_prefix().as_bytes())
            .map_err(|e| ProtocolError::iceoryx(&self.0, "making the file prefix", e))
    }
}

impl std::fmt::Display for RunId {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.0)
    }
}

/// The publish-subscribe channels of the runtime (docs/design.md).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Channel {
    Observations,
    Actions,
    PromptRequests,
    Prompts,
    Rollout,
    Episodes,
    Denoise,
    Latency,
}

impl Channel {
    pub const ALL: [Channel; 8] = [
        Self::Observations,
        Self::Actions,
        Self::PromptRequests,
        Self::Prompts,
        Self::Rollout,
        Self::Episodes,
        Self::Denoise,
        Self::Latency,
    ];

    /// The part of the service name after `pd/<run_id>/`.
    pub const fn path(self) -> &'static str {
        match self {
            Self::Observations => "observations",
            Self::Actions => "actions",
            Self::PromptRequests => "prompt-requests",
            Self::Prompts => "prompts",
            Self::Rollout => "telemetry/rollout",
            Self::Episodes => "telemetry/episodes",
            Self::Denoise => "telemetry/denoise",
            Self::Latency => "telemetry/latency",
        }
    }

    /// Whether the channel is telemetry (may have no reader; must never hold up the hot path).
    pub const fn is_telemetry(self) -> bool {
        matches!(
            self,
            Self::Rollout | Self::Episodes | Self::Denoise | Self::Latency
        )
    }

    /// `pd/<run_id>/<path>`: the publish-subscribe service.
    pub fn service_name(self, run_id: &RunId) -> String {
        format!("pd/{run_id}/{}", self.path())
    }

    /// `pd/<run_id>/<path>/wake`: the event service its publishers notify after each send.
    pub fn wake_event_name(self, run_id: &RunId) -> String {
        format!("{}/wake", self.service_name(run_id))
    }
}

pub(crate) fn iceoryx_service_name(name: &str) -> Result<ServiceName> {
    ServiceName::new(name).map_err(|e| ProtocolError::iceoryx(name, "making the service name", e))
}
