//! SAC's learner and its loop: the updates, the workers that step the
//! environments, checkpoints, snapshots and their resumption.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use candle_core::{DType, Device, Tensor, Var};
use pd_numerics::adam::Adam;
use pd_numerics::atomic::write_atomically;
use pd_numerics::safetensors_file::{RawTensor, SafetensorsWriteError, write_safetensors};
use pd_sim::RobotModel;
use pd_sim::Suite;
use pd_sim::{Env, RewardTerms};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::ExpertError;
use crate::mlp::{Grad, Mlp};

use super::config::SacConfig;
use super::networks::{Actor, goal_features, network_input, normal, q_vars};
use super::policy::SacPolicy;
use super::replay::{ReplayBuffer, Transition, goal_reward};

/// What a running training reports.
#[derive(Debug, Clone)]
pub enum SacEvent {
    /// Every 1000 steps: the averages since the last report.
    Progress {
        step: usize,
        total_steps: usize,
        steps_per_s: f64,
        q_loss: f64,
        actor_loss: f64,
        alpha: f64,
        episode_return: Option<f64>,
    },
    /// The deterministic policy's return on each test task.
    Eval {
        step: usize,
        returns: Vec<(usize, f64)>,
    },
    Checkpoint {
        step: usize,
        path: PathBuf,
    },
    Resumed {
        step: usize,
    },
}

/// The learner: networks, optimisers and the replay buffer.
pub struct Sac {
    config: SacConfig,
    actor: Actor,
    q: [Mlp; 2],
    q_target: [Mlp; 2],
    log_alpha: Var,
    actor_opt: Adam,
    q_opt: Adam,
    alpha_opt: Adam,
    buffer: ReplayBuffer,
    step: usize,
}

const CHECKPOINT_FILE: &str = "checkpoint.safetensors";
const POLICY_FILE: &str = "policy.safetensors";
const SNAPSHOT_DIR: &str = "snapshots";

/// Where a run in `dir` keeps its policy as it was after `step` steps.
pub fn snapshot_path(dir: &Path, step: usize) -> PathBuf {
    dir.join(SNAPSHOT_DIR).join(snapshot_name(step))
}

fn snapshot_name(step: usize) -> String {
    format!("policy-{step:07}.safetensors")
}

/// The policy snapshots in `folder` (a run's `snapshots/` or an installed
/// history), by step; an error when there are none.
pub fn snapshots(folder: &Path) -> Result<Vec<(usize, PathBuf)>, ExpertError> {
    let missing = || ExpertError::MissingHistory {
        path: folder.to_path_buf(),
    };
    let entries = std::fs::read_dir(folder).map_err(|_| missing())?;
    let mut found = Vec::new();
    for entry in entries.flatten() {
        let path = entry.path();
        let step = path.file_name().and_then(|n| n.to_str()).and_then(|n| {
            n.strip_prefix("policy-")?
                .strip_suffix(".safetensors")?
                .parse()
                .ok()
        });
        if let Some(step) = step {
            found.push((step, path));
        }
    }
    if found.is_empty() {
        return Err(missing());
    }
    found.sort();
    Ok(found)
}

/// Copies a run's snapshots into `folder`, the history the replay datasets
/// are rolled out from; snapshots of an earlier run there are removed first,
/// so one history never mixes two runs.
pub fn install_snapshots(run_dir: &Path, folder: &Path) -> Result<usize, ExpertError> {
    let found = snapshots(&run_dir.join(SNAPSHOT_DIR))?;
    for (_, stale) in snapshots(folder).unwrap_or_default() {
        std::fs::remove_file(&stale).map_err(|source| ExpertError::Write {
            path: stale,
            source,
        })?;
    }
    for (step, path) in &found {
        let bytes = std::fs::read(path).map_err(|e| ExpertError::BadCheckpoint {
            path: path.clone(),
            reason: e.to_string(),
        })?;
        let target = folder.join(snapshot_name(*step));
        write_atomically(&target, &bytes).map_err(|source| ExpertError::Write {
            path: target,
            source,
        })?;
    }
    Ok(found.len())
}

impl Sac {
    pub fn new(config: SacConfig) -> Result<Sac, ExpertError> {
        let buffer = ReplayBuffer::new(config.buffer_size, config.suite)?;
        Sac::build(config, buffer).map_err(candle_error)
    }

    fn build(config: SacConfig, buffer: ReplayBuffer) -> candle_core::Result<Sac> {
        let info = config.suite.info();
        let input = info.obs_dim + buffer.goal_dim;
        let mut rng = ChaCha8Rng::seed_from_u64(config.seed);
        let actor = Actor {
            net: Mlp::new(input, config.hidden, 2 * info.act_dim, &mut rng)?,
            act_dim: info.act_dim,
        };
        let q = [
            Mlp::new(input + info.act_dim, config.hidden, 1, &mut rng)?,
            Mlp::new(input + info.act_dim, config.hidden, 1, &mut rng)?,
        ];
        let q_target = [q[0].copy()?, q[1].copy()?];
        let log_alpha = Var::zeros(1, DType::F32, &Device::Cpu)?;
        let actor_opt = Adam::new(&[&actor.net.theta], config.policy_lr);
        let q_opt = Adam::new(&q_vars(&q), config.q_lr);
        let alpha_opt = Adam::new(&[&log_alpha], config.q_lr);
        Ok(Sac {
            config,
            actor,
            q,
            q_target,
            log_alpha,
            actor_opt,
            q_opt,
            alpha_opt,
            buffer,
            step: 0,
        })
    }

    fn alpha(&self) -> candle_core::Result<f64> {
        Ok(self.log_alpha.as_tensor().exp()?.to_vec1::<f32>()?[0] as f64)
    }

    /// One gradient step of the critics and, on its turn, of the actor and
    /// the temperature. Returns (critic loss, actor loss if updated).
    fn update(&mut self, rng: &mut ChaCha8Rng) -> candle_core::Result<(f64, Option<f64>)> {
        let (n, a) = (self.config.batch_size, self.actor.act_dim);
        let batch = self.buffer.sample(n, rng)?;
        let alpha = self.alpha()?;
        let next_noise = Tensor::from_vec(normal(n * a, rng), (n, a), &Device::Cpu)?;
        let (next_action, next_log_prob) =
            self.actor
                .sample(&batch.next_inputs, &next_noise, Grad::Constant)?;
        let next_pair = Tensor::cat(&[&batch.next_inputs, &next_action], 1)?;
        let next_q = self.q_target[0]
            .forward(&next_pair, Grad::Constant)?
            .minimum(&self.q_target[1].forward(&next_pair, Grad::Constant)?)?;
        let soft_value = (next_q - (next_log_prob * alpha)?)?;
        let not_terminal = batch.terminals.affine(-1.0, 1.0)?;
        let target = (batch.rewards
            + (not_terminal * soft_value)?.affine(self.config.gamma, 0.0)?)?
        .detach();

        let pair = Tensor::cat(&[&batch.inputs, &batch.actions], 1)?;
        let q_loss = ((self.q[0].forward(&pair, Grad::Track)? - &target)?
            .sqr()?
            .mean_all()?
            + (self.q[1].forward(&pair, Grad::Track)? - &target)?
                .sqr()?
                .mean_all()?)?;
        let grads = q_loss.backward()?;
        self.q_opt.update(&q_vars(&self.q), &grads)?;
        let q_loss = q_loss.to_scalar::<f32>()? as f64;

        let mut actor_loss = None;
        if self.step.is_multiple_of(self.config.policy_frequency) {
            for _ in 0..self.config.policy_frequency {
                let noise = Tensor::from_vec(normal(n * a, rng), (n, a), &Device::Cpu)?;
                let (action, log_prob) = self.actor.sample(&batch.inputs, &noise, Grad::Track)?;
                let pair = Tensor::cat(&[&batch.inputs, &action], 1)?;
                let q = self.q[0]
                    .forward(&pair, Grad::Constant)?
                    .minimum(&self.q[1].forward(&pair, Grad::Constant)?)?;
                let loss = ((&log_prob * self.alpha()?)? - q)?.mean_all()?;
                let grads = loss.backward()?;
                self.actor_opt.update(&[&self.actor.net.theta], &grads)?;
                actor_loss = Some(loss.to_scalar::<f32>()? as f64);

                let target_entropy = -(a as f64);
                let entropy_gap = log_prob.detach().affine(1.0, target_entropy)?.mean_all()?;
                let alpha_loss =
                    (self.log_alpha.as_tensor().broadcast_mul(&entropy_gap)? * -1.0)?.sum_all()?;
                let grads = alpha_loss.backward()?;
                self.alpha_opt.update(&[&self.log_alpha], &grads)?;
            }
        }

        for (online, target) in self.q.iter().zip(self.q_target.iter()) {
            let (v, t) = (online.theta.as_tensor(), target.theta.as_tensor());
            target
                .theta
                .set(&((v * self.config.tau)? + (t * (1.0 - self.config.tau))?)?)?;
        }
        Ok((q_loss, actor_loss))
    }

    /// Trains until `total_steps`, checkpointing into `dir` (resuming from
    /// its checkpoint if there is one) and writing the policy to
    /// `dir/policy.safetensors` at every checkpoint.
    pub fn train(
        config: SacConfig,
        dir: &Path,
        on_event: &dyn Fn(SacEvent),
    ) -> Result<PathBuf, ExpertError> {
        pd_numerics::heap::keep_tensors_on_the_heap();
        let checkpoint = dir.join(CHECKPOINT_FILE);
        let mut sac = if checkpoint.exists() {
            let sac = Sac::load_checkpoint(&checkpoint, config)?;
            on_event(SacEvent::Resumed { step: sac.step });
            sac
        } else {
            Sac::new(config)?
        };
        sac.run(dir, on_event)?;
        Ok(dir.join(POLICY_FILE))
    }

    fn run(&mut self, dir: &Path, on_event: &dyn Fn(SacEvent)) -> Result<(), ExpertError> {
        let suite = self.config.suite;
        let info = suite.info();
        let model = RobotModel::load(info.robot)?;
        // Noise and tasks depend on where the run (re)starts, so a resumed
        // run is reproducible from its checkpoint.
        let mut rng = ChaCha8Rng::seed_from_u64(
            self.config.seed ^ (self.step as u64).wrapping_mul(0x9e37_79b9_7f4a_7c15),
        );
        let mut envs: Vec<Worker> = (0..self.config.envs)
            .map(|_| Worker::start(&model, suite, &mut rng))
            .collect::<Result<_, _>>()?;
        let mut meter = Meter::new(self.step);
        while self.step < self.config.total_steps {
            for worker in &mut envs {
                let action = if self.step < self.config.learning_starts {
                    (0..info.act_dim)
                        .map(|_| rng.random_range(-1.0f32..1.0))
                        .collect()
                } else {
                    self.act(&worker.input(), Some(&mut rng))
                        .map_err(candle_error)?
                };
                if let Some(finished) =
                    worker.step(&action, &mut self.buffer, &model, &self.config, &mut rng)?
                {
                    meter.returns.push(finished);
                }
                self.step += 1;
                if self.step > self.config.learning_starts {
                    let (q_loss, actor_loss) = self.update(&mut rng).map_err(candle_error)?;
                    meter.add(q_loss, actor_loss);
                }
                if self.step.is_multiple_of(1000) {
                    on_event(meter.report(
                        self.step,
                        self.config.total_steps,
                        self.alpha().map_err(candle_error)?,
                    ));
                }
                if self.step.is_multiple_of(self.config.eval_every)
                    || self.step == self.config.total_steps
                {
                    let returns = self.evaluate(&model, &suite.test_tasks(), self.config.seed)?;
                    on_event(SacEvent::Eval {
                        step: self.step,
                        returns,
                    });
                }
                if self.step.is_multiple_of(self.config.snapshot_every)
                    || self.step == self.config.total_steps
                {
                    self.policy().save(&snapshot_path(dir, self.step))?;
                }
                if self.step.is_multiple_of(self.config.checkpoint_every)
                    || self.step == self.config.total_steps
                {
                    let path = dir.join(CHECKPOINT_FILE);
                    self.save_checkpoint(&path)?;
                    self.policy().save(&dir.join(POLICY_FILE))?;
                    on_event(SacEvent::Checkpoint {
                        step: self.step,
                        path,
                    });
                }
                if self.step >= self.config.total_steps {
                    break;
                }
            }
        }
        Ok(())
    }

    /// The policy's action for one network input; with `rng` drawn from it,
    /// without, its mean.
    fn act(&self, input: &[f32], rng: Option<&mut ChaCha8Rng>) -> candle_core::Result<Vec<f32>> {
        let x = Tensor::from_slice(input, (1, input.len()), &Device::Cpu)?;
        let action = match rng {
            Some(rng) => {
                let noise = Tensor::from_vec(
                    normal(self.actor.act_dim, rng),
                    (1, self.actor.act_dim),
                    &Device::Cpu,
                )?;
                self.actor.sample(&x, &noise, Grad::Constant)?.0
            }
            None => self.actor.mean_and_log_std(&x, Grad::Constant)?.0.tanh()?,
        };
        action.flatten_all()?.to_vec1()
    }

    fn evaluate(
        &self,
        model: &Arc<RobotModel>,
        tasks: &[usize],
        seed: u64,
    ) -> Result<Vec<(usize, f64)>, ExpertError> {
        let policy = self.policy();
        tasks
            .iter()
            .map(|&task| {
                Ok((
                    task,
                    policy
                        .rollout(model, self.config.suite, task, seed)?
                        .episode_return,
                ))
            })
            .collect()
    }

    /// The current deterministic policy, detached from training.
    pub fn policy(&self) -> SacPolicy {
        let pieces = self
            .actor
            .net
            .pieces()
            .expect("slicing the parameters on the CPU cannot fail");
        let layers = pieces
            .chunks_exact(2)
            .map(|p| (p[0].clone(), p[1].clone()))
            .collect();
        SacPolicy {
            suite: self.config.suite,
            act_dim: self.actor.act_dim,
            layers,
            steps: self.step,
        }
    }

    /// The networks' parameters by checkpoint name: `<net>.<i>` for the
    /// pieces w0, b0, w1, b1, w2, b2 of each network.
    fn networks(&self) -> [(&'static str, &Mlp); 5] {
        [
            ("actor", &self.actor.net),
            ("q0", &self.q[0]),
            ("q1", &self.q[1]),
            ("q0_target", &self.q_target[0]),
            ("q1_target", &self.q_target[1]),
        ]
    }

    fn named_tensors(&self) -> candle_core::Result<Vec<(String, Tensor)>> {
        let mut named = Vec::new();
        for (prefix, net) in self.networks() {
            for (i, piece) in net.pieces()?.into_iter().enumerate() {
                named.push((format!("{prefix}.{i}"), piece));
            }
        }
        named.push((
            "log_alpha.0".to_string(),
            self.log_alpha.as_detached_tensor(),
        ));
        Ok(named)
    }

    fn save_checkpoint(&self, path: &Path) -> Result<(), ExpertError> {
        let b = &self.buffer;
        let (n, d, a) = (b.len, b.obs_dim, b.act_dim);
        let mut tensors: Vec<(String, Vec<usize>, Vec<f32>)> = self
            .named_tensors()
            .map_err(candle_error)?
            .into_iter()
            .map(|(name, t)| Ok((name, t.dims().to_vec(), t.flatten_all()?.to_vec1::<f32>()?)))
            .collect::<candle_core::Result<_>>()
            .map_err(candle_error)?;
        for (name, opt) in [
            ("actor_opt", &self.actor_opt),
            ("q_opt", &self.q_opt),
            ("alpha_opt", &self.alpha_opt),
        ] {
            for (i, (m, v)) in opt.moments.iter().enumerate() {
                tensors.push((format!("{name}.m.{i}"), vec![m.len()], m.clone()));
                tensors.push((format!("{name}.v.{i}"), vec![v.len()], v.clone()));
            }
        }
        for (name, shape, data) in [
            ("buffer.observations", vec![n, d], &b.observations),
            ("buffer.actions", vec![n, a], &b.actions),
            ("buffer.base_rewards", vec![n], &b.base_rewards),
            ("buffer.velocities", vec![n, 2], &b.velocities),
            ("buffer.next_observations", vec![n, d], &b.next_observations),
            ("buffer.terminals", vec![n], &b.terminals),
        ] {
            tensors.push((name.to_string(), shape, data.clone()));
        }
        let state = CheckpointState {
            config: self.config.clone(),
            step: self.step,
            next_slot: b.next_slot,
            optimiser_steps: [self.actor_opt.step, self.q_opt.step, self.alpha_opt.step],
        };
        let metadata = HashMap::from([(
            "sac".to_string(),
            serde_json::to_string(&state).expect("plain data serialises"),
        )]);
        write_f32_tensors(path, &tensors, metadata)
    }

    fn load_checkpoint(path: &Path, config: SacConfig) -> Result<Sac, ExpertError> {
        let bad = |reason: String| ExpertError::BadCheckpoint {
            path: path.to_path_buf(),
            reason,
        };
        let bytes = std::fs::read(path).map_err(|e| bad(e.to_string()))?;
        let (_, header) =
            safetensors::SafeTensors::read_metadata(&bytes).map_err(|e| bad(e.to_string()))?;
        let state: CheckpointState = header
            .metadata()
            .as_ref()
            .and_then(|m| m.get("sac"))
            .ok_or_else(|| bad("no 'sac' metadata".into()))
            .and_then(|json| serde_json::from_str(json).map_err(|e| bad(e.to_string())))?;
        let saved = CheckpointState {
            config: SacConfig {
                total_steps: config.total_steps,
                ..state.config.clone()
            },
            ..state
        };
        if saved.config != config {
            return Err(bad(format!(
                "it was made with other settings ({:?}); delete its folder to start afresh, or rerun with those settings",
                state.config
            )));
        }
        let file = safetensors::SafeTensors::deserialize(&bytes).map_err(|e| bad(e.to_string()))?;
        let mut sac = Sac::new(config)?;
        let get = |name: &str| -> Result<Vec<f32>, ExpertError> {
            let view = file.tensor(name).map_err(|e| bad(format!("{name}: {e}")))?;
            Ok(view
                .data()
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                .collect())
        };
        let restore = |shape: &[usize], name: &str| -> Result<Vec<f32>, ExpertError> {
            let data = get(name)?;
            let expected: usize = shape.iter().product();
            if data.len() != expected {
                return Err(bad(format!(
                    "{name} has {} values, expected {expected} ({shape:?})",
                    data.len()
                )));
            }
            Ok(data)
        };
        for (prefix, net) in sac.networks() {
            let pieces = net
                .dims
                .piece_shapes()
                .iter()
                .enumerate()
                .map(|(i, shape)| restore(shape, &format!("{prefix}.{i}")))
                .collect::<Result<Vec<_>, _>>()?;
            net.set_pieces(&pieces).map_err(candle_error)?;
        }
        let log_alpha = restore(&[1], "log_alpha.0")?;
        sac.log_alpha
            .set(&Tensor::from_vec(log_alpha, 1, &Device::Cpu).map_err(candle_error)?)
            .map_err(candle_error)?;
        for (name, opt, step) in [
            ("actor_opt", &mut sac.actor_opt, state.optimiser_steps[0]),
            ("q_opt", &mut sac.q_opt, state.optimiser_steps[1]),
            ("alpha_opt", &mut sac.alpha_opt, state.optimiser_steps[2]),
        ] {
            opt.step = step;
            for (i, (m, v)) in opt.moments.iter_mut().enumerate() {
                for (kind, moment) in [("m", m), ("v", v)] {
                    let name = format!("{name}.{kind}.{i}");
                    let data = get(&name)?;
                    if data.len() != moment.len() {
                        return Err(bad(format!(
                            "{name} has {} values, expected {}",
                            data.len(),
                            moment.len()
                        )));
                    }
                    *moment = data;
                }
            }
        }
        let b = &mut sac.buffer;
        b.observations = get("buffer.observations")?;
        b.actions = get("buffer.actions")?;
        b.base_rewards = get("buffer.base_rewards")?;
        b.velocities = get("buffer.velocities")?;
        b.next_observations = get("buffer.next_observations")?;
        b.terminals = get("buffer.terminals")?;
        b.len = b.base_rewards.len();
        b.next_slot = state.next_slot;
        let widths = [
            (&b.observations, b.obs_dim),
            (&b.next_observations, b.obs_dim),
            (&b.actions, b.act_dim),
            (&b.velocities, 2),
            (&b.terminals, 1),
        ];
        if widths
            .iter()
            .any(|(data, width)| data.len() != b.len * width)
        {
            return Err(bad("the replay buffer's arrays disagree in length".into()));
        }
        sac.step = state.step;
        Ok(sac)
    }
}

#[derive(Serialize, Deserialize)]
struct CheckpointState {
    config: SacConfig,
    step: usize,
    next_slot: usize,
    optimiser_steps: [i32; 3],
}

pub(super) fn candle_error(e: candle_core::Error) -> ExpertError {
    ExpertError::Candle {
        reason: e.to_string(),
    }
}

pub(super) fn write_f32_tensors(
    path: &Path,
    tensors: &[(String, Vec<usize>, Vec<f32>)],
    metadata: HashMap<String, String>,
) -> Result<(), ExpertError> {
    let raw: Vec<(&str, RawTensor)> = tensors
        .iter()
        .map(|(name, shape, data)| (name.as_str(), RawTensor::f32(shape.clone(), data)))
        .collect();
    write_safetensors(path, raw.iter().map(|(name, t)| (*name, t)), Some(metadata)).map_err(|e| {
        match e {
            SafetensorsWriteError::Io(source) => ExpertError::Write {
                path: path.to_path_buf(),
                source,
            },
            SafetensorsWriteError::Encode(reason) => ExpertError::BadCheckpoint {
                path: path.to_path_buf(),
                reason,
            },
        }
    })
}

/// One training environment: its task (redrawn every episode), its current
/// observation and the return so far.
pub(super) struct Worker {
    pub(super) env: Env,
    obs: Vec<f64>,
    torso: usize,
    episode_return: f64,
}

impl Worker {
    pub(super) fn start(
        model: &Arc<RobotModel>,
        suite: Suite,
        rng: &mut ChaCha8Rng,
    ) -> Result<Worker, ExpertError> {
        let mut env = Env::with_model(
            model.clone(),
            suite,
            rng.random_range(0..suite.info().num_tasks),
        )?;
        let obs = env.reset(rng.random());
        let torso = env.body_names().iter().position(|name| name == "torso").ok_or_else(|| ExpertError::InvalidSetting { what: "SAC suite", value: suite.name().into(), expected: "a suite whose robot has a torso body (ant-dir, ant-dir-ood, cheetah-dir, cheetah-vel)" })?;
        Ok(Worker {
            env,
            obs,
            torso,
            episode_return: 0.0,
        })
    }

    fn input(&self) -> Vec<f32> {
        network_input(&self.obs, &goal_features(&self.env.spec().params))
    }

    /// Steps with `action`, stores the transition (its reward less the goal's
    /// part, less the upright penalty); at the episode's end starts the next
    /// one and returns the finished return.
    pub(super) fn step(
        &mut self,
        action: &[f32],
        buffer: &mut ReplayBuffer,
        model: &Arc<RobotModel>,
        config: &SacConfig,
        rng: &mut ChaCha8Rng,
    ) -> Result<Option<f64>, ExpertError> {
        let before = self.env.body_positions()[self.torso];
        let action64: Vec<f64> = action.iter().map(|&a| a as f64).collect();
        let step = self.env.step(&action64)?;
        // The velocity the environment's reward read: the cheetah's from its
        // root joint, the ant's from its torso's position (as Gymnasium's).
        let velocity = match step.terms {
            RewardTerms::Cheetah { forward_vel, .. } => [forward_vel, 0.0],
            _ => {
                let (after, dt) = (self.env.body_positions()[self.torso], self.env.dt());
                [(after[0] - before[0]) / dt, (after[1] - before[1]) / dt]
            }
        };
        let tilt = 1.0
            - config
                .suite
                .info()
                .robot
                .uprightness(&self.env.state().qpos);
        let base_reward = step.reward
            - goal_reward(&self.env.spec().params, velocity)
            - config.upright_weight * tilt;
        let obs: Vec<f32> = self.obs.iter().map(|&x| x as f32).collect();
        let next_obs: Vec<f32> = step.obs.iter().map(|&x| x as f32).collect();
        buffer.push(&Transition {
            obs: &obs,
            action,
            base_reward: base_reward as f32,
            velocity: [velocity[0] as f32, velocity[1] as f32],
            next_obs: &next_obs,
            terminal: step.terminated,
        });
        self.episode_return += step.reward;
        if !(step.terminated || step.truncated) {
            self.obs = step.obs;
            return Ok(None);
        }
        let finished = self.episode_return;
        *self = Worker::start(model, config.suite, rng)?;
        Ok(Some(finished))
    }
}

/// Averages between two progress reports.
struct Meter {
    since: Instant,
    since_step: usize,
    q_losses: Vec<f64>,
    actor_losses: Vec<f64>,
    returns: Vec<f64>,
}

impl Meter {
    fn new(step: usize) -> Meter {
        Meter {
            since: Instant::now(),
            since_step: step,
            q_losses: Vec::new(),
            actor_losses: Vec::new(),
            returns: Vec::new(),
        }
    }

    fn add(&mut self, q_loss: f64, actor_loss: Option<f64>) {
        self.q_losses.push(q_loss);
        self.actor_losses.extend(actor_loss);
    }

    fn report(&mut self, step: usize, total_steps: usize, alpha: f64) -> SacEvent {
        let mean = |v: &[f64]| {
            if v.is_empty() {
                f64::NAN
            } else {
                v.iter().sum::<f64>() / v.len() as f64
            }
        };
        let event = SacEvent::Progress {
            step,
            total_steps,
            steps_per_s: (step - self.since_step) as f64 / self.since.elapsed().as_secs_f64(),
            q_loss: mean(&self.q_losses),
            actor_loss: mean(&self.actor_losses),
            alpha,
            episode_return: (!self.returns.is_empty()).then(|| mean(&self.returns)),
        };
        *self = Meter::new(step);
        event
    }
}

/// What one episode of a policy gave.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EpisodeStats {
    pub episode_return: f64,
    pub steps: usize,
    /// The share of steps with the torso's top facing up (not on its back).
    pub upright_share: f64,
    pub terminated: bool,
}
