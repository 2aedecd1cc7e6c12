//! The errors of the harness: each keeps the error of the crate it came
//! from, and names the cell, model or file it stopped at and what to run.

use std::path::PathBuf;

use pd_model::ModelError;
use pd_sim::Suite;

use crate::template::TemplateError;

/// The model errors of a step are boxed: they would double the size of every result.
#[derive(Debug, thiserror::Error)]
pub enum HarnessError {
    #[error(transparent)]
    Protocol(#[from] pd_protocol::ProtocolError),
    #[error(transparent)]
    Env(#[from] pd_env::EnvError),
    #[error(transparent)]
    Policy(#[from] pd_policy::PolicyError),
    #[error(transparent)]
    Prompt(#[from] pd_prompt::PromptError),
    #[error(transparent)]
    Data(#[from] pd_data::DataError),
    #[error(transparent)]
    Model(#[from] ModelError),
    #[error(transparent)]
    MissingCheckpoint(#[from] MissingCheckpoint),
    /// The report's code and one of its templates disagree.
    #[error(transparent)]
    Template(#[from] TemplateError),
    #[error("cannot read {}: {source}", path.display())]
    Read {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("could not write {}: {source}", path.display())]
    Write {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("could not remove {}: {source}", path.display())]
    Remove {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("evaluation: nothing to evaluate: give at least one task, one episode and one seed")]
    NothingToEvaluate,
    #[error("evaluation: {tasks} tasks do not fit a batch of at most {max} environments")]
    TooManyTasks { tasks: usize, max: usize },
    /// Pre-training the generator in the folder `generator` (`diffuser`, `vae-k40`, ...).
    #[error("pre-training the {suite} {generator}: {source}")]
    Pretraining {
        suite: Suite,
        generator: String,
        source: Box<ModelError>,
    },
    /// Making the copy of the suite's Prompt-DT that reads `prompt_len` prompt tokens.
    #[error("the {suite} Prompt-DT read with K* = {prompt_len}: {source}")]
    PromptLength {
        suite: Suite,
        prompt_len: usize,
        source: Box<ModelError>,
    },
    /// A cell's tuning by `method` (its name, as in the cell's file name).
    #[error("{method} {suite} task {task} seed {seed}: {source}")]
    Tuning {
        method: &'static str,
        suite: Suite,
        task: usize,
        seed: u64,
        source: Box<ModelError>,
    },
    #[error("{}: not a cell result of `pd experiment`: {source}; delete it and run the experiment again", path.display())]
    NotACellResult {
        path: PathBuf,
        source: serde_json::Error,
    },
    #[error("{} holds no cell results: run `pd experiment NAME --out {}` first", dir.display(), dir.display())]
    NoResults { dir: PathBuf },
    #[error("cannot read the plots' font {}: {source}; run scripts/setup.sh to fetch DejaVu Sans", path.display())]
    FontUnreadable {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{} is not a TrueType font: run scripts/setup.sh to fetch DejaVu Sans", path.display())]
    NotAFont { path: PathBuf },
    #[error("probing the {suite} Prompt-DT: {source}")]
    Probe {
        suite: Suite,
        source: Box<ModelError>,
    },
    #[error("the denoising plot of {suite}: {source}")]
    Denoising {
        suite: Suite,
        source: pd_protocol::ProtocolError,
    },
    #[error("drawing {}: {source}", path.display())]
    Plot {
        path: PathBuf,
        source: Box<dyn std::error::Error + Send + Sync>,
    },
}

/// A model a suite's cells need that the checkpoint root does not hold.
/// Kept by the suite's models until a cell that needs it runs (only
/// MT-ORL's cells need MT-ORL), so it is its own error, cloneable.
#[derive(Debug, Clone, thiserror::Error)]
#[error("{suite} has no {model} checkpoint at {}: make one with `{command} --out {}`", dir.display(), dir.display())]
pub struct MissingCheckpoint {
    pub suite: Suite,
    /// `prompt-dt` or `mt-orl`.
    pub model: &'static str,
    pub dir: PathBuf,
    /// The command that makes it, but for its `--out`.
    pub command: String,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn messages_name_the_cell_the_file_and_what_to_run() {
        let missing = MissingCheckpoint {
            suite: Suite::Reach,
            model: "mt-orl",
            dir: PathBuf::from("ckpt/reach/mt-orl"),
            command: "pd train dt --suite reach --scale cpu --method mt-orl --data datasets".into(),
        };
        assert_eq!(
            HarnessError::from(missing).to_string(),
            "reach has no mt-orl checkpoint at ckpt/reach/mt-orl: make one with `pd train dt --suite reach --scale cpu --method mt-orl --data datasets --out ckpt/reach/mt-orl`"
        );
        let tuning = HarnessError::Tuning {
            method: "adaptor",
            suite: Suite::CheetahVel,
            task: 2,
            seed: 1,
            source: Box::new(ModelError::Width {
                what: "state",
                found: 3,
                expected: 20,
            }),
        };
        assert_eq!(
            tuning.to_string(),
            "adaptor cheetah-vel task 2 seed 1: state: 3 values, expected 20"
        );
        assert!(
            std::error::Error::source(&tuning).is_some(),
            "the model error is kept"
        );
    }
}
