//! The `--viewer-*` flags of `pd launch`, `pd profile`, `pd train` and
//! `pd tune`, and the training curves they send to a pd-viewer child.
//!
//! Only pd-viewer links rerun: `pd` hands it pd-viewer's own output flags,
//! and training curves go to it as JSON lines on a pipe.

use std::io::Write;
use std::path::PathBuf;
use std::process::{Child, ChildStdin, Command, Stdio};

use clap::Args;

use crate::error::CliError;

/// Where a viewer records: at most one of these.
#[derive(Args, Debug, Clone, Default)]
#[group(id = "viewer", multiple = false)]
pub struct ViewerOutputArgs {
    /// Record to this .rrd file (open it with `rerun FILE`, from `pip install rerun-sdk==0.36.3`).
    #[arg(long, value_name = "FILE.rrd")]
    viewer_save: Option<PathBuf>,
    /// Watch in a new native viewer (`rerun` on PATH).
    #[arg(long)]
    viewer_spawn: bool,
    /// Stream to a running viewer, e.g. rerun+http://127.0.0.1:9876/proxy.
    #[arg(long, value_name = "URL")]
    viewer_connect: Option<String>,
    /// Watch in the web viewer on http://127.0.0.1:9090 (`rerun` on PATH).
    #[arg(long)]
    viewer_serve_web: bool,
}

impl ViewerOutputArgs {
    /// pd-viewer's output flags for these, or `None` where none was given.
    pub fn flags(&self) -> Option<Vec<String>> {
        match (
            &self.viewer_save,
            self.viewer_spawn,
            &self.viewer_connect,
            self.viewer_serve_web,
        ) {
            (Some(file), ..) => Some(vec!["--save".into(), file.display().to_string()]),
            (_, true, ..) => Some(vec!["--spawn".into()]),
            (_, _, Some(url), _) => Some(vec!["--connect".into(), url.clone()]),
            (.., true) => Some(vec!["--serve-web".into()]),
            _ => None,
        }
    }
}

/// Training curves on their way to a `pd-viewer curves` child. Losing the
/// viewer loses the curves, never the training: a failed write is reported
/// once and the rest are dropped.
pub struct CurveLog {
    child: Option<(Child, ChildStdin)>,
}

impl CurveLog {
    /// A log to `output`'s viewer under the recording name `name`; one that
    /// drops everything where `output` gives no viewer.
    pub fn start(name: &str, output: &ViewerOutputArgs) -> Result<CurveLog, CliError> {
        let Some(flags) = output.flags() else {
            return Ok(CurveLog { child: None });
        };
        let program = pd_launch::service_binary("pd-viewer")?;
        let mut child = Command::new(&program)
            .args(["curves", "--name", name])
            .args(flags)
            .stdin(Stdio::piped())
            .spawn()
            .map_err(|e| CliError::Usage(format!("could not start {}: {e}", program.display())))?;
        let stdin = child.stdin.take().expect("stdin was piped");
        Ok(CurveLog {
            child: Some((child, stdin)),
        })
    }

    /// Sends one point: `values` at training step `step`.
    pub fn log(&mut self, step: usize, values: &[(&str, f64)]) {
        let Some((_, stdin)) = &mut self.child else {
            return;
        };
        let values: serde_json::Map<String, serde_json::Value> = values
            .iter()
            .filter(|(_, v)| v.is_finite())
            .map(|(k, v)| (k.to_string(), (*v).into()))
            .collect();
        let line = serde_json::json!({ "step": step, "values": values });
        if let Err(e) = writeln!(stdin, "{line}") {
            eprintln!("pd: the training curves' viewer stopped ({e}); training goes on without it");
            self.child = None;
        }
    }

    /// Closes the pipe and waits for the viewer to write out the recording.
    pub fn finish(self) -> Result<(), CliError> {
        let Some((mut child, stdin)) = self.child else {
            return Ok(());
        };
        drop(stdin);
        match child.wait() {
            Ok(status) if status.success() => Ok(()),
            Ok(status) => Err(CliError::RunFailed {
                what: format!("pd-viewer curves {status}: the curves' recording is not complete"),
            }),
            Err(e) => Err(CliError::RunFailed {
                what: format!("waiting for pd-viewer curves: {e}"),
            }),
        }
    }
}
