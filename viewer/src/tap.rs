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
use pd_protocol::{DenoiseFrame, EpisodeResult, LatencySample, Message, Receiver, RolloutFrame, RunId, RunNode, WaitStrategy};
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
            let before = read;
            while let Some(frame) = self.rollout.try_receive()? {
                self.counts.rollout += 1;
                self.counts.lost_in_channel += self.gaps[0].before(frame.header().sequence);
                push(queue, Telemetry::Rollout(Box::new(*frame)), &mut self.counts)?;
                read += 1;
            }
            while let Some(result) = self.episodes.try_receive()? {
                self.counts.episodes += 1;
                self.counts.lost_in_channel += self.gaps[1].before(result.header().sequence);
                push(queue, Telemetry::Episode(*result), &mut self.counts)?;
                read += 1;
            }
            while let Some(frame) = self.denoise.try_receive()? {
                self.counts.denoise += 1;
                self.counts.lost_in_channel += self.gaps[2].before(frame.header().sequence);
                push(queue, Telemetry::Denoise(Box::new(*frame)), &mut self.counts)?;
                read += 1;
            }
            while let Some(sample) = self.latency.try_receive()? {
                self.counts.latency += 1;
                push(queue, Telemetry::Latency(*sample), &mut self.counts)?;
                read += 1;
            }
            if read == before {
                return Ok(read);
            }
        }
    }

    pub fn counts(&self) -> TapCounts {
        self.counts
    }
}

fn push(queue: &QueueSender<Telemetry>, message: Telemetry, counts: &mut TapCounts) -> Result<()> {
    match queue.try_send(message) {
        Ok(()) => Ok(()),
        Err(TrySendError::Full(_)) => {
            counts.lost_at_queue += 1;
            Ok(())
        }
        Err(TrySendError::Disconnected(_)) => Err(ViewerError::RecorderStopped),
    }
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
        assert_eq!(gaps.before(40), 40, "0 to 39 were overwritten before the viewer read");
        assert_eq!(gaps.before(41), 0);
    }
}
