//! The suite manifest, `{root}/{suite}/manifest.json`: which dataset files a
//! suite folder holds, so a reader can list them (and their size and mean
//! return) without opening each one.

use std::fs;
use std::io;
use std::path::{Path, PathBuf};

use pd_sim::Suite;
use serde::{Deserialize, Serialize};

use crate::dataset::FORMAT_VERSION;
use crate::layout::{Quality, dataset_file_name, manifest_path};
use crate::{DataError, Dataset};
use pd_numerics::atomic::write_atomically;

/// One dataset file of the suite.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ManifestEntry {
    pub task: usize,
    pub quality: Quality,
    pub episodes: usize,
    pub mean_return: f64,
    /// The file name inside the suite folder, as [`dataset_file_name`] gives it.
    pub file: String,
}

impl ManifestEntry {
    pub fn of(dataset: &Dataset) -> ManifestEntry {
        ManifestEntry {
            task: dataset.task(),
            quality: dataset.quality(),
            episodes: dataset.num_episodes(),
            mean_return: dataset.metadata().returns.mean,
            file: dataset_file_name(dataset.task(), dataset.quality()),
        }
    }
}

/// Every dataset file of one suite, sorted by task, then quality.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SuiteManifest {
    pub format_version: u32,
    pub suite: Suite,
    pub files: Vec<ManifestEntry>,
}

impl SuiteManifest {
    pub fn new(suite: Suite) -> SuiteManifest {
        SuiteManifest {
            format_version: FORMAT_VERSION,
            suite,
            files: Vec::new(),
        }
    }

    /// Adds the dataset's entry, replacing any earlier one of the same task
    /// and quality.
    pub fn record(&mut self, dataset: &Dataset) -> Result<(), DataError> {
        if dataset.suite() != self.suite {
            return Err(DataError::MixedSuites {
                what: "suite manifest",
                expected: self.suite,
                found: dataset.suite(),
            });
        }
        let entry = ManifestEntry::of(dataset);
        self.files
            .retain(|e| (e.task, e.quality) != (entry.task, entry.quality));
        self.files.push(entry);
        self.files.sort_by_key(|e| (e.task, e.quality));
        Ok(())
    }

    pub fn entry(&self, task: usize, quality: Quality) -> Option<&ManifestEntry> {
        self.files
            .iter()
            .find(|e| e.task == task && e.quality == quality)
    }

    /// Writes `{root}/{suite}/manifest.json` atomically; returns its path.
    pub fn write(&self, root: &Path) -> Result<PathBuf, DataError> {
        let path = manifest_path(root, self.suite);
        let mut json = serde_json::to_vec_pretty(self).map_err(|e| DataError::Encode {
            path: path.clone(),
            reason: e.to_string(),
        })?;
        json.push(b'\n');
        write_atomically(&path, &json).map_err(|source| DataError::Write {
            path: path.clone(),
            source,
        })?;
        Ok(path)
    }

    /// Reads and checks `{root}/{suite}/manifest.json`.
    pub fn load(root: &Path, suite: Suite) -> Result<SuiteManifest, DataError> {
        let path = manifest_path(root, suite);
        let bad = |reason: String| DataError::BadManifest {
            path: path.clone(),
            suite,
            reason,
        };
        let text = fs::read_to_string(&path).map_err(|source| match source.kind() {
            io::ErrorKind::NotFound => DataError::MissingManifest {
                path: path.clone(),
                suite,
            },
            _ => DataError::Read {
                path: path.clone(),
                source,
            },
        })?;
        let value: serde_json::Value =
            serde_json::from_str(&text).map_err(|e| bad(e.to_string()))?;
        let version = value
            .get("format_version")
            .ok_or_else(|| bad("there is no field `format_version`".to_string()))?;
        let found = version.as_u64().ok_or_else(|| {
            bad(format!(
                "format_version is {version}, expected an unsigned integer"
            ))
        })?;
        if found != u64::from(FORMAT_VERSION) {
            return Err(DataError::WrongVersion {
                path: path.clone(),
                found,
                supported: FORMAT_VERSION,
                fix: format!("regenerate the suite with `pd collect --suite {suite}`"),
            });
        }
        let manifest: SuiteManifest =
            serde_json::from_value(value).map_err(|e| bad(e.to_string()))?;
        if manifest.suite != suite {
            return Err(bad(format!(
                "suite is {}, expected {suite} (the folder it is in)",
                manifest.suite
            )));
        }
        for (index, entry) in manifest.files.iter().enumerate() {
            if suite.check_task(entry.task).is_err() {
                return Err(bad(format!(
                    "files[{index}].task is {}, expected a task of {suite}: 0 to {}",
                    entry.task,
                    suite.info().num_tasks - 1
                )));
            }
            let file = dataset_file_name(entry.task, entry.quality);
            if entry.file != file {
                return Err(bad(format!(
                    "files[{index}].file is {:?}, expected {file:?} for task {} ({})",
                    entry.file, entry.task, entry.quality
                )));
            }
            if manifest.files[..index]
                .iter()
                .any(|e| (e.task, e.quality) == (entry.task, entry.quality))
            {
                return Err(bad(format!(
                    "files[{index}] lists task {} ({}) a second time",
                    entry.task, entry.quality
                )));
            }
        }
        Ok(manifest)
    }
}
