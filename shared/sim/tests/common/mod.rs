//! Helpers shared by the pd-sim integration tests: deterministic
//! pseudo-random actions (the tests cannot use the crate's `rand`), float
//! comparisons that name what differed, and hand-made states.
#![allow(dead_code)]

use pd_sim::{Env, PhysicsState};

/// SplitMix64: a tiny, well-mixed generator for reproducible test actions.
pub struct Actions(u64);

impl Actions {
    pub fn new(seed: u64) -> Actions {
        Actions(seed)
    }

    /// Uniform in [-1, 1).
    pub fn uniform(&mut self) -> f64 {
        self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^= z >> 31;
        (z >> 11) as f64 / (1u64 << 53) as f64 * 2.0 - 1.0
    }

    /// One action of `dim` entries, each uniform in [-scale, scale).
    pub fn next(&mut self, dim: usize, scale: f64) -> Vec<f64> {
        (0..dim).map(|_| scale * self.uniform()).collect()
    }
}

/// |got − expected| ≤ tol, with a message that says which quantity failed.
#[track_caller]
pub fn assert_close(what: &str, got: f64, expected: f64, tol: f64) {
    assert!(
        (got - expected).abs() <= tol,
        "{what}: got {got}, expected {expected} (|diff| {:e} > {tol:e})",
        (got - expected).abs()
    );
}

#[track_caller]
pub fn assert_all_close(what: &str, got: &[f64], expected: &[f64], tol: f64) {
    assert_eq!(got.len(), expected.len(), "{what}: lengths differ");
    for (i, (g, e)) in got.iter().zip(expected).enumerate() {
        assert_close(&format!("{what}[{i}]"), *g, *e, tol);
    }
}

/// Index of body `name` in `env.body_names()` (and so in `env.body_positions()`).
#[track_caller]
pub fn body_index(env: &Env, name: &str) -> usize {
    env.body_names()
        .iter()
        .position(|n| n == name)
        .unwrap_or_else(|| panic!("no body named '{name}' in {:?}", env.body_names()))
}

pub fn body_position(env: &Env, name: &str) -> [f64; 3] {
    env.body_positions()[body_index(env, name)]
}

/// qpos[i] = 0.01·(i+1), qvel[i] = −0.02·(i+1): every entry different, so a
/// misplaced slice in the observation shows.
pub fn distinct_state(nq: usize, nv: usize) -> PhysicsState {
    PhysicsState {
        qpos: (0..nq).map(|i| 0.01 * (i + 1) as f64).collect(),
        qvel: (0..nv).map(|i| -0.02 * (i + 1) as f64).collect(),
        mocap_pos: vec![],
    }
}

pub fn sum_of_squares(a: &[f64]) -> f64 {
    a.iter().map(|v| v * v).sum()
}

pub fn norm3(a: [f64; 3], b: [f64; 3]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
}
