//! The benchmark suites as data: dimensions, horizons, task parameters and
//! the train/test splits of the paper (Appendix, task splits).

use std::f64::consts::PI;
use std::fmt;
use std::str::FromStr;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::SimError;
use crate::robot::Robot;
use crate::space::{BoxBounds, UNBOUNDED, UNIT_ACTIONS, first};
use crate::task::TaskParams;

/// A benchmark suite: a family of tasks on one MuJoCo model.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Suite {
    CheetahDir,
    CheetahVel,
    AntDir,
    /// The ant-dir tasks with the paper's out-of-distribution split.
    AntDirOod,
    Reach,
}

/// The static description of a suite.
#[derive(Debug, Clone, Serialize)]
pub struct SuiteInfo {
    pub suite: Suite,
    pub name: &'static str,
    #[serde(skip)]
    pub robot: Robot,
    pub obs_dim: usize,
    pub act_dim: usize,
    pub horizon: usize,
    pub num_tasks: usize,
    /// `None`: every task that is not a test task.
    #[serde(skip)]
    train: Option<&'static [usize]>,
    pub test: &'static [usize],
    /// The bounds of the observations, as Gymnasium's `Box` observation
    /// space of the environment gives them.
    pub observation_space: BoxBounds,
    /// The bounds of the actions: every actuator's control range.
    pub action_space: BoxBounds,
}

const REACH_TRAIN: &[usize] = &[1, 2, 3, 4, 5, 7, 8, 10, 11, 12, 13, 14, 17, 18, 19];

const SUITES: [SuiteInfo; 5] = [
    SuiteInfo {
        suite: Suite::CheetahDir,
        name: "cheetah-dir",
        robot: Robot::Cheetah,
        obs_dim: 20,
        act_dim: 6,
        horizon: 200,
        num_tasks: 2,
        train: Some(&[0, 1]),
        test: &[0, 1],
        observation_space: first(UNBOUNDED, 20),
        action_space: first(UNIT_ACTIONS, 6),
    },
    SuiteInfo {
        suite: Suite::CheetahVel,
        name: "cheetah-vel",
        robot: Robot::Cheetah,
        obs_dim: 20,
        act_dim: 6,
        horizon: 200,
        num_tasks: 40,
        train: None,
        test: &[2, 7, 15, 23, 26],
        observation_space: first(UNBOUNDED, 20),
        action_space: first(UNIT_ACTIONS, 6),
    },
    SuiteInfo {
        suite: Suite::AntDir,
        name: "ant-dir",
        robot: Robot::Ant,
        obs_dim: 27,
        act_dim: 8,
        horizon: 200,
        num_tasks: 50,
        train: None,
        test: &[6, 17, 23, 30, 41],
        observation_space: first(UNBOUNDED, 27),
        action_space: first(UNIT_ACTIONS, 8),
    },
    SuiteInfo {
        suite: Suite::AntDirOod,
        name: "ant-dir-ood",
        robot: Robot::Ant,
        obs_dim: 27,
        act_dim: 8,
        horizon: 200,
        num_tasks: 50,
        train: Some(&[8, 13, 16, 20, 22, 26, 32, 37]),
        test: &[1, 4, 41],
        observation_space: first(UNBOUNDED, 27),
        action_space: first(UNIT_ACTIONS, 8),
    },
    SuiteInfo {
        suite: Suite::Reach,
        name: "reach",
        robot: Robot::Sawyer,
        obs_dim: 39,
        act_dim: 4,
        horizon: 500,
        num_tasks: 50,
        train: Some(REACH_TRAIN),
        test: &[6, 9, 15, 16, 20],
        observation_space: crate::reach::OBSERVATION_SPACE,
        action_space: first(UNIT_ACTIONS, 4),
    },
];

/// Reach goals and object positions are drawn once from this seed, so every
/// build and machine sees the same 50 tasks.
const REACH_TASK_SEED: u64 = 0x7072_6f6d_7074_2d64;
const REACH_GOAL_LOW: [f64; 3] = [-0.1, 0.8, 0.05];
const REACH_GOAL_HIGH: [f64; 3] = [0.1, 0.9, 0.3];
const REACH_OBJECT_LOW: [f64; 3] = [-0.1, 0.6, 0.02];
const REACH_OBJECT_HIGH: [f64; 3] = [0.1, 0.7, 0.02];
/// Meta-World redraws a task whose goal stands this close (in xy) to the object.
const REACH_MIN_GOAL_OBJECT_XY: f64 = 0.15;

impl Suite {
    pub const ALL: [Suite; 5] = [
        Suite::CheetahDir,
        Suite::CheetahVel,
        Suite::AntDir,
        Suite::AntDirOod,
        Suite::Reach,
    ];

    pub fn info(self) -> &'static SuiteInfo {
        SUITES
            .iter()
            .find(|s| s.suite == self)
            .expect("every suite has an entry in SUITES")
    }

    pub fn name(self) -> &'static str {
        self.info().name
    }

    /// Checks a task index against the suite.
    pub fn check_task(self, index: usize) -> Result<(), SimError> {
        let count = self.info().num_tasks;
        if index < count {
            Ok(())
        } else {
            Err(SimError::UnknownTask {
                suite: self.name(),
                index,
                count,
            })
        }
    }

    /// The parameters of task `index`.
    pub fn task(self, index: usize) -> Result<TaskParams, SimError> {
        self.check_task(index)?;
        let i = index as f64;
        Ok(match self {
            Suite::CheetahDir => TaskParams::Direction {
                dir: if index == 0 { 1.0 } else { -1.0 },
            },
            Suite::CheetahVel => TaskParams::Velocity {
                goal_vel: 0.075 * (i + 1.0),
            },
            Suite::AntDir | Suite::AntDirOod => TaskParams::Angle {
                theta: 2.0 * PI * i / 50.0,
            },
            Suite::Reach => reach_tasks()[index],
        })
    }

    pub fn train_tasks(self) -> Vec<usize> {
        let info = self.info();
        match info.train {
            Some(train) => train.to_vec(),
            None => (0..info.num_tasks)
                .filter(|t| !info.test.contains(t))
                .collect(),
        }
    }

    pub fn test_tasks(self) -> Vec<usize> {
        self.info().test.to_vec()
    }
}

fn reach_tasks() -> Vec<TaskParams> {
    let mut rng = ChaCha8Rng::seed_from_u64(REACH_TASK_SEED);
    let mut draw = |low: [f64; 3], high: [f64; 3]| -> [f64; 3] {
        std::array::from_fn(|k| {
            if low[k] == high[k] {
                low[k]
            } else {
                rng.random_range(low[k]..high[k])
            }
        })
    };
    (0..Suite::Reach.info().num_tasks)
        .map(|_| {
            loop {
                let object = draw(REACH_OBJECT_LOW, REACH_OBJECT_HIGH);
                let goal = draw(REACH_GOAL_LOW, REACH_GOAL_HIGH);
                if (object[0] - goal[0]).hypot(object[1] - goal[1]) >= REACH_MIN_GOAL_OBJECT_XY {
                    break TaskParams::Goal { goal, object };
                }
            }
        })
        .collect()
}

impl fmt::Display for Suite {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for Suite {
    type Err = SimError;

    fn from_str(name: &str) -> Result<Self, SimError> {
        Suite::ALL
            .into_iter()
            .find(|s| s.name() == name)
            .ok_or_else(|| SimError::UnknownSuite {
                name: name.to_string(),
                known: Suite::ALL.map(Suite::name).join(", "),
            })
    }
}
