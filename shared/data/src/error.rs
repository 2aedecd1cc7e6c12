//! The one error type of the dataset crate. Each way a file can be wrong has
//! its own variant; the message names the file, the field, the value found
//! and what was expected, and ends with what to run (`fix`), usually the
//! `pd collect` command that regenerates the file.

use std::path::PathBuf;

use pd_experts::ExpertError;
use pd_sim::{SimError, Suite};

use crate::layout::DatasetKey;

#[derive(Debug, thiserror::Error)]
pub enum DataError {
    #[error(transparent)]
    Sim(#[from] SimError),
    #[error(transparent)]
    Expert(#[from] ExpertError),

    #[error("{key}: episode {episode}: {problem}")]
    InvalidEpisode {
        key: DatasetKey,
        episode: usize,
        problem: EpisodeProblem,
    },

    #[error("{key}: a dataset needs at least one episode, got none")]
    NoEpisodes { key: DatasetKey },

    // Writing.
    #[error("could not write {}: {source}; any file that was there is unchanged", path.display())]
    Write {
        path: PathBuf,
        source: std::io::Error,
    },

    #[error("could not encode {} as safetensors: {reason}", path.display())]
    Encode { path: PathBuf, reason: String },

    // Reading a dataset file: the container.
    #[error("{}: no such file; {fix}", path.display())]
    MissingFile { path: PathBuf, fix: String },

    #[error("could not read {}: {source}", path.display())]
    Read {
        path: PathBuf,
        source: std::io::Error,
    },

    #[error("{}: the file is cut short: it has {found_bytes} bytes, its header needs at least {needed_bytes}; {fix}", path.display())]
    Truncated {
        path: PathBuf,
        found_bytes: u64,
        needed_bytes: u64,
        fix: String,
    },

    #[error("{}: not a valid safetensors file: {reason}; {fix}", path.display())]
    NotSafetensors {
        path: PathBuf,
        reason: String,
        fix: String,
    },

    // Reading a dataset file: the metadata.
    #[error("{}: the header has no `__metadata__` entry \"pd\" (the dataset's JSON metadata); {fix}", path.display())]
    MissingMetadata { path: PathBuf, fix: String },

    #[error("{}: the metadata \"pd\" is not valid dataset JSON: {reason}; {fix}", path.display())]
    BadMetadataJson {
        path: PathBuf,
        reason: String,
        fix: String,
    },

    #[error("{}: format_version is {found}, this code reads version {supported}; {fix}", path.display())]
    WrongVersion {
        path: PathBuf,
        found: u64,
        supported: u32,
        fix: String,
    },

    #[error("{}: metadata {field} is {found}, expected {expected} (the dataset asked for); {fix}", path.display())]
    NotExpectedDataset {
        path: PathBuf,
        field: &'static str,
        found: String,
        expected: String,
        fix: String,
    },

    #[error("{}: metadata {field} is {found}, but the code's suite gives {expected}; {fix}", path.display())]
    MetadataDisagreesWithSuite {
        path: PathBuf,
        field: &'static str,
        found: String,
        expected: String,
        fix: String,
    },

    #[error("{}: metadata {field} is {found}, but the arrays give {expected}; {fix}", path.display())]
    MetadataDisagreesWithArrays {
        path: PathBuf,
        field: &'static str,
        found: String,
        expected: String,
        fix: String,
    },

    #[error("{}: metadata returns.{field} is {found}, but the rewards give {computed}; {fix}", path.display())]
    ReturnsMismatch {
        path: PathBuf,
        field: String,
        found: f64,
        computed: f64,
        fix: String,
    },

    // Reading a dataset file: the tensors.
    #[error("{}: tensor `{name}` is missing; {fix}", path.display())]
    MissingTensor {
        path: PathBuf,
        name: &'static str,
        fix: String,
    },

    #[error("{}: unexpected tensor `{name}` (a dataset holds observations, actions, rewards, terminals, timeouts, episode_ends); {fix}", path.display())]
    UnexpectedTensor {
        path: PathBuf,
        name: String,
        fix: String,
    },

    #[error("{}: tensor `{tensor}` has dtype {found}, expected {expected}; {fix}", path.display())]
    WrongDtype {
        path: PathBuf,
        tensor: &'static str,
        found: String,
        expected: &'static str,
        fix: String,
    },

    #[error("{}: tensor `{tensor}` has shape {found:?}, expected {expected}; {fix}", path.display())]
    WrongShape {
        path: PathBuf,
        tensor: &'static str,
        found: Vec<usize>,
        expected: String,
        fix: String,
    },

    #[error("{}: episode_ends[{index}] is {found}, expected {expected}; {fix}", path.display())]
    BadEpisodeEnds {
        path: PathBuf,
        index: usize,
        found: i64,
        expected: String,
        fix: String,
    },

    #[error("{}: episode {episode} has {len} steps, more than the suite's horizon {horizon}; {fix}", path.display())]
    EpisodeTooLong {
        path: PathBuf,
        episode: usize,
        len: usize,
        horizon: usize,
        fix: String,
    },

    #[error("{}: {tensor}[{step}] is {found}, expected 0 or 1; {fix}", path.display())]
    BadFlag {
        path: PathBuf,
        tensor: &'static str,
        step: usize,
        found: u8,
        fix: String,
    },

    #[error("{}: {tensor}[{step}] is 1 inside episode {episode}, expected 1 only on its last step {last_step}; {fix}", path.display())]
    FlagBeforeEpisodeEnd {
        path: PathBuf,
        tensor: &'static str,
        step: usize,
        episode: usize,
        last_step: usize,
        fix: String,
    },

    /// `column` is `None` for the one-value-per-step tensors (rewards).
    #[error("{}: {tensor}{} is {value}, expected a finite number; {fix}", path.display(), element(*step, *column))]
    NonFiniteValue {
        path: PathBuf,
        tensor: &'static str,
        step: usize,
        column: Option<usize>,
        value: f32,
        fix: String,
    },

    // The suite manifest.
    #[error("{}: no such file; write the suite's datasets with `pd collect --suite {suite}`", path.display())]
    MissingManifest { path: PathBuf, suite: Suite },

    #[error("{}: not a valid manifest: {reason}; rewrite it with `pd collect --suite {suite}`", path.display())]
    BadManifest {
        path: PathBuf,
        suite: Suite,
        reason: String,
    },

    // Minari export and import (`crate::minari`).
    #[error("{}: no such file: `pd data {action} --format minari` runs Minari in the set-up's Python venv; make it with `scripts/setup.sh --venv`", python.display())]
    MinariVenvMissing {
        python: PathBuf,
        action: &'static str,
    },

    #[error("{} {action} failed ({status}): {detail}", script.display())]
    MinariToolFailed {
        script: PathBuf,
        action: &'static str,
        status: String,
        detail: String,
    },

    /// Something about a whole Minari dataset: it cannot be found or read,
    /// or its spaces or metadata do not fit the suite.
    #[error("Minari dataset {dataset}: {problem}")]
    MinariDataset {
        dataset: String,
        field: Option<String>,
        problem: String,
    },

    /// Something about one episode (its index in the dataset) of a Minari
    /// dataset; `problem` names the field.
    #[error("Minari dataset {dataset}: episode {episode}: {problem}")]
    MinariEpisode {
        dataset: String,
        episode: usize,
        field: Option<String>,
        problem: String,
    },

    #[error("{key} is in two files, {} and {}: give a folder that holds each dataset once", first.display(), second.display())]
    DuplicateDataset {
        key: DatasetKey,
        first: PathBuf,
        second: PathBuf,
    },

    #[error("{}: already exists; {advice}", path.display())]
    AlreadyExists { path: PathBuf, advice: &'static str },

    #[error("Minari namespace {namespace:?}: {reason}")]
    BadMinariNamespace { namespace: String, reason: String },

    // State statistics and sampling.
    #[error("state statistics need at least one step: got no datasets or only empty ones")]
    NoStates,

    #[error(
        "{what}: {found} does not belong with {expected}: every dataset here must be of one suite"
    )]
    MixedSuites {
        what: &'static str,
        expected: Suite,
        found: Suite,
    },

    #[error("{what} has {found} values, expected {expected} (the {suite} obs_dim)")]
    StateWidth {
        what: &'static str,
        suite: Suite,
        found: usize,
        expected: usize,
    },

    #[error(
        "{suite} task {task} has history data but no prompt episodes: give a prompt dataset for it"
    )]
    NoPromptEpisodes { suite: Suite, task: usize },

    #[error("the sampler has no data for {suite} task {task}; it has tasks {known:?}")]
    UnknownSamplerTask {
        suite: Suite,
        task: usize,
        known: Vec<usize>,
    },

    #[error("segment sampling needs at least one history dataset")]
    NoHistoryDatasets,

    #[error("episode start share {found}: expected 0 to 1")]
    BadEpisodeStartShare { found: f64 },
    #[error("rtg_scale is {found}, expected a finite number above 0")]
    BadRtgScale { found: f32 },

    #[error("{what} must be at least 1 step, got 0")]
    ZeroLength { what: &'static str },

    #[error("history segment start {start} is not a step of the episode: it has {len} steps")]
    StartPastEnd { start: usize, len: usize },
}

/// What is wrong with one episode handed to [`Dataset::from_episodes`](crate::Dataset::from_episodes).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum EpisodeProblem {
    #[error("it has no steps")]
    Empty,

    #[error("it has {len} steps, more than the suite's horizon {horizon}")]
    LongerThanHorizon { len: usize, horizon: usize },

    #[error("{field} has {found} values, expected {steps} steps × {width}")]
    WrongSize {
        field: &'static str,
        found: usize,
        steps: usize,
        width: usize,
    },

    /// `column` is `None` for rewards.
    #[error("{field}{} is {value}, expected a finite number", element(*step, *column))]
    NonFinite {
        field: &'static str,
        step: usize,
        column: Option<usize>,
        value: f32,
    },
}

/// `[step][column]`, or `[step]` for a one-value-per-step array.
fn element(step: usize, column: Option<usize>) -> String {
    match column {
        Some(column) => format!("[{step}][{column}]"),
        None => format!("[{step}]"),
    }
}
