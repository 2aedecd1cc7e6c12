//! Adam as SAC trains with it (the learning rates of its actor, critics and
//! temperature are its own, and it has no weight decay). pd-model's trainings
//! use [`crate::adamw::AdamW`], candle-nn's update operation for operation;
//! this one computes the same update in a loop of its own, whose rounding
//! the committed SAC experts were trained with.

use candle_core::backprop::GradStore;
use candle_core::{Device, Result, Tensor, Var};

/// Adam with bias correction (Kingma and Ba 2015) as one loop over each
/// parameter's values: candle would spend ten allocating tensor operations
/// per parameter per step. Its moments are kept so a run can stop and resume.
pub struct Adam {
    pub lr: f64,
    pub step: i32,
    pub moments: Vec<(Vec<f32>, Vec<f32>)>,
}

pub const ADAM_BETAS: (f32, f32) = (0.9, 0.999);
pub const ADAM_EPS: f32 = 1e-8;

impl Adam {
    pub fn new(vars: &[&Var], lr: f64) -> Adam {
        Adam {
            lr,
            step: 0,
            moments: vars
                .iter()
                .map(|v| (vec![0.0; v.elem_count()], vec![0.0; v.elem_count()]))
                .collect(),
        }
    }

    pub fn update(&mut self, vars: &[&Var], grads: &GradStore) -> Result<()> {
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
