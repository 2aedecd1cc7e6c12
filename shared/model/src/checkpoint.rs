//! Checkpoint files of every model here: a folder with the weights
//! (`model.safetensors`) and a `config.json`, each written whole or not at
//! all (pd-numerics' atomic writes).

use std::collections::HashMap;
use std::path::Path;

use candle_core::Tensor;
use candle_nn::VarMap;
use pd_numerics::safetensors_file::SafetensorsWriteError;
use serde::Serialize;

use crate::ModelError;

pub(crate) const WEIGHTS_FILE: &str = "model.safetensors";
pub(crate) const CONFIG_FILE: &str = "config.json";

/// Writes `varmap`'s tensors and `checkpoint` into `out`, each file whole or not at all.
pub(crate) fn save_checkpoint(
    varmap: &VarMap,
    checkpoint: &impl Serialize,
    out: &Path,
) -> Result<(), ModelError> {
    save_tensors(&varmap_tensors(varmap), checkpoint, out)
}

/// The tensors of `varmap` by name.
pub(crate) fn varmap_tensors(varmap: &VarMap) -> HashMap<String, Tensor> {
    varmap
        .data()
        .lock()
        .expect("the var map is not poisoned")
        .iter()
        .map(|(k, v)| (k.clone(), v.as_tensor().clone()))
        .collect()
}

/// Writes `tensors` and `checkpoint` into `out`, each file whole or not at all.
pub(crate) fn save_tensors(
    tensors: &HashMap<String, Tensor>,
    checkpoint: &impl Serialize,
    out: &Path,
) -> Result<(), ModelError> {
    write_safetensors(tensors, None, &out.join(WEIGHTS_FILE))?;
    write_config(checkpoint, out)
}

/// Writes `tensors` (and `metadata`, the header's strings) as safetensors at `path`, whole or not at all.
pub(crate) fn write_safetensors(
    tensors: &HashMap<String, Tensor>,
    metadata: Option<HashMap<String, String>>,
    path: &Path,
) -> Result<(), ModelError> {
    pd_numerics::safetensors_file::write_safetensors(
        path,
        tensors.iter().map(|(k, v)| (k.as_str(), v)),
        metadata,
    )
    .map_err(|e| match e {
        SafetensorsWriteError::Io(source) => ModelError::Write {
            path: path.to_path_buf(),
            source,
        },
        SafetensorsWriteError::Encode(reason) => ModelError::Checkpoint {
            path: path.to_path_buf(),
            reason,
        },
    })
}

/// Writes `checkpoint` as `out/config.json`, whole or not at all.
pub(crate) fn write_config(checkpoint: &impl Serialize, out: &Path) -> Result<(), ModelError> {
    let config = out.join(CONFIG_FILE);
    let mut json = serde_json::to_vec_pretty(checkpoint).expect("plain data serialises");
    json.push(b'\n');
    pd_numerics::atomic::write_atomically(&config, &json).map_err(|source| ModelError::Write {
        path: config,
        source,
    })
}

/// The JSON at `path`; `hint` says what to run when it is missing.
pub(crate) fn read_json<T: serde::de::DeserializeOwned>(
    path: &Path,
    hint: &str,
) -> Result<T, ModelError> {
    let text = std::fs::read_to_string(path).map_err(|e| ModelError::Checkpoint {
        path: path.to_path_buf(),
        reason: format!("{e}: {hint}"),
    })?;
    serde_json::from_str(&text).map_err(|e| ModelError::Checkpoint {
        path: path.to_path_buf(),
        reason: e.to_string(),
    })
}
