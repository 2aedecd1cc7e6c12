//! Where a recording goes.

use std::net::{Ipv4Addr, SocketAddr, TcpStream};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use rerun::{RecordingStream, RecordingStreamBuilder};

use crate::blueprint::Layout;
use crate::{Result, ViewerError};

/// The application id the recordings carry (the viewer groups by it).
pub const APPLICATION_ID: &str = "prompt-diffuser";

/// How long `--serve-web` waits for `rerun --serve-web` to listen.
pub const SERVE_WEB_START: Duration = Duration::from_secs(30);

/// How long closing a recording may take to write out what is buffered.
pub const FLUSH_TIMEOUT: Duration = Duration::from_secs(60);

/// The four places a recording can go.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Output {
    /// An `.rrd` file, written under a temporary name and renamed when the
    /// recording is closed, so a file under the name is always whole.
    Save(PathBuf),
    /// A new native viewer (the `rerun` command on PATH).
    Spawn,
    /// A viewer or server already running at this gRPC URL, e.g.
    /// `rerun+http://127.0.0.1:9876/proxy`.
    Connect(String),
    /// The web viewer: starts `rerun --serve-web` on loopback (gRPC on
    /// `grpc_port`, the page on `web_port`), streams into it, and leaves it
    /// serving after the run so the page stays up.
    ServeWeb { grpc_port: u16, web_port: u16 },
}

impl Output {
    /// The `.rrd` file a `Save` output writes, beside it while it is being written.
    pub fn partial_path(file: &Path) -> PathBuf {
        let mut name = file.file_name().unwrap_or_default().to_os_string();
        name.push(".partial");
        file.with_file_name(name)
    }

    /// Opens a recording named `name` on this output, laid out by `layout`
    /// (the viewer's own heuristics where none).
    pub fn open(&self, name: &str, layout: Option<&Layout>) -> Result<Opened> {
        let builder = RecordingStreamBuilder::new(APPLICATION_ID).recording_name(name);
        let (stream, file, web) = match self {
            Output::Save(file) => {
                if let Some(parent) = file.parent().filter(|p| !p.as_os_str().is_empty()) {
                    std::fs::create_dir_all(parent).map_err(|source| ViewerError::File {
                        path: parent.to_path_buf(),
                        action: "creating the folder",
                        source,
                    })?;
                }
                let partial = Self::partial_path(file);
                (builder.save(&partial)?, Some((partial, file.clone())), None)
            }
            Output::Spawn => {
                find_rerun()?;
                (builder.spawn()?, None, None)
            }
            Output::Connect(url) => (builder.connect_grpc_opts(url.clone())?, None, None),
            Output::ServeWeb {
                grpc_port,
                web_port,
            } => {
                let pid = serve_web(*grpc_port, *web_port)?;
                let stream = builder
                    .connect_grpc_opts(format!("rerun+http://127.0.0.1:{grpc_port}/proxy"))?;
                (stream, None, Some((pid, *web_port, *grpc_port)))
            }
        };
        if let Some(layout) = layout {
            layout.send(&stream, APPLICATION_ID)?;
        }
        Ok(Opened {
            stream: Some(stream),
            file,
            web,
        })
    }
}

/// An open recording stream and what closing it must do. One dropped
/// without [`Opened::close`] (on an error) removes its unfinished file.
pub struct Opened {
    /// `Some` until closed.
    stream: Option<RecordingStream>,
    /// Save: (the file being written, the name it gets when whole).
    file: Option<(PathBuf, PathBuf)>,
    /// ServeWeb: (the server's pid, which is its process group's id, the page's port, its gRPC port).
    web: Option<(u32, u16, u16)>,
}

impl Opened {
    pub fn stream(&self) -> &RecordingStream {
        self.stream
            .as_ref()
            .expect("an open recording has its stream")
    }

    /// Where the recording goes, as a user opens it.
    pub fn destination(&self) -> String {
        match (&self.file, &self.web) {
            (Some((_, file)), _) => format!(
                "{} (open it with `rerun {}`)",
                file.display(),
                file.display()
            ),
            (_, Some((pid, web_port, grpc_port))) => format!(
                "http://127.0.0.1:{web_port}/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A{grpc_port}%2Fproxy (the web viewer keeps serving after the run: `kill -- -{pid}` stops it and its process group)"
            ),
            _ => "the Rerun viewer".to_string(),
        }
    }

    /// Writes out everything buffered and, for a file, gives it its name.
    /// Every other handle on the stream must be gone: the file is complete
    /// once the last one is dropped.
    pub fn close(mut self) -> Result<()> {
        if let Some(stream) = self.stream.take() {
            stream.flush_with_timeout(FLUSH_TIMEOUT)?;
        }
        if let Some((partial, file)) = self.file.take() {
            std::fs::rename(&partial, &file).map_err(|source| ViewerError::File {
                path: file,
                action: "naming the finished recording",
                source,
            })?;
        }
        Ok(())
    }
}

impl Drop for Opened {
    fn drop(&mut self) {
        drop(self.stream.take());
        if let Some((partial, _)) = self.file.take() {
            let _ = std::fs::remove_file(partial);
        }
    }
}

/// The `rerun` command on PATH, or why there is none.
fn find_rerun() -> Result<()> {
    match Command::new("rerun")
        .arg("--version")
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
    {
        Ok(status) if status.success() => Ok(()),
        Ok(status) => Err(ViewerError::RerunMissing {
            detail: format!("`rerun --version` {status}"),
        }),
        Err(e) => Err(ViewerError::RerunMissing {
            detail: e.to_string(),
        }),
    }
}

/// Starts `rerun --serve-web` on loopback in its own session (so it outlives
/// this process and the launcher's signals) and waits until it listens.
fn serve_web(grpc_port: u16, web_port: u16) -> Result<u32> {
    use std::os::unix::process::CommandExt;
    find_rerun()?;
    let mut command = Command::new("rerun");
    command
        .args([
            "--serve-web",
            "--bind",
            "127.0.0.1",
            "--port",
            &grpc_port.to_string(),
            "--web-viewer-port",
            &web_port.to_string(),
        ])
        // Detached from this process's output too: it outlives the run, and a
        // pipe it held open would keep a reader of the run's output waiting.
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::null());
    // SAFETY: setsid(2) is async-signal-safe; nothing else runs between fork
    // and exec. Failing (already a session leader) is harmless.
    unsafe {
        command.pre_exec(|| {
            libc::setsid();
            Ok(())
        });
    }
    let child = command.spawn().map_err(|e| ViewerError::RerunMissing {
        detail: e.to_string(),
    })?;
    let address = SocketAddr::from((Ipv4Addr::LOCALHOST, grpc_port));
    let started = Instant::now();
    while TcpStream::connect_timeout(&address, Duration::from_millis(200)).is_err() {
        if started.elapsed() > SERVE_WEB_START {
            return Err(ViewerError::ServeWebTimeout {
                pid: child.id(),
                port: grpc_port,
                waited_s: SERVE_WEB_START.as_secs(),
            });
        }
        std::thread::sleep(Duration::from_millis(200));
    }
    Ok(child.id())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_file_is_written_beside_its_name() {
        assert_eq!(
            Output::partial_path(Path::new("out/demo.rrd")),
            PathBuf::from("out/demo.rrd.partial")
        );
    }
}
