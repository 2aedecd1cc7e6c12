//! The parameters that set one task of a suite apart from the others.

use serde::Serialize;

/// What tells the tasks of a suite apart.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum TaskParams {
    /// cheetah-dir: +1 runs forward, −1 backward.
    Direction { dir: f64 },
    /// cheetah-vel: the forward velocity to hold.
    Velocity { goal_vel: f64 },
    /// ant-dir: the heading to run along, radians.
    Angle { theta: f64 },
    /// reach: where the gripper must go, and where the (untouched) object stands.
    Goal { goal: [f64; 3], object: [f64; 3] },
}
