//! Scripted experts: policies that solve a task from its parameters, used to
//! collect data and as reference policies.

/// Gain of the reach expert's proportional step towards the goal.
const REACH_GAIN: f64 = 5.0;

/// Meta-World's reach policy: move the hand by 5·(goal − hand), clipped to
/// the action box, gripper command 0. `hand` is obs[0..3].
pub fn reach_expert_action(hand: [f64; 3], goal: [f64; 3]) -> [f64; 4] {
    let delta = |k: usize| (REACH_GAIN * (goal[k] - hand[k])).clamp(-1.0, 1.0);
    [delta(0), delta(1), delta(2), 0.0]
}
