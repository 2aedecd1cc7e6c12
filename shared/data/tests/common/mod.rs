//! Helpers shared by the dataset tests: scratch folders, hand-made episodes,
//! and rewriting a file's tensors and metadata with the safetensors crate.
#![allow(dead_code)] // each test file uses its own subset

use std::collections::HashMap;
use std::fs;
use std::path::{Path, PathBuf};

use pd_data::{Dataset, DatasetKey, Episode, Generator, Quality};
use pd_sim::Suite;
use safetensors::tensor::TensorView;
use safetensors::{Dtype, SafeTensors};

/// An empty folder of its own for one test, under Cargo's scratch space.
pub fn scratch_dir(name: &str) -> PathBuf {
    let dir = Path::new(env!("CARGO_TARGET_TMPDIR"))
        .join("pd-data")
        .join(format!("{name}-{}", std::process::id()));
    if dir.exists() {
        fs::remove_dir_all(&dir).unwrap();
    }
    fs::create_dir_all(&dir).unwrap();
    dir
}

/// An episode of `len` steps whose values are easy to recognise: reward of
/// step t is `reward_base + t`, observation (t, j) is `t + j / 100`, action
/// (t, j) is `(t + j) % 3 − 1`.
pub fn episode(
    suite: Suite,
    len: usize,
    reward_base: f32,
    terminated: bool,
    truncated: bool,
) -> Episode {
    let info = suite.info();
    Episode {
        observations: (0..len)
            .flat_map(|t| (0..info.obs_dim).map(move |j| t as f32 + j as f32 / 100.0))
            .collect(),
        actions: (0..len)
            .flat_map(|t| (0..info.act_dim).map(move |j| ((t + j) % 3) as f32 - 1.0))
            .collect(),
        rewards: (0..len).map(|t| reward_base + t as f32).collect(),
        terminated,
        truncated,
    }
}

pub fn generator() -> Generator {
    Generator {
        name: "hand-made".to_string(),
        settings: serde_json::json!({ "note": "test data" }),
    }
}

/// cheetah-vel task 3, expert: three episodes of 200 (time limit), 57
/// (terminated) and 1 step.
pub fn sample_key() -> DatasetKey {
    DatasetKey::new(Suite::CheetahVel, 3, Quality::Expert)
}

pub fn sample_dataset() -> Dataset {
    let suite = Suite::CheetahVel;
    let episodes = [
        episode(suite, 200, 0.5, false, true),
        episode(suite, 57, -2.0, true, false),
        episode(suite, 1, 3.0, false, false),
    ];
    Dataset::from_episodes(sample_key(), generator(), 17, &episodes).unwrap()
}

/// One tensor of a safetensors file, owned.
#[derive(Debug, Clone)]
pub struct RawTensor {
    pub dtype: Dtype,
    pub shape: Vec<usize>,
    pub bytes: Vec<u8>,
}

/// The tensors and the `__metadata__` map of a file.
pub struct RawFile {
    pub tensors: HashMap<String, RawTensor>,
    pub metadata: Option<HashMap<String, String>>,
}

impl RawFile {
    pub fn read(path: &Path) -> RawFile {
        let bytes = fs::read(path).unwrap();
        let (_, header) = SafeTensors::read_metadata(&bytes).unwrap();
        let file = SafeTensors::deserialize(&bytes).unwrap();
        let tensors = file
            .tensors()
            .into_iter()
            .map(|(name, view)| {
                (
                    name,
                    RawTensor {
                        dtype: view.dtype(),
                        shape: view.shape().to_vec(),
                        bytes: view.data().to_vec(),
                    },
                )
            })
            .collect();
        RawFile {
            tensors,
            metadata: header.metadata().clone(),
        }
    }

    pub fn write(&self, path: &Path) {
        let views: Vec<(String, TensorView<'_>)> = self
            .tensors
            .iter()
            .map(|(name, t)| {
                (
                    name.clone(),
                    TensorView::new(t.dtype, t.shape.clone(), &t.bytes).unwrap(),
                )
            })
            .collect();
        fs::write(
            path,
            safetensors::serialize(views, self.metadata.clone()).unwrap(),
        )
        .unwrap();
    }

    /// The `"pd"` metadata, parsed.
    pub fn pd_metadata(&self) -> serde_json::Value {
        serde_json::from_str(&self.metadata.as_ref().unwrap()["pd"]).unwrap()
    }

    pub fn set_pd_metadata(&mut self, value: &serde_json::Value) {
        self.metadata
            .as_mut()
            .unwrap()
            .insert("pd".to_string(), value.to_string());
    }

    pub fn tensor(&mut self, name: &str) -> &mut RawTensor {
        self.tensors.get_mut(name).unwrap()
    }
}

/// Writes the sample dataset to `dir`, edits it, and returns its path.
pub fn corrupted(dir: &Path, edit: impl FnOnce(&mut RawFile)) -> PathBuf {
    let path = pd_data::dataset_path(dir, sample_key());
    sample_dataset().write(&path).unwrap();
    let mut raw = RawFile::read(&path);
    edit(&mut raw);
    raw.write(&path);
    path
}
