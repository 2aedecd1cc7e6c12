//! What the diffuser and VAE tests share: the committed cheetah-vel
//! Prompt-DT and few-shot data they run against.

// Each test binary uses its own subset of these helpers.
#![allow(dead_code)]

use std::path::{Path, PathBuf};

use pd_data::Dataset;

pub fn repo() -> &'static Path {
    Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/../.."))
}

pub fn plm_dir() -> PathBuf {
    repo().join("data/checkpoints/cheetah-vel/prompt-dt")
}

pub fn fewshot_task2() -> Dataset {
    Dataset::load(
        &repo().join("data/fewshot/cheetah-vel/task002-expert.safetensors"),
        None,
    )
    .unwrap()
}
