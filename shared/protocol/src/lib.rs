//! The messages and channels of the Prompt Diffuser runtime (docs/design.md).
//!
//! - [`messages`]: fixed-capacity `#[repr(C)]` payloads, zero-copy over iceoryx2.
//! - [`names`]: the run id and the service name of every channel, derived from it.
//! - [`qos`]: every quality-of-service number, and opening a channel with them.
//! - [`version`]: the layout hashes behind the fingerprint that makes two
//!   different builds refuse to talk ([`PROTOCOL_FINGERPRINT`]).
//! - [`Sender`] and [`Receiver`] ends of a channel, and the receiver's [`WaitStrategy`].
//! - [`cleanup`]: finding and removing a run's files once it has ended.
//! - [`log_line`]: one whole line on the stderr the launcher and its children share.
//!
//! A service's loop reads like iceoryx2's examples:
//!
//! ```no_run
//! use std::time::Duration;
//! use pd_protocol::{ActionBatch, ObservationBatch, Receiver, RunId, Sender, WaitStrategy, create_node};
//!
//! # fn main() -> Result<(), pd_protocol::ProtocolError> {
//! let run = RunId::new("demo")?;
//! let node = create_node(&run, "policy")?;
//! let observations = Receiver::<ObservationBatch>::new(&node, &run, WaitStrategy::HOT_PATH)?;
//! let mut actions = Sender::<ActionBatch>::new(&node, &run)?;
//! while node.wait(Duration::ZERO).is_ok() {
//!     let Some(batch) = observations.receive(Duration::from_millis(100))? else { continue };
//!     let act_dim = 6;
//!     let zeros = vec![0.0; batch.num_envs() * act_dim];
//!     actions.send_with(|a| a.write(batch.step(), act_dim, &zeros))?;
//! }
//! # Ok(())
//! # }
//! ```

mod channel;
pub mod cleanup;
mod error;
mod log;
pub mod messages;
pub mod names;
pub mod qos;
mod suites;
pub mod version;

pub use channel::{
    LatencyLog, Receipt, Received, Receiver, RunNode, Sender, WaitStrategy, create_node,
    reader_ready,
};
pub use error::{ProtocolError, Result};
pub use log::log_line;
pub use messages::PROTOCOL_FINGERPRINT;
pub use messages::{
    ActionBatch, DenoiseFrame, EpisodeResult, GeneratorId, Hop, LatencySample, MAX_ACT_DIM,
    MAX_BODIES, MAX_ENVS, MAX_OBS_DIM, MAX_PROMPT_TOKENS, Message, MessageHeader, ObservationBatch,
    Prompt, PromptRequest, RolloutFrame, TokenView,
};
pub use names::{Channel, RunId};
pub use suites::{SUITE_WIRE_NAMES, suite_wire_id, suite_wire_name};
pub use version::LAYOUT_REVISION;

/// The seed of episode `episode` of environment `env` in a run seeded with
/// `seed`. The env process resets with it and the policy seeds its
/// randomness with it, so an episode rerun after a restart replays exactly
/// what an uninterrupted run plays (SplitMix64 finaliser over the three).
pub fn episode_seed(seed: u64, env: usize, episode: u32) -> u64 {
    let mut z = seed
        ^ (env as u64).wrapping_mul(0x9e37_79b9_7f4a_7c15)
        ^ u64::from(episode).wrapping_mul(0xc2b2_ae3d_27d4_eb4f);
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

/// Nanoseconds on CLOCK_MONOTONIC: one clock for every process of the machine,
/// so a send time stamped in one process is comparable with a receive time
/// read in another (`std::time::Instant` cannot be turned into such a number).
pub fn monotonic_ns() -> u64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: `ts` is a valid, writable timespec; CLOCK_MONOTONIC always exists on Linux.
    let rc = unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
    debug_assert_eq!(rc, 0, "clock_gettime(CLOCK_MONOTONIC) failed");
    ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64
}
