//! Datasets in [Minari](https://minari.farama.org)'s format (Farama's
//! successor to D4RL): [`export_minari`] and [`import_minari`], behind `pd
//! data export --format minari` and `pd data import --format minari`.
//!
//! Minari's on-disk format (HDF5 files under
//! `<root>/<namespace>/<name>-v<N>/data/`, spaces serialised by its own rules,
//! episode metadata as HDF5 attributes) is written and read by Minari's own
//! Python API: [`MinariTool`] runs `scripts/minari_io.py` in the set-up's
//! venv (`scripts/setup.sh --venv`). What crosses between the two is a
//! *bundle*, a safetensors file of plain arrays with JSON in its header; this
//! module makes and checks every bundle, and the project's files are written
//! by [`Dataset::write`] alone, so a round trip gives them back byte for byte.
//!
//! The export: one Minari dataset per (suite, quality) of the input,
//! `<namespace>/<suite>-<quality>-v0` ([`minari_dataset_id`]); one episode
//! per trajectory, in task order, with `task`, `task_params` and
//! `episode_in_file` in its metadata; observation and action spaces the
//! suite's Gymnasium `Box`es (`pd env list --json`); and under the dataset
//! metadata's `prompt_diffuser` every file's own metadata (generator and
//! settings, seed, returns), which the import restores. Minari keeps T + 1
//! observations per episode, the last one the observation after the last
//! step; the project's files never recorded it, so it is NaN.
//!
//! The import takes any Minari dataset of Box spaces: its episodes are
//! checked against the suite (each error names the dataset, the episode and
//! the field), grouped by task, and written as one file per task; the final
//! observation of each episode is dropped, as the project's files hold only
//! the observations actions were taken in.

use std::collections::BTreeMap;
use std::fs;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::atomic::{AtomicU64, Ordering};

use pd_numerics::safetensors_file::RawTensor;
use pd_sim::{Suite, SuiteInfo};
use safetensors::tensor::TensorView;
use safetensors::{Dtype, SafeTensors};
use serde::{Deserialize, Serialize};
use serde_json::{Value, json};

use crate::DataError;
use crate::collect::find_datasets;
use crate::dataset::{
    Dataset, DatasetMetadata, Episode, FORMAT_VERSION, Generator, task_params_json,
};
use crate::format::{from_le_bytes, write_tensors};
use crate::layout::{DatasetKey, Quality, dataset_file_name, dataset_path};
use crate::manifest::SuiteManifest;

/// The Minari release `scripts/setup.sh --venv` installs.
pub const MINARI_VERSION: &str = "0.5.4";

/// The namespace of exported dataset ids unless one is given.
pub const DEFAULT_NAMESPACE: &str = "prompt-diffuser";

/// The version of every exported id (`-v0`).
const DATASET_VERSION: u32 = 0;

/// The layout of the `prompt_diffuser` metadata an export writes.
const LAYOUT_VERSION: u32 = 1;

/// The header key of a bundle's JSON.
const BUNDLE_KEY: &str = "minari";

/// `minari_io.py` exits with this status when a dataset cannot be read, its
/// report on stdout.
const PROBLEM_STATUS: i32 = 3;

const AUTHOR: &str = "Prompt Diffuser reference implementation";

/// What `prompt_diffuser.final_observation` says of the (T + 1)-th observation.
const FINAL_OBSERVATION: &str = "not recorded: the project's datasets keep the observation each action was taken in, so the observation after an episode's last step is NaN";

/// The Python side: the venv's interpreter and `scripts/minari_io.py`.
#[derive(Debug, Clone)]
pub struct MinariTool {
    python: PathBuf,
    script: PathBuf,
}

impl MinariTool {
    /// The set-up's venv (`.cache/venv` of this repository, or `PD_VENV_DIR`)
    /// and the repository's `scripts/minari_io.py`.
    pub fn from_setup() -> MinariTool {
        let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
        let venv =
            std::env::var_os("PD_VENV_DIR").map_or_else(|| root.join(".cache/venv"), PathBuf::from);
        MinariTool::new(venv.join("bin/python"), root.join("scripts/minari_io.py"))
    }

    pub fn new(python: PathBuf, script: PathBuf) -> MinariTool {
        MinariTool { python, script }
    }

    /// Runs `minari_io.py ACTION JOB` and returns its JSON reply; a dataset
    /// it could not read becomes [`DataError::MinariDataset`] or
    /// [`DataError::MinariEpisode`].
    /// Whether the venv is there, before anything is written.
    fn check(&self, action: &'static str) -> Result<(), DataError> {
        if self.python.is_file() {
            Ok(())
        } else {
            Err(DataError::MinariVenvMissing {
                python: self.python.clone(),
                action,
            })
        }
    }

    fn run(&self, action: &'static str, job: &Path) -> Result<Value, DataError> {
        self.check(action)?;
        let failed = |status: String, detail: String| DataError::MinariToolFailed {
            script: self.script.clone(),
            action,
            status,
            detail,
        };
        let out = Command::new(&self.python)
            .arg(&self.script)
            .arg(action)
            .arg(job)
            .output()
            .map_err(|e| {
                failed(
                    "not started".to_string(),
                    format!("{}: {e}", self.python.display()),
                )
            })?;
        let stdout = String::from_utf8_lossy(&out.stdout);
        let reply = stdout
            .lines()
            .rev()
            .find(|line| !line.trim().is_empty())
            .and_then(|line| serde_json::from_str::<Value>(line).ok());
        match (out.status.code(), reply) {
            (Some(0), Some(reply)) => Ok(reply),
            (Some(PROBLEM_STATUS), Some(reply)) if reply.get("problem").is_some() => {
                Err(problem_error(&reply["problem"]))
            }
            _ => Err(failed(
                out.status.to_string(),
                last_lines(&String::from_utf8_lossy(&out.stderr), 20),
            )),
        }
    }
}

/// The tool's report of a dataset it could not read, as the error.
fn problem_error(report: &Value) -> DataError {
    let text = |key: &str| report.get(key).and_then(Value::as_str).map(str::to_string);
    let dataset = text("dataset").unwrap_or_default();
    let field = text("field");
    let problem = text("problem").unwrap_or_default();
    match report.get("episode").and_then(Value::as_u64) {
        Some(episode) => DataError::MinariEpisode {
            dataset,
            episode: episode as usize,
            field,
            problem,
        },
        None => DataError::MinariDataset {
            dataset,
            field,
            problem,
        },
    }
}

fn last_lines(text: &str, count: usize) -> String {
    let lines: Vec<&str> = text.trim_end().lines().collect();
    lines[lines.len().saturating_sub(count)..].join("\n")
}

/// A scratch folder for one export or import, removed when dropped.
struct Staging(PathBuf);

impl Staging {
    fn new(parent: &Path) -> Result<Staging, DataError> {
        static COUNT: AtomicU64 = AtomicU64::new(0);
        let dir = parent.join(format!(
            ".pd-minari-{}-{}",
            std::process::id(),
            COUNT.fetch_add(1, Ordering::Relaxed)
        ));
        fs::create_dir_all(&dir).map_err(|source| DataError::Write {
            path: dir.clone(),
            source,
        })?;
        Ok(Staging(dir))
    }

    fn path(&self, name: &str) -> PathBuf {
        self.0.join(name)
    }

    fn write_job(&self, job: &Value) -> Result<PathBuf, DataError> {
        let path = self.path("job.json");
        fs::write(&path, job.to_string()).map_err(|source| DataError::Write {
            path: path.clone(),
            source,
        })?;
        Ok(path)
    }
}

impl Drop for Staging {
    fn drop(&mut self) {
        // Scratch files only; a failure to remove them changes no result.
        let _ = fs::remove_dir_all(&self.0);
    }
}

/// `<namespace>/<suite>-<quality>-v0`, e.g.
/// `prompt-diffuser/cheetah-vel-expert-v0`.
pub fn minari_dataset_id(namespace: &str, suite: Suite, quality: Quality) -> String {
    format!("{namespace}/{suite}-{quality}-v{DATASET_VERSION}")
}

/// Minari's namespace rule (`[-_\w][-_\w/]*[-_\w]+`), here in ASCII: two or
/// more letters, digits, `-`, `_`, with `/` between nested namespaces.
fn check_namespace(namespace: &str) -> Result<(), DataError> {
    let bad = |reason: &str| {
        Err(DataError::BadMinariNamespace {
            namespace: namespace.to_string(),
            reason: reason.to_string(),
        })
    };
    let word = |c: char| c.is_ascii_alphanumeric() || c == '-' || c == '_';
    if namespace.len() < 2 {
        return bad("expected at least two characters");
    }
    if !namespace.chars().all(|c| word(c) || c == '/') {
        return bad("expected only letters, digits, '-', '_' and '/'");
    }
    if namespace.starts_with('/') || namespace.ends_with('/') || namespace.contains("//") {
        return bad("'/' only separates nested namespaces: not first, last or twice");
    }
    Ok(())
}

/// One Minari dataset an export wrote.
#[derive(Debug, Clone, PartialEq)]
pub struct ExportedDataset {
    pub dataset_id: String,
    /// `OUT/<dataset id>`, the folder holding `data/`.
    pub path: PathBuf,
    pub suite: Suite,
    pub quality: Quality,
    pub tasks: Vec<usize>,
    pub episodes: usize,
    pub steps: usize,
}

/// Exports every dataset file under `input` (a file, a suite folder or a
/// data root, each file loaded with every check) as one Minari dataset per
/// (suite, quality) under `out` (a Minari datasets root: load them with
/// `MINARI_DATASETS_PATH=out`). Existing Minari datasets are never
/// overwritten; each dataset is made in a scratch folder inside `out` and
/// moved into place whole. Returns them in suite and quality order; none if
/// `input` holds no dataset files.
pub fn export_minari(
    tool: &MinariTool,
    input: &Path,
    out: &Path,
    namespace: &str,
) -> Result<Vec<ExportedDataset>, DataError> {
    check_namespace(namespace)?;
    tool.check("export")?;
    let mut groups: BTreeMap<(usize, Quality), Vec<(PathBuf, Dataset)>> = BTreeMap::new();
    for file in find_datasets(input)? {
        let dataset = Dataset::load(&file, None)?;
        let suite_index = Suite::ALL
            .iter()
            .position(|&s| s == dataset.suite())
            .expect("every suite is in Suite::ALL");
        groups
            .entry((suite_index, dataset.quality()))
            .or_default()
            .push((file, dataset));
    }
    if groups.is_empty() {
        return Ok(Vec::new());
    }
    for group in groups.values_mut() {
        group.sort_by_key(|(_, d)| d.task());
        if let Some(pair) = group.windows(2).find(|p| p[0].1.task() == p[1].1.task()) {
            return Err(DataError::DuplicateDataset {
                key: pair[0].1.key(),
                first: pair[0].0.clone(),
                second: pair[1].0.clone(),
            });
        }
    }
    let planned: Vec<(String, &[(PathBuf, Dataset)])> = groups
        .values()
        .map(|group| {
            let first = &group[0].1;
            (
                minari_dataset_id(namespace, first.suite(), first.quality()),
                group.as_slice(),
            )
        })
        .collect();
    for (id, _) in &planned {
        let target = out.join(id);
        if target.exists() {
            return Err(DataError::AlreadyExists {
                path: target,
                advice: "a Minari dataset is never overwritten: remove it or export to another folder",
            });
        }
    }
    let staging = Staging::new(out)?;
    let mut bundles = Vec::new();
    for (index, (id, group)) in planned.iter().enumerate() {
        let bundle = staging.path(&format!("bundle-{index}.safetensors"));
        write_export_bundle(&bundle, id, group)?;
        bundles.push(bundle);
    }
    let minari_root = staging.path("minari");
    let job = staging.write_job(&json!({ "root": minari_root, "bundles": bundles }))?;
    tool.run("export", &job)?;
    // Each namespace's metadata file first (Minari lists a namespace by
    // it), then each dataset, each with one rename.
    let mut prefix = PathBuf::new();
    for part in namespace.split('/') {
        prefix.push(part);
        let file = prefix.join("namespace_metadata.json");
        if !out.join(&file).exists() {
            move_into_place(&minari_root.join(&file), &out.join(&file))?;
        }
    }
    let mut exported = Vec::new();
    for (id, group) in planned {
        let path = out.join(&id);
        move_into_place(&minari_root.join(&id), &path)?;
        let first = &group[0].1;
        exported.push(ExportedDataset {
            dataset_id: id,
            path,
            suite: first.suite(),
            quality: first.quality(),
            tasks: group.iter().map(|(_, d)| d.task()).collect(),
            episodes: group.iter().map(|(_, d)| d.num_episodes()).sum(),
            steps: group.iter().map(|(_, d)| d.num_steps()).sum(),
        });
    }
    Ok(exported)
}

fn move_into_place(from: &Path, to: &Path) -> Result<(), DataError> {
    let moved = match to.parent() {
        Some(parent) => fs::create_dir_all(parent),
        None => Ok(()),
    }
    .and_then(|()| fs::rename(from, to));
    moved.map_err(|source| DataError::Write {
        path: to.to_path_buf(),
        source,
    })
}

/// The `prompt_diffuser` entry of an exported dataset's metadata.
#[derive(Debug, Serialize, Deserialize)]
struct ExportMetadata {
    layout_version: u32,
    suite: Suite,
    quality: Quality,
    obs_dim: usize,
    act_dim: usize,
    horizon: usize,
    final_observation: String,
    files: Vec<ExportedFile>,
}

/// One project file of an exported dataset: its episodes
/// `first_episode..first_episode + episodes` and its own metadata.
#[derive(Debug, Serialize, Deserialize)]
struct ExportedFile {
    file: String,
    task: usize,
    first_episode: usize,
    episodes: usize,
    metadata: DatasetMetadata,
}

/// The episodes of one (suite, quality), the files in task order, as the
/// tool's export reads them.
fn write_export_bundle(
    path: &Path,
    id: &str,
    group: &[(PathBuf, Dataset)],
) -> Result<(), DataError> {
    let first = &group[0].1;
    let (suite, quality) = (first.suite(), first.quality());
    let info = suite.info();
    let (mut observations, mut actions, mut rewards) = (Vec::new(), Vec::new(), Vec::new());
    let (mut terminations, mut truncations, mut ends) = (Vec::new(), Vec::new(), Vec::new());
    let (mut episodes, mut files, mut generators) = (Vec::new(), Vec::new(), Vec::<&str>::new());
    for (_, dataset) in group {
        let offset = rewards.len();
        files.push(ExportedFile {
            file: dataset_file_name(dataset.task(), quality),
            task: dataset.task(),
            first_episode: ends.len(),
            episodes: dataset.num_episodes(),
            metadata: dataset.metadata().clone(),
        });
        let name = dataset.metadata().generator.name.as_str();
        if !generators.contains(&name) {
            generators.push(name);
        }
        observations.extend_from_slice(dataset.observations());
        actions.extend_from_slice(dataset.actions());
        rewards.extend_from_slice(dataset.rewards());
        terminations.extend_from_slice(dataset.terminals());
        truncations.extend_from_slice(dataset.timeouts());
        for (index, &end) in dataset.episode_ends().iter().enumerate() {
            ends.push((offset + end) as i64);
            episodes.push(json!({
                "task": dataset.task(),
                "task_params": dataset.metadata().task_params,
                "episode_in_file": index,
            }));
        }
    }
    let tasks: Vec<String> = files.iter().map(|f| f.task.to_string()).collect();
    let description = format!(
        "{suite} {quality} data of the Prompt Diffuser reference implementation: {} episodes of tasks {} (one project file per task), made by {}. Each episode's metadata holds its task and task_params; the dataset's `prompt_diffuser` entry holds every file's own metadata (generator and settings, seed, returns), which `pd data import --format minari` restores. Observations are the ones the actions were taken in; the observation after an episode's last step was not recorded and is NaN.",
        ends.len(),
        tasks.join(", "),
        generators.join(", ")
    );
    let metadata = ExportMetadata {
        layout_version: LAYOUT_VERSION,
        suite,
        quality,
        obs_dim: info.obs_dim,
        act_dim: info.act_dim,
        horizon: info.horizon,
        final_observation: FINAL_OBSERVATION.to_string(),
        files,
    };
    let header = json!({
        "dataset_id": id,
        "algorithm_name": generators.join(", "),
        "author": AUTHOR,
        "description": description,
        "metadata": { "prompt_diffuser": metadata },
        "episodes": episodes,
    });
    let (steps, bounds) = (rewards.len(), |b: &[f64]| -> Vec<f32> {
        b.iter().map(|&v| v as f32).collect()
    });
    let (obs, act) = (info.observation_space, info.action_space);
    let tensors = [
        (
            "observations",
            RawTensor::f32(vec![steps, info.obs_dim], &observations),
        ),
        (
            "actions",
            RawTensor::f32(vec![steps, info.act_dim], &actions),
        ),
        ("rewards", RawTensor::f32(vec![steps], &rewards)),
        ("terminations", RawTensor::u8(vec![steps], terminations)),
        ("truncations", RawTensor::u8(vec![steps], truncations)),
        ("episode_ends", RawTensor::i64(vec![ends.len()], &ends)),
        (
            "observation_low",
            RawTensor::f32(vec![info.obs_dim], &bounds(obs.low)),
        ),
        (
            "observation_high",
            RawTensor::f32(vec![info.obs_dim], &bounds(obs.high)),
        ),
        (
            "action_low",
            RawTensor::f32(vec![info.act_dim], &bounds(act.low)),
        ),
        (
            "action_high",
            RawTensor::f32(vec![info.act_dim], &bounds(act.high)),
        ),
    ];
    write_tensors(path, &tensors, BUNDLE_KEY, header.to_string())
}

/// Where a Minari dataset to import is.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum MinariSource {
    /// Its folder (the one holding `data/`, or `data/` itself).
    Folder(PathBuf),
    /// Its id, among the local datasets (`MINARI_DATASETS_PATH`, else
    /// `~/.minari/datasets`), as `minari.load_dataset` finds it.
    Id(String),
}

impl MinariSource {
    /// A folder when `arg` names an existing one, else a dataset id.
    pub fn from_arg(arg: &str) -> MinariSource {
        if Path::new(arg).is_dir() {
            MinariSource::Folder(PathBuf::from(arg))
        } else {
            MinariSource::Id(arg.to_string())
        }
    }

    fn job(&self) -> Value {
        match self {
            MinariSource::Folder(path) => json!({ "path": path }),
            MinariSource::Id(id) => json!({ "id": id }),
        }
    }
}

/// What an import needs beyond the datasets. `task`, `quality` and `seed`
/// fill in what a dataset's metadata lacks (a dataset not made by `pd data
/// export`), and must agree with what it has.
#[derive(Debug, Clone)]
pub struct ImportOptions {
    pub suite: Suite,
    /// The data root the files go to: `out/<suite>/task<III>-<quality>.safetensors`.
    pub out: PathBuf,
    pub task: Option<usize>,
    pub quality: Option<Quality>,
    pub seed: Option<u64>,
}

/// One project file an import wrote.
#[derive(Debug, Clone, PartialEq)]
pub struct ImportedFile {
    pub dataset_id: String,
    pub key: DatasetKey,
    pub path: PathBuf,
    pub episodes: usize,
    pub mean_return: f64,
}

/// Imports Minari datasets as project files under `options.out`, updating
/// the suite's manifest. Every dataset is read and checked, and every
/// target is known to be new, before the first file is written.
pub fn import_minari(
    tool: &MinariTool,
    sources: &[MinariSource],
    options: &ImportOptions,
) -> Result<Vec<ImportedFile>, DataError> {
    tool.check("import")?;
    let staging = Staging::new(&std::env::temp_dir())?;
    let bundles: Vec<PathBuf> = (0..sources.len())
        .map(|i| staging.path(&format!("bundle-{i}.safetensors")))
        .collect();
    let job = staging.write_job(&json!({
        "sources": sources.iter().map(MinariSource::job).collect::<Vec<_>>(),
        "bundles": bundles,
    }))?;
    tool.run("import", &job)?;
    let mut datasets: Vec<(String, Dataset)> = Vec::new();
    for bundle in &bundles {
        datasets.extend(read_import_bundle(bundle, options)?);
    }
    for (index, (id, dataset)) in datasets.iter().enumerate() {
        if let Some((other, _)) = datasets[..index]
            .iter()
            .find(|(_, d)| d.key() == dataset.key())
        {
            return Err(DataError::MinariDataset {
                dataset: id.clone(),
                field: None,
                problem: format!(
                    "holds {} as {other} does: import them to different --out folders",
                    dataset.key()
                ),
            });
        }
        let path = dataset_path(&options.out, dataset.key());
        if path.exists() {
            return Err(DataError::AlreadyExists {
                path,
                advice: "an import writes new files only: remove it or import to another --out",
            });
        }
    }
    let suite = options.suite;
    let mut manifest = match SuiteManifest::load(&options.out, suite) {
        Ok(manifest) => manifest,
        Err(DataError::MissingManifest { .. }) => SuiteManifest::new(suite),
        Err(e) => return Err(e),
    };
    let mut imported = Vec::new();
    for (id, dataset) in datasets {
        let path = dataset_path(&options.out, dataset.key());
        dataset.write(&path)?;
        manifest.record(&dataset)?;
        imported.push(ImportedFile {
            dataset_id: id,
            key: dataset.key(),
            path,
            episodes: dataset.num_episodes(),
            mean_return: dataset.metadata().returns.mean,
        });
    }
    manifest.write(&options.out)?;
    Ok(imported)
}

/// A bundle's JSON, as `minari_io.py import` writes it.
#[derive(Debug, Deserialize)]
struct ImportHeader {
    dataset_id: String,
    metadata: Value,
    observation_space: SpaceHeader,
    action_space: SpaceHeader,
    episodes: Vec<EpisodeHeader>,
}

#[derive(Debug, Deserialize)]
struct SpaceHeader {
    #[serde(rename = "type")]
    kind: String,
    #[serde(default)]
    dtype: Option<String>,
    #[serde(default)]
    shape: Option<Vec<usize>>,
}

#[derive(Debug, Deserialize)]
struct EpisodeHeader {
    metadata: Value,
}

/// One Minari dataset being imported: its name for messages, its arrays and
/// the suite; every check names the dataset.
struct ImportCheck<'a> {
    dataset: String,
    tensors: SafeTensors<'a>,
    suite: Suite,
    info: &'static SuiteInfo,
}

impl ImportCheck<'_> {
    fn dataset_error(&self, field: &str, problem: String) -> DataError {
        DataError::MinariDataset {
            dataset: self.dataset.clone(),
            field: Some(field.to_string()),
            problem,
        }
    }

    fn episode_error(&self, episode: usize, field: &str, problem: String) -> DataError {
        DataError::MinariEpisode {
            dataset: self.dataset.clone(),
            episode,
            field: Some(field.to_string()),
            problem,
        }
    }

    /// A Box of floats of the suite's width.
    fn space(
        &self,
        field: &str,
        space: &SpaceHeader,
        width: usize,
        what: &str,
    ) -> Result<(), DataError> {
        if space.kind != "Box" {
            return Err(self.dataset_error(
                field,
                format!("{field} is a {} space, expected a Box", space.kind),
            ));
        }
        let dtype = space.dtype.as_deref().unwrap_or("unknown");
        if !matches!(dtype, "float32" | "float64") {
            return Err(self.dataset_error(
                field,
                format!("{field} has dtype {dtype}, expected float32 or float64"),
            ));
        }
        let shape = space.shape.clone().unwrap_or_default();
        if shape != [width] {
            return Err(self.dataset_error(
                field,
                format!(
                    "{field} has shape {shape:?}, expected [{width}] (the {} {what})",
                    self.suite
                ),
            ));
        }
        Ok(())
    }

    fn tensor(&self, episode: usize, field: &str) -> Result<TensorView<'_>, DataError> {
        self.tensors
            .tensor(&format!("episode/{episode}/{field}"))
            .map_err(|_| self.episode_error(episode, field, format!("{field} is missing")))
    }

    /// A float array of `shape` (as F32; F64 is rounded to it).
    fn floats(
        &self,
        episode: usize,
        field: &str,
        shape: &[usize],
        meaning: &str,
    ) -> Result<Vec<f32>, DataError> {
        let view = self.tensor(episode, field)?;
        if view.shape() != shape {
            return Err(self.episode_error(
                episode,
                field,
                format!(
                    "{field} has shape {:?}, expected {shape:?} ({meaning})",
                    view.shape()
                ),
            ));
        }
        match view.dtype() {
            Dtype::F32 => Ok(from_le_bytes(view.data(), f32::from_le_bytes)),
            Dtype::F64 => Ok(from_le_bytes(view.data(), f64::from_le_bytes)
                .into_iter()
                .map(|v| v as f32)
                .collect()),
            other => Err(self.episode_error(
                episode,
                field,
                format!("{field} has dtype {other:?}, expected F32 or F64"),
            )),
        }
    }

    /// A flag per step, 1 only on the last.
    fn flags(&self, episode: usize, field: &str, steps: usize) -> Result<Vec<bool>, DataError> {
        let view = self.tensor(episode, field)?;
        if view.shape() != [steps] {
            return Err(self.episode_error(
                episode,
                field,
                format!(
                    "{field} has shape {:?}, expected [{steps}] (one flag per step, as rewards)",
                    view.shape()
                ),
            ));
        }
        if !matches!(view.dtype(), Dtype::BOOL | Dtype::U8) {
            return Err(self.episode_error(
                episode,
                field,
                format!("{field} has dtype {:?}, expected BOOL", view.dtype()),
            ));
        }
        let flags = view.data();
        if let Some((step, &value)) = flags.iter().enumerate().find(|(_, v)| **v > 1) {
            return Err(self.episode_error(
                episode,
                field,
                format!("{field}[{step}] is {value}, expected 0 or 1"),
            ));
        }
        if let Some(step) = flags[..steps - 1].iter().position(|&v| v == 1) {
            return Err(self.episode_error(
                episode,
                field,
                format!(
                    "{field}[{step}] is set before the episode's last step {}: an episode ends once",
                    steps - 1
                ),
            ));
        }
        Ok(flags.iter().map(|&v| v == 1).collect())
    }

    /// Episode `index`'s arrays, checked against the suite, without its
    /// final observation.
    fn episode(&self, index: usize) -> Result<Episode, DataError> {
        let (suite, info) = (self.suite, self.info);
        let rewards = self.tensor(index, "rewards")?;
        let steps = match rewards.shape() {
            &[steps] => steps,
            shape => {
                return Err(self.episode_error(
                    index,
                    "rewards",
                    format!("rewards has shape {shape:?}, expected [T], one reward per step"),
                ));
            }
        };
        if steps == 0 || steps > info.horizon {
            return Err(self.episode_error(
                index,
                "rewards",
                format!(
                    "the episode has {steps} steps, expected 1 to the {suite} horizon {}",
                    info.horizon
                ),
            ));
        }
        let rewards = self.floats(index, "rewards", &[steps], "one reward per step")?;
        let mut observations = self.floats(
            index,
            "observations",
            &[steps + 1, info.obs_dim],
            &format!(
                "the T + 1 = {} observations Minari holds, of the {suite} obs_dim {}",
                steps + 1,
                info.obs_dim
            ),
        )?;
        observations.truncate(steps * info.obs_dim);
        let actions = self.floats(
            index,
            "actions",
            &[steps, info.act_dim],
            &format!(
                "one action per step, of the {suite} act_dim {}",
                info.act_dim
            ),
        )?;
        let terminations = self.flags(index, "terminations", steps)?;
        let truncations = self.flags(index, "truncations", steps)?;
        let (terminated, truncated) = (terminations[steps - 1], truncations[steps - 1]);
        if !terminated && !truncated {
            return Err(self.episode_error(
                index,
                "terminations",
                format!(
                    "neither terminations nor truncations is set on the last step ({}): the episode has no end",
                    steps - 1
                ),
            ));
        }
        Ok(Episode {
            observations,
            actions,
            rewards,
            terminated,
            truncated,
        })
    }

    /// The episode's task: its metadata's `task`, else `--task`; its
    /// `task_params`, when there, must be the code's.
    fn task(
        &self,
        index: usize,
        metadata: &Value,
        given: Option<usize>,
    ) -> Result<usize, DataError> {
        let task = match (metadata.get("task"), given) {
            (Some(value), given) => {
                let task = value.as_u64().ok_or_else(|| {
                    self.episode_error(
                        index,
                        "task",
                        format!("task is {value}, expected a task index"),
                    )
                })? as usize;
                if let Some(given) = given.filter(|&g| g != task) {
                    return Err(self.episode_error(
                        index,
                        "task",
                        format!("task is {task} in its metadata, but --task {given} was given"),
                    ));
                }
                task
            }
            (None, Some(given)) => given,
            (None, None) => {
                return Err(self.episode_error(
                    index,
                    "task",
                    "the episode's metadata has no task: give --task T if every episode is of task T".to_string(),
                ));
            }
        };
        let params = self.suite.task(task).map_err(|_| {
            self.episode_error(
                index,
                "task",
                format!(
                    "task is {task}, expected a task of {}: 0 to {}",
                    self.suite,
                    self.info.num_tasks - 1
                ),
            )
        })?;
        let expected = task_params_json(params);
        match metadata.get("task_params") {
            Some(found) if *found != expected => Err(self.episode_error(
                index,
                "task_params",
                format!(
                    "task_params is {found}, but the code's {} task {task} has {expected}",
                    self.suite
                ),
            )),
            _ => Ok(task),
        }
    }
}

/// `what` from the metadata when it has it, else from the option; both
/// must agree.
fn agreed<T: PartialEq + std::fmt::Display + Copy>(
    check: &ImportCheck<'_>,
    field: &str,
    stated: Option<T>,
    given: Option<T>,
    flag: &str,
) -> Result<Option<T>, DataError> {
    match (stated, given) {
        (Some(stated), Some(given)) if stated != given => Err(check.dataset_error(
            field,
            format!("{field} is {stated}, but {flag} {given} was given"),
        )),
        (stated, given) => Ok(stated.or(given)),
    }
}

/// The datasets (one per task) one bundle holds.
fn read_import_bundle(
    path: &Path,
    options: &ImportOptions,
) -> Result<Vec<(String, Dataset)>, DataError> {
    let read_error = |detail: String| DataError::MinariToolFailed {
        script: path.to_path_buf(),
        action: "import",
        status: "its bundle is unreadable".to_string(),
        detail,
    };
    let bytes = fs::read(path).map_err(|e| read_error(e.to_string()))?;
    let (_, header) = SafeTensors::read_metadata(&bytes).map_err(|e| read_error(e.to_string()))?;
    let header: ImportHeader = header
        .metadata()
        .as_ref()
        .and_then(|m| m.get(BUNDLE_KEY))
        .ok_or_else(|| read_error(format!("no header key {BUNDLE_KEY:?}")))
        .and_then(|json| serde_json::from_str(json).map_err(|e| read_error(e.to_string())))?;
    let tensors = SafeTensors::deserialize(&bytes).map_err(|e| read_error(e.to_string()))?;
    let suite = options.suite;
    let check = ImportCheck {
        dataset: header.dataset_id.clone(),
        tensors,
        suite,
        info: suite.info(),
    };
    let stated = match header.metadata.get("prompt_diffuser") {
        Some(value) => Some(export_metadata(&check, value)?),
        None => None,
    };
    agreed(
        &check,
        "prompt_diffuser.suite",
        stated.as_ref().map(|m| m.suite),
        Some(suite),
        "--suite",
    )?;
    let info = check.info;
    check.space(
        "observation_space",
        &header.observation_space,
        info.obs_dim,
        "obs_dim",
    )?;
    check.space(
        "action_space",
        &header.action_space,
        info.act_dim,
        "act_dim",
    )?;
    if header.episodes.is_empty() {
        return Err(check.dataset_error("episodes", "it holds no episodes".to_string()));
    }
    let quality = agreed(
        &check,
        "prompt_diffuser.quality",
        stated.as_ref().map(|m| m.quality),
        options.quality,
        "--quality",
    )?
    .ok_or_else(|| {
        check.dataset_error(
            "quality",
            "its metadata has no prompt_diffuser.quality (it was not made by `pd data export`): give --quality".to_string(),
        )
    })?;
    let mut by_task: BTreeMap<usize, Vec<(usize, Episode)>> = BTreeMap::new();
    for (index, episode) in header.episodes.iter().enumerate() {
        let task = check.task(index, &episode.metadata, options.task)?;
        by_task
            .entry(task)
            .or_default()
            .push((index, check.episode(index)?));
    }
    let mut datasets = Vec::new();
    match stated {
        Some(stated) => {
            let mut covered = 0;
            for (position, file) in stated.files.iter().enumerate() {
                let field = format!("prompt_diffuser.files[{position}]");
                let range = file.first_episode..file.first_episode + file.episodes;
                let episodes = by_task.remove(&file.task).unwrap_or_default();
                if episodes.iter().map(|(i, _)| *i).ne(range.clone()) {
                    return Err(check.dataset_error(
                        &field,
                        format!(
                            "{field} lists episodes {} to {} for task {}, but the episodes of task {} are {:?}",
                            range.start,
                            range.end.saturating_sub(1),
                            file.task,
                            file.task,
                            episodes.iter().map(|(i, _)| *i).collect::<Vec<_>>()
                        ),
                    ));
                }
                covered += file.episodes;
                let key = DatasetKey::new(suite, file.task, quality);
                let dataset = build(
                    &check,
                    key,
                    &file.metadata.generator,
                    file.metadata.seed,
                    episodes,
                )?;
                restored_as_stated(&check, &field, &dataset, &file.metadata)?;
                datasets.push((check.dataset.clone(), dataset));
            }
            if covered != header.episodes.len() || !by_task.is_empty() {
                return Err(check.dataset_error(
                    "prompt_diffuser.files",
                    format!(
                        "prompt_diffuser.files lists {covered} episodes of tasks {:?}, but the dataset has {} (tasks {:?} are not listed)",
                        stated.files.iter().map(|f| f.task).collect::<Vec<_>>(),
                        header.episodes.len(),
                        by_task.keys().collect::<Vec<_>>()
                    ),
                ));
            }
        }
        None => {
            let generator = foreign_generator(&header);
            for (task, episodes) in by_task {
                let key = DatasetKey::new(suite, task, quality);
                let dataset = build(&check, key, &generator, options.seed.unwrap_or(0), episodes)?;
                datasets.push((check.dataset.clone(), dataset));
            }
        }
    }
    Ok(datasets)
}

/// The `prompt_diffuser` metadata of an export, its versions checked first.
fn export_metadata(check: &ImportCheck<'_>, value: &Value) -> Result<ExportMetadata, DataError> {
    let bad = |field: &str, problem: String| check.dataset_error(field, problem);
    let layout = value.get("layout_version").and_then(Value::as_u64);
    if layout != Some(u64::from(LAYOUT_VERSION)) {
        return Err(bad(
            "prompt_diffuser.layout_version",
            format!(
                "prompt_diffuser.layout_version is {}, this code reads {LAYOUT_VERSION}: export it again with this version of `pd data export`",
                value.get("layout_version").unwrap_or(&Value::Null)
            ),
        ));
    }
    let files = value.get("files").and_then(Value::as_array);
    for (index, file) in files.into_iter().flatten().enumerate() {
        let version = file
            .pointer("/metadata/format_version")
            .and_then(Value::as_u64);
        if version != Some(u64::from(FORMAT_VERSION)) {
            return Err(bad(
                "prompt_diffuser.files",
                format!(
                    "prompt_diffuser.files[{index}].metadata.format_version is {}, this code reads version {FORMAT_VERSION}",
                    file.pointer("/metadata/format_version")
                        .unwrap_or(&Value::Null)
                ),
            ));
        }
    }
    let stated: ExportMetadata = serde_json::from_value(value.clone()).map_err(|e| {
        bad(
            "prompt_diffuser",
            format!("prompt_diffuser is not what `pd data export` writes: {e}"),
        )
    })?;
    for (index, file) in stated.files.iter().enumerate() {
        let found = file.metadata.key();
        let expected = DatasetKey::new(stated.suite, file.task, stated.quality);
        if found != expected {
            return Err(bad(
                "prompt_diffuser.files",
                format!(
                    "prompt_diffuser.files[{index}].metadata holds {found}, expected {expected}"
                ),
            ));
        }
    }
    Ok(stated)
}

/// The generator of a dataset `pd data export` did not make: Minari, and
/// what its metadata says of where the data came from.
fn foreign_generator(header: &ImportHeader) -> Generator {
    let mut settings = serde_json::Map::new();
    settings.insert("dataset_id".to_string(), json!(header.dataset_id));
    for key in [
        "algorithm_name",
        "author",
        "code_permalink",
        "minari_version",
    ] {
        if let Some(value) = header.metadata.get(key) {
            settings.insert(key.to_string(), value.clone());
        }
    }
    Generator {
        name: "minari".to_string(),
        settings: Value::Object(settings),
    }
}

/// The dataset of one task's episodes (`(index in the Minari dataset,
/// episode)`), its errors naming the Minari episode.
fn build(
    check: &ImportCheck<'_>,
    key: DatasetKey,
    generator: &Generator,
    seed: u64,
    episodes: Vec<(usize, Episode)>,
) -> Result<Dataset, DataError> {
    let (indices, episodes): (Vec<usize>, Vec<Episode>) = episodes.into_iter().unzip();
    Dataset::from_episodes(key, generator.clone(), seed, &episodes).map_err(|e| match e {
        DataError::InvalidEpisode {
            episode, problem, ..
        } => {
            let field = match &problem {
                crate::EpisodeProblem::WrongSize { field, .. }
                | crate::EpisodeProblem::NonFinite { field, .. } => field,
                _ => "rewards",
            };
            check.episode_error(indices[episode], field, problem.to_string())
        }
        other => other,
    })
}

/// An exported file comes back as it was: its task parameters (the
/// code's), its episode count and its returns.
fn restored_as_stated(
    check: &ImportCheck<'_>,
    field: &str,
    dataset: &Dataset,
    stated: &DatasetMetadata,
) -> Result<(), DataError> {
    let built = dataset.metadata();
    if built.task_params != stated.task_params {
        return Err(check.dataset_error(
            field,
            format!(
                "{field}.metadata.task_params is {}, but the code's {} task {} has {}",
                stated.task_params, built.suite, built.task, built.task_params
            ),
        ));
    }
    if built.episodes != stated.episodes || stated.returns.per_episode.len() != built.episodes {
        return Err(check.dataset_error(
            field,
            format!(
                "{field}.metadata lists {} episodes ({} returns), but the dataset has {} of task {}",
                stated.episodes,
                stated.returns.per_episode.len(),
                built.episodes,
                built.task
            ),
        ));
    }
    match stated.returns.disagreement(&built.returns) {
        Some((name, found, computed)) => Err(check.dataset_error(
            field,
            format!("{field}.metadata.returns.{name} is {found}, but the rewards give {computed}"),
        )),
        None => Ok(()),
    }
}
