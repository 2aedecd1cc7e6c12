//! Writing and loading the dataset file, whose layout the crate docs give
//! (six tensors, and [`DatasetMetadata`] as JSON under the safetensors
//! `__metadata__` key `"pd"`). Writing is atomic ([`crate::atomic`]); loading
//! checks everything before it returns anything, so a [`Dataset`] in memory is
//! always whole and consistent.

use std::collections::HashMap;
use std::fs;
use std::io;
use std::path::{Path, PathBuf};

use pd_sim::SuiteInfo;
use safetensors::Dtype;
use safetensors::tensor::{Metadata, TensorInfo};

use crate::DataError;
use crate::dataset::{
    Dataset, DatasetMetadata, FORMAT_VERSION, ReturnsSummary, first_non_finite, task_params_json,
};
use crate::layout::{DatasetKey, regenerate_advice};
use pd_numerics::safetensors_file::{RawTensor, SafetensorsWriteError, write_safetensors};

/// The `__metadata__` key that holds the dataset's JSON.
const METADATA_KEY: &str = "pd";

/// Every tensor of a dataset file with its dtype (and the dtype's name in
/// messages), in the order they are checked.
const TENSORS: [(&str, Dtype, &str); 6] = [
    ("observations", Dtype::F32, "F32"),
    ("actions", Dtype::F32, "F32"),
    ("rewards", Dtype::F32, "F32"),
    ("terminals", Dtype::U8, "U8"),
    ("timeouts", Dtype::U8, "U8"),
    ("episode_ends", Dtype::I64, "I64"),
];

/// safetensors starts with the header length as a little-endian u64.
const HEADER_LEN_BYTES: usize = 8;

/// safetensors refuses longer headers; a longer "length" means the file is
/// something else, not a cut-off dataset.
const MAX_HEADER_BYTES: u64 = 100_000_000;

impl Dataset {
    /// Writes the dataset to `path` atomically (creating the parent folders):
    /// readers see the previous file or this one, never a partial file.
    pub fn write(&self, path: &Path) -> Result<(), DataError> {
        let (obs_dim, act_dim) = (self.obs_dim(), self.act_dim());
        let (steps, episodes) = (self.num_steps(), self.num_episodes());
        let ends: Vec<i64> = self.episode_ends.iter().map(|&end| end as i64).collect();
        let tensors = [
            (
                "observations",
                RawTensor::f32(vec![steps, obs_dim], &self.observations),
            ),
            (
                "actions",
                RawTensor::f32(vec![steps, act_dim], &self.actions),
            ),
            ("rewards", RawTensor::f32(vec![steps], &self.rewards)),
            (
                "terminals",
                RawTensor::u8(vec![steps], self.terminals.clone()),
            ),
            (
                "timeouts",
                RawTensor::u8(vec![steps], self.timeouts.clone()),
            ),
            ("episode_ends", RawTensor::i64(vec![episodes], &ends)),
        ];
        let json = serde_json::to_string(&self.metadata).map_err(|e| DataError::Encode {
            path: path.to_path_buf(),
            reason: e.to_string(),
        })?;
        write_tensors(path, &tensors, METADATA_KEY, json)
    }

    /// Loads and checks a dataset file. With `expected`, the file must hold
    /// that suite, task and quality. Any problem is an error naming the file
    /// and the field, with the `pd collect` command that regenerates it; no
    /// partial data is ever returned.
    pub fn load(path: &Path, expected: Option<DatasetKey>) -> Result<Dataset, DataError> {
        // The advice names what the file should hold: what the caller expects,
        // else what its path says, else (once read) what its metadata says.
        let known_key = expected.or_else(|| DatasetKey::from_path(path));
        let mut check = FileCheck {
            path: path.to_path_buf(),
            fix: regenerate_advice(known_key),
        };
        let bytes = fs::read(path).map_err(|source| match source.kind() {
            io::ErrorKind::NotFound => DataError::MissingFile {
                path: check.path.clone(),
                fix: check.fix.clone(),
            },
            _ => DataError::Read {
                path: check.path.clone(),
                source,
            },
        })?;
        let (header, data) = check.container(&bytes)?;
        let metadata = check.metadata(&header)?;
        if known_key.is_none() {
            check.fix = regenerate_advice(Some(metadata.key()));
        }
        if let Some(expected) = expected {
            check.expected(&metadata, expected)?;
        }
        check.task_matches_suite(&metadata)?;
        let info = metadata.suite.info();
        check.tensor_names(&header)?;
        let steps = check.layout(&header, info)?;
        let tensor = |name: &str| {
            let (start, end) = header
                .info(name)
                .expect("tensor_names checked every tensor is present")
                .data_offsets;
            &data[start..end]
        };
        let episode_ends = check.episode_ends(
            &from_le_bytes(tensor("episode_ends"), i64::from_le_bytes),
            steps,
            info,
        )?;
        let dataset = Dataset {
            observations: from_le_bytes(tensor("observations"), f32::from_le_bytes),
            actions: from_le_bytes(tensor("actions"), f32::from_le_bytes),
            rewards: from_le_bytes(tensor("rewards"), f32::from_le_bytes),
            terminals: tensor("terminals").to_vec(),
            timeouts: tensor("timeouts").to_vec(),
            episode_ends,
            metadata,
        };
        check.flags("terminals", &dataset.terminals, &dataset.episode_ends)?;
        check.flags("timeouts", &dataset.timeouts, &dataset.episode_ends)?;
        check.finite("observations", &dataset.observations, info.obs_dim)?;
        check.finite("actions", &dataset.actions, info.act_dim)?;
        check.finite("rewards", &dataset.rewards, 1)?;
        check.returns(&dataset)?;
        Ok(dataset)
    }
}

/// Writes `tensors` to `path` as safetensors, atomically, with `json`
/// under the header key `key`: the one writer of this crate's files.
pub(crate) fn write_tensors(
    path: &Path,
    tensors: &[(&str, RawTensor)],
    key: &str,
    json: String,
) -> Result<(), DataError> {
    let header_metadata = HashMap::from([(key.to_string(), json)]);
    write_safetensors(
        path,
        tensors.iter().map(|(name, t)| (*name, t)),
        Some(header_metadata),
    )
    .map_err(|e| match e {
        SafetensorsWriteError::Io(source) => DataError::Write {
            path: path.to_path_buf(),
            source,
        },
        SafetensorsWriteError::Encode(reason) => DataError::Encode {
            path: path.to_path_buf(),
            reason,
        },
    })
}

/// The checks of one file being loaded: each names the file and ends with
/// the same advice.
struct FileCheck {
    path: PathBuf,
    fix: String,
}

impl FileCheck {
    /// Parses the safetensors header; returns it and the data that follows.
    fn container<'b>(&self, bytes: &'b [u8]) -> Result<(Metadata, &'b [u8]), DataError> {
        let truncated = |needed_bytes: u64| DataError::Truncated {
            path: self.path.clone(),
            found_bytes: bytes.len() as u64,
            needed_bytes,
            fix: self.fix.clone(),
        };
        let not_safetensors = |reason: String| DataError::NotSafetensors {
            path: self.path.clone(),
            reason,
            fix: self.fix.clone(),
        };
        let Some(length_bytes) = bytes.first_chunk::<HEADER_LEN_BYTES>() else {
            return Err(truncated(HEADER_LEN_BYTES as u64));
        };
        let header_len = u64::from_le_bytes(*length_bytes);
        if header_len > MAX_HEADER_BYTES {
            return Err(not_safetensors(format!(
                "it starts with a header length of {header_len} bytes, over safetensors' limit of {MAX_HEADER_BYTES}"
            )));
        }
        let header_end = HEADER_LEN_BYTES as u64 + header_len;
        if header_end > bytes.len() as u64 {
            return Err(truncated(header_end));
        }
        let header_end = header_end as usize;
        let header: Metadata = serde_json::from_slice(&bytes[HEADER_LEN_BYTES..header_end])
            .map_err(|e| not_safetensors(format!("the header does not parse: {e}")))?;
        let data = &bytes[header_end..];
        let data_len = header.data_len();
        if data.len() < data_len {
            return Err(truncated((header_end + data_len) as u64));
        }
        if data.len() > data_len {
            return Err(not_safetensors(format!(
                "{} bytes follow the last tensor, expected none",
                data.len() - data_len
            )));
        }
        Ok((header, data))
    }

    /// Reads the `"pd"` metadata, checking the format version before the rest
    /// so an old file is reported as old, not as malformed.
    fn metadata(&self, header: &Metadata) -> Result<DatasetMetadata, DataError> {
        let bad_json = |reason: String| DataError::BadMetadataJson {
            path: self.path.clone(),
            reason,
            fix: self.fix.clone(),
        };
        let json = header
            .metadata()
            .as_ref()
            .and_then(|m| m.get(METADATA_KEY))
            .ok_or_else(|| DataError::MissingMetadata {
                path: self.path.clone(),
                fix: self.fix.clone(),
            })?;
        let value: serde_json::Value =
            serde_json::from_str(json).map_err(|e| bad_json(e.to_string()))?;
        let version = value
            .get("format_version")
            .ok_or_else(|| bad_json("there is no field `format_version`".to_string()))?;
        let found = version.as_u64().ok_or_else(|| {
            bad_json(format!(
                "format_version is {version}, expected an unsigned integer"
            ))
        })?;
        if found != u64::from(FORMAT_VERSION) {
            return Err(DataError::WrongVersion {
                path: self.path.clone(),
                found,
                supported: FORMAT_VERSION,
                fix: self.fix.clone(),
            });
        }
        serde_json::from_value(value).map_err(|e| bad_json(e.to_string()))
    }

    fn expected(&self, metadata: &DatasetMetadata, expected: DatasetKey) -> Result<(), DataError> {
        let found = metadata.key();
        let fields = [
            ("suite", found.suite.to_string(), expected.suite.to_string()),
            ("task", found.task.to_string(), expected.task.to_string()),
            (
                "quality",
                found.quality.to_string(),
                expected.quality.to_string(),
            ),
        ];
        match fields
            .into_iter()
            .find(|(_, found, expected)| found != expected)
        {
            Some((field, found, expected)) => Err(DataError::NotExpectedDataset {
                path: self.path.clone(),
                field,
                found,
                expected,
                fix: self.fix.clone(),
            }),
            None => Ok(()),
        }
    }

    fn task_matches_suite(&self, metadata: &DatasetMetadata) -> Result<(), DataError> {
        let mismatch = |field: &'static str, found: String, expected: String| {
            DataError::MetadataDisagreesWithSuite {
                path: self.path.clone(),
                field,
                found,
                expected,
                fix: self.fix.clone(),
            }
        };
        let suite = metadata.suite;
        let params = suite.task(metadata.task).map_err(|_| {
            mismatch(
                "task",
                metadata.task.to_string(),
                format!("a task of {suite}: 0 to {}", suite.info().num_tasks - 1),
            )
        })?;
        let params = task_params_json(params);
        if metadata.task_params != params {
            return Err(mismatch(
                "task_params",
                metadata.task_params.to_string(),
                format!("{params} for {suite} task {}", metadata.task),
            ));
        }
        Ok(())
    }

    fn tensor_names(&self, header: &Metadata) -> Result<(), DataError> {
        let mut names: Vec<String> = header.tensors().into_keys().collect();
        names.sort();
        if let Some(name) = names
            .into_iter()
            .find(|n| !TENSORS.iter().any(|(known, ..)| known == n))
        {
            return Err(DataError::UnexpectedTensor {
                path: self.path.clone(),
                name,
                fix: self.fix.clone(),
            });
        }
        match TENSORS
            .into_iter()
            .map(|(name, ..)| name)
            .find(|name| header.info(name).is_none())
        {
            Some(name) => Err(DataError::MissingTensor {
                path: self.path.clone(),
                name,
                fix: self.fix.clone(),
            }),
            None => Ok(()),
        }
    }

    /// Checks every tensor's dtype and shape against the suite; returns N,
    /// the step count (the length of `rewards`).
    fn layout(&self, header: &Metadata, info: &SuiteInfo) -> Result<usize, DataError> {
        let tensor = |name: &str| -> &TensorInfo {
            header
                .info(name)
                .expect("tensor_names checked every tensor is present")
        };
        for (name, expected, expected_name) in TENSORS {
            let found = tensor(name).dtype;
            if found != expected {
                return Err(DataError::WrongDtype {
                    path: self.path.clone(),
                    tensor: name,
                    found: format!("{found:?}"),
                    expected: expected_name,
                    fix: self.fix.clone(),
                });
            }
        }
        let wrong_shape = |name: &'static str, expected: String| DataError::WrongShape {
            path: self.path.clone(),
            tensor: name,
            found: tensor(name).shape.clone(),
            expected,
            fix: self.fix.clone(),
        };
        let steps = match tensor("rewards").shape.as_slice() {
            &[steps] => steps,
            _ => {
                return Err(wrong_shape(
                    "rewards",
                    "[N], one reward per step".to_string(),
                ));
            }
        };
        let suite = info.name;
        for (name, expected, what) in [
            (
                "observations",
                vec![steps, info.obs_dim],
                format!(
                    "(N = {steps} steps as in rewards, {} = the {suite} obs_dim)",
                    info.obs_dim
                ),
            ),
            (
                "actions",
                vec![steps, info.act_dim],
                format!(
                    "(N = {steps} steps as in rewards, {} = the {suite} act_dim)",
                    info.act_dim
                ),
            ),
            (
                "terminals",
                vec![steps],
                format!("(N = {steps} steps as in rewards)"),
            ),
            (
                "timeouts",
                vec![steps],
                format!("(N = {steps} steps as in rewards)"),
            ),
        ] {
            if tensor(name).shape != expected {
                return Err(wrong_shape(name, format!("{expected:?} {what}")));
            }
        }
        match tensor("episode_ends").shape.as_slice() {
            &[episodes] if episodes >= 1 => Ok(steps),
            _ => Err(wrong_shape(
                "episode_ends",
                "[E], one end per episode, with at least one episode".to_string(),
            )),
        }
    }

    /// Checks the episode boundaries and lengths; returns them as indices.
    fn episode_ends(
        &self,
        ends: &[i64],
        steps: usize,
        info: &SuiteInfo,
    ) -> Result<Vec<usize>, DataError> {
        let bad = |index: usize, found: i64, expected: String| DataError::BadEpisodeEnds {
            path: self.path.clone(),
            index,
            found,
            expected,
            fix: self.fix.clone(),
        };
        let mut previous = 0usize;
        let mut checked = Vec::with_capacity(ends.len());
        for (index, &end) in ends.iter().enumerate() {
            if end <= previous as i64 {
                let expected = match index {
                    0 => "at least 1 (an episode has at least one step)".to_string(),
                    _ => format!(
                        "more than episode_ends[{}] = {previous} (strictly increasing)",
                        index - 1
                    ),
                };
                return Err(bad(index, end, expected));
            }
            if end > steps as i64 {
                return Err(bad(
                    index,
                    end,
                    format!("at most N = {steps}, the step count"),
                ));
            }
            let end = end as usize;
            let len = end - previous;
            if len > info.horizon {
                return Err(DataError::EpisodeTooLong {
                    path: self.path.clone(),
                    episode: index,
                    len,
                    horizon: info.horizon,
                    fix: self.fix.clone(),
                });
            }
            checked.push(end);
            previous = end;
        }
        if previous != steps {
            return Err(bad(
                ends.len() - 1,
                previous as i64,
                format!("N = {steps}, the step count (the last episode ends with the data)"),
            ));
        }
        Ok(checked)
    }

    /// A flag is 0 or 1, and 1 only on the last step of an episode.
    fn flags(
        &self,
        tensor: &'static str,
        flags: &[u8],
        episode_ends: &[usize],
    ) -> Result<(), DataError> {
        for (step, &found) in flags.iter().enumerate() {
            if found > 1 {
                return Err(DataError::BadFlag {
                    path: self.path.clone(),
                    tensor,
                    step,
                    found,
                    fix: self.fix.clone(),
                });
            }
            let episode = episode_ends.partition_point(|&end| end <= step);
            let last_step = episode_ends[episode] - 1;
            if found == 1 && step != last_step {
                return Err(DataError::FlagBeforeEpisodeEnd {
                    path: self.path.clone(),
                    tensor,
                    step,
                    episode,
                    last_step,
                    fix: self.fix.clone(),
                });
            }
        }
        Ok(())
    }

    fn finite(&self, tensor: &'static str, values: &[f32], width: usize) -> Result<(), DataError> {
        match first_non_finite(values) {
            Some((at, value)) => Err(DataError::NonFiniteValue {
                path: self.path.clone(),
                tensor,
                step: at / width,
                column: (width > 1).then_some(at % width),
                value,
                fix: self.fix.clone(),
            }),
            None => Ok(()),
        }
    }

    /// The metadata's episode count and returns summary against the arrays.
    fn returns(&self, dataset: &Dataset) -> Result<(), DataError> {
        let stated = &dataset.metadata.returns;
        let episodes = dataset.num_episodes();
        let disagrees =
            |field: &'static str, found: usize| DataError::MetadataDisagreesWithArrays {
                path: self.path.clone(),
                field,
                found: found.to_string(),
                expected: format!("{episodes} (the episodes in episode_ends)"),
                fix: self.fix.clone(),
            };
        if dataset.metadata.episodes != episodes {
            return Err(disagrees("episodes", dataset.metadata.episodes));
        }
        if stated.per_episode.len() != episodes {
            return Err(disagrees(
                "returns.per_episode (its length)",
                stated.per_episode.len(),
            ));
        }
        let computed: ReturnsSummary = dataset
            .returns_from_rewards()
            .expect("episode_ends checked there is at least one episode");
        match stated.disagreement(&computed) {
            Some((field, found, computed)) => Err(DataError::ReturnsMismatch {
                path: self.path.clone(),
                field,
                found,
                computed,
                fix: self.fix.clone(),
            }),
            None => Ok(()),
        }
    }
}

pub(crate) fn from_le_bytes<T, const W: usize>(
    bytes: &[u8],
    from_bytes: fn([u8; W]) -> T,
) -> Vec<T> {
    bytes
        .chunks_exact(W)
        .map(|chunk| from_bytes(chunk.try_into().expect("chunks_exact yields W bytes")))
        .collect()
}
