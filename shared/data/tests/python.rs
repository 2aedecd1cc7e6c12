//! Python reads what Rust writes: `safetensors.numpy` loads the file and
//! its metadata, and they agree with the dataset in Rust.

mod common;

use std::path::PathBuf;
use std::process::Command;

use common::{sample_dataset, sample_key, scratch_dir};
use pd_data::dataset_path;

const READ_WITH_NUMPY: &str = r#"
import json, sys
import numpy as np
from safetensors import safe_open
from safetensors.numpy import load_file

path = sys.argv[1]
arrays = load_file(path)
with safe_open(path, framework="np") as f:
    meta = json.loads(f.metadata()["pd"])
print(json.dumps({
    "shapes": {k: list(v.shape) for k, v in arrays.items()},
    "dtypes": {k: str(v.dtype) for k, v in arrays.items()},
    "reward_sum": float(arrays["rewards"].astype(np.float64).sum()),
    "observation_sum": float(arrays["observations"].astype(np.float64).sum()),
    "episode_ends": arrays["episode_ends"].tolist(),
    "timeouts_at": np.flatnonzero(arrays["timeouts"]).tolist(),
    "metadata": meta,
}))
"#;

fn venv_python() -> PathBuf {
    let python = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../.cache/venv/bin/python");
    assert!(
        python.exists(),
        "{} is missing: run `scripts/setup.sh --venv` to make the Python venv",
        python.display()
    );
    python
}

#[test]
fn python_reads_a_written_file() {
    let python = venv_python();
    let dir = scratch_dir("python");
    let dataset = sample_dataset();
    let path = dataset_path(&dir, sample_key());
    dataset.write(&path).unwrap();

    let output = Command::new(&python)
        .arg("-c")
        .arg(READ_WITH_NUMPY)
        .arg(&path)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(
        !stderr.contains("No module named 'safetensors'"),
        "the venv has no safetensors package: run `scripts/setup.sh --venv` (or `{} -m pip install safetensors==0.6.2`)",
        python.display()
    );
    assert!(output.status.success(), "python failed: {stderr}");
    let read: serde_json::Value = serde_json::from_slice(&output.stdout).unwrap();

    let (n, e) = (dataset.num_steps(), dataset.num_episodes());
    assert_eq!(
        read["shapes"],
        serde_json::json!({
            "observations": [n, 20], "actions": [n, 6], "rewards": [n],
            "terminals": [n], "timeouts": [n], "episode_ends": [e],
        })
    );
    assert_eq!(
        read["dtypes"],
        serde_json::json!({
            "observations": "float32", "actions": "float32", "rewards": "float32",
            "terminals": "uint8", "timeouts": "uint8", "episode_ends": "int64",
        })
    );
    let reward_sum: f64 = dataset.rewards().iter().map(|&r| f64::from(r)).sum();
    assert!((read["reward_sum"].as_f64().unwrap() - reward_sum).abs() < 1e-9);
    let observation_sum: f64 = dataset.observations().iter().map(|&o| f64::from(o)).sum();
    assert!(
        (read["observation_sum"].as_f64().unwrap() - observation_sum).abs()
            < 1e-6 * observation_sum.abs()
    );
    assert_eq!(
        read["episode_ends"],
        serde_json::json!(dataset.episode_ends())
    );
    assert_eq!(read["timeouts_at"], serde_json::json!([199]));
    assert_eq!(
        read["metadata"],
        serde_json::to_value(dataset.metadata()).unwrap()
    );
}
