//! SAC's networks: the goal features the networks read
//! and the tanh-squashed Gaussian actor.

use candle_core::{Tensor, Var};
use pd_sim::{Suite, TaskParams};
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;

use crate::ExpertError;
use crate::mlp::{Grad, Mlp};

/// What the goal of a task looks like to the networks.
pub fn goal_features(params: &TaskParams) -> Vec<f64> {
    match *params {
        TaskParams::Angle { theta } => vec![theta.cos(), theta.sin()],
        TaskParams::Direction { dir } => vec![dir],
        TaskParams::Velocity { goal_vel } => vec![goal_vel],
        TaskParams::Goal { goal, .. } => goal.to_vec(),
    }
}

pub(super) fn input_dim(suite: Suite) -> Result<usize, ExpertError> {
    Ok(suite.info().obs_dim + goal_features(&suite.task(0)?).len())
}

pub(super) const LOG_STD_MIN: f64 = -5.0;
pub(super) const LOG_STD_MAX: f64 = 2.0;

/// The tanh-squashed Gaussian policy: the network outputs the mean and the
/// log standard deviation of each action dimension.
pub(super) struct Actor {
    pub(super) net: Mlp,
    pub(super) act_dim: usize,
}

impl Actor {
    pub(super) fn mean_and_log_std(
        &self,
        x: &Tensor,
        grad: Grad,
    ) -> candle_core::Result<(Tensor, Tensor)> {
        let out = self.net.forward(x, grad)?;
        let mean = out.narrow(1, 0, self.act_dim)?;
        let squashed = out.narrow(1, self.act_dim, self.act_dim)?.tanh()?;
        let log_std = squashed.affine(
            0.5 * (LOG_STD_MAX - LOG_STD_MIN),
            LOG_STD_MIN + 0.5 * (LOG_STD_MAX - LOG_STD_MIN),
        )?;
        Ok((mean, log_std))
    }

    /// Actions drawn with the standard normal `noise`, and their log-density
    /// (the Gaussian's, corrected for the tanh).
    pub(super) fn sample(
        &self,
        x: &Tensor,
        noise: &Tensor,
        grad: Grad,
    ) -> candle_core::Result<(Tensor, Tensor)> {
        let (mean, log_std) = self.mean_and_log_std(x, grad)?;
        let action = (mean + (log_std.exp()? * noise)?)?.tanh()?;
        let gaussian = ((noise.sqr()? * -0.5)? - log_std)?
            .affine(1.0, -0.5 * (2.0 * std::f64::consts::PI).ln())?;
        let squash = (action.sqr()?.affine(-1.0, 1.0 + 1e-6))?.log()?;
        let log_prob = (gaussian - squash)?.sum_keepdim(1)?;
        Ok((action, log_prob))
    }
}

pub(super) fn normal(n: usize, rng: &mut ChaCha8Rng) -> Vec<f32> {
    (0..n)
        .map(|_| rng.sample::<f32, _>(StandardNormal))
        .collect()
}

pub(super) fn q_vars(q: &[Mlp; 2]) -> Vec<&Var> {
    q.iter().map(|net| &net.theta).collect()
}

pub(super) fn network_input(obs: &[f64], goal: &[f64]) -> Vec<f32> {
    obs.iter().chain(goal).map(|&x| x as f32).collect()
}
