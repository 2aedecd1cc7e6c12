//! One environment: a MuJoCo model and its data, a suite and a task, with a
//! Gymnasium-shaped API (`reset(seed)`, `step(action)`).

use std::sync::Arc;

use mujoco_rs::prelude::{MjData, MjModel};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use serde::{Deserialize, Serialize};

use crate::assets::RobotModel;
use crate::physics::{FRAME_SKIP, Physics};
use crate::reward::{RewardTerms, reward};
use crate::robot::Robot;
use crate::suite::{Suite, SuiteInfo};
use crate::task::TaskParams;
use crate::{SimError, ant, cheetah, reach};

/// Everything a caller needs to know about an environment before using it.
#[derive(Debug, Clone, Serialize)]
pub struct EnvSpec {
    pub suite: Suite,
    pub task: usize,
    pub params: TaskParams,
    pub obs_dim: usize,
    pub act_dim: usize,
    pub horizon: usize,
}

/// The physics state that `state`/`set_state` move: MuJoCo's qpos and qvel,
/// plus the mocap targets where the model has any (the Sawyer hand).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PhysicsState {
    pub qpos: Vec<f64>,
    pub qvel: Vec<f64>,
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub mocap_pos: Vec<[f64; 3]>,
}

/// Points to draw a robot with, and the (from, to) index pairs of the
/// segments between them.
#[derive(Debug, Clone, PartialEq)]
pub struct Pose {
    pub points: Vec<[f64; 3]>,
    pub limbs: Vec<[usize; 2]>,
}

/// What one step returns besides the observation.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Outcome {
    pub reward: f64,
    pub terminated: bool,
    pub truncated: bool,
    pub terms: RewardTerms,
}

/// A step's result with its observation, as Gymnasium returns it.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Step {
    pub obs: Vec<f64>,
    pub reward: f64,
    pub terminated: bool,
    pub truncated: bool,
    pub terms: RewardTerms,
}

#[derive(Debug)]
pub struct Env {
    spec: EnvSpec,
    info: &'static SuiteInfo,
    physics: Physics,
    steps: usize,
    done: bool,
    /// The reach observation stacks the previous frame: the frames of the
    /// last observation returned, so `observation()` repeats it.
    reach_frames: ReachFrames,
}

impl Env {
    /// Loads the suite's model and makes task `task` of it.
    pub fn new(suite: Suite, task: usize) -> Result<Env, SimError> {
        suite.check_task(task)?;
        Env::with_model(RobotModel::load(suite.info().robot)?, suite, task)
    }

    /// Makes an environment on an already loaded model (shared by a batch).
    pub fn with_model(model: Arc<RobotModel>, suite: Suite, task: usize) -> Result<Env, SimError> {
        let info = suite.info();
        let params = suite.task(task)?;
        debug_assert_eq!(model.robot, info.robot);
        let data = MjData::new(model.mj.clone());
        let spec = EnvSpec {
            suite,
            task,
            params,
            obs_dim: info.obs_dim,
            act_dim: info.act_dim,
            horizon: info.horizon,
        };
        let mut env = Env {
            spec,
            info,
            physics: Physics { model, data },
            steps: 0,
            done: false,
            reach_frames: ReachFrames::default(),
        };
        env.reset(0);
        Ok(env)
    }

    pub fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    /// Starts an episode from the suite's initial state distribution, drawn
    /// from `seed`; returns the first observation.
    pub fn reset(&mut self, seed: u64) -> Vec<f64> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        self.physics.data.reset();
        match self.spec.params {
            TaskParams::Goal { object, .. } => reach::reset(&mut self.physics, object),
            _ => perturb_initial_state(&mut self.physics, &mut rng),
        }
        self.start_episode();
        self.observation()
    }

    fn start_episode(&mut self) {
        self.steps = 0;
        self.done = false;
        if self.info.robot == Robot::Sawyer {
            let frame = reach::frame(&self.physics);
            self.reach_frames = ReachFrames {
                previous: frame,
                current: frame,
            };
        }
    }

    /// Applies `action` for one environment step (FRAME_SKIP MuJoCo steps).
    pub fn step(&mut self, action: &[f64]) -> Result<Step, SimError> {
        let mut obs = vec![0.0; self.spec.obs_dim];
        let outcome = self.step_into(action, &mut obs)?;
        Ok(Step {
            obs,
            reward: outcome.reward,
            terminated: outcome.terminated,
            truncated: outcome.truncated,
            terms: outcome.terms,
        })
    }

    /// `step`, writing the observation into `obs` (length obs_dim) instead of
    /// allocating: the form the batched and hot paths use.
    pub fn step_into(&mut self, action: &[f64], obs: &mut [f64]) -> Result<Outcome, SimError> {
        let name = self.info.name;
        check_vector(name, "action", action, self.spec.act_dim)?;
        if obs.len() != self.spec.obs_dim {
            return Err(SimError::WrongLength {
                suite: name,
                what: "observation buffer",
                expected: self.spec.obs_dim,
                got: obs.len(),
            });
        }
        if self.done {
            return Err(SimError::EpisodeOver { suite: name });
        }
        let (terms, terminated) = match self.spec.params {
            TaskParams::Direction { .. } | TaskParams::Velocity { .. } => {
                (cheetah::step(&mut self.physics, action), false)
            }
            TaskParams::Angle { theta } => ant::step(&mut self.physics, action, theta),
            TaskParams::Goal { goal, .. } => (reach::step(&mut self.physics, action, goal), false),
        };
        self.steps += 1;
        let truncated = self.steps >= self.spec.horizon;
        self.done = terminated || truncated;
        self.write_observation(obs);
        Ok(Outcome {
            reward: reward(&terms, &self.spec.params),
            terminated,
            truncated,
            terms,
        })
    }

    /// The observation of the current state.
    pub fn observation(&self) -> Vec<f64> {
        let mut obs = vec![0.0; self.spec.obs_dim];
        self.observe_into(&mut obs);
        obs
    }

    fn observe_into(&self, obs: &mut [f64]) {
        match self.info.robot {
            Robot::Cheetah => cheetah::observe(&self.physics, obs),
            Robot::Ant => ant::observe(&self.physics, obs),
            Robot::Sawyer => reach::observe(&self.physics, &self.reach_frames.previous, obs),
        }
    }

    /// The observation after a step: for reach, the frame of the last
    /// observation becomes the previous one.
    fn write_observation(&mut self, obs: &mut [f64]) {
        if self.info.robot == Robot::Sawyer {
            self.reach_frames = ReachFrames {
                previous: self.reach_frames.current,
                current: reach::frame(&self.physics),
            };
        }
        self.observe_into(obs);
    }

    pub fn state(&self) -> PhysicsState {
        let data = &self.physics.data;
        PhysicsState {
            qpos: data.qpos().to_vec(),
            qvel: data.qvel().to_vec(),
            mocap_pos: data.mocap_pos().to_vec(),
        }
    }

    /// Sets qpos, qvel (and mocap targets, where given), recomputes the
    /// derived quantities and starts a new episode from there.
    pub fn set_state(&mut self, state: &PhysicsState) -> Result<(), SimError> {
        let name = self.info.name;
        let data = &mut self.physics.data;
        check_vector(name, "qpos", &state.qpos, data.qpos().len())?;
        check_vector(name, "qvel", &state.qvel, data.qvel().len())?;
        if !state.mocap_pos.is_empty() {
            let flat: Vec<f64> = state.mocap_pos.iter().flatten().copied().collect();
            check_vector(name, "mocap_pos", &flat, 3 * data.mocap_pos().len())?;
            data.mocap_pos_mut().copy_from_slice(&state.mocap_pos);
        }
        data.qpos_mut().copy_from_slice(&state.qpos);
        data.qvel_mut().copy_from_slice(&state.qvel);
        data.forward();
        self.start_episode();
        Ok(())
    }

    /// Seconds of simulated time per environment step.
    pub fn dt(&self) -> f64 {
        self.physics.model.mj.opt().timestep * FRAME_SKIP as f64
    }

    /// Names of the bodies (world excluded), matching `body_positions`.
    pub fn body_names(&self) -> &[String] {
        &self.physics.model.body_names
    }

    /// World positions (MuJoCo `xpos`) of the bodies, world excluded.
    pub fn body_positions(&self) -> &[[f64; 3]] {
        &self.physics.data.xpos()[1..]
    }

    /// The limbs to draw between `body_positions`: (parent, child) index
    /// pairs into `body_names`, the bodies hung on the world left out.
    pub fn limbs(&self) -> Vec<[usize; 2]> {
        let parents = self.physics.model.mj.body_parentid();
        (2..parents.len())
            .filter(|&id| parents[id] > 0)
            .map(|id| [parents[id] as usize - 1, id - 1])
            .collect()
    }

    /// What an observation shows of the robot, for drawing a state that
    /// exists only as an observation (a prompt token, a denoising step).
    /// The cheetah's and the ant's observations hold their joint state: the
    /// environment takes that state (the ant's torso at x = y = 0, which its
    /// observation leaves out) and the pose is every body, by forward
    /// kinematics. The Sawyer's holds positions only: the pose is the hand
    /// and the object, unconnected. The episode under way is lost: reset
    /// before stepping again.
    pub fn observed_pose(&mut self, obs: &[f64]) -> Result<Pose, SimError> {
        check_vector(self.info.name, "observation", obs, self.spec.obs_dim)?;
        match self.info.robot {
            Robot::Cheetah | Robot::Ant => {
                if self.info.robot == Robot::Cheetah {
                    cheetah::set_from_observation(&mut self.physics, obs);
                } else {
                    ant::set_from_observation(&mut self.physics, obs);
                }
                self.physics.data.kinematics();
                self.done = true;
                Ok(Pose {
                    points: self.body_positions().to_vec(),
                    limbs: self.limbs(),
                })
            }
            Robot::Sawyer => Ok(Pose {
                points: vec![[obs[0], obs[1], obs[2]], [obs[4], obs[5], obs[6]]],
                limbs: Vec::new(),
            }),
        }
    }

    /// Whether the episode has ended (terminated or truncated).
    pub fn is_done(&self) -> bool {
        self.done
    }

    /// Steps taken in the current episode.
    pub fn elapsed_steps(&self) -> usize {
        self.steps
    }

    /// The MuJoCo model, for planners that simulate ahead on a copy (MPPI).
    pub fn mj_model(&self) -> &Arc<MjModel> {
        &self.physics.model.mj
    }

    /// The MuJoCo state, for planners that copy it into their scratch data.
    pub fn mj_data(&self) -> &MjData<Arc<MjModel>> {
        &self.physics.data
    }
}

#[derive(Debug, Clone, Copy)]
struct ReachFrames {
    previous: [f64; reach::FRAME_LEN],
    current: [f64; reach::FRAME_LEN],
}

impl Default for ReachFrames {
    fn default() -> Self {
        ReachFrames {
            previous: [0.0; reach::FRAME_LEN],
            current: [0.0; reach::FRAME_LEN],
        }
    }
}

/// Half-width of the uniform noise on qpos and scale of the normal noise on
/// qvel at reset (the cheetah and the ant, as in Gymnasium's v5 tasks).
const RESET_NOISE: f64 = 0.1;

/// qpos0 + U(−0.1, 0.1), qvel 0 + 0.1·N(0, 1), then the derived quantities.
fn perturb_initial_state(p: &mut Physics, rng: &mut ChaCha8Rng) {
    for q in p.data.qpos_mut() {
        *q += rng.random_range(-RESET_NOISE..RESET_NOISE);
    }
    for v in p.data.qvel_mut() {
        *v += RESET_NOISE * rng.sample::<f64, _>(StandardNormal);
    }
    p.data.forward();
}

/// Checks that a user-given vector has the right length and only finite values.
pub(crate) fn check_vector(
    suite: &'static str,
    what: &'static str,
    values: &[f64],
    expected: usize,
) -> Result<(), SimError> {
    if values.len() != expected {
        return Err(SimError::WrongLength {
            suite,
            what,
            expected,
            got: values.len(),
        });
    }
    match values.iter().position(|v| !v.is_finite()) {
        Some(index) => Err(SimError::NonFinite {
            suite,
            what,
            index,
            value: values[index],
            values: values.to_vec(),
        }),
        None => Ok(()),
    }
}
