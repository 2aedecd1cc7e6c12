use std::path::PathBuf;

use pd_protocol::ProtocolError;
use pd_sim::SimError;

pub type Result<T, E = ViewerError> = std::result::Result<T, E>;

#[derive(Debug, thiserror::Error)]
pub enum ViewerError {
    #[error(transparent)]
    Protocol(#[from] ProtocolError),
    #[error(transparent)]
    Sim(#[from] SimError),
    #[error("rerun: {0}")]
    Rerun(#[from] rerun::RecordingStreamError),
    #[error("rerun: writing the recording: {0}")]
    Flush(#[from] rerun::sink::SinkFlushError),
    #[error("{path}: {action}: {source}")]
    File {
        path: PathBuf,
        action: &'static str,
        source: std::io::Error,
    },
    #[error(
        "{path}: not a Rerun recording this build can read: {detail} (it reads what rerun 0.36 writes)"
    )]
    Decode { path: PathBuf, detail: String },
    #[error("{path}: nothing is logged on the timeline '{timeline}' (it has: {known})")]
    NoTimeline {
        path: PathBuf,
        timeline: String,
        known: String,
    },
    #[error(
        "the `rerun` command was not found ({detail}); it comes with the viewer that reads what this build writes: `pip install rerun-sdk==0.36.3`, or record to a file with `--save FILE.rrd`"
    )]
    RerunMissing { detail: String },
    #[error(
        "the web viewer (`rerun --serve-web`, pid {pid}) did not accept connections on 127.0.0.1:{port} within {waited_s} s"
    )]
    ServeWebTimeout { pid: u32, port: u16, waited_s: u64 },
    #[error(
        "curves, line {line}: '{text}': {detail} (expected {{\"step\": N, \"values\": {{\"NAME\": VALUE}}}})"
    )]
    CurveLine {
        line: usize,
        text: String,
        detail: String,
    },
    #[error("could not start the recorder thread: {0}")]
    Thread(std::io::Error),
    #[error("the recorder thread stopped before the run ended")]
    RecorderStopped,
    #[error("the recorder thread panicked")]
    RecorderPanicked,
}
