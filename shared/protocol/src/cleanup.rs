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

use std::path::{Path, PathBuf};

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
        let removed = if path.is_dir() { std::fs::remove_dir_all(path) } else { std::fs::remove_file(path) };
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

fn scan(dir: &Path, prefix: &str, found: &mut Vec<PathBuf>) {
    let Ok(entries) = std::fs::read_dir(dir) else { return };
    for entry in entries.flatten() {
        let path = entry.path();
        if entry.file_name().to_string_lossy().starts_with(prefix) {
            found.push(path);
        } else if entry.file_type().is_ok_and(|t| t.is_dir()) {
            scan(&path, prefix, found);
        }
    }
}
