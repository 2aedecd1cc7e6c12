//! Prompt-DT's linear and layer-norm layers and the diffuser's Mish as single
//! candle operations with hand-written backward passes.
//!
//! Built from candle's operations, a training step spent more time in the
//! graph's bookkeeping than in matrix products: a bias or a layer-norm
//! weight broadcast over batch and time gets its gradient through candle's
//! strided reduction, and every intermediate tensor's gradient is allocated
//! and summed (a profile of a batch-128 step: ~20 % reductions, ~24 %
//! gradient sums, ~22 % matrix products). Here a linear layer is one `gemm`
//! call forward and two backward, and a layer norm one pass over the rows
//! each way.
//!
//! Only f32 takes the fused path; other dtypes (the f64 finite-difference
//! test) run the same maths written out in candle operations, and the tests
//! compare the two paths.

use candle_core::{CpuStorage, CustomOp1, CustomOp3, DType, Device, Layout, Result, Shape, Tensor, D};
use candle_nn::VarBuilder;
use pd_sim::kernels::{column_sums, contiguous_f32, matmul, needs_grad};

/// `y = x · Wᵀ + b` over the last dimension, `W: [out, in]` (candle-nn's
/// layout and parameter names, so checkpoints keep their tensor names).
pub struct Linear {
    weight: Tensor,
    bias: Tensor,
}

impl Linear {
    pub fn new(inputs: usize, outputs: usize, vb: VarBuilder) -> Result<Linear> {
        let made = candle_nn::linear(inputs, outputs, vb)?;
        let bias = made.bias().cloned().ok_or_else(|| candle_core::Error::Msg("candle_nn::linear has a bias".into()))?;
        Ok(Linear { weight: made.weight().clone(), bias })
    }

    /// A layer whose fresh weights and bias are zero (it starts as the zero map).
    pub fn zeros(inputs: usize, outputs: usize, vb: VarBuilder) -> Result<Linear> {
        let zero = candle_nn::Init::Const(0.0);
        Ok(Linear { weight: vb.get_with_hints((outputs, inputs), "weight", zero)?, bias: vb.get_with_hints(outputs, "bias", zero)? })
    }

    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.forward_with(x, false)
    }

    /// `relu(x · Wᵀ + b)` in one pass, for evaluation (no backward pass): the
    /// ReLU as candle's own would give it, without candle's element-wise
    /// operation over the widest activation of Prompt-DT's MLP.
    pub fn forward_relu(&self, x: &Tensor) -> Result<Tensor> {
        self.forward_with(x, true)
    }

    fn forward_with(&self, x: &Tensor, relu: bool) -> Result<Tensor> {
        let (outputs, inputs) = self.weight.dims2()?;
        let mut shape = x.dims().to_vec();
        *shape.last_mut().ok_or_else(|| candle_core::Error::Msg("a linear layer needs at least one dimension".into()))? = outputs;
        let flat = x.reshape((x.elem_count() / inputs, inputs))?;
        let y = if x.dtype() == DType::F32 {
            flat.contiguous()?.apply_op3(&self.weight, &self.bias, LinearOp { relu })?
        } else {
            let y = flat.matmul(&self.weight.t()?)?.broadcast_add(&self.bias)?;
            if relu { y.relu()? } else { y }
        };
        y.reshape(shape)
    }
}

/// Layer normalisation over the last dimension.
pub struct LayerNorm {
    weight: Tensor,
    bias: Tensor,
}

const LAYER_NORM_EPS: f64 = 1e-5;

impl LayerNorm {
    pub fn new(size: usize, vb: VarBuilder) -> Result<LayerNorm> {
        Ok(LayerNorm { weight: vb.get_with_hints(size, "weight", candle_nn::Init::Const(1.0))?, bias: vb.get_with_hints(size, "bias", candle_nn::Init::Const(0.0))? })
    }

    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        if x.dtype() != DType::F32 {
            return layer_norm_reference(x, &self.weight, &self.bias);
        }
        let width = self.weight.dim(0)?;
        let flat = x.reshape((x.elem_count() / width, width))?.contiguous()?;
        flat.apply_op3(&self.weight, &self.bias, LayerNormOp)?.reshape(x.shape())
    }
}

/// Layer norm written out in differentiable candle operations (candle's
/// fused layer norm drops gradients, DESIGN section 6).
pub fn layer_norm_reference(x: &Tensor, weight: &Tensor, bias: &Tensor) -> Result<Tensor> {
    let centred = x.broadcast_sub(&x.mean_keepdim(D::Minus1)?)?;
    let variance = centred.sqr()?.mean_keepdim(D::Minus1)?;
    let normed = centred.broadcast_div(&(variance + LAYER_NORM_EPS)?.sqrt()?)?;
    normed.broadcast_mul(weight)?.broadcast_add(bias)
}

/// Mish, x·tanh(softplus(x)), element-wise. candle's own `ops::mish` returns
/// NaN gradients above x ≈ 88 (DESIGN section 6). The f32 path uses one
/// exponential, e = eˣ and n = e(e + 2): tanh(ln(1 + e)) = n/(n + 2) (glibc's
/// tanh and log1p made Mish half of a reverse step's time; per element on
/// [−4, 4], one exponential was 6.5× faster forward and 10.6× backward,
/// within 5e-7, as `cargo bench -p pd-model --bench prompt_diffuser` at
/// commit 09093ad measured, beside the two-pass form it then still held).
pub fn mish(x: &Tensor) -> Result<Tensor> {
    if x.dtype() != DType::F32 {
        let softplus = (x.relu()? + (x.abs()?.neg()?.exp()? + 1.0)?.log()?)?;
        return x * softplus.tanh()?;
    }
    x.contiguous()?.apply_op1(MishOp)
}

struct MishOp;

/// Above this, tanh(softplus(x)) is 1 in f32 (and e² would overflow near 44).
const MISH_LINEAR_FROM: f32 = 20.0;

fn mish_value(x: f32) -> f32 {
    if x > MISH_LINEAR_FROM {
        return x;
    }
    let e = x.exp();
    let n = e * (e + 2.0);
    x * n / (n + 2.0)
}

/// d/dx x·n/(n + 2) = n/(n + 2) + 4x·e(1 + e)/(n + 2)².
fn mish_slope(x: f32) -> f32 {
    if x > MISH_LINEAR_FROM {
        return 1.0;
    }
    let e = x.exp();
    let n = e * (e + 2.0);
    let d = n + 2.0;
    n / d + 4.0 * x * e * (1.0 + e) / (d * d)
}

impl CustomOp1 for MishOp {
    fn name(&self) -> &'static str {
        "pd-mish"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = contiguous_f32(storage, layout)?;
        Ok((CpuStorage::F32(x.iter().map(|&v| mish_value(v)).collect()), layout.shape().clone()))
    }

    fn bwd(&self, x: &Tensor, _y: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        gradient(x, || Ok(values(x)?.iter().zip(values(grad)?).map(|(&v, g)| g * mish_slope(v)).collect()))
    }
}

fn values(t: &Tensor) -> Result<Vec<f32>> {
    t.flatten_all()?.to_vec1::<f32>()
}

/// The gradient of `t` (shaped like it) from `compute`, if the graph wants one.
fn gradient(t: &Tensor, compute: impl FnOnce() -> Result<Vec<f32>>) -> Result<Option<Tensor>> {
    if !needs_grad(t) {
        return Ok(None);
    }
    Ok(Some(Tensor::from_vec(compute()?, t.shape(), &Device::Cpu)?))
}

/// A linear layer, its output through a ReLU with `relu`.
struct LinearOp {
    relu: bool,
}

impl CustomOp3 for LinearOp {
    fn name(&self) -> &'static str {
        if self.relu { "pd-linear-relu" } else { "pd-linear" }
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout, s3: &CpuStorage, l3: &Layout) -> Result<(CpuStorage, Shape)> {
        let (x, w, b) = (contiguous_f32(s1, l1)?, contiguous_f32(s2, l2)?, contiguous_f32(s3, l3)?);
        let (rows, inputs) = l1.shape().dims2()?;
        let (outputs, w_inputs) = l2.shape().dims2()?;
        if w_inputs != inputs || b.len() != outputs {
            candle_core::bail!("linear layer [{outputs}, {w_inputs}] with bias {} given input [{rows}, {inputs}]", b.len());
        }
        let mut y = vec![0.0; rows * outputs];
        y.chunks_exact_mut(outputs).for_each(|row| row.copy_from_slice(b));
        matmul(&mut y, x, w, rows, inputs, outputs, false, true, true);
        if self.relu {
            y.iter_mut().for_each(|v| *v = v.max(0.0));
        }
        Ok((CpuStorage::F32(y), Shape::from((rows, outputs))))
    }

    fn bwd(&self, x: &Tensor, w: &Tensor, b: &Tensor, _y: &Tensor, grad: &Tensor) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        if self.relu {
            candle_core::bail!("the fused linear layer and ReLU is for evaluation and has no backward pass");
        }
        let (rows, inputs) = x.dims2()?;
        let outputs = w.dim(0)?;
        let g = values(grad)?;
        let gx = gradient(x, || {
            let mut gx = vec![0.0; rows * inputs];
            matmul(&mut gx, &g, &values(w)?, rows, outputs, inputs, false, false, false);
            Ok(gx)
        })?;
        let gw = gradient(w, || {
            let mut gw = vec![0.0; outputs * inputs];
            matmul(&mut gw, &g, &values(x)?, outputs, rows, inputs, true, false, false);
            Ok(gw)
        })?;
        let gb = gradient(b, || {
            let mut gb = vec![0.0; outputs];
            column_sums(&g, rows, outputs, &mut gb);
            Ok(gb)
        })?;
        Ok((gx, gw, gb))
    }
}

struct LayerNormOp;

/// The mean and 1/std of one row.
fn row_moments(row: &[f32]) -> (f32, f32) {
    let n = row.len() as f32;
    let mean = row.iter().sum::<f32>() / n;
    let variance = row.iter().map(|v| (v - mean) * (v - mean)).sum::<f32>() / n;
    (mean, 1.0 / (variance + LAYER_NORM_EPS as f32).sqrt())
}

impl CustomOp3 for LayerNormOp {
    fn name(&self) -> &'static str {
        "pd-layer-norm"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout, s3: &CpuStorage, l3: &Layout) -> Result<(CpuStorage, Shape)> {
        let (x, w, b) = (contiguous_f32(s1, l1)?, contiguous_f32(s2, l2)?, contiguous_f32(s3, l3)?);
        let (rows, width) = l1.shape().dims2()?;
        if w.len() != width || b.len() != width {
            candle_core::bail!("layer norm of width {} given rows of {width}", w.len());
        }
        let mut y = vec![0.0; rows * width];
        for (out, row) in y.chunks_exact_mut(width).zip(x.chunks_exact(width)) {
            let (mean, inv_std) = row_moments(row);
            for (((o, &v), &w), &b) in out.iter_mut().zip(row).zip(w).zip(b) {
                *o = (v - mean) * inv_std * w + b;
            }
        }
        Ok((CpuStorage::F32(y), Shape::from((rows, width))))
    }

    fn bwd(&self, x: &Tensor, w: &Tensor, b: &Tensor, _y: &Tensor, grad: &Tensor) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (rows, width) = x.dims2()?;
        let (xs, ws, g) = (values(x)?, values(w)?, values(grad)?);
        let (mut gx, mut gw, mut gb) = (vec![0.0; rows * width], vec![0.0; width], vec![0.0; width]);
        let mut normed = vec![0.0; width];
        let mut g_normed = vec![0.0; width];
        for ((row, g_row), gx_row) in xs.chunks_exact(width).zip(g.chunks_exact(width)).zip(gx.chunks_exact_mut(width)) {
            let (mean, inv_std) = row_moments(row);
            for i in 0..width {
                normed[i] = (row[i] - mean) * inv_std;
                g_normed[i] = g_row[i] * ws[i];
                gw[i] += g_row[i] * normed[i];
                gb[i] += g_row[i];
            }
            // dx = (dx̂ − mean(dx̂) − x̂·mean(dx̂·x̂)) / std
            let n = width as f32;
            let mean_g = g_normed.iter().sum::<f32>() / n;
            let mean_gx = g_normed.iter().zip(&normed).map(|(g, x)| g * x).sum::<f32>() / n;
            for i in 0..width {
                gx_row[i] = (g_normed[i] - mean_g - normed[i] * mean_gx) * inv_std;
            }
        }
        Ok((gradient(x, || Ok(gx))?, gradient(w, || Ok(gw))?, gradient(b, || Ok(gb))?))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Var;

    fn data(n: usize, phase: f32) -> Vec<f32> {
        (0..n).map(|i| ((i as f32 + phase) * 0.61).sin()).collect()
    }

    fn max_diff(a: &Tensor, b: &Tensor) -> f32 {
        (a - b).unwrap().abs().unwrap().flatten_all().unwrap().max(0).unwrap().to_scalar::<f32>().unwrap()
    }

    /// The fused layers against candle's own operations: outputs and the
    /// gradients of input, weight and bias, on a [2, 3, width] input.
    #[test]
    fn fused_layers_match_candles_operations() {
        let dev = Device::Cpu;
        let x = Var::from_vec(data(2 * 3 * 8, 0.0), (2, 3, 8), &dev).unwrap();
        let upstream = Tensor::from_vec(data(2 * 3 * 5, 3.0), (2, 3, 5), &dev).unwrap();
        let (w, b) = (Var::from_vec(data(5 * 8, 1.0), (5, 8), &dev).unwrap(), Var::from_vec(data(5, 2.0), 5, &dev).unwrap());
        let linear = Linear { weight: w.as_tensor().clone(), bias: b.as_tensor().clone() };
        let fused = linear.forward(&x).unwrap();
        let reference = x.broadcast_matmul(&w.t().unwrap()).unwrap().broadcast_add(&b).unwrap();
        assert!(max_diff(&fused, &reference) < 1e-5);
        let (gf, gr) = ((fused * &upstream).unwrap().sum_all().unwrap().backward().unwrap(), (reference * &upstream).unwrap().sum_all().unwrap().backward().unwrap());
        for t in [x.as_tensor(), w.as_tensor(), b.as_tensor()] {
            assert!(max_diff(gf.get(t).unwrap(), gr.get(t).unwrap()) < 1e-5, "linear gradient of {:?}", t.shape());
        }

        let (lw, lb) = (Var::from_vec(data(8, 4.0), 8, &dev).unwrap(), Var::from_vec(data(8, 5.0), 8, &dev).unwrap());
        let norm = LayerNorm { weight: lw.as_tensor().clone(), bias: lb.as_tensor().clone() };
        let upstream = Tensor::from_vec(data(2 * 3 * 8, 6.0), (2, 3, 8), &dev).unwrap();
        let fused = norm.forward(&x).unwrap();
        let reference = layer_norm_reference(&x, &lw, &lb).unwrap();
        assert!(max_diff(&fused, &reference) < 1e-5);
        let (gf, gr) = ((fused * &upstream).unwrap().sum_all().unwrap().backward().unwrap(), (reference * &upstream).unwrap().sum_all().unwrap().backward().unwrap());
        for t in [x.as_tensor(), lw.as_tensor(), lb.as_tensor()] {
            assert!(max_diff(gf.get(t).unwrap(), gr.get(t).unwrap()) < 1e-4, "layer norm gradient of {:?}", t.shape());
        }
    }

    /// Mish against its written-out f64 form, including inputs far past
    /// where candle's own Mish gradient turns NaN.
    #[test]
    fn mish_matches_its_formula_and_stays_finite() {
        let values: Vec<f32> = vec![-120.0, -20.0, -3.0, -0.5, 0.0, 0.7, 4.0, 30.0, 95.0, 300.0];
        let x32 = Var::from_vec(values.clone(), values.len(), &Device::Cpu).unwrap();
        let x64 = Var::from_vec(values.iter().map(|&v| f64::from(v)).collect::<Vec<_>>(), values.len(), &Device::Cpu).unwrap();
        let (y32, y64) = (mish(&x32).unwrap(), mish(&x64).unwrap());
        let (g32, g64) = (y32.sum_all().unwrap().backward().unwrap(), y64.sum_all().unwrap().backward().unwrap());
        let grad32 = g32.get(&x32).unwrap().to_vec1::<f32>().unwrap();
        let grad64 = g64.get(&x64).unwrap().to_vec1::<f64>().unwrap();
        for (i, (a, b)) in y32.to_vec1::<f32>().unwrap().iter().zip(y64.to_vec1::<f64>().unwrap()).enumerate() {
            assert!((f64::from(*a) - b).abs() <= 1e-5 * b.abs().max(1.0), "mish({}) = {a}, expected {b}", values[i]);
            assert!(grad32[i].is_finite() && (f64::from(grad32[i]) - grad64[i]).abs() < 1e-4, "mish'({}) = {}, expected {}", values[i], grad32[i], grad64[i]);
        }
        // mish(0) = 0, mish'(0) = tanh(ln 2) = 0.6; large x: mish(x) = x, mish'(x) = 1.
        assert!((grad32[4] - 0.6).abs() < 1e-6 && (grad32[9] - 1.0).abs() < 1e-6 && y32.to_vec1::<f32>().unwrap()[9] == 300.0);
    }
}
