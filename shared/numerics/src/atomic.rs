//! Atomic file replacement: the bytes go to a temporary file beside the
//! target, are synced to disk, and only then renamed over it. A reader sees
//! the old file or the new one, never a partial one, even if the writer
//! crashes or the disk fills up; a failed write leaves the old file as it was.

use std::fs::{self, File, OpenOptions};
use std::io::{self, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

/// Temporary names must not collide between threads of one process either.
static TEMP_COUNTER: AtomicU64 = AtomicU64::new(0);

/// Keeps temporary names within the 255-byte limit of common file systems
/// whatever the target's name.
const TEMP_NAME_STEM_MAX: usize = 128;

/// Writes `bytes` to `path` atomically, creating the parent folders.
pub fn write_atomically(path: &Path, bytes: &[u8]) -> io::Result<()> {
    let dir = match path.parent() {
        Some(dir) if !dir.as_os_str().is_empty() => dir,
        _ => Path::new("."),
    };
    fs::create_dir_all(dir)?;
    let temp = temp_path(dir, path);
    let written = write_synced(&temp, bytes).and_then(|()| fs::rename(&temp, path));
    if let Err(source) = written {
        // The temporary file is ours alone; failing to remove it changes
        // nothing about the error to report.
        let _ = fs::remove_file(&temp);
        return Err(source);
    }
    // The new file is in place. Syncing the folder makes the rename survive
    // a power cut too; some file systems refuse to sync a folder, and the
    // write has happened either way, so that is not an error.
    let _ = File::open(dir).and_then(|d| d.sync_all());
    Ok(())
}

fn temp_path(dir: &Path, target: &Path) -> PathBuf {
    let name = target
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let mut stem_end = name.len().min(TEMP_NAME_STEM_MAX);
    while !name.is_char_boundary(stem_end) {
        stem_end -= 1;
    }
    let count = TEMP_COUNTER.fetch_add(1, Ordering::Relaxed);
    dir.join(format!(
        ".{}.tmp-{}-{count}",
        &name[..stem_end],
        std::process::id()
    ))
}

fn write_synced(temp: &Path, bytes: &[u8]) -> io::Result<()> {
    let mut file = OpenOptions::new().write(true).create_new(true).open(temp)?;
    file.write_all(bytes)?;
    file.sync_all()
}

/// Removes the temporary files that writers killed mid-write left in `dir`
/// (those whose process is gone); returns how many. A missing folder has none.
pub fn remove_stale_temp_files(dir: &Path) -> usize {
    let Ok(entries) = fs::read_dir(dir) else {
        return 0;
    };
    let mut removed = 0;
    for entry in entries.flatten() {
        let name = entry.file_name().to_string_lossy().into_owned();
        let Some(pid) = temp_file_pid(&name) else {
            continue;
        };
        let alive = Path::new("/proc").join(pid.to_string()).exists();
        if !alive && fs::remove_file(entry.path()).is_ok() {
            removed += 1;
        }
    }
    removed
}

/// The writer's process id in a temporary name `.{stem}.tmp-{pid}-{count}`.
fn temp_file_pid(name: &str) -> Option<u32> {
    if !name.starts_with('.') {
        return None;
    }
    let (_, suffix) = name.rsplit_once(".tmp-")?;
    let (pid, count) = suffix.split_once('-')?;
    count.parse::<u64>().ok()?;
    pid.parse().ok()
}
