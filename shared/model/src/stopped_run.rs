//! A training run's state on disk, so that a run stopped part-way (killed,
//! out of time) goes on where it stopped and ends with the bytes an
//! unbroken run writes. One safetensors file, written whole or not at all:
//! the trained variables (`weights/<name>`), AdamW's moments
//! (`first_moment/<name>`, `second_moment/<name>`) and the trainer's own
//! bookkeeping (settings, step, random stream, report window) as JSON under
//! the header's `stopped_run` key. Prompt-DT's pre-training and the
//! diffuser's pre-training and tuning save and resume through it.

use std::path::Path;
use std::time::{Duration, Instant};

use candle_core::{Device, Var};
use candle_nn::VarMap;
use rand_chacha::ChaCha8Rng;
use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};

use crate::ModelError;
use crate::checkpoint::write_safetensors;
use pd_numerics::adamw::{AdamW, AdamWState};

/// A stopped run's file, in the folder its checkpoint is written to.
pub const STOPPED_RUN_FILE: &str = "stopped-run.safetensors";

/// How often a run saves its state, at the least.
const SAVE_EVERY: Duration = Duration::from_secs(60);

/// When a run saves its state: at least every minute while it goes on,
/// and once more when it returns before its last step.
pub(crate) struct SaveClock {
    saved: Instant,
}

impl SaveClock {
    pub(crate) fn start() -> SaveClock {
        SaveClock {
            saved: Instant::now(),
        }
    }

    /// Whether to save now, `done` steps into a call that runs to `until`
    /// of the run's `steps` (the clock restarts when it says yes).
    pub(crate) fn due(&mut self, done: usize, until: usize, steps: usize) -> bool {
        let due = if done == until {
            until < steps
        } else {
            self.saved.elapsed() >= SAVE_EVERY
        };
        if due {
            self.saved = Instant::now();
        }
        due
    }
}

/// What a trainer keeps besides its tensors.
pub(crate) trait RunState: Serialize + DeserializeOwned {
    /// Why the `saved` state cannot go on as the run that `self` describes, if it cannot.
    fn refusal(&self, saved: &Self) -> Option<String>;
    /// The steps the optimiser had taken (its bias correction).
    fn optimiser_steps(&self) -> usize;
}

/// Which run a stopped run was: what must match for it to go on.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub(crate) struct RunOf<T> {
    pub code_version: String,
    pub training: T,
    pub tasks: Vec<usize>,
}

impl<T: PartialEq + Serialize> RunOf<T> {
    /// Why the `saved` run is not this one, if it is not.
    pub(crate) fn refusal(&self, saved: &RunOf<T>) -> Option<String> {
        if saved.code_version != self.code_version {
            Some(format!(
                "stopped by {}, this is {}",
                saved.code_version, self.code_version
            ))
        } else if saved.training != self.training {
            Some(format!(
                "a run of other settings ({}): run it with those to go on",
                differing_fields(&saved.training, &self.training)
            ))
        } else if saved.tasks != self.tasks {
            Some(format!(
                "a run on tasks {:?}, not {:?}",
                saved.tasks, self.tasks
            ))
        } else {
            None
        }
    }
}

/// The top-level fields where `saved` and `here` differ, as `field: saved → here`.
fn differing_fields<T: Serialize>(saved: &T, here: &T) -> String {
    let value = |v: &T| serde_json::to_value(v).expect("plain data serialises");
    let (saved, here) = (value(saved), value(here));
    let (serde_json::Value::Object(saved), serde_json::Value::Object(here)) = (&saved, &here)
    else {
        return format!("{saved} → {here}");
    };
    let names: std::collections::BTreeSet<&String> = saved.keys().chain(here.keys()).collect();
    let missing = serde_json::Value::Null;
    names
        .into_iter()
        .filter_map(|name| {
            let (was, is) = (
                saved.get(name).unwrap_or(&missing),
                here.get(name).unwrap_or(&missing),
            );
            (was != is).then(|| format!("{name}: {was} there, {is} here"))
        })
        .collect::<Vec<_>>()
        .join(", ")
}

/// The trained variables of `varmap` and their names, in name order: the
/// optimiser's moments, the saved state and every sum over the parameters
/// (the clip's norm, the guidance's dot products) follow it, whatever the
/// order of the var map's hash.
pub(crate) fn named_vars(varmap: &VarMap) -> (Vec<String>, Vec<Var>) {
    let mut named: Vec<(String, Var)> = varmap
        .data()
        .lock()
        .expect("the var map is not poisoned")
        .iter()
        .map(|(k, v)| (k.clone(), v.clone()))
        .collect();
    named.sort_by(|a, b| a.0.cmp(&b.0));
    named.into_iter().unzip()
}

/// Writes `vars` (named `names`), `optimiser`'s moments and `state` to `path`.
pub(crate) fn save(
    path: &Path,
    names: &[String],
    vars: &[Var],
    optimiser: &AdamW,
    state: &impl Serialize,
) -> Result<(), ModelError> {
    let moments = optimiser.state()?.moments;
    let mut tensors = std::collections::HashMap::new();
    for ((name, var), (first, second)) in names.iter().zip(vars).zip(moments) {
        tensors.insert(format!("weights/{name}"), var.as_tensor().clone());
        tensors.insert(format!("first_moment/{name}"), first);
        tensors.insert(format!("second_moment/{name}"), second);
    }
    let metadata = std::collections::HashMap::from([(
        "stopped_run".to_string(),
        serde_json::to_string(state).expect("plain data serialises"),
    )]);
    write_safetensors(&tensors, Some(metadata), path)
}

/// The stopped run at `path`, if there is one, put back into `vars` and
/// `optimiser`: its saved state.
/// `Ok(None)` when there is no such file; an error naming what differs
/// when `here.refusal(saved)` has something against it (the file is kept).
pub(crate) fn resume<S: RunState>(
    path: &Path,
    names: &[String],
    vars: &[Var],
    optimiser: &mut AdamW,
    here: &S,
) -> Result<Option<S>, ModelError> {
    let bytes = match std::fs::read(path) {
        Ok(bytes) => bytes,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
        Err(e) => {
            return Err(ModelError::Checkpoint {
                path: path.to_path_buf(),
                reason: format!("could not read it: {e}"),
            });
        }
    };
    let bad = |reason: String| ModelError::Checkpoint {
        path: path.to_path_buf(),
        reason: format!("{reason}; delete it to start the training afresh"),
    };
    let (_, header) = safetensors::SafeTensors::read_metadata(&bytes)
        .map_err(|e| bad(format!("not a stopped run's file ({e})")))?;
    let text = header
        .metadata()
        .as_ref()
        .and_then(|m| m.get("stopped_run"))
        .ok_or_else(|| bad("no stopped_run metadata".into()))?;
    let saved: S = serde_json::from_str(text)
        .map_err(|e| bad(format!("its stopped_run metadata does not parse ({e})")))?;
    if let Some(reason) = here.refusal(&saved) {
        return Err(bad(reason));
    }
    let tensors = candle_core::safetensors::load_buffer(&bytes, &Device::Cpu)?;
    let tensor = |kind: &str, name: &str| {
        tensors
            .get(&format!("{kind}/{name}"))
            .cloned()
            .ok_or_else(|| bad(format!("no tensor '{kind}/{name}'")))
    };
    let mut moments = Vec::with_capacity(vars.len());
    for (name, var) in names.iter().zip(vars) {
        let weights = tensor("weights", name)?;
        if weights.dims() != var.dims() {
            return Err(bad(format!(
                "'weights/{name}' has shape {:?}, the model's is {:?}",
                weights.dims(),
                var.dims()
            )));
        }
        var.set(&weights)?;
        moments.push((
            tensor("first_moment", name)?,
            tensor("second_moment", name)?,
        ));
    }
    optimiser
        .restore(&AdamWState {
            steps: saved.optimiser_steps(),
            moments,
        })
        .map_err(bad)?;
    Ok(Some(saved))
}

/// A random stream's position as a stopped run keeps it (a u128, as text:
/// JSON numbers stop at 2⁵³).
pub(crate) fn stream_position(rng: &ChaCha8Rng) -> String {
    rng.get_word_pos().to_string()
}

/// Puts `rng` back at `position` ([`stream_position`]); `path` is the file it came from.
pub(crate) fn restore_stream(
    rng: &mut ChaCha8Rng,
    position: &str,
    path: &Path,
) -> Result<(), ModelError> {
    let word_pos: u128 = position.parse().map_err(|_| ModelError::Checkpoint {
        path: path.to_path_buf(),
        reason: format!(
            "rng_word_pos '{position}' is not a number; delete it to start the training afresh"
        ),
    })?;
    rng.set_word_pos(word_pos);
    Ok(())
}
