//! SAC's networks and their optimiser: the goal features the networks read,
//! the tanh-squashed Gaussian actor, and Adam as one loop per parameter.

use candle_core::{Device, Tensor, Var};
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

/// Adam with bias correction (Kingma and Ba 2015) as one loop over each
/// parameter's values: candle would spend ten allocating tensor operations
/// per parameter per step. Its moments are kept so a run can stop and resume.
pub(super) struct Adam {
    pub(super) lr: f64,
    pub(super) step: i32,
    pub(super) moments: Vec<(Vec<f32>, Vec<f32>)>,
}

pub(super) const ADAM_BETAS: (f32, f32) = (0.9, 0.999);
pub(super) const ADAM_EPS: f32 = 1e-8;

impl Adam {
    pub(super) fn new(vars: &[&Var], lr: f64) -> Adam {
        Adam {
            lr,
            step: 0,
            moments: vars
                .iter()
                .map(|v| (vec![0.0; v.elem_count()], vec![0.0; v.elem_count()]))
                .collect(),
        }
    }

    pub(super) fn update(
        &mut self,
        vars: &[&Var],
        grads: &candle_core::backprop::GradStore,
    ) -> candle_core::Result<()> {
        self.step += 1;
        let (b1, b2) = ADAM_BETAS;
        let step_size = (self.lr / (1.0 - (b1 as f64).powi(self.step))) as f32;
        let v_correction = 1.0 / (1.0 - (b2 as f64).powi(self.step)) as f32;
        for (var, (m, v)) in vars.iter().zip(self.moments.iter_mut()) {
            let Some(g) = grads.get(var) else { continue };
            let g = g.flatten_all()?.to_vec1::<f32>()?;
            let mut p = var.flatten_all()?.to_vec1::<f32>()?;
            for i in 0..p.len() {
                m[i] = b1 * m[i] + (1.0 - b1) * g[i];
                v[i] = b2 * v[i] + (1.0 - b2) * g[i] * g[i];
                p[i] -= step_size * m[i] / ((v[i] * v_correction).sqrt() + ADAM_EPS);
            }
            var.set(&Tensor::from_vec(p, var.dims(), &Device::Cpu)?)?;
        }
        Ok(())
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
