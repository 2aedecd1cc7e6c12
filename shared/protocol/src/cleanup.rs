//! Removing what a run leaves on disk.
//!
//! Every iceoryx2 file of a run is named with the run's prefix
//! ([`RunId::file_prefix`]). Dropping every node, service and port removes
//! them all but one: iceoryx2 0.10 keeps a small persistent segment per prefix
//! (`<prefix><hash>_node.0_10_0.global_mgmt` in /dev/shm, the counter it draws
//! node ids from) and never deletes it, since with the shared default prefix
//! it is meant to outlive every process. With a prefix per run it would pile
//! up, one file per run, so the launcher calls [`remove_run_files`] when a run
//! ends; the same call clears what a crashed run left.
//!
//! A launcher that dies (SIGKILL, a lost terminal) cannot clean up. So each
//! one leaves a claim beside its run's files ([`claim_run`]: its pid and
//! that pid's start time), and every later start sweeps the runs whose
//! claimant is gone ([`sweep_stale_runs`]): the pid is dead, or now belongs
//! to a process started at another time. A live run's files are never
//! touched, whichever launch file it came from.

use std::os::unix::fs::PermissionsExt;
use std::path::{Path, PathBuf};
use std::time::Duration;

use iceoryx2::prelude::Config;

use crate::error::{ProtocolError, Result};
use crate::names::RunId;

/// POSIX shared memory on Linux (`shm_open`), where iceoryx2 puts its segments.
const SHM_DIR: &str = "/dev/shm";

/// Every file or folder of `run_id` that exists now, in /dev/shm and under
/// iceoryx2's root (`/tmp/iceoryx2/` by default).
pub fn run_files(run_id: &RunId) -> Vec<PathBuf> {
    let prefix = run_id.file_prefix();
    let root = Config::default().global.root_path().to_string();
    let mut found = Vec::new();
    for dir in [SHM_DIR, root.as_str()] {
        scan(Path::new(dir), &prefix, &mut found);
    }
    found
}

/// Removes every file of `run_id`. Call it only once no process of the run is
/// alive: it pulls the shared memory from under anyone still using it.
/// Returns what it removed.
pub fn remove_run_files(run_id: &RunId) -> Result<Vec<PathBuf>> {
    let found = run_files(run_id);
    for path in &found {
        let removed = if path.is_dir() {
            std::fs::remove_dir_all(path)
        } else {
            std::fs::remove_file(path)
        };
        match removed {
            Ok(()) => {}
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
            Err(e) => {
                return Err(ProtocolError::Iceoryx {
                    service: run_id.to_string(),
                    operation: "removing the run's files",
                    detail: format!("{}: {e}", path.display()),
                });
            }
        }
    }
    Ok(found)
}

/// iceoryx2 writes a service's static config with these permissions and makes
/// it read-only once it is complete (`iceoryx2-cal`'s file static storage).
const UNFINISHED_CONFIG_MODE: u32 = 0o600;

/// Removes the service configs of `run_id` that their creator never finished
/// and that are older than `older_than`: a process killed in the moment
/// between creating a service's static config and completing it leaves the
/// file behind, and every later `open_or_create` of that service waits
/// iceoryx2's creation timeout and fails with `HangsInCreation`, for as long
/// as the file stays. Returns what it removed.
pub fn remove_unfinished_service_configs(
    run_id: &RunId,
    older_than: Duration,
) -> Result<Vec<PathBuf>> {
    let config = Config::default();
    let dir = Path::new(&config.global.root_path().to_string())
        .join(config.global.service.directory.to_string());
    let prefix = run_id.file_prefix();
    let suffix = config
        .global
        .service
        .static_config_storage_suffix
        .to_string();
    let mut removed = Vec::new();
    let Ok(entries) = std::fs::read_dir(&dir) else {
        return Ok(removed);
    };
    for entry in entries.flatten() {
        let name = entry.file_name().to_string_lossy().into_owned();
        if !name.starts_with(&prefix) || !name.ends_with(&suffix) {
            continue;
        }
        let Ok(metadata) = entry.metadata() else {
            continue;
        };
        let age = metadata.modified().ok().and_then(|t| t.elapsed().ok());
        if metadata.permissions().mode() & 0o777 != UNFINISHED_CONFIG_MODE
            || age.is_none_or(|age| age < older_than)
        {
            continue;
        }
        match std::fs::remove_file(entry.path()) {
            Ok(()) => removed.push(entry.path()),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
            Err(e) => {
                return Err(ProtocolError::Iceoryx {
                    service: run_id.to_string(),
                    operation: "removing a service config its creator left unfinished",
                    detail: format!("{}: {e}", entry.path().display()),
                });
            }
        }
    }
    Ok(removed)
}

/// The claim's name after the run's prefix: `/dev/shm/pd_<run>_launcher`.
const CLAIM_SUFFIX: &str = "launcher";

fn claim_path(run_id: &RunId) -> PathBuf {
    Path::new(SHM_DIR).join(format!("{}{CLAIM_SUFFIX}", run_id.file_prefix()))
}

/// Marks `run_id` as this process's until its files are removed (the claim
/// carries the run's prefix, so [`remove_run_files`] removes it too).
pub fn claim_run(run_id: &RunId) -> Result<()> {
    let me = std::process::id();
    let started = start_time(me).unwrap_or(0);
    let path = claim_path(run_id);
    let temp = path.with_extension("tmp");
    std::fs::write(&temp, format!("{me} {started}\n"))
        .and_then(|()| std::fs::rename(&temp, &path))
        .map_err(|e| ProtocolError::Iceoryx {
            service: run_id.to_string(),
            operation: "claiming the run",
            detail: format!("{}: {e}", path.display()),
        })
}

/// A run whose launcher is gone, and the files that were removed.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SweptRun {
    pub run_id: String,
    /// The claimant's pid, and why it is gone.
    pub pid: u32,
    pub reason: &'static str,
    pub removed: Vec<PathBuf>,
}

/// Removes the files of every claimed run whose launcher is gone; returns
/// what it removed, run by run.
pub fn sweep_stale_runs() -> Result<Vec<SweptRun>> {
    let mut swept = Vec::new();
    let Ok(entries) = std::fs::read_dir(SHM_DIR) else {
        return Ok(swept);
    };
    for entry in entries.flatten() {
        let name = entry.file_name().to_string_lossy().into_owned();
        let Some(run) = name
            .strip_prefix("pd_")
            .and_then(|n| n.strip_suffix(&format!("_{CLAIM_SUFFIX}")))
        else {
            continue;
        };
        let Ok(run_id) = RunId::new(run) else {
            continue;
        };
        // A claim being written, or one that cannot be read: left alone.
        let Ok(text) = std::fs::read_to_string(entry.path()) else {
            continue;
        };
        let mut fields = text.split_whitespace().map(|f| f.parse::<u64>().ok());
        let (Some(Some(pid)), Some(Some(started))) = (fields.next(), fields.next()) else {
            continue;
        };
        let reason = match start_time(pid as u32) {
            None => "its launcher is dead",
            Some(now) if now != started => "its launcher's pid now belongs to another process",
            Some(_) => continue,
        };
        let removed = remove_run_files(&run_id)?;
        swept.push(SweptRun {
            run_id: run_id.to_string(),
            pid: pid as u32,
            reason,
            removed,
        });
    }
    swept.sort_by(|a, b| a.run_id.cmp(&b.run_id));
    Ok(swept)
}

/// When process `pid` started (clock ticks since boot, field 22 of
/// `/proc/<pid>/stat`); `None` if there is no such process.
fn start_time(pid: u32) -> Option<u64> {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    // The command name (field 2) may hold spaces and parentheses: count from the last ')'.
    let after_name = &stat[stat.rfind(')')? + 1..];
    after_name.split_whitespace().nth(19)?.parse().ok()
}

fn scan(dir: &Path, prefix: &str, found: &mut Vec<PathBuf>) {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return;
    };
    for entry in entries.flatten() {
        let path = entry.path();
        if entry.file_name().to_string_lossy().starts_with(prefix) {
            found.push(path);
        } else if entry.file_type().is_ok_and(|t| t.is_dir()) {
            scan(&path, prefix, found);
        }
    }
}
