//! Prompt-DT's linear and layer-norm layers and self-attention, and the
//! diffuser's Mish, as single candle operations with hand-written backward
//! passes.
//!
//! Built from candle's operations, a training step spent more time in the
//! graph's bookkeeping than in matrix products: a bias or a layer-norm
//! weight broadcast over batch and time gets its gradient through candle's
//! strided reduction, and every intermediate tensor's gradient is allocated
//! and summed (a profile of a batch-128 step: ~20 % reductions, ~24 %
//! gradient sums, ~22 % matrix products). Here a linear layer (with its
//! ReLU or its output's dropout) is one `gemm` call forward and two
//! backward, a layer norm one pass over the rows each way, and
//! self-attention's mix one operation each way.
//!
//! Only f32 takes the fused path; other dtypes (the f64 finite-difference
//! test) run the same maths written out in candle operations, and the tests
//! compare the two paths.

use candle_core::{CpuStorage, CustomOp1, CustomOp3, DType, Device, Layout, Result, Shape, Storage, Tensor, D};
use candle_nn::VarBuilder;
use pd_sim::kernels::{column_sums, contiguous_f32, matmul, needs_grad};

/// `y = x · Wᵀ + b` over the last dimension, `W: [out, in]` (candle-nn's
/// layout and parameter names, so checkpoints keep their tensor names).
pub struct Linear {
    weight: Tensor,
    bias: Tensor,
    /// `Wᵀ` as `[in, out]`, kept for a frozen f32 layer (its weight is no
    /// variable): gemm reads a product's weight in place in this layout,
    /// where it copies `W` into its own layout on every call (a fifth of
    /// one environment's action in a profile).
    weight_t: Option<Tensor>,
}

/// Inference reads the transposed weight for products of 2 to 255 rows
/// with more than 256 outputs in all: there gemm skips its copy of `W` and
/// its sums are the same bit for bit
/// (`a_frozen_layer_gives_the_trained_layers_outputs_bit_for_bit`). gemm
/// gives one row to its matrix-vector kernel and at most 16 × 16 outputs to
/// a small-product kernel, both of which read `W` as stored and sum in
/// another order; from a few hundred rows on, the copy is a small part of
/// the product.
fn reads_weight_in_place(rows: usize, outputs: usize) -> bool {
    (2..256).contains(&rows) && rows * outputs > 256
}

impl Linear {
    pub fn new(inputs: usize, outputs: usize, vb: VarBuilder) -> Result<Linear> {
        let made = candle_nn::linear(inputs, outputs, vb)?;
        let bias = made.bias().cloned().ok_or_else(|| candle_core::Error::Msg("candle_nn::linear has a bias".into()))?;
        Linear::with(made.weight().clone(), bias)
    }

    /// A layer whose fresh weights and bias are zero (it starts as the zero map).
    pub fn zeros(inputs: usize, outputs: usize, vb: VarBuilder) -> Result<Linear> {
        let zero = candle_nn::Init::Const(0.0);
        Linear::with(vb.get_with_hints((outputs, inputs), "weight", zero)?, vb.get_with_hints(outputs, "bias", zero)?)
    }

    fn with(weight: Tensor, bias: Tensor) -> Result<Linear> {
        let weight_t = if weight.dtype() == DType::F32 && !weight.is_variable() { Some(weight.t()?.contiguous()?) } else { None };
        Ok(Linear { weight, bias, weight_t })
    }

    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.forward_with(x, false, None)
    }

    /// `relu(x · Wᵀ + b)` in one pass each way: the ReLU as candle's own
    /// would give it, without candle's element-wise operations (four of them
    /// backward) over the widest activation of Prompt-DT's MLP.
    pub fn forward_relu(&self, x: &Tensor) -> Result<Tensor> {
        self.forward_with(x, true, None)
    }

    /// `(x · Wᵀ + b) ⊙ kept`, dropout on the output inside the layer's own
    /// operation, `kept` given by [`Linear::outputs_for`]'s count of values
    /// (each 0 or 1/(1 − p)); candle's multiplication also took the
    /// gradient of the constant mask.
    pub fn forward_dropped(&self, x: &Tensor, kept: Option<Vec<f32>>) -> Result<Tensor> {
        self.forward_with(x, false, kept)
    }

    /// How many values the layer's output for `x` has.
    pub fn outputs_for(&self, x: &Tensor) -> Result<usize> {
        let (outputs, inputs) = self.weight.dims2()?;
        Ok(x.elem_count() / inputs * outputs)
    }

    fn forward_with(&self, x: &Tensor, relu: bool, kept: Option<Vec<f32>>) -> Result<Tensor> {
        let (outputs, inputs) = self.weight.dims2()?;
        let mut shape = x.dims().to_vec();
        *shape.last_mut().ok_or_else(|| candle_core::Error::Msg("a linear layer needs at least one dimension".into()))? = outputs;
        let rows = x.elem_count() / inputs;
        let flat = x.reshape((rows, inputs))?;
        let y = if x.dtype() == DType::F32 {
            match &self.weight_t {
                // No gradient flows through this product: its backward pass never reads the transposed weight.
                Some(weight_t) if reads_weight_in_place(rows, outputs) && !needs_grad(x) => flat.contiguous()?.apply_op3(weight_t, &self.bias, LinearOp { relu, kept, transposed: true })?,
                _ => flat.contiguous()?.apply_op3(&self.weight, &self.bias, LinearOp { relu, kept, transposed: false })?,
            }
        } else {
            let y = flat.matmul(&self.weight.t()?)?.broadcast_add(&self.bias)?;
            let y = if relu { y.relu()? } else { y };
            match kept {
                Some(mask) => (&y * Tensor::from_vec(mask, y.shape(), y.device())?.to_dtype(y.dtype())?)?,
                None => y,
            }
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
        flat.apply_op3(&self.weight, &self.bias, LayerNormOp { moments: std::sync::Mutex::new(Vec::new()) })?.reshape(x.shape())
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

/// Attention's mix in candle's operations: softmax(q·kᵀ/√d + bias)·v, the
/// weights times the dropout mask `kept` (each 0 or 1/(1 − p)) if there is
/// one, for `q` `[B, heads, Lq, d]`, `k` and `v` `[B, heads, Lk, d]` and
/// `bias` `[B, 1, Lq, Lk]`: `[B, heads, Lq, d]`. Evaluation over cached keys
/// and values runs it; [`self_attention`] is the fused form training takes.
pub fn attention(q: &Tensor, k: &Tensor, v: &Tensor, bias: &Tensor, kept: Option<Vec<f32>>) -> Result<Tensor> {
    let scores = (q.matmul(&k.t()?)? / (q.dim(3)? as f64).sqrt())?.broadcast_add(bias)?;
    let weights = candle_nn::ops::softmax(&scores, D::Minus1)?;
    let weights = match kept {
        Some(mask) => (&weights * Tensor::from_vec(mask, weights.shape(), weights.device())?.to_dtype(weights.dtype())?)?,
        None => weights,
    };
    weights.matmul(v)
}

/// Which tokens of a sequence a self-attention asks for: `count` of them,
/// every `stride`-th from `first` on.
#[derive(Debug, Clone, Copy)]
pub struct QueryRows {
    pub first: usize,
    pub stride: usize,
    pub count: usize,
}

impl QueryRows {
    pub fn all(tokens: usize) -> QueryRows {
        QueryRows { first: 0, stride: 1, count: tokens }
    }

    fn row(self, i: usize) -> usize {
        self.first + i * self.stride
    }
}

/// Self-attention's mix ([`attention`]) for the `queries` tokens of a batch
/// whose queries, keys and values are the thirds of `qkv` `[B, L, 3H]`
/// (a linear layer's output, the heads side by side in each third), `bias`
/// `[B, 1, Lq, L]`: `[B, Lq, H]`, the heads side by side, as one operation
/// with a hand-written backward pass. In candle's operations, splitting
/// `qkv` into heads took three copies each way and three zero-padded
/// gradients to sum, and the scores' scaling, the bias, the softmax's five
/// steps and the dropout were each a node over the `[B, heads, Lq, L]`
/// weights, whose backward passes also took the gradients of the constant
/// bias and mask. Here the mix runs sequence by sequence, each sequence's
/// rows gathered from `qkv` and its gradients written into one `[B, L, 3H]`
/// tensor.
pub fn self_attention(qkv: &Tensor, heads: usize, bias: &Tensor, queries: QueryRows, kept: Option<Vec<f32>>) -> Result<Tensor> {
    let (b, l, three_h) = qkv.dims3()?;
    let h = three_h / 3;
    if qkv.dtype() != DType::F32 {
        let split = |i: usize| qkv.narrow(2, i * h, h)?.reshape((b, l, heads, h / heads))?.transpose(1, 2)?.contiguous();
        let rows = Tensor::from_vec((0..queries.count).map(|i| queries.row(i) as u32).collect::<Vec<u32>>(), queries.count, qkv.device())?;
        let q = split(0)?.index_select(&rows, 2)?;
        return attention(&q, &split(1)?, &split(2)?, bias, kept)?.transpose(1, 2)?.reshape((b, queries.count, h));
    }
    qkv.contiguous()?.apply_op1(SelfAttentionOp { heads, queries, mix: Mix::new(bias, kept)? })
}

/// What the backward pass of a mix needs besides its inputs: the bias, the
/// dropout mask and the softmax's weights (before dropout) the forward pass
/// computed.
struct Mix {
    bias: Tensor,
    kept: Option<Vec<f32>>,
    weights: std::sync::Mutex<Vec<f32>>,
}

/// One sequence's sizes: `queries` × `keys` weights, rows of `width`.
#[derive(Clone, Copy)]
struct MixDims {
    queries: usize,
    keys: usize,
    width: usize,
}

impl Mix {
    fn new(bias: &Tensor, kept: Option<Vec<f32>>) -> Result<Mix> {
        Ok(Mix { bias: bias.contiguous()?, kept, weights: std::sync::Mutex::new(Vec::new()) })
    }

    fn weights(&self) -> Result<std::sync::MutexGuard<'_, Vec<f32>>> {
        self.weights.lock().map_err(|_| candle_core::Error::Msg("an attention's weights were poisoned".into()))
    }

    /// Checks the bias against `batch` sequences of `dims`.
    fn check(&self, batch: usize, dims: MixDims) -> Result<()> {
        if self.bias.dims() != [batch, 1, dims.queries, dims.keys] {
            candle_core::bail!("attention of {batch} × {} queries over {} keys given a bias of {:?}", dims.queries, dims.keys, self.bias.dims());
        }
        Ok(())
    }

    /// The forward pass of `sequences` sequences (`heads` to a batch row),
    /// sequence `s`'s q, k and v gathered into the buffers by `gather(s, q,
    /// k, v)`, its output handed to `scatter(s, out)`.
    fn forward(&self, sequences: usize, heads: usize, dims: MixDims, gather: impl Fn(usize, &mut [f32], &mut [f32], &mut [f32]), mut scatter: impl FnMut(usize, &[f32])) -> Result<()> {
        let MixDims { queries, keys, width } = dims;
        let scale = 1.0 / (width as f32).sqrt();
        let mut weights = vec![0.0; sequences * queries * keys];
        let (mut q, mut k, mut v, mut out) = (vec![0.0; queries * width], vec![0.0; keys * width], vec![0.0; keys * width], vec![0.0; queries * width]);
        with_values(&self.bias, |bias| {
            for (s, w) in weights.chunks_exact_mut(queries * keys).enumerate() {
                gather(s, &mut q, &mut k, &mut v);
                matmul(w, &q, &k, queries, width, keys, false, true, false);
                for (row, bias) in w.chunks_exact_mut(keys).zip(bias[(s / heads) * queries * keys..][..queries * keys].chunks_exact(keys)) {
                    row.iter_mut().zip(bias).for_each(|(x, b)| *x = *x * scale + b);
                    let max = row.iter().fold(f32::NEG_INFINITY, |m, &x| m.max(x));
                    row.iter_mut().for_each(|x| *x = (*x - max).exp());
                    let sum: f32 = row.iter().sum();
                    row.iter_mut().for_each(|x| *x /= sum);
                }
                matmul(&mut out, &self.kept_weights(w, s, dims), &v, queries, keys, width, false, false, false);
                scatter(s, &out);
            }
            Ok(())
        })?;
        *self.weights()? = weights;
        Ok(())
    }

    /// Sequence `s`'s weights `w` times its dropout mask, if any.
    fn kept_weights(&self, w: &[f32], s: usize, dims: MixDims) -> Vec<f32> {
        let size = dims.queries * dims.keys;
        match &self.kept {
            Some(mask) => w.iter().zip(&mask[s * size..][..size]).map(|(w, m)| w * m).collect(),
            None => w.to_vec(),
        }
    }

    /// The backward pass: sequence by sequence, its q, k, v and upstream
    /// gradient `g` gathered by `gather(s, q, k, v, g)`, the gradients of
    /// q, k and v handed to `scatter(s, gq, gk, gv)`.
    fn backward(&self, sequences: usize, dims: MixDims, gather: impl Fn(usize, &mut [f32], &mut [f32], &mut [f32], &mut [f32]), mut scatter: impl FnMut(usize, &[f32], &[f32], &[f32])) -> Result<()> {
        let MixDims { queries, keys, width } = dims;
        let scale = 1.0 / (width as f32).sqrt();
        let weights = self.weights()?;
        let (mut q, mut k, mut v, mut g) = (vec![0.0; queries * width], vec![0.0; keys * width], vec![0.0; keys * width], vec![0.0; queries * width]);
        let (mut gq, mut gk, mut gv, mut g_weights) = (vec![0.0; queries * width], vec![0.0; keys * width], vec![0.0; keys * width], vec![0.0; queries * keys]);
        for s in 0..sequences {
            gather(s, &mut q, &mut k, &mut v, &mut g);
            let at = s * queries * keys;
            let w = &weights[at..at + queries * keys];
            // out = (P ⊙ M)·v: dv = (P ⊙ M)ᵀ·g, dP = (g·vᵀ) ⊙ M.
            matmul(&mut gv, &self.kept_weights(w, s, dims), &g, keys, queries, width, true, false, false);
            matmul(&mut g_weights, &g, &v, queries, width, keys, false, true, false);
            if let Some(mask) = &self.kept {
                g_weights.iter_mut().zip(&mask[at..at + queries * keys]).for_each(|(g, m)| *g *= m);
            }
            // Through the softmax: dS = P ⊙ (dP − Σ dP ⊙ P) per row, then the scale.
            for (gw, p) in g_weights.chunks_exact_mut(keys).zip(w.chunks_exact(keys)) {
                let dot: f32 = gw.iter().zip(p).map(|(g, p)| g * p).sum();
                gw.iter_mut().zip(p).for_each(|(g, p)| *g = p * (*g - dot) * scale);
            }
            matmul(&mut gq, &g_weights, &k, queries, keys, width, false, false, false);
            matmul(&mut gk, &g_weights, &q, keys, queries, width, true, false, false);
            scatter(s, &gq, &gk, &gv);
        }
        Ok(())
    }
}

struct SelfAttentionOp {
    heads: usize,
    queries: QueryRows,
    mix: Mix,
}

/// Where sequence `s` (head `s % heads` of batch row `s / heads`) has its
/// rows in `qkv` `[B, L, 3H]` (and its gradient) and in the output
/// `[B, Lq, H]`: offsets of each row's `width` values.
#[derive(Clone, Copy)]
struct HeadRows {
    heads: usize,
    tokens: usize,
    hidden: usize,
    width: usize,
    queries: QueryRows,
}

impl HeadRows {
    /// Token `token`'s query in `qkv`; its key and value follow at `hidden` and `2 · hidden`.
    fn token(self, s: usize, token: usize) -> usize {
        ((s / self.heads) * self.tokens + token) * 3 * self.hidden + (s % self.heads) * self.width
    }

    fn output(self, s: usize, i: usize) -> usize {
        ((s / self.heads) * self.queries.count + i) * self.hidden + (s % self.heads) * self.width
    }

    /// Copies sequence `s`'s queries, keys and values out of `qkv`.
    fn gather(self, qkv: &[f32], s: usize, q: &mut [f32], k: &mut [f32], v: &mut [f32]) {
        let width = self.width;
        for (i, q) in q.chunks_exact_mut(width).enumerate() {
            q.copy_from_slice(&qkv[self.token(s, self.queries.row(i))..][..width]);
        }
        for (j, (k, v)) in k.chunks_exact_mut(width).zip(v.chunks_exact_mut(width)).enumerate() {
            let at = self.token(s, j);
            k.copy_from_slice(&qkv[at + self.hidden..][..width]);
            v.copy_from_slice(&qkv[at + 2 * self.hidden..][..width]);
        }
    }

    /// Writes sequence `s`'s gradients of its queries, keys and values into `g_qkv`.
    fn scatter(self, g_qkv: &mut [f32], s: usize, dq: &[f32], dk: &[f32], dv: &[f32]) {
        let width = self.width;
        for (i, dq) in dq.chunks_exact(width).enumerate() {
            g_qkv[self.token(s, self.queries.row(i))..][..width].copy_from_slice(dq);
        }
        for (j, (dk, dv)) in dk.chunks_exact(width).zip(dv.chunks_exact(width)).enumerate() {
            let at = self.token(s, j);
            g_qkv[at + self.hidden..][..width].copy_from_slice(dk);
            g_qkv[at + 2 * self.hidden..][..width].copy_from_slice(dv);
        }
    }
}

impl SelfAttentionOp {
    /// The batch rows, where each sequence's rows lie, and one sequence's sizes, for `qkv`'s shape.
    fn dims(&self, qkv: &Shape) -> Result<(usize, HeadRows, MixDims)> {
        let (b, l, three_h) = qkv.dims3()?;
        let h = three_h / 3;
        if three_h % 3 != 0 || h % self.heads != 0 || self.queries.count == 0 || self.queries.row(self.queries.count - 1) >= l {
            candle_core::bail!("self-attention of {} heads and queries {:?} given qkv {qkv:?}", self.heads, self.queries);
        }
        let width = h / self.heads;
        Ok((b, HeadRows { heads: self.heads, tokens: l, hidden: h, width, queries: self.queries }, MixDims { queries: self.queries.count, keys: l, width }))
    }
}

impl CustomOp1 for SelfAttentionOp {
    fn name(&self) -> &'static str {
        "pd-self-attention"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        let qkv = contiguous_f32(storage, layout)?;
        let (b, rows, dims) = self.dims(layout.shape())?;
        self.mix.check(b, dims)?;
        let mut out = vec![0.0; b * dims.queries * rows.hidden];
        self.mix.forward(
            b * self.heads,
            self.heads,
            dims,
            |s, q, k, v| rows.gather(qkv, s, q, k, v),
            |s, o| {
                for (i, o) in o.chunks_exact(rows.width).enumerate() {
                    out[rows.output(s, i)..][..rows.width].copy_from_slice(o);
                }
            },
        )?;
        Ok((CpuStorage::F32(out), Shape::from((b, dims.queries, rows.hidden))))
    }

    fn bwd(&self, qkv: &Tensor, _out: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        let (b, rows, dims) = self.dims(qkv.shape())?;
        let mut g_qkv = vec![0.0; b * rows.tokens * 3 * rows.hidden];
        with_values(qkv, |x| {
            with_values(grad, |g| {
                self.mix.backward(
                    b * self.heads,
                    dims,
                    |s, q, k, v, gs| {
                        rows.gather(x, s, q, k, v);
                        for (i, gs) in gs.chunks_exact_mut(rows.width).enumerate() {
                            gs.copy_from_slice(&g[rows.output(s, i)..][..rows.width]);
                        }
                    },
                    |s, dq, dk, dv| rows.scatter(&mut g_qkv, s, dq, dk, dv),
                )
            })
        })?;
        gradient(qkv, || Ok(g_qkv))
    }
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
        gradient(x, || with_values(x, |x| with_values(grad, |g| Ok(x.iter().zip(g).map(|(&v, g)| g * mish_slope(v)).collect()))))
    }
}

/// `f` on the f32 values of `t`: its storage itself when `t` is contiguous
/// (a backward pass reads activations of several MB), a copy otherwise.
fn with_values<R>(t: &Tensor, f: impl FnOnce(&[f32]) -> Result<R>) -> Result<R> {
    {
        let (storage, layout) = t.storage_and_layout();
        if let (Storage::Cpu(cpu), Some((start, end))) = (&*storage, layout.contiguous_offsets()) {
            return f(&cpu.as_slice::<f32>()?[start..end]);
        }
    }
    f(&t.flatten_all()?.to_vec1::<f32>()?)
}

/// The gradient of `t` (shaped like it) from `compute`, if the graph wants one.
fn gradient(t: &Tensor, compute: impl FnOnce() -> Result<Vec<f32>>) -> Result<Option<Tensor>> {
    if !needs_grad(t) {
        return Ok(None);
    }
    Ok(Some(Tensor::from_vec(compute()?, t.shape(), &Device::Cpu)?))
}

/// A linear layer, its output through a ReLU with `relu`, then times the
/// dropout mask `kept` if there is one.
struct LinearOp {
    relu: bool,
    kept: Option<Vec<f32>>,
    /// The weight is given as `Wᵀ`, `[in, out]` (a frozen layer's inference).
    transposed: bool,
}

impl CustomOp3 for LinearOp {
    fn name(&self) -> &'static str {
        if self.relu { "pd-linear-relu" } else { "pd-linear" }
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout, s3: &CpuStorage, l3: &Layout) -> Result<(CpuStorage, Shape)> {
        let (x, w, b) = (contiguous_f32(s1, l1)?, contiguous_f32(s2, l2)?, contiguous_f32(s3, l3)?);
        let (rows, inputs) = l1.shape().dims2()?;
        let (outputs, w_inputs) = if self.transposed { let (i, o) = l2.shape().dims2()?; (o, i) } else { l2.shape().dims2()? };
        if w_inputs != inputs || b.len() != outputs {
            candle_core::bail!("linear layer [{outputs}, {w_inputs}] with bias {} given input [{rows}, {inputs}]", b.len());
        }
        // Every row starts as the bias, and the product is added to it.
        let mut y = b.repeat(rows);
        matmul(&mut y, x, w, rows, inputs, outputs, false, !self.transposed, true);
        if self.relu {
            y.iter_mut().for_each(|v| *v = v.max(0.0));
        }
        if let Some(mask) = &self.kept {
            if mask.len() != y.len() {
                candle_core::bail!("a dropout mask of {} values for a linear layer's {} outputs", mask.len(), y.len());
            }
            y.iter_mut().zip(mask).for_each(|(v, m)| *v *= m);
        }
        Ok((CpuStorage::F32(y), Shape::from((rows, outputs))))
    }

    fn bwd(&self, x: &Tensor, w: &Tensor, b: &Tensor, y: &Tensor, grad: &Tensor) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        if self.transposed {
            candle_core::bail!("a frozen linear layer's inference product has no backward pass");
        }
        match (self.relu, &self.kept) {
            (false, None) => with_values(grad, |g| linear_gradients(x, w, b, g)),
            (relu, kept) => {
                // Through the mask, then behind the ReLU where the output is
                // positive (a dropped output is 0, and so is its gradient).
                let masked: Vec<f32> = with_values(y, |y| {
                    with_values(grad, |g| {
                        Ok(g.iter()
                            .zip(y)
                            .enumerate()
                            .map(|(i, (&g, &y))| {
                                let g = kept.as_ref().map_or(g, |m| g * m[i]);
                                if relu && y <= 0.0 { 0.0 } else { g }
                            })
                            .collect())
                    })
                })?;
                linear_gradients(x, w, b, &masked)
            }
        }
    }
}

/// A linear layer's gradients of input, weight and bias (those the graph
/// wants) from the gradient `g` of its output before any activation.
fn linear_gradients(x: &Tensor, w: &Tensor, b: &Tensor, g: &[f32]) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
    let (rows, inputs) = x.dims2()?;
    let outputs = w.dim(0)?;
    let gx = gradient(x, || {
        let mut gx = vec![0.0; rows * inputs];
        with_values(w, |w| {
            matmul(&mut gx, g, w, rows, outputs, inputs, false, false, false);
            Ok(())
        })?;
        Ok(gx)
    })?;
    let gw = gradient(w, || {
        let mut gw = vec![0.0; outputs * inputs];
        with_values(x, |x| {
            matmul(&mut gw, g, x, outputs, rows, inputs, true, false, false);
            Ok(())
        })?;
        Ok(gw)
    })?;
    let gb = gradient(b, || {
        let mut gb = vec![0.0; outputs];
        column_sums(g, rows, outputs, &mut gb);
        Ok(gb)
    })?;
    Ok((gx, gw, gb))
}

struct LayerNormOp {
    /// Each row's mean and 1/std from the forward pass, for the backward one.
    moments: std::sync::Mutex<Vec<(f32, f32)>>,
}

impl LayerNormOp {
    fn moments(&self) -> Result<std::sync::MutexGuard<'_, Vec<(f32, f32)>>> {
        self.moments.lock().map_err(|_| candle_core::Error::Msg("a layer norm's moments were poisoned".into()))
    }
}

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
        let mut moments = Vec::with_capacity(rows);
        for (out, row) in y.chunks_exact_mut(width).zip(x.chunks_exact(width)) {
            let (mean, inv_std) = row_moments(row);
            moments.push((mean, inv_std));
            for (((o, &v), &w), &b) in out.iter_mut().zip(row).zip(w).zip(b) {
                *o = (v - mean) * inv_std * w + b;
            }
        }
        *self.moments()? = moments;
        Ok((CpuStorage::F32(y), Shape::from((rows, width))))
    }

    fn bwd(&self, x: &Tensor, w: &Tensor, b: &Tensor, _y: &Tensor, grad: &Tensor) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let moments = self.moments()?;
        with_values(x, |xs| with_values(w, |ws| with_values(grad, |g| layer_norm_gradients(x, w, b, xs, ws, g, &moments))))
    }
}

/// The layer norm's gradients of input, weight and bias (those the graph
/// wants) from the values of `x`, `w` and the upstream gradient `g`, and
/// the rows' `moments` of the forward pass.
#[allow(clippy::too_many_arguments)]
fn layer_norm_gradients(x: &Tensor, w: &Tensor, b: &Tensor, xs: &[f32], ws: &[f32], g: &[f32], moments: &[(f32, f32)]) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
    let (rows, width) = x.dims2()?;
    if moments.len() != rows {
        candle_core::bail!("a layer norm's backward pass over {rows} rows with the moments of {}", moments.len());
    }
    let (mut gx, mut gw, mut gb) = (vec![0.0; rows * width], vec![0.0; width], vec![0.0; width]);
    let mut normed = vec![0.0; width];
    let mut g_normed = vec![0.0; width];
    for (((row, g_row), gx_row), &(mean, inv_std)) in xs.chunks_exact(width).zip(g.chunks_exact(width)).zip(gx.chunks_exact_mut(width)).zip(moments) {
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
        let linear = Linear::with(w.as_tensor().clone(), b.as_tensor().clone()).unwrap();
        let fused = linear.forward(&x).unwrap();
        let reference = x.broadcast_matmul(&w.t().unwrap()).unwrap().broadcast_add(&b).unwrap();
        assert!(max_diff(&fused, &reference) < 1e-5);
        let (gf, gr) = ((fused * &upstream).unwrap().sum_all().unwrap().backward().unwrap(), (&reference * &upstream).unwrap().sum_all().unwrap().backward().unwrap());
        for t in [x.as_tensor(), w.as_tensor(), b.as_tensor()] {
            assert!(max_diff(gf.get(t).unwrap(), gr.get(t).unwrap()) < 1e-5, "linear gradient of {:?}", t.shape());
        }

        let kept: Vec<f32> = (0..2 * 3 * 5).map(|i| if i % 4 == 1 { 0.0 } else { 1.25 }).collect();
        for relu in [false, true] {
            let op = LinearOp { relu, kept: Some(kept.clone()), transposed: false };
            let fused = x.reshape((6, 8)).unwrap().apply_op3(&w, &b, op).unwrap().reshape((2, 3, 5)).unwrap();
            let pre = if relu { reference.relu().unwrap() } else { reference.clone() };
            let dropped = (&pre * Tensor::from_vec(kept.clone(), (2, 3, 5), &dev).unwrap()).unwrap();
            assert!(max_diff(&fused, &dropped) < 1e-5);
            let (gf, gr) = ((fused * &upstream).unwrap().sum_all().unwrap().backward().unwrap(), (dropped * &upstream).unwrap().sum_all().unwrap().backward().unwrap());
            for t in [x.as_tensor(), w.as_tensor(), b.as_tensor()] {
                assert!(max_diff(gf.get(t).unwrap(), gr.get(t).unwrap()) < 1e-5, "dropped linear (ReLU {relu}) gradient of {:?}", t.shape());
            }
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

    /// A frozen layer (plain tensors, as a checkpoint loads) reads its
    /// transposed weight; its outputs are a trained layer's (variables, `W`
    /// as stored) bit for bit, with and without the ReLU, at Prompt-DT's
    /// and the diffuser's shapes, every row count to 79 and some beyond, on
    /// both sides of the in-place rule. A gemm whose sums differ by layout
    /// fails here.
    #[test]
    fn a_frozen_layer_gives_the_trained_layers_outputs_bit_for_bit() {
        let dev = Device::Cpu;
        let shapes = [(128, 384), (128, 128), (128, 512), (512, 128), (1, 128), (6, 128), (20, 128), (128, 6), (171, 256), (256, 256), (256, 135)];
        for (inputs, outputs) in shapes {
            let (w, b) = (data(outputs * inputs, 1.0), data(outputs, 2.0));
            let trained = Linear::with(Var::from_vec(w.clone(), (outputs, inputs), &dev).unwrap().as_tensor().clone(), Var::from_vec(b.clone(), outputs, &dev).unwrap().as_tensor().clone()).unwrap();
            let frozen = Linear::with(Tensor::from_vec(w, (outputs, inputs), &dev).unwrap(), Tensor::from_vec(b, outputs, &dev).unwrap()).unwrap();
            assert!(trained.weight_t.is_none() && frozen.weight_t.is_some());
            for rows in (1..80).chain([100, 128, 200, 255, 256, 960]) {
                let x = Tensor::from_vec(data(rows * inputs, 3.0), (rows, inputs), &dev).unwrap();
                for (a, b) in [(trained.forward(&x).unwrap(), frozen.forward(&x).unwrap()), (trained.forward_relu(&x).unwrap(), frozen.forward_relu(&x).unwrap())] {
                    let (a, b) = (a.flatten_all().unwrap().to_vec1::<f32>().unwrap(), b.flatten_all().unwrap().to_vec1::<f32>().unwrap());
                    let differing = a.iter().zip(&b).filter(|(a, b)| a.to_bits() != b.to_bits()).count();
                    assert_eq!(differing, 0, "[{rows}, {inputs}] → {outputs}: {differing} of {} outputs differ", a.len());
                }
            }
        }
    }

    /// Fused self-attention on a `qkv` tensor against its reference path
    /// (candle's operations on f64): 2 sequences of 9 tokens, 2 heads of
    /// width 2, the queries every third token from the second (as the last
    /// block asks for the state tokens), with a dropout mask.
    #[test]
    fn fused_self_attention_matches_candles_operations() {
        let dev = Device::Cpu;
        let qkv = data(2 * 9 * 12, 0.5);
        let queries = QueryRows { first: 1, stride: 3, count: 3 };
        let bias: Vec<f32> = (0..2 * 3 * 9).map(|i| if (i % 9) > 3 * ((i / 9) % 3) + 1 { -1e9 } else { 0.0 }).collect();
        let upstream = data(2 * 3 * 4, 7.0);
        let kept: Vec<f32> = (0..2 * 2 * 3 * 9).map(|i| if i % 5 == 0 { 0.0 } else { 1.25 }).collect();
        let run = |dtype: DType| {
            let x = Var::from_tensor(&Tensor::from_slice(&qkv, (2, 9, 12), &dev).unwrap().to_dtype(dtype).unwrap()).unwrap();
            let bias = Tensor::from_slice(&bias, (2, 1, 3, 9), &dev).unwrap().to_dtype(dtype).unwrap();
            let out = self_attention(&x, 2, &bias, queries, Some(kept.clone())).unwrap();
            let upstream = Tensor::from_slice(&upstream, (2, 3, 4), &dev).unwrap().to_dtype(dtype).unwrap();
            let grads = (&out * upstream).unwrap().sum_all().unwrap().backward().unwrap();
            let values = |t: &Tensor| t.to_dtype(DType::F64).unwrap().flatten_all().unwrap().to_vec1::<f64>().unwrap();
            [values(&out), values(grads.get(&x).unwrap())]
        };
        let (fused, reference) = (run(DType::F32), run(DType::F64));
        for (what, (a, b)) in ["output", "dqkv"].iter().zip(fused.iter().zip(&reference)) {
            assert_eq!(a.len(), b.len());
            for (x, y) in a.iter().zip(b) {
                assert!((x - y).abs() < 1e-5, "{what}: {x} against {y}");
            }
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
