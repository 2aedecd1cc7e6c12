//! Where datasets live and what they are called: one folder per suite under a
//! data root, one file per (task, quality) in it, and the suite's manifest.
//!
//! ```text
//! {root}/cheetah-vel/task003-expert.safetensors
//! {root}/cheetah-vel/manifest.json
//! ```
//!
//! The same names give the command that regenerates a file, which every
//! error about a bad file ends with.

use std::fmt;
use std::path::{Path, PathBuf};

pub use pd_experts::Quality;
use pd_sim::Suite;

/// Which dataset a file holds: everything its name and metadata identify.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct DatasetKey {
    pub suite: Suite,
    pub task: usize,
    pub quality: Quality,
}

impl DatasetKey {
    pub fn new(suite: Suite, task: usize, quality: Quality) -> DatasetKey {
        DatasetKey {
            suite,
            task,
            quality,
        }
    }

    /// The command that writes this dataset again.
    pub fn collect_command(&self) -> String {
        format!(
            "pd collect --suite {} --tasks {} --quality {}",
            self.suite, self.task, self.quality
        )
    }

    /// Reads the key back from a path laid out as [`dataset_path`] lays it
    /// out; `None` for any other path.
    pub(crate) fn from_path(path: &Path) -> Option<DatasetKey> {
        let suite: Suite = path.parent()?.file_name()?.to_str()?.parse().ok()?;
        let stem = path.file_name()?.to_str()?.strip_suffix(".safetensors")?;
        let (task, quality) = stem.strip_prefix("task")?.split_once('-')?;
        Some(DatasetKey {
            suite,
            task: task.parse().ok()?,
            quality: quality.parse().ok()?,
        })
    }
}

impl fmt::Display for DatasetKey {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{} task {} ({})", self.suite, self.task, self.quality)
    }
}

/// The advice every error about a bad dataset file ends with.
pub(crate) fn regenerate_advice(key: Option<DatasetKey>) -> String {
    match key {
        Some(key) => format!("regenerate it with `{}`", key.collect_command()),
        None => "regenerate it with `pd collect --suite SUITE --tasks TASK --quality QUALITY` for the suite, task and quality it should hold".to_string(),
    }
}

/// `{root}/{suite}`: the folder of one suite's datasets.
pub fn suite_dir(root: &Path, suite: Suite) -> PathBuf {
    root.join(suite.name())
}

/// `task{III}-{quality}.safetensors`, the task index zero-padded to three digits.
pub fn dataset_file_name(task: usize, quality: Quality) -> String {
    format!("task{task:03}-{quality}.safetensors")
}

/// `{root}/{suite}/task{III}-{quality}.safetensors`.
pub fn dataset_path(root: &Path, key: DatasetKey) -> PathBuf {
    suite_dir(root, key.suite).join(dataset_file_name(key.task, key.quality))
}

/// `{root}/{suite}/manifest.json`.
pub fn manifest_path(root: &Path, suite: Suite) -> PathBuf {
    suite_dir(root, suite).join("manifest.json")
}
