//! The trained SAC policy: acting, sampling, rollouts, and its file.

use std::collections::HashMap;
use std::path::Path;
use std::sync::Arc;

use candle_core::{Device, Tensor};
use pd_sim::Env;
use pd_sim::RobotModel;
use pd_sim::{Suite, TaskParams};
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use serde::{Deserialize, Serialize};

use crate::ExpertError;

use super::config::expert_name;
use super::networks::{LOG_STD_MAX, LOG_STD_MIN, goal_features, input_dim, network_input};
use super::training::{EpisodeStats, candle_error, write_f32_tensors};

/// A trained SAC policy acting deterministically (the mean action): the
/// expert of data collection. Holds only the actor.
#[derive(Debug, Clone)]
pub struct SacPolicy {
    pub(super) suite: Suite,
    pub(super) act_dim: usize,
    pub(super) layers: Vec<(Tensor, Tensor)>,
    pub(super) steps: usize,
}

#[derive(Serialize, Deserialize)]
struct PolicyMetadata {
    suite: Suite,
    act_dim: usize,
    steps: usize,
}

impl SacPolicy {
    /// The environment steps its training took.
    pub fn steps(&self) -> usize {
        self.steps
    }

    pub fn suite(&self) -> Suite {
        self.suite
    }

    /// The action for observation `obs` in the task of `params`: the
    /// policy's mean.
    pub fn act(&self, obs: &[f64], params: &TaskParams) -> Result<Vec<f64>, ExpertError> {
        let mean = || {
            self.forward(obs, params)?
                .narrow(1, 0, self.act_dim)?
                .tanh()?
                .flatten_all()?
                .to_vec1::<f32>()
        };
        Ok(mean()
            .map_err(candle_error)?
            .into_iter()
            .map(f64::from)
            .collect())
    }

    /// An action drawn from the policy as the learner explored with it:
    /// tanh of the Gaussian with the network's mean and standard deviation.
    pub fn sample(
        &self,
        obs: &[f64],
        params: &TaskParams,
        rng: &mut ChaCha8Rng,
    ) -> Result<Vec<f64>, ExpertError> {
        let out = self
            .forward(obs, params)
            .and_then(|h| h.flatten_all()?.to_vec1::<f32>())
            .map_err(candle_error)?;
        let (mean, raw) = out.split_at(self.act_dim);
        let half_range = 0.5 * (LOG_STD_MAX - LOG_STD_MIN);
        Ok(mean
            .iter()
            .zip(raw)
            .map(|(&m, &r)| {
                let log_std = LOG_STD_MIN + half_range * (f64::from(r).tanh() + 1.0);
                (f64::from(m) + log_std.exp() * rng.sample::<f64, _>(StandardNormal)).tanh()
            })
            .collect())
    }

    /// The network's raw outputs, [1, 2·act_dim]: the means, then the
    /// unsquashed log standard deviations.
    fn forward(&self, obs: &[f64], params: &TaskParams) -> candle_core::Result<Tensor> {
        let input = network_input(obs, &goal_features(params));
        let mut h = Tensor::from_slice(&input, (1, input.len()), &Device::Cpu)?;
        for (i, (w, b)) in self.layers.iter().enumerate() {
            h = h.matmul(w)?.broadcast_add(b)?;
            if i + 1 < self.layers.len() {
                h = h.relu()?;
            }
        }
        Ok(h)
    }

    /// One episode of `task` from reset seed `seed`.
    pub fn rollout(
        &self,
        model: &Arc<RobotModel>,
        suite: Suite,
        task: usize,
        seed: u64,
    ) -> Result<EpisodeStats, ExpertError> {
        let mut env = Env::with_model(model.clone(), suite, task)?;
        let mut obs = env.reset(seed);
        let (mut total, mut steps, mut upright) = (0.0, 0, 0);
        loop {
            let step = env.step(&self.act(&obs, &env.spec().params)?)?;
            total += step.reward;
            steps += 1;
            if suite.info().robot.uprightness(&env.state().qpos) > 0.0 {
                upright += 1;
            }
            if step.terminated || step.truncated {
                return Ok(EpisodeStats {
                    episode_return: total,
                    steps,
                    upright_share: upright as f64 / steps as f64,
                    terminated: step.terminated,
                });
            }
            obs = step.obs;
        }
    }

    pub fn save(&self, path: &Path) -> Result<(), ExpertError> {
        let mut tensors = Vec::new();
        for (i, (w, b)) in self.layers.iter().enumerate() {
            for (kind, t) in [("w", w), ("b", b)] {
                let data = t
                    .flatten_all()
                    .and_then(|t| t.to_vec1::<f32>())
                    .map_err(candle_error)?;
                tensors.push((format!("actor.{i}.{kind}"), t.dims().to_vec(), data));
            }
        }
        let metadata = PolicyMetadata {
            suite: self.suite,
            act_dim: self.act_dim,
            steps: self.steps,
        };
        write_f32_tensors(
            path,
            &tensors,
            HashMap::from([(
                "sac_policy".to_string(),
                serde_json::to_string(&metadata).expect("plain data serialises"),
            )]),
        )
    }

    /// Loads a policy saved by [`SacPolicy::save`] and checks it fits `suite`.
    pub fn load(path: &Path, suite: Suite) -> Result<SacPolicy, ExpertError> {
        let bad = |reason: String| ExpertError::BadCheckpoint {
            path: path.to_path_buf(),
            reason,
        };
        let bytes = std::fs::read(path).map_err(|e| match e.kind() {
            std::io::ErrorKind::NotFound => ExpertError::MissingExpert {
                path: path.to_path_buf(),
                suite: suite.name(),
            },
            _ => bad(e.to_string()),
        })?;
        let (_, header) =
            safetensors::SafeTensors::read_metadata(&bytes).map_err(|e| bad(e.to_string()))?;
        let metadata: PolicyMetadata = header
            .metadata()
            .as_ref()
            .and_then(|m| m.get("sac_policy"))
            .ok_or_else(|| bad("no 'sac_policy' metadata: not a policy file".into()))
            .and_then(|json| {
                serde_json::from_str(json).map_err(|e| bad(format!("metadata: {e}")))
            })?;
        if expert_name(metadata.suite) != expert_name(suite)
            || metadata.act_dim != suite.info().act_dim
        {
            return Err(bad(format!(
                "it is a {} policy, not one for {}",
                metadata.suite, suite
            )));
        }
        let file = safetensors::SafeTensors::deserialize(&bytes).map_err(|e| bad(e.to_string()))?;
        let mut layers = Vec::new();
        let mut expected_inputs = input_dim(suite)?;
        for i in 0..3 {
            let mut pair = Vec::new();
            for kind in ["w", "b"] {
                let name = format!("actor.{i}.{kind}");
                let view = file
                    .tensor(&name)
                    .map_err(|e| bad(format!("{name}: {e}")))?;
                if view.dtype() != safetensors::Dtype::F32 {
                    return Err(bad(format!("{name} is {:?}, expected F32", view.dtype())));
                }
                let data: Vec<f32> = view
                    .data()
                    .chunks_exact(4)
                    .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                    .collect();
                if data.iter().any(|x| !x.is_finite()) {
                    return Err(bad(format!("{name} holds a non-finite value")));
                }
                pair.push(
                    Tensor::from_vec(data, view.shape(), &Device::Cpu).map_err(candle_error)?,
                );
            }
            let (w, b) = (pair.remove(0), pair.remove(0));
            let dims = w.dims().to_vec();
            if dims.len() != 2 || dims[0] != expected_inputs || b.dims() != [dims[1]] {
                return Err(bad(format!(
                    "layer {i} has weights {:?} and bias {:?}, expected [{expected_inputs}, _] and [_]",
                    dims,
                    b.dims()
                )));
            }
            expected_inputs = dims[1];
            layers.push((w, b));
        }
        if expected_inputs != 2 * metadata.act_dim {
            return Err(bad(format!(
                "the last layer has {expected_inputs} outputs, expected {}",
                2 * metadata.act_dim
            )));
        }
        Ok(SacPolicy {
            suite,
            act_dim: metadata.act_dim,
            layers,
            steps: metadata.steps,
        })
    }
}
