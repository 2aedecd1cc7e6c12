//! AdamW whose moments can be saved and restored, so a stopped training
//! resumes exactly where it was.
//!
//! The update is candle-nn's `AdamW`, operation for operation (a test
//! checks the two bit for bit); candle-nn keeps its moments private, so a
//! run resumed with it would restart them from zero.

use candle_core::backprop::GradStore;
use candle_core::{DType, Result, Tensor, Var};
use candle_nn::ParamsAdamW;

/// AdamW (decoupled weight decay) over `vars`.
pub struct AdamW {
    vars: Vec<Moments>,
    step_t: usize,
    params: ParamsAdamW,
}

struct Moments {
    var: Var,
    first: Var,
    second: Var,
}

/// What [`AdamW::state`] gives and [`AdamW::restore`] takes: the number of
/// steps taken and each variable's first and second moments, in the order
/// of the variables the optimiser was made with.
pub struct AdamWState {
    pub steps: usize,
    pub moments: Vec<(Tensor, Tensor)>,
}

impl AdamW {
    pub fn new(vars: Vec<Var>, params: ParamsAdamW) -> Result<AdamW> {
        let vars = vars
            .into_iter()
            .filter(|var| var.dtype().is_float())
            .map(|var| {
                Ok(Moments {
                    first: Var::zeros(var.shape(), var.dtype(), var.device())?,
                    second: Var::zeros(var.shape(), var.dtype(), var.device())?,
                    var,
                })
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(AdamW {
            vars,
            step_t: 0,
            params,
        })
    }

    /// The updates taken so far.
    pub fn steps(&self) -> usize {
        self.step_t
    }

    pub fn set_learning_rate(&mut self, lr: f64) {
        self.params.lr = lr;
    }

    /// One update of every variable `grads` holds a gradient for.
    pub fn step(&mut self, grads: &GradStore) -> Result<()> {
        self.step_t += 1;
        let ParamsAdamW {
            lr,
            beta1,
            beta2,
            eps,
            weight_decay,
        } = self.params;
        let scale_m = 1.0 / (1.0 - beta1.powi(self.step_t as i32));
        let scale_v = 1.0 / (1.0 - beta2.powi(self.step_t as i32));
        for Moments { var, first, second } in &self.vars {
            let Some(g) = grads.get(var) else { continue };
            let m = ((first.as_tensor() * beta1)? + (g * (1.0 - beta1))?)?;
            let v = ((second.as_tensor() * beta2)? + (g.sqr()? * (1.0 - beta2))?)?;
            let decayed = (var.as_tensor() * (1.0 - lr * weight_decay))?;
            let adjusted = ((&m * scale_m)? / ((&v * scale_v)?.sqrt()? + eps)?)?;
            var.set(&(decayed - (adjusted * lr)?)?)?;
            first.set(&m)?;
            second.set(&v)?;
        }
        Ok(())
    }

    pub fn state(&self) -> Result<AdamWState> {
        let moments = self
            .vars
            .iter()
            .map(|m| Ok((m.first.as_tensor().copy()?, m.second.as_tensor().copy()?)))
            .collect::<Result<_>>()?;
        Ok(AdamWState {
            steps: self.step_t,
            moments,
        })
    }

    /// Puts back a [`state`](AdamW::state) of an optimiser over variables of
    /// the same shapes, in the same order; says which one does not fit.
    pub fn restore(&mut self, state: &AdamWState) -> std::result::Result<(), String> {
        if state.moments.len() != self.vars.len() {
            return Err(format!(
                "{} variables' moments for an optimiser over {}",
                state.moments.len(),
                self.vars.len()
            ));
        }
        for (i, (m, (first, second))) in self.vars.iter().zip(&state.moments).enumerate() {
            if first.dims() != m.var.dims() || second.dims() != m.var.dims() {
                return Err(format!(
                    "variable {i}: moments of shape {:?} and {:?} for a variable of shape {:?}",
                    first.dims(),
                    second.dims(),
                    m.var.dims()
                ));
            }
            m.first.set(first).map_err(|e| e.to_string())?;
            m.second.set(second).map_err(|e| e.to_string())?;
        }
        self.step_t = state.steps;
        Ok(())
    }
}

/// Global L2 norm of all gradients, scaled down to `max_norm` if above; returns the norm before clipping.
pub fn clip_grad_norm(vars: &[Var], grads: &mut GradStore, max_norm: f64) -> Result<f64> {
    let mut total = 0.0f64;
    for var in vars {
        if let Some(g) = grads.get(var) {
            total += g
                .sqr()?
                .sum_all()?
                .to_dtype(DType::F64)?
                .to_scalar::<f64>()?;
        }
    }
    let norm = total.sqrt();
    if norm > max_norm {
        let scale = max_norm / (norm + 1e-6);
        for var in vars {
            if let Some(g) = grads.get(var) {
                let scaled = (g * scale)?;
                grads.insert(var, scaled);
            }
        }
    }
    Ok(norm)
}
