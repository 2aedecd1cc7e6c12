//! The viewer's end of the run's telemetry channels.
//!
//! Reading is a copy out of shared memory and a push onto a bounded queue,
//! nothing more, so the tap keeps up with the channels while the recorder
//! (the slow part) works on another thread. Where it still falls behind,
//! frames are lost in one of two places, and both are counted: in the
//! channel (iceoryx2's safe overflow drops the oldest, which shows as a gap
//! in the sender's sequence numbers) or at the queue (full: the newest is
//! dropped).

use crossbeam::channel::{Sender as QueueSender, TrySendError};
use pd_protocol::{
    DenoiseFrame, EpisodeResult, LatencySample, Message, Receiver, RolloutFrame, RunId, RunNode,
    WaitStrategy,
};
use serde::Serialize;

use crate::{Result, ViewerError};

/// One telemetry message, copied out of shared memory.
#[derive(Debug, Clone)]
pub enum Telemetry {
    Rollout(Box<RolloutFrame>),
    Episode(EpisodeResult),
    Denoise(Box<DenoiseFrame>),
    Latency(LatencySample),
}

/// Messages per channel: received, and lost on the way.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct TapCounts {
    pub rollout: u64,
    pub episodes: u64,
    pub denoise: u64,
    pub latency: u64,
    /// Gaps in the rollout, episode and denoise senders' sequences, counted
    /// from 0: lost in the channel. (The latency channel has several
    /// senders; its losses show only at the queue.) Frames a sender sent
    /// after the last one the viewer read are not counted.
    pub lost_in_channel: u64,
    /// Dropped because the recorder's queue was full.
    pub lost_at_queue: u64,
}

impl TapCounts {
    pub fn lost(&self) -> u64 {
        self.lost_in_channel + self.lost_at_queue
    }
}

/// The next sequence number a single-sender channel should bring. It starts
/// at 0: `pd launch` starts the viewer before any sender, so a viewer that
/// first sees message 40 has lost 0 to 39 (and one started by hand after the
/// run began counts what it never saw).
#[derive(Debug, Default)]
struct Gaps(u64);

impl Gaps {
    /// Messages lost before one numbered `sequence`. A number lower than
    /// expected is a restarted sender counting from 0 again: nothing lost.
    fn before(&mut self, sequence: u64) -> u64 {
        let lost = sequence.saturating_sub(self.0);
        self.0 = sequence + 1;
        lost
    }
}

/// The viewer's subscribers on one run's telemetry.
pub struct Tap {
    rollout: Receiver<RolloutFrame>,
    episodes: Receiver<EpisodeResult>,
    denoise: Receiver<DenoiseFrame>,
    latency: Receiver<LatencySample>,
    gaps: [Gaps; 3],
    counts: TapCounts,
}

impl Tap {
    /// Subscribes to the four telemetry channels of `run` (the denoise
    /// channel last: the launcher takes its reader there as the sign that
    /// the viewer is listening).
    pub fn new(node: &RunNode, run: &RunId) -> Result<Tap> {
        Ok(Tap {
            rollout: Receiver::new(node, run, WaitStrategy::Block)?,
            episodes: Receiver::new(node, run, WaitStrategy::Block)?,
            latency: Receiver::new(node, run, WaitStrategy::Block)?,
            denoise: Receiver::new(node, run, WaitStrategy::Block)?,
            gaps: Default::default(),
            counts: TapCounts::default(),
        })
    }

    /// Moves every message waiting on the channels onto `queue`; returns how
    /// many were read. Fails only when a channel does, or when the recorder
    /// on the other end of `queue` has stopped.
    pub fn drain(&mut self, queue: &QueueSender<Telemetry>) -> Result<usize> {
        let mut read = 0;
        loop {
            let c = &mut self.counts;
            let [rollout, episodes, denoise] = &mut self.gaps;
            let before = read;
            read += take(
                &self.rollout,
                Some(rollout),
                &mut c.rollout,
                |m| Telemetry::Rollout(Box::new(m)),
                queue,
                &mut c.lost_in_channel,
                &mut c.lost_at_queue,
            )?;
            read += take(
                &self.episodes,
                Some(episodes),
                &mut c.episodes,
                Telemetry::Episode,
                queue,
                &mut c.lost_in_channel,
                &mut c.lost_at_queue,
            )?;
            read += take(
                &self.denoise,
                Some(denoise),
                &mut c.denoise,
                |m| Telemetry::Denoise(Box::new(m)),
                queue,
                &mut c.lost_in_channel,
                &mut c.lost_at_queue,
            )?;
            read += take(
                &self.latency,
                None,
                &mut c.latency,
                Telemetry::Latency,
                queue,
                &mut c.lost_in_channel,
                &mut c.lost_at_queue,
            )?;
            if read == before {
                return Ok(read);
            }
        }
    }

    pub fn counts(&self) -> TapCounts {
        self.counts
    }
}

/// Moves every message waiting on `receiver` onto `queue`, counting it in
/// `received`, the gaps before it (where the channel has one sender) in
/// `lost_in_channel` and a full queue in `lost_at_queue`; returns how many.
fn take<T: Message>(
    receiver: &Receiver<T>,
    mut gaps: Option<&mut Gaps>,
    received: &mut u64,
    wrap: impl Fn(T) -> Telemetry,
    queue: &QueueSender<Telemetry>,
    lost_in_channel: &mut u64,
    lost_at_queue: &mut u64,
) -> Result<usize> {
    let mut read = 0;
    while let Some(message) = receiver.try_receive()? {
        *received += 1;
        if let Some(gaps) = gaps.as_deref_mut() {
            *lost_in_channel += gaps.before(message.header().sequence);
        }
        match queue.try_send(wrap(*message)) {
            Ok(()) => {}
            Err(TrySendError::Full(_)) => *lost_at_queue += 1,
            Err(TrySendError::Disconnected(_)) => return Err(ViewerError::RecorderStopped),
        }
        read += 1;
    }
    Ok(read)
}

#[cfg(test)]
mod tests {
    use super::Gaps;

    #[test]
    fn gaps_count_skipped_numbers_and_a_restart_is_no_loss() {
        let mut gaps = Gaps::default();
        assert_eq!(gaps.before(0), 0);
        assert_eq!(gaps.before(1), 0);
        assert_eq!(gaps.before(5), 3, "2, 3 and 4 were lost");
        assert_eq!(gaps.before(0), 0, "a restarted sender counts from 0 again");
        assert_eq!(gaps.before(2), 1);
    }

    #[test]
    fn the_messages_before_the_first_one_seen_are_lost() {
        let mut gaps = Gaps::default();
        assert_eq!(
            gaps.before(40),
            40,
            "0 to 39 were overwritten before the viewer read"
        );
        assert_eq!(gaps.before(41), 0);
    }
}
