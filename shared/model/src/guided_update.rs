//! Prompt Diffuser's update: the gradient of the diffusion loss g_DM and of
//! the frozen Prompt-DT's action loss g_DT, over all of ε_θ's parameters,
//! merged by [`Guidance`], then a global norm clip and an AdamW step.
//!
//! `projected` (the paper's): g = g_DM + λ·(g_DT − (g_DT·g_DM/‖g_DM‖²)·g_DM)
//! when g_DM·g_DT < 0, else g_DM + λ·g_DT: guidance never pulls against
//! the diffusion loss. The ablations: `dm` (g_DM), `dt` (g_DT), `sum`
//! (g_DM + λ·g_DT).

use candle_core::backprop::GradStore;
use candle_core::{DType, Result, Tensor, Var};
use candle_nn::ParamsAdamW;
use serde::{Deserialize, Serialize};

use crate::ModelError;
use pd_numerics::adamw::AdamW;

/// Which gradients make the update.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Guidance {
    Dm,
    Dt,
    Sum,
    Projected,
}

impl Guidance {
    pub const ALL: [Guidance; 4] = [
        Guidance::Dm,
        Guidance::Dt,
        Guidance::Sum,
        Guidance::Projected,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Guidance::Dm => "dm",
            Guidance::Dt => "dt",
            Guidance::Sum => "sum",
            Guidance::Projected => "projected",
        }
    }

    /// Whether the update needs L_DT (a reverse chain through the PLM).
    pub fn uses_dt(self) -> bool {
        self != Guidance::Dm
    }

    /// Whether the update needs L_DM.
    pub fn uses_dm(self) -> bool {
        self != Guidance::Dt
    }
}

impl std::fmt::Display for Guidance {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl std::str::FromStr for Guidance {
    type Err = ModelError;

    fn from_str(name: &str) -> std::result::Result<Guidance, ModelError> {
        Guidance::ALL
            .into_iter()
            .find(|g| g.name() == name)
            .ok_or_else(|| ModelError::UnknownGuidance {
                name: name.to_string(),
            })
    }
}

/// What one update did: the two gradients' norms and cosine, whether the
/// projection fired, the merged gradient's norm before clipping, and its
/// cosine with g_DM (1 when the update is the diffusion loss's alone).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize)]
pub struct GuidanceStats {
    pub dm_norm: f64,
    pub dt_norm: f64,
    pub cosine: f64,
    pub projected: bool,
    pub norm: f64,
    pub merged_dm_cosine: f64,
    /// ‖∂L_DT/∂x⁰‖, L_DT's gradient in the sampled prompts themselves (in
    /// the diffuser's [−1, 1] units): how hard the PLM pulls on its prompt,
    /// so ‖g_DT‖ over it is the reverse chain's gain (0 without g_DT; set
    /// by the trainer, which holds the prompts).
    pub prompt_norm: f64,
}

fn dot(a: &[Tensor], b: &[Tensor]) -> Result<f64> {
    a.iter().zip(b).try_fold(0.0, |sum, (x, y)| {
        Ok(sum
            + (x * y)?
                .sum_all()?
                .to_dtype(DType::F64)?
                .to_scalar::<f64>()?)
    })
}

/// The merged gradient, one tensor per parameter, from `dm` and `dt` (either
/// may be absent where the variant does not use it: it counts as zero).
pub fn merge(
    dm: &[Tensor],
    dt: &[Tensor],
    guidance: Guidance,
    lambda: f64,
) -> Result<(Vec<Tensor>, GuidanceStats)> {
    if matches!(guidance, Guidance::Sum | Guidance::Projected) && dm.len() != dt.len() {
        candle_core::bail!(
            "{guidance} guidance needs both gradients: {} and {} parameter tensors",
            dm.len(),
            dt.len()
        );
    }
    let (dm_sq, dt_sq) = (dot(dm, dm)?, dot(dt, dt)?);
    let cross = if dm.is_empty() || dt.is_empty() {
        0.0
    } else {
        dot(dm, dt)?
    };
    let mut stats = GuidanceStats {
        dm_norm: dm_sq.sqrt(),
        dt_norm: dt_sq.sqrt(),
        cosine: cross / (dm_sq.sqrt() * dt_sq.sqrt()).max(f64::MIN_POSITIVE),
        ..Default::default()
    };
    let merged: Vec<Tensor> = match guidance {
        Guidance::Dm => dm.to_vec(),
        Guidance::Dt => dt.to_vec(),
        Guidance::Sum => dm
            .iter()
            .zip(dt)
            .map(|(m, t)| m + (t * lambda)?)
            .collect::<Result<_>>()?,
        Guidance::Projected => {
            stats.projected = cross < 0.0;
            // The component of g_DT along g_DM, removed only when the two disagree.
            let along = if stats.projected { cross / dm_sq } else { 0.0 };
            dm.iter()
                .zip(dt)
                .map(|(m, t)| m + ((t - (m * along)?)? * lambda)?)
                .collect::<Result<_>>()?
        }
    };
    stats.norm = dot(&merged, &merged)?.sqrt();
    if !dm.is_empty() {
        stats.merged_dm_cosine =
            dot(&merged, dm)? / (stats.norm * stats.dm_norm).max(f64::MIN_POSITIVE);
    }
    Ok((merged, stats))
}

/// Each var's gradient in `grads`, zeros where the loss did not reach it.
pub fn gradients(vars: &[Var], grads: &GradStore) -> Result<Vec<Tensor>> {
    vars.iter()
        .map(|v| grads.get(v).cloned().map_or_else(|| v.zeros_like(), Ok))
        .collect()
}

/// AdamW on ε_θ's parameters, fed merged gradients.
pub struct GuidedUpdate {
    vars: Vec<Var>,
    opt: AdamW,
    pub guidance: Guidance,
    pub lambda: f64,
    pub clip_norm: f64,
}

impl GuidedUpdate {
    pub fn new(
        vars: Vec<Var>,
        params: ParamsAdamW,
        guidance: Guidance,
        lambda: f64,
        clip_norm: f64,
    ) -> Result<GuidedUpdate> {
        Ok(GuidedUpdate {
            opt: AdamW::new(vars.clone(), params)?,
            vars,
            guidance,
            lambda,
            clip_norm,
        })
    }

    /// One step from the losses' gradient stores (`None` for a loss the variant does not use).
    /// The optimiser, whose state a stopped run saves and puts back.
    pub fn optimiser(&mut self) -> &mut AdamW {
        &mut self.opt
    }

    pub fn step(
        &mut self,
        dm: Option<&GradStore>,
        dt: Option<&GradStore>,
    ) -> Result<GuidanceStats> {
        let dm = dm
            .map(|g| gradients(&self.vars, g))
            .transpose()?
            .unwrap_or_default();
        let dt = dt
            .map(|g| gradients(&self.vars, g))
            .transpose()?
            .unwrap_or_default();
        let (merged, stats) = merge(&dm, &dt, self.guidance, self.lambda)?;
        let scale = if stats.norm > self.clip_norm {
            self.clip_norm / (stats.norm + 1e-6)
        } else {
            1.0
        };
        // AdamW reads gradients from a GradStore: one from a backward pass, refilled with the merged values.
        let mut store = Tensor::zeros((), DType::F32, &candle_core::Device::Cpu)?.backward()?;
        for (var, g) in self.vars.iter().zip(merged) {
            store.insert(var, (g * scale)?);
        }
        self.opt.step(&store)?;
        Ok(stats)
    }
}
