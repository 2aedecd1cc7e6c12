//! One environment's MuJoCo model and data, which each robot's step
//! function (ant, cheetah, reach) advances.

use std::sync::Arc;

use mujoco_rs::prelude::{MjData, MjModel};

use crate::assets::RobotModel;

/// The MuJoCo model and data of one environment.
#[derive(Debug)]
pub(crate) struct Physics {
    pub model: Arc<RobotModel>,
    pub data: MjData<Arc<MjModel>>,
}

impl Physics {
    pub fn step_frames(&mut self, frames: usize) {
        for _ in 0..frames {
            self.data.step();
        }
    }
}

/// MuJoCo steps per environment step, for every suite.
pub const FRAME_SKIP: usize = 5;
