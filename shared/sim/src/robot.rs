//! The three MuJoCo robots the suites run on.

/// The MuJoCo model a suite runs on.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Robot {
    Cheetah,
    Ant,
    Sawyer,
}

impl Robot {
    pub fn name(self) -> &'static str {
        match self {
            Robot::Cheetah => "cheetah",
            Robot::Ant => "ant",
            Robot::Sawyer => "sawyer",
        }
    }

    /// The cosine of the torso's tilt from upright in state `qpos`: 1
    /// upright, −1 on its back (the cheetah's pitch, rooty; for the ant, the
    /// world z of its torso's z axis, 1 − 2(x² + y²) of its quaternion
    /// (w, x, y, z); the arm does not tilt).
    pub fn uprightness(self, qpos: &[f64]) -> f64 {
        match self {
            Robot::Cheetah => qpos[2].cos(),
            Robot::Ant => 1.0 - 2.0 * (qpos[4] * qpos[4] + qpos[5] * qpos[5]),
            Robot::Sawyer => 1.0,
        }
    }
}
