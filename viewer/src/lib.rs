//! `pd-viewer`: a run's telemetry, logged to Rerun (docs/design.md).
//!
//! - [`tap`]: the iceoryx2 side. Subscribes to the run's rollout, episode,
//!   denoise and latency channels and copies every message into a bounded
//!   queue; a message that does not fit is dropped and counted, and so is a
//!   gap in a sender's sequence, so a slow viewer loses frames and never
//!   holds up the hot path (every telemetry channel has safe overflow on).
//! - [`record`]: the Rerun side. Turns each message into entities on the
//!   `step`, `episode`, `denoise_step` and `time` timelines.
//! - [`blueprint`]: the default layout a viewer opens with: Rollouts,
//!   Denoising and Latency, each with data on open, all on the `step` timeline.
//! - [`output`]: where the recording goes: an `.rrd` file, a spawned viewer,
//!   a running viewer, or the web viewer.
//! - [`recording`]: reading an `.rrd` file back (`pd-viewer inspect`, the tests).
//! - [`curves`]: training curves from a pipe (`pd train`, `pd tune`).
//!
//! [`run`] wires the three together the way the `pd-viewer` process runs them.

pub mod blueprint;
pub mod curves;
mod error;
pub mod output;
mod process;
pub mod record;
pub mod recording;
pub mod tap;

pub use error::{Result, ViewerError};
pub use output::Output;
pub use process::{ViewerArgs, run_process};
pub use record::Recorder;
pub use recording::Recording;
pub use tap::{Tap, TapCounts, Telemetry};

use std::time::Duration;

use pd_protocol::{RunId, create_node};
use pd_sim::Suite;

/// Messages the queue between the tap and the recorder holds: a few seconds
/// of rollout frames of a full batch, and every denoise frame of a batch's prompts.
pub const QUEUE_CAPACITY: usize = 1 << 16;

/// How long the tap sleeps when every channel is empty: well inside the
/// slack of the smallest telemetry buffer at the runtime's step rates.
pub const IDLE_POLL: Duration = Duration::from_millis(1);

/// What one viewer process records.
#[derive(Debug, Clone)]
pub struct ViewerConfig {
    pub run: RunId,
    pub suite: Suite,
    /// The task of each environment of the batch.
    pub tasks: Vec<usize>,
    /// The prompt service publishes denoise frames (else the Denoising tab says it has none).
    pub denoising: bool,
    /// The run has latency samples on (else the Latency tab says how to get them).
    pub latency: bool,
    pub output: Output,
}

impl ViewerConfig {
    /// What the default layout needs to know of the run.
    pub fn layout(&self) -> blueprint::RunLayout {
        blueprint::RunLayout {
            suite: self.suite,
            tasks: self.tasks.clone(),
            denoising: self.denoising,
            latency: self.latency,
        }
    }
}

/// What a viewer saw and recorded.
#[derive(Debug, Clone, Default, PartialEq, Eq, serde::Serialize)]
pub struct ViewerReport {
    pub counts: TapCounts,
    /// Where the recording went, as the user would open it.
    pub destination: String,
}

/// Records the run until SIGINT or SIGTERM: the tap on this thread, the
/// recorder on another. On the signal, what is already on the channels is
/// still read and recorded, then the recording is closed (an `.rrd` file
/// appears under its name only then).
///
/// The calling thread, and every thread it starts (the recorder's, rerun's),
/// runs under SCHED_IDLE: only on a core nothing else wants, so on a
/// machine as small as the run's processes (two spinning on two cores) the
/// viewer falls behind and drops frames instead of taking time from them.
pub fn run(config: &ViewerConfig) -> Result<ViewerReport> {
    run_when_idle();
    let node = create_node(&config.run, "viewer")?;
    let mut tap = Tap::new(&node, &config.run)?;
    let opened = config.output.open(
        config.run.as_str(),
        Some(&blueprint::default_blueprint(&config.layout())),
    )?;
    let destination = opened.destination();
    let mut recorder = Recorder::new(
        opened.stream().clone(),
        config.suite,
        &config.tasks,
        config.denoising,
        config.latency,
    )?;
    let (queue, received) = crossbeam::channel::bounded::<Telemetry>(QUEUE_CAPACITY);
    let recording = std::thread::Builder::new()
        .name("pd-viewer-record".into())
        .spawn(move || -> Result<()> {
            for message in received {
                recorder.record(&message)?;
            }
            recorder.finish()
        })
        .map_err(ViewerError::Thread)?;
    let tapped = loop {
        let interrupted = node.wait(Duration::ZERO).is_err();
        match tap.drain(&queue) {
            Ok(0) if !interrupted => std::thread::sleep(IDLE_POLL),
            Ok(_) if !interrupted => {}
            Ok(_) => break Ok(()),
            Err(e) => break Err(e),
        }
    };
    drop(queue);
    let recorded = recording
        .join()
        .map_err(|_| ViewerError::RecorderPanicked)?;
    // A recorder that failed stops the tap too: its error is the one to tell.
    recorded?;
    tapped?;
    opened.close()?;
    Ok(ViewerReport {
        counts: tap.counts(),
        destination,
    })
}

/// Moves the calling thread to SCHED_IDLE (threads it starts inherit it).
/// Unprivileged processes may always lower their own policy; where the
/// kernel refuses anyway, the viewer runs at its normal priority and says so.
fn run_when_idle() {
    let param = libc::sched_param { sched_priority: 0 };
    // SAFETY: sched_setscheduler(2) on this thread (0) with a valid sched_param.
    if unsafe { libc::sched_setscheduler(0, libc::SCHED_IDLE, &param) } != 0 {
        pd_protocol::log_line(&format!(
            "pd-viewer: could not lower its priority to SCHED_IDLE ({}); it competes with the run for CPU",
            std::io::Error::last_os_error()
        ));
    }
}
