//! Offline datasets of the Prompt Diffuser benchmark.
//!
//! * [`Dataset`]: one safetensors file per (suite, task, [`Quality`]) at
//!   [`dataset_path`] — built from collected [`Episode`]s, written
//!   atomically, loaded with every field checked ([`DataError`] says which
//!   and what to run). [`SuiteManifest`] lists a suite folder's files.
//! * [`StateStats`]: the per-suite state mean and std.
//! * [`SegmentSampler`]: Prompt-DT history segments and tail prompts,
//!   left-padded and normalised, in flat arrays ready for tensors.
//! * [`export_minari`], [`import_minari`]: the datasets in Minari's format
//!   (Farama's successor to D4RL), through Minari's own Python API.
//!
//! # The file
//!
//! | tensor | dtype | shape | meaning |
//! |---|---|---|---|
//! | `observations` | F32 | `[N, obs_dim]` | the observation each action was taken in |
//! | `actions` | F32 | `[N, act_dim]` | |
//! | `rewards` | F32 | `[N]` | |
//! | `terminals` | U8 | `[N]` | 1 on the last step of an episode that terminated |
//! | `timeouts` | U8 | `[N]` | 1 on the last step of an episode that hit the time limit |
//! | `episode_ends` | I64 | `[E]` | exclusive end step of each episode: strictly increasing, the last = N |
//!
//! The safetensors `__metadata__` key `"pd"` holds [`DatasetMetadata`] as a
//! JSON string: `format_version` ([`FORMAT_VERSION`]), `suite`, `task`,
//! `task_params`, `quality`, `generator` {`name`, `settings`}, `seed`,
//! `episodes` and `returns` {`mean`, `std`, `min`, `max`, `per_episode`}.
//!
//! Python reads a file with `safetensors.numpy`:
//!
//! ```python
//! import json
//! from safetensors import safe_open
//! from safetensors.numpy import load_file
//!
//! path = "data/cheetah-vel/task003-expert.safetensors"
//! arrays = load_file(path)           # dict of numpy arrays
//! with safe_open(path, framework="np") as f:
//!     meta = json.loads(f.metadata()["pd"])
//!
//! obs, actions, rewards = arrays["observations"], arrays["actions"], arrays["rewards"]
//! ends = arrays["episode_ends"]      # exclusive end of each episode
//! starts = [0, *ends[:-1]]
//! episodes = [(obs[s:e], actions[s:e], rewards[s:e]) for s, e in zip(starts, ends)]
//! print(meta["suite"], meta["task"], meta["quality"], meta["returns"]["mean"])
//! ```

mod collect;
mod dataset;
mod error;
mod format;
mod layout;
mod manifest;
mod minari;
mod sampling;
mod state_stats;

pub use collect::{
    CollectEvent, CollectPlan, MEDIUM_BAND, collect, find_datasets, in_medium_band, replay_spread,
    share_of_the_way,
};
pub use dataset::{
    Dataset, DatasetMetadata, Episode, FORMAT_VERSION, Generator, ReturnsSummary, Trajectory,
};
pub use error::{DataError, EpisodeProblem};
pub use layout::{DatasetKey, Quality, dataset_file_name, dataset_path, manifest_path, suite_dir};
pub use manifest::{ManifestEntry, SuiteManifest};
pub use minari::{
    DEFAULT_NAMESPACE, ExportedDataset, ImportOptions, ImportedFile, MINARI_VERSION, MinariSource,
    MinariTool, export_minari, import_minari, minari_dataset_id,
};
pub use sampling::{
    HISTORY_LEN, PAD_ACTION, PROMPT_LEN, SegmentBatch, SegmentConfig, SegmentSampler, Segments,
    history_window, prompt_window, rtg_scale,
};
pub use state_stats::{STD_FLOOR, StateStats};
