//! Prompt-DT's linear and layer-norm layers, and the diffuser's Mish, as
//! single candle operations with hand-written backward passes; attention
//! in candle's operations where gradients flow, and evaluation's on slices,
//! bit for bit what candle's operations give.
//!
//! Built from candle's operations, a training step spent more time in the
//! graph's bookkeeping than in matrix products: a bias or a layer-norm
//! weight broadcast over batch and time gets its gradient through candle's
//! strided reduction, and every intermediate tensor's gradient is allocated
//! and summed (a profile of a batch-128 step: ~20 % reductions, ~24 %
//! gradient sums, ~22 % matrix products). Here a linear layer (with its
//! ReLU) is one `gemm` call forward and two backward, and a layer norm
//! one pass over the rows each way. A GPT-2 block in training is one
//! operation built of the same pieces (`fused_block.rs`).
//!
//! Only f32 takes the fused path; other dtypes (the f64 finite-difference
//! test) run the same maths written out in candle operations, and the tests
//! compare the two paths.

use candle_core::{
    CpuStorage, CustomOp1, CustomOp3, D, DType, Device, Layout, Result, Shape, Storage, Tensor,
};
use candle_nn::VarBuilder;
use pd_numerics::kernels::{
    Strided, column_sums, contiguous_f32, matmul, matmul_strided, needs_grad, product,
};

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
        let bias = made
            .bias()
            .cloned()
            .ok_or_else(|| candle_core::Error::Msg("candle_nn::linear has a bias".into()))?;
        Linear::with(made.weight().clone(), bias)
    }

    /// A layer whose fresh weights and bias are zero (it starts as the zero map).
    pub fn zeros(inputs: usize, outputs: usize, vb: VarBuilder) -> Result<Linear> {
        let zero = candle_nn::Init::Const(0.0);
        Linear::with(
            vb.get_with_hints((outputs, inputs), "weight", zero)?,
            vb.get_with_hints(outputs, "bias", zero)?,
        )
    }

    fn with(weight: Tensor, bias: Tensor) -> Result<Linear> {
        let weight_t = if weight.dtype() == DType::F32 && !weight.is_variable() {
            Some(weight.t()?.contiguous()?)
        } else {
            None
        };
        Ok(Linear {
            weight,
            bias,
            weight_t,
        })
    }

    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.forward_with(x, false)
    }

    /// `relu(x · Wᵀ + b)` in one pass each way: the ReLU as candle's own
    /// would give it, without candle's element-wise operations (four of them
    /// backward) over the widest activation of Prompt-DT's MLP.
    pub fn forward_relu(&self, x: &Tensor) -> Result<Tensor> {
        self.forward_with(x, true)
    }

    /// The weight `[out, in]` and the bias.
    pub(crate) fn parameters(&self) -> [&Tensor; 2] {
        [&self.weight, &self.bias]
    }

    fn forward_with(&self, x: &Tensor, relu: bool) -> Result<Tensor> {
        let (outputs, inputs) = self.weight.dims2()?;
        let mut shape = x.dims().to_vec();
        *shape.last_mut().ok_or_else(|| {
            candle_core::Error::Msg("a linear layer needs at least one dimension".into())
        })? = outputs;
        let rows = x.elem_count() / inputs;
        let flat = x.reshape((rows, inputs))?;
        let y = if x.dtype() == DType::F32 {
            match &self.weight_t {
                // No gradient flows through this product: its backward pass never reads the transposed weight.
                Some(weight_t) if reads_weight_in_place(rows, outputs) && !needs_grad(x) => {
                    flat.contiguous()?.apply_op3(
                        weight_t,
                        &self.bias,
                        LinearOp {
                            relu,
                            transposed: true,
                        },
                    )?
                }
                _ => flat.contiguous()?.apply_op3(
                    &self.weight,
                    &self.bias,
                    LinearOp {
                        relu,
                        transposed: false,
                    },
                )?,
            }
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
        Ok(LayerNorm {
            weight: vb.get_with_hints(size, "weight", candle_nn::Init::Const(1.0))?,
            bias: vb.get_with_hints(size, "bias", candle_nn::Init::Const(0.0))?,
        })
    }

    /// The weight and the bias.
    pub(crate) fn parameters(&self) -> [&Tensor; 2] {
        [&self.weight, &self.bias]
    }

    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        if x.dtype() != DType::F32 {
            return layer_norm_reference(x, &self.weight, &self.bias);
        }
        let width = self.weight.dim(0)?;
        let flat = x.reshape((x.elem_count() / width, width))?.contiguous()?;
        let sums = RowSums::for_pass(needs_grad(x) || needs_grad(&self.weight));
        flat.apply_op3(
            &self.weight,
            &self.bias,
            LayerNormOp {
                sums,
                moments: std::sync::Mutex::new(Vec::new()),
            },
        )?
        .reshape(x.shape())
    }
}

/// How a layer norm sums a row's values for its mean and variance.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) enum RowSums {
    /// One after another, as evaluation has always summed them: the
    /// committed evaluation results come out again bit for bit.
    InOrder,
    /// In eight interleaved partial sums, as a vector unit adds: in order,
    /// each add waits on the one before, and the layer norms took 5–6 % of
    /// a training step in a profile.
    InLanes,
}

impl RowSums {
    /// In lanes for a pass whose gradients are taken (training, tuning),
    /// in order for inference.
    pub(crate) fn for_pass(with_gradients: bool) -> RowSums {
        if with_gradients {
            RowSums::InLanes
        } else {
            RowSums::InOrder
        }
    }

    /// Each row's mean and 1/std, `x` being rows of `width` values.
    fn moments(self, x: &[f32], width: usize) -> Vec<(f32, f32)> {
        let mut moments = Vec::with_capacity(x.len() / width);
        match self {
            RowSums::InOrder => {
                let mut groups = x.chunks_exact(ROWS_AT_ONCE * width);
                for group in groups.by_ref() {
                    moments.extend(in_order_moments::<ROWS_AT_ONCE>(group, width));
                }
                for row in groups.remainder().chunks_exact(width) {
                    moments.extend(in_order_moments::<1>(row, width));
                }
            }
            RowSums::InLanes => {
                let n = width as f32;
                for row in x.chunks_exact(width) {
                    let mean = in_lanes(row, |v| v) / n;
                    let variance = in_lanes(row, |v| (v - mean) * (v - mean)) / n;
                    moments.push((mean, 1.0 / (variance + LAYER_NORM_EPS as f32).sqrt()));
                }
            }
        }
        moments
    }
}

/// How many rows [`RowSums::InOrder`] sums side by side.
const ROWS_AT_ONCE: usize = 8;

/// The mean and 1/std of each of the `ROWS` rows of `width` values in
/// `group`, each row's values added one after another as `Iterator::sum`
/// adds them (from its empty sum on), so bit for bit. One row's adds each
/// wait on the one before; the rows' chains are independent and run side
/// by side (the layer norms were a ninth of an action in a profile of
/// inference, summed row by row).
// `j` indexes all the rows' slices at once.
#[allow(clippy::needless_range_loop)]
fn in_order_moments<const ROWS: usize>(group: &[f32], width: usize) -> [(f32, f32); ROWS] {
    let n = width as f32;
    let rows: [&[f32]; ROWS] = std::array::from_fn(|r| &group[r * width..(r + 1) * width]);
    let empty: f32 = std::iter::empty::<f32>().sum();
    let mut sums = [empty; ROWS];
    for j in 0..width {
        let column: [f32; ROWS] = std::array::from_fn(|r| rows[r][j]);
        sums = std::array::from_fn(|r| sums[r] + column[r]);
    }
    let means = sums.map(|sum| sum / n);
    let mut squares = [empty; ROWS];
    for j in 0..width {
        let column: [f32; ROWS] = std::array::from_fn(|r| rows[r][j] - means[r]);
        squares = std::array::from_fn(|r| squares[r] + column[r] * column[r]);
    }
    std::array::from_fn(|r| {
        (
            means[r],
            1.0 / (squares[r] / n + LAYER_NORM_EPS as f32).sqrt(),
        )
    })
}

/// The sum of `value` over `values` in eight interleaved partial sums ([`RowSums::InLanes`]).
fn in_lanes(values: &[f32], value: impl Fn(f32) -> f32) -> f32 {
    const LANES: usize = 8;
    let mut lanes = [0.0f32; LANES];
    let chunks = values.chunks_exact(LANES);
    let rest = chunks.remainder();
    for chunk in chunks {
        for (lane, &v) in lanes.iter_mut().zip(chunk) {
            *lane += value(v);
        }
    }
    for (lane, &v) in lanes.iter_mut().zip(rest) {
        *lane += value(v);
    }
    ((lanes[0] + lanes[4]) + (lanes[2] + lanes[6]))
        + ((lanes[1] + lanes[5]) + (lanes[3] + lanes[7]))
}

/// Layer norm written out in differentiable candle operations (candle's
/// fused layer norm drops gradients, docs/design.md).
pub fn layer_norm_reference(x: &Tensor, weight: &Tensor, bias: &Tensor) -> Result<Tensor> {
    let centred = x.broadcast_sub(&x.mean_keepdim(D::Minus1)?)?;
    let variance = centred.sqr()?.mean_keepdim(D::Minus1)?;
    let normed = centred.broadcast_div(&(variance + LAYER_NORM_EPS)?.sqrt()?)?;
    normed.broadcast_mul(weight)?.broadcast_add(bias)
}

/// Attention's mix in candle's operations: softmax(q·kᵀ/√d + bias)·v, the
/// weights times the dropout mask `kept` (each 0 or 1/(1 − p)) if there is
/// one, for `q` `[B, heads, Lq, d]`, `k` and `v` `[B, heads, Lk, d]` and
/// `bias` `[B, 1, Lq, Lk]`: `[B, heads, Lq, d]`. The layers' path of other
/// dtypes than f32 takes it ([`self_attention`]); evaluation's attention
/// ([`cached_self_attention`]) gives what it gives, bit for bit.
fn attention(
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    bias: &Tensor,
    kept: Option<Vec<f32>>,
) -> Result<Tensor> {
    let scores = (q.matmul(&k.t()?)? / (q.dim(3)? as f64).sqrt())?.broadcast_add(bias)?;
    let weights = candle_nn::ops::softmax(&scores, D::Minus1)?;
    let weights = match kept {
        Some(mask) => {
            (&weights
                * Tensor::from_vec(mask, weights.shape(), weights.device())?
                    .to_dtype(weights.dtype())?)?
        }
        None => weights,
    };
    weights.matmul(v)
}

/// Scores' scale 1/√d as candle's `Tensor / f64` applies it: an affine
/// map by the reciprocal, taken in f64.
fn score_scale(d: usize) -> f32 {
    (1.0 / (d as f64).sqrt()) as f32
}

/// Rows of `keys` scores `q·kᵀ` into attention weights as
/// [`attention`]'s candle operations make them, step for step: scaled
/// (`v · scale + 0`), plus the bias row, less the row's maximum, `exp`
/// ([`exp_or_zero`]), over the row's sum (`VecOps::vec_reduce_sum`, candle's
/// own).
fn softmax_as_candle(scores: &mut [f32], bias: &[f32], keys: usize, scale: f32) {
    for (row, bias) in scores.chunks_exact_mut(keys).zip(bias.chunks_exact(keys)) {
        row.iter_mut()
            .zip(bias)
            .for_each(|(x, b)| *x = (*x * scale + 0.0) + b);
        let max = row.iter().copied().fold(f32::NEG_INFINITY, f32::max);
        row.iter_mut().for_each(|x| *x = exp_or_zero(*x - max));
        let mut sum = 0.0f32;
        // SAFETY: `row` holds `keys` values and `sum` is one.
        unsafe {
            <f32 as candle_core::cpu::kernels::VecOps>::vec_reduce_sum(row.as_ptr(), &mut sum, keys)
        };
        row.iter_mut().for_each(|x| *x /= sum);
    }
}

/// Evaluation's self-attention over cached keys: the `queries` tokens of
/// `qkv` `[B, L, 3H]` from `first_query` on (a linear layer's output, the
/// heads side by side in each third) attending over the `past` keys and
/// values `[B, heads, P, d]` (a prompt's, if any) followed by `qkv`'s own
/// L, `bias` `[B, 1, Lq, P + L]`: `[B, Lq, H]`, the heads side by side.
/// Queries and keys are read in place, and each score product is split at
/// the past's keys; the values are copied into one `[P + L, d]` run per
/// sequence and head, since the weights' sum over keys must stay one
/// product. What it gives is [`attention`]'s over the split and joined
/// heads, bit for bit (`cached_attention_is_attention_bit_for_bit`):
/// those copies were 7 % of 32 environments' action in a profile.
pub fn cached_self_attention(
    qkv: &Tensor,
    heads: usize,
    past: Option<(&Tensor, &Tensor)>,
    bias: &Tensor,
    first_query: usize,
    queries: usize,
) -> Result<Tensor> {
    if qkv.dtype() != DType::F32 {
        candle_core::bail!(
            "evaluation's attention over cached keys runs in f32, not {:?}",
            qkv.dtype()
        );
    }
    let (b, l, three_h) = qkv.dims3()?;
    let h = three_h / 3;
    let d = h / heads;
    let p = match past {
        Some((keys, values)) => {
            let p = keys.dim(2)?;
            if keys.dims4()? != (b, heads, p, d) || values.dims4()? != (b, heads, p, d) {
                candle_core::bail!(
                    "cached keys {:?} and values {:?} for {b} sequences of {heads} heads of {d}",
                    keys.dims(),
                    values.dims()
                );
            }
            p
        }
        None => 0,
    };
    let lk = p + l;
    if bias.dims4()? != (b, 1, queries, lk) || first_query + queries > l || heads * d != h {
        candle_core::bail!(
            "self-attention of {queries} queries from token {first_query} of {:?} over {p} cached keys with a bias {:?}",
            qkv.dims(),
            bias.dims()
        );
    }
    let scale = score_scale(d);
    let mut out = vec![0.0f32; b * queries * h];
    let (mut weights, mut values) = (vec![0.0f32; queries * lk], vec![0.0f32; lk * d]);
    let no_past = Tensor::zeros(0, DType::F32, &Device::Cpu)?;
    let (past_keys, past_values) = past.unwrap_or((&no_past, &no_past));
    with_values(qkv, |xs| {
        with_values(past_keys, |pk| {
            with_values(past_values, |pv| {
                with_values(bias, |bs| {
                    for sequence in 0..b {
                        let bias = &bs[sequence * queries * lk..(sequence + 1) * queries * lk];
                        let row = |token: usize, third: usize, head: usize| {
                            (sequence * l + token) * three_h + third * h + head * d
                        };
                        for head in 0..heads {
                            let cached = (sequence * heads + head) * p * d;
                            let q = Strided::rows(row(first_query, 0, head), three_h);
                            if p > 0 {
                                matmul_strided(
                                    &mut weights,
                                    Strided::rows(0, lk),
                                    xs,
                                    q,
                                    pk,
                                    Strided::rows(cached, d).t(),
                                    queries,
                                    d,
                                    p,
                                    false,
                                );
                            }
                            matmul_strided(
                                &mut weights,
                                Strided::rows(p, lk),
                                xs,
                                q,
                                xs,
                                Strided::rows(row(0, 1, head), three_h).t(),
                                queries,
                                d,
                                l,
                                false,
                            );
                            softmax_as_candle(&mut weights, bias, lk, scale);
                            values[..p * d].copy_from_slice(&pv[cached..cached + p * d]);
                            for (token, value) in values[p * d..].chunks_exact_mut(d).enumerate() {
                                value.copy_from_slice(
                                    &xs[row(token, 2, head)..row(token, 2, head) + d],
                                );
                            }
                            matmul_strided(
                                &mut out,
                                Strided::rows(sequence * queries * h + head * d, h),
                                &weights,
                                Strided::rows(0, lk),
                                &values,
                                Strided::rows(0, d),
                                queries,
                                lk,
                                d,
                                false,
                            );
                        }
                    }
                    Ok(())
                })
            })
        })
    })?;
    Tensor::from_vec(out, (b, queries, h), &Device::Cpu)
}

/// Below this, eˣ rounds to +0 in f32 (e^−104 is under half the least
/// subnormal, 2^−150).
const EXP_IS_ZERO_BELOW: f32 = -104.0;

/// eˣ, with the +0 it rounds to below [`EXP_IS_ZERO_BELOW`] given without
/// calling `exp`: a masked key's score (its bias −1e9) took glibc's slow
/// underflow path (0.4 % of a training step in a profile).
pub(crate) fn exp_or_zero(x: f32) -> f32 {
    if x < EXP_IS_ZERO_BELOW { 0.0 } else { x.exp() }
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
        QueryRows {
            first: 0,
            stride: 1,
            count: tokens,
        }
    }

    pub(crate) fn row(self, i: usize) -> usize {
        self.first + i * self.stride
    }
}

/// Self-attention's mix ([`attention`]) for the `queries` tokens of a batch
/// whose queries, keys and values are the thirds of `qkv` `[B, L, 3H]`
/// (a linear layer's output, the heads side by side in each third), `bias`
/// `[B, 1, Lq, L]`: `[B, Lq, H]`, the heads side by side, in candle's
/// operations. A block's layers take it (`prompt_dt::Block`) for other
/// dtypes than f32; for f32 the block is one operation (`fused_block.rs`),
/// checked against these.
pub fn self_attention(
    qkv: &Tensor,
    heads: usize,
    bias: &Tensor,
    queries: QueryRows,
    kept: Option<Vec<f32>>,
) -> Result<Tensor> {
    let (b, l, three_h) = qkv.dims3()?;
    let h = three_h / 3;
    let split = |i: usize| {
        qkv.narrow(2, i * h, h)?
            .reshape((b, l, heads, h / heads))?
            .transpose(1, 2)?
            .contiguous()
    };
    let rows = Tensor::from_vec(
        (0..queries.count)
            .map(|i| queries.row(i) as u32)
            .collect::<Vec<u32>>(),
        queries.count,
        qkv.device(),
    )?;
    let q = split(0)?.index_select(&rows, 2)?;
    attention(&q, &split(1)?, &split(2)?, bias, kept)?
        .transpose(1, 2)?
        .reshape((b, queries.count, h))
}

/// Mish, x·tanh(softplus(x)), element-wise. candle's own `ops::mish` returns
/// NaN gradients above x ≈ 88 (docs/design.md). The f32 path uses one
/// exponential, e = eˣ and n = e(e + 2): tanh(ln(1 + e)) = n/(n + 2), as
/// glibc's tanh and log1p made Mish half of a reverse step's time
/// (docs/performance.md, "Thresholds").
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
        Ok((
            CpuStorage::F32(x.iter().map(|&v| mish_value(v)).collect()),
            layout.shape().clone(),
        ))
    }

    fn bwd(&self, x: &Tensor, _y: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        gradient(x, || {
            with_values(x, |x| {
                with_values(grad, |g| {
                    Ok(x.iter().zip(g).map(|(&v, g)| g * mish_slope(v)).collect())
                })
            })
        })
    }
}

/// `f` on the f32 values of `t`: its storage itself when `t` is contiguous
/// (a backward pass reads activations of several MB), a copy otherwise.
pub(crate) fn with_values<R>(t: &Tensor, f: impl FnOnce(&[f32]) -> Result<R>) -> Result<R> {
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

/// A linear layer, its output through a ReLU with `relu`.
struct LinearOp {
    relu: bool,
    /// The weight is given as `Wᵀ`, `[in, out]` (a frozen layer's inference).
    transposed: bool,
}

impl CustomOp3 for LinearOp {
    fn name(&self) -> &'static str {
        if self.relu {
            "pd-linear-relu"
        } else {
            "pd-linear"
        }
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (x, w, b) = (
            contiguous_f32(s1, l1)?,
            contiguous_f32(s2, l2)?,
            contiguous_f32(s3, l3)?,
        );
        let (rows, inputs) = l1.shape().dims2()?;
        let (outputs, w_inputs) = if self.transposed {
            let (i, o) = l2.shape().dims2()?;
            (o, i)
        } else {
            l2.shape().dims2()?
        };
        if w_inputs != inputs || b.len() != outputs {
            candle_core::bail!(
                "linear layer [{outputs}, {w_inputs}] with bias {} given input [{rows}, {inputs}]",
                b.len()
            );
        }
        let mut y = linear_rows(x, w, b, rows, inputs, outputs, self.transposed);
        if self.relu {
            y.iter_mut().for_each(|v| *v = v.max(0.0));
        }
        Ok((CpuStorage::F32(y), Shape::from((rows, outputs))))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        b: &Tensor,
        y: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        if self.transposed {
            candle_core::bail!("a frozen linear layer's inference product has no backward pass");
        }
        if !self.relu {
            return with_values(grad, |g| linear_gradients(x, w, b, g));
        }
        // Behind the ReLU where the output is positive.
        let passed: Vec<f32> = with_values(y, |y| {
            with_values(grad, |g| {
                Ok(g.iter()
                    .zip(y)
                    .map(|(&g, &y)| if y <= 0.0 { 0.0 } else { g })
                    .collect())
            })
        })?;
        linear_gradients(x, w, b, &passed)
    }
}

/// `x · Wᵀ + b` for `rows` rows of `inputs` values, `w` as `[outputs,
/// inputs]` or, `transposed`, as `Wᵀ` `[inputs, outputs]`.
pub(crate) fn linear_rows(
    x: &[f32],
    w: &[f32],
    b: &[f32],
    rows: usize,
    inputs: usize,
    outputs: usize,
    transposed: bool,
) -> Vec<f32> {
    // Every row starts as the bias, and the product is added to it.
    let mut y = b.repeat(rows);
    matmul(
        &mut y,
        x,
        w,
        rows,
        inputs,
        outputs,
        false,
        !transposed,
        true,
    );
    y
}

/// Which of a layer's gradients a backward pass computes.
#[derive(Clone, Copy)]
pub(crate) struct Wanted {
    pub input: bool,
    pub weight: bool,
    pub bias: bool,
}

/// A linear layer's gradients of input, weight and bias (those `wanted`)
/// from its input `x` `[rows, inputs]`, weight `w` `[outputs, inputs]` and
/// the gradient `g` `[rows, outputs]` of its output before any activation.
#[allow(clippy::type_complexity)]
pub(crate) fn linear_backward(
    x: &[f32],
    w: &[f32],
    g: &[f32],
    rows: usize,
    inputs: usize,
    outputs: usize,
    wanted: Wanted,
) -> (Option<Vec<f32>>, Option<Vec<f32>>, Option<Vec<f32>>) {
    let gx = wanted
        .input
        .then(|| product(g, w, rows, outputs, inputs, false, false));
    let gw = wanted
        .weight
        .then(|| product(g, x, outputs, rows, inputs, true, false));
    let gb = wanted.bias.then(|| {
        let mut gb = vec![0.0; outputs];
        column_sums(g, rows, outputs, &mut gb);
        gb
    });
    (gx, gw, gb)
}

/// [`linear_backward`] on the layer's tensors, for those the graph wants.
fn linear_gradients(
    x: &Tensor,
    w: &Tensor,
    b: &Tensor,
    g: &[f32],
) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
    let (rows, inputs) = x.dims2()?;
    let outputs = w.dim(0)?;
    let wanted = Wanted {
        input: needs_grad(x),
        weight: needs_grad(w),
        bias: needs_grad(b),
    };
    let (gx, gw, gb) = with_values(x, |xs| {
        with_values(w, |ws| {
            Ok(linear_backward(xs, ws, g, rows, inputs, outputs, wanted))
        })
    })?;
    let tensor = |values: Option<Vec<f32>>, t: &Tensor| {
        values
            .map(|v| Tensor::from_vec(v, t.shape(), &Device::Cpu))
            .transpose()
    };
    Ok((tensor(gx, x)?, tensor(gw, w)?, tensor(gb, b)?))
}

struct LayerNormOp {
    sums: RowSums,
    /// Each row's mean and 1/std from the forward pass, for the backward one.
    moments: std::sync::Mutex<Vec<(f32, f32)>>,
}

impl LayerNormOp {
    fn moments(&self) -> Result<std::sync::MutexGuard<'_, Vec<(f32, f32)>>> {
        self.moments
            .lock()
            .map_err(|_| candle_core::Error::Msg("a layer norm's moments were poisoned".into()))
    }
}

impl CustomOp3 for LayerNormOp {
    fn name(&self) -> &'static str {
        "pd-layer-norm"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (x, w, b) = (
            contiguous_f32(s1, l1)?,
            contiguous_f32(s2, l2)?,
            contiguous_f32(s3, l3)?,
        );
        let (rows, width) = l1.shape().dims2()?;
        if w.len() != width || b.len() != width {
            candle_core::bail!("layer norm of width {} given rows of {width}", w.len());
        }
        let (y, moments) = layer_norm_rows(x, w, b, self.sums);
        *self.moments()? = moments;
        Ok((CpuStorage::F32(y), Shape::from((rows, width))))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        b: &Tensor,
        _y: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let moments = self.moments()?;
        let rows = x.dim(0)?;
        if moments.len() != rows {
            candle_core::bail!(
                "a layer norm's backward pass over {rows} rows with the moments of {}",
                moments.len()
            );
        }
        let (gx, gw, gb) = with_values(x, |xs| {
            with_values(w, |ws| {
                with_values(grad, |g| Ok(layer_norm_backward(xs, ws, g, &moments)))
            })
        })?;
        Ok((
            gradient(x, || Ok(gx))?,
            gradient(w, || Ok(gw))?,
            gradient(b, || Ok(gb))?,
        ))
    }
}

/// Layer norm of the rows of `x` (rows of `w.len()` values), their
/// moments summed as `sums` says, and each row's mean and 1/std for the
/// backward pass.
pub(crate) fn layer_norm_rows(
    x: &[f32],
    w: &[f32],
    b: &[f32],
    sums: RowSums,
) -> (Vec<f32>, Vec<(f32, f32)>) {
    let width = w.len();
    let mut y = vec![0.0; x.len()];
    let moments = sums.moments(x, width);
    for ((out, row), &(mean, inv_std)) in y
        .chunks_exact_mut(width)
        .zip(x.chunks_exact(width))
        .zip(&moments)
    {
        for (((o, &v), &w), &b) in out.iter_mut().zip(row).zip(w).zip(b) {
            *o = (v - mean) * inv_std * w + b;
        }
    }
    (y, moments)
}

/// The layer norm's gradients of input, weight and bias from the rows of
/// `x`, the weight `w`, the upstream gradient `g` and the rows' `moments`
/// of the forward pass, its row sums in lanes (only gradients take them).
pub(crate) fn layer_norm_backward(
    x: &[f32],
    w: &[f32],
    g: &[f32],
    moments: &[(f32, f32)],
) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
    let width = w.len();
    let (mut gx, mut gw, mut gb) = (vec![0.0; x.len()], vec![0.0; width], vec![0.0; width]);
    let mut normed = vec![0.0; width];
    let mut g_normed = vec![0.0; width];
    let mut g_x_normed = vec![0.0; width];
    for (((row, g_row), gx_row), &(mean, inv_std)) in x
        .chunks_exact(width)
        .zip(g.chunks_exact(width))
        .zip(gx.chunks_exact_mut(width))
        .zip(moments)
    {
        for i in 0..width {
            normed[i] = (row[i] - mean) * inv_std;
            g_normed[i] = g_row[i] * w[i];
            gw[i] += g_row[i] * normed[i];
            gb[i] += g_row[i];
        }
        // dx = (dx̂ − mean(dx̂) − x̂·mean(dx̂·x̂)) / std
        let n = width as f32;
        let mean_g = in_lanes(&g_normed, |g| g) / n;
        for (gx, (g, x)) in g_x_normed.iter_mut().zip(g_normed.iter().zip(&normed)) {
            *gx = g * x;
        }
        let mean_gx = in_lanes(&g_x_normed, |v| v) / n;
        for i in 0..width {
            gx_row[i] = (g_normed[i] - mean_g - normed[i] * mean_gx) * inv_std;
        }
    }
    (gx, gw, gb)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Var;

    fn data(n: usize, phase: f32) -> Vec<f32> {
        (0..n).map(|i| ((i as f32 + phase) * 0.61).sin()).collect()
    }

    fn max_diff(a: &Tensor, b: &Tensor) -> f32 {
        (a - b)
            .unwrap()
            .abs()
            .unwrap()
            .flatten_all()
            .unwrap()
            .max(0)
            .unwrap()
            .to_scalar::<f32>()
            .unwrap()
    }

    /// The fused layers against candle's own operations: outputs and the
    /// gradients of input, weight and bias, on a [2, 3, width] input.
    #[test]
    fn fused_layers_match_candles_operations() {
        let dev = Device::Cpu;
        let x = Var::from_vec(data(2 * 3 * 8, 0.0), (2, 3, 8), &dev).unwrap();
        let upstream = Tensor::from_vec(data(2 * 3 * 5, 3.0), (2, 3, 5), &dev).unwrap();
        let (w, b) = (
            Var::from_vec(data(5 * 8, 1.0), (5, 8), &dev).unwrap(),
            Var::from_vec(data(5, 2.0), 5, &dev).unwrap(),
        );
        let linear = Linear::with(w.as_tensor().clone(), b.as_tensor().clone()).unwrap();
        let fused = linear.forward(&x).unwrap();
        let reference = x
            .broadcast_matmul(&w.t().unwrap())
            .unwrap()
            .broadcast_add(&b)
            .unwrap();
        assert!(max_diff(&fused, &reference) < 1e-5);
        let (gf, gr) = (
            (fused * &upstream)
                .unwrap()
                .sum_all()
                .unwrap()
                .backward()
                .unwrap(),
            (&reference * &upstream)
                .unwrap()
                .sum_all()
                .unwrap()
                .backward()
                .unwrap(),
        );
        for t in [x.as_tensor(), w.as_tensor(), b.as_tensor()] {
            assert!(
                max_diff(gf.get(t).unwrap(), gr.get(t).unwrap()) < 1e-5,
                "linear gradient of {:?}",
                t.shape()
            );
        }

        let fused = linear.forward_relu(&x).unwrap();
        let relu = reference.relu().unwrap();
        assert!(max_diff(&fused, &relu) < 1e-5);
        let (gf, gr) = (
            (fused * &upstream)
                .unwrap()
                .sum_all()
                .unwrap()
                .backward()
                .unwrap(),
            (relu * &upstream)
                .unwrap()
                .sum_all()
                .unwrap()
                .backward()
                .unwrap(),
        );
        for t in [x.as_tensor(), w.as_tensor(), b.as_tensor()] {
            assert!(
                max_diff(gf.get(t).unwrap(), gr.get(t).unwrap()) < 1e-5,
                "linear with ReLU: gradient of {:?}",
                t.shape()
            );
        }

        let (lw, lb) = (
            Var::from_vec(data(8, 4.0), 8, &dev).unwrap(),
            Var::from_vec(data(8, 5.0), 8, &dev).unwrap(),
        );
        let norm = LayerNorm {
            weight: lw.as_tensor().clone(),
            bias: lb.as_tensor().clone(),
        };
        let upstream = Tensor::from_vec(data(2 * 3 * 8, 6.0), (2, 3, 8), &dev).unwrap();
        let fused = norm.forward(&x).unwrap();
        let reference = layer_norm_reference(&x, &lw, &lb).unwrap();
        assert!(max_diff(&fused, &reference) < 1e-5);
        let (gf, gr) = (
            (fused * &upstream)
                .unwrap()
                .sum_all()
                .unwrap()
                .backward()
                .unwrap(),
            (reference * &upstream)
                .unwrap()
                .sum_all()
                .unwrap()
                .backward()
                .unwrap(),
        );
        for t in [x.as_tensor(), lw.as_tensor(), lb.as_tensor()] {
            assert!(
                max_diff(gf.get(t).unwrap(), gr.get(t).unwrap()) < 1e-4,
                "layer norm gradient of {:?}",
                t.shape()
            );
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
        let shapes = [
            (128, 384),
            (128, 128),
            (128, 512),
            (512, 128),
            (1, 128),
            (6, 128),
            (20, 128),
            (128, 6),
            (171, 256),
            (256, 256),
            (256, 135),
        ];
        for (inputs, outputs) in shapes {
            let (w, b) = (data(outputs * inputs, 1.0), data(outputs, 2.0));
            let trained = Linear::with(
                Var::from_vec(w.clone(), (outputs, inputs), &dev)
                    .unwrap()
                    .as_tensor()
                    .clone(),
                Var::from_vec(b.clone(), outputs, &dev)
                    .unwrap()
                    .as_tensor()
                    .clone(),
            )
            .unwrap();
            let frozen = Linear::with(
                Tensor::from_vec(w, (outputs, inputs), &dev).unwrap(),
                Tensor::from_vec(b, outputs, &dev).unwrap(),
            )
            .unwrap();
            assert!(trained.weight_t.is_none() && frozen.weight_t.is_some());
            for rows in (1..80).chain([100, 128, 200, 255, 256, 960]) {
                let x = Tensor::from_vec(data(rows * inputs, 3.0), (rows, inputs), &dev).unwrap();
                for (a, b) in [
                    (trained.forward(&x).unwrap(), frozen.forward(&x).unwrap()),
                    (
                        trained.forward_relu(&x).unwrap(),
                        frozen.forward_relu(&x).unwrap(),
                    ),
                ] {
                    let (a, b) = (
                        a.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
                        b.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
                    );
                    let differing = a
                        .iter()
                        .zip(&b)
                        .filter(|(a, b)| a.to_bits() != b.to_bits())
                        .count();
                    assert_eq!(
                        differing,
                        0,
                        "[{rows}, {inputs}] → {outputs}: {differing} of {} outputs differ",
                        a.len()
                    );
                }
            }
        }
    }

    /// Inference's layer-norm moments, eight rows at a time, are each row
    /// summed alone by `Iterator::sum` bit for bit (the committed
    /// evaluation results depend on it), for row counts with and without a
    /// remainder and rows of zeros of either sign.
    #[test]
    fn in_order_moments_are_each_rows_own_sums() {
        let width = 128;
        for rows in [1, 7, 8, 9, 60, 75] {
            let mut x = data(rows * width, 0.3);
            x.iter_mut()
                .enumerate()
                .for_each(|(i, v)| *v *= 1.0 + (i % 13) as f32 * 40.0);
            x[..width].fill(-0.0);
            let moments = RowSums::InOrder.moments(&x, width);
            assert_eq!(moments.len(), rows);
            for (row, &(mean, inv_std)) in x.chunks_exact(width).zip(&moments) {
                let row_mean = row.iter().sum::<f32>() / width as f32;
                let variance = row
                    .iter()
                    .map(|&v| (v - row_mean) * (v - row_mean))
                    .sum::<f32>()
                    / width as f32;
                let row_inv_std = 1.0 / (variance + LAYER_NORM_EPS as f32).sqrt();
                assert_eq!(
                    (mean.to_bits(), inv_std.to_bits()),
                    (row_mean.to_bits(), row_inv_std.to_bits()),
                    "{rows} rows"
                );
            }
        }
    }

    /// Skipping `exp` below the threshold gives what `exp` gives, bit for
    /// bit, across the threshold and at a masked key's score.
    #[test]
    fn exp_or_zero_is_exp() {
        let near = (0..40_000).map(|i| -120.0 + i as f32 * 0.001);
        for x in near.chain([-1e9, -2e9, f32::MIN, 0.0, 3.5]) {
            assert_eq!(exp_or_zero(x).to_bits(), x.exp().to_bits(), "e^{x}");
        }
    }

    /// Evaluation's attention over a prompt's cached keys, read in place,
    /// is [`attention`]'s over the split heads and the keys
    /// joined, bit for bit: Prompt-DT's shapes (60 history tokens after 15
    /// prompt keys, and the last layer's one query), no past (MT-ORL),
    /// two heads, padded and causal keys.
    #[test]
    fn cached_attention_is_attention_bit_for_bit() {
        let dev = Device::Cpu;
        for (b, heads, l, p, first_query, queries, h) in [
            (2, 1, 60, 15, 0, 60, 128),
            (3, 1, 60, 15, 58, 1, 128),
            (2, 1, 60, 0, 0, 60, 128),
            (2, 2, 9, 4, 3, 5, 16),
        ] {
            let d = h / heads;
            let lk = p + l;
            let values =
                |n: usize, phase: f32| data(n, phase).iter().map(|v| v * 3.0).collect::<Vec<f32>>();
            let qkv = Tensor::from_vec(values(b * l * 3 * h, 0.5), (b, l, 3 * h), &dev).unwrap();
            let (past_keys, past_values) = (
                Tensor::from_vec(values(b * heads * p * d, 1.5), (b, heads, p, d), &dev).unwrap(),
                Tensor::from_vec(values(b * heads * p * d, 2.5), (b, heads, p, d), &dev).unwrap(),
            );
            let bias: Vec<f32> = (0..b * queries * lk)
                .map(|at| {
                    let (sequence, i, j) = (at / (queries * lk), at / lk % queries, at % lk);
                    if j > p + first_query + i || (sequence == 0 && j < 2) {
                        -1e9
                    } else {
                        0.0
                    }
                })
                .collect();
            let bias = Tensor::from_vec(bias, (b, 1, queries, lk), &dev).unwrap();
            let past = (p > 0).then_some((&past_keys, &past_values));
            let cached =
                cached_self_attention(&qkv, heads, past, &bias, first_query, queries).unwrap();
            let split = |i: usize| {
                qkv.narrow(2, i * h, h)
                    .unwrap()
                    .reshape((b, l, heads, d))
                    .unwrap()
                    .transpose(1, 2)
                    .unwrap()
                    .contiguous()
                    .unwrap()
            };
            let joined = |past: &Tensor, own: Tensor| {
                if p > 0 {
                    Tensor::cat(&[past, &own], 2).unwrap()
                } else {
                    own
                }
            };
            let q = split(0)
                .narrow(2, first_query, queries)
                .unwrap()
                .contiguous()
                .unwrap();
            let reference = attention(
                &q,
                &joined(&past_keys, split(1)),
                &joined(&past_values, split(2)),
                &bias,
                None,
            )
            .unwrap()
            .transpose(1, 2)
            .unwrap()
            .reshape((b, queries, h))
            .unwrap();
            let (cached, reference) = (
                cached.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
                reference.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
            );
            let differing = cached
                .iter()
                .zip(&reference)
                .filter(|(c, r)| c.to_bits() != r.to_bits())
                .count();
            assert_eq!(
                differing,
                0,
                "{b} sequences, {heads} heads, {queries} queries from {first_query} of {l} after {p} cached: {differing} of {} differ",
                cached.len()
            );
        }
    }

    /// Mish against its written-out f64 form, including inputs far past
    /// where candle's own Mish gradient turns NaN.
    #[test]
    fn mish_matches_its_formula_and_stays_finite() {
        let values: Vec<f32> = vec![-120.0, -20.0, -3.0, -0.5, 0.0, 0.7, 4.0, 30.0, 95.0, 300.0];
        let x32 = Var::from_vec(values.clone(), values.len(), &Device::Cpu).unwrap();
        let x64 = Var::from_vec(
            values.iter().map(|&v| f64::from(v)).collect::<Vec<_>>(),
            values.len(),
            &Device::Cpu,
        )
        .unwrap();
        let (y32, y64) = (mish(&x32).unwrap(), mish(&x64).unwrap());
        let (g32, g64) = (
            y32.sum_all().unwrap().backward().unwrap(),
            y64.sum_all().unwrap().backward().unwrap(),
        );
        let grad32 = g32.get(&x32).unwrap().to_vec1::<f32>().unwrap();
        let grad64 = g64.get(&x64).unwrap().to_vec1::<f64>().unwrap();
        for (i, (a, b)) in y32
            .to_vec1::<f32>()
            .unwrap()
            .iter()
            .zip(y64.to_vec1::<f64>().unwrap())
            .enumerate()
        {
            assert!(
                (f64::from(*a) - b).abs() <= 1e-5 * b.abs().max(1.0),
                "mish({}) = {a}, expected {b}",
                values[i]
            );
            assert!(
                grad32[i].is_finite() && (f64::from(grad32[i]) - grad64[i]).abs() < 1e-4,
                "mish'({}) = {}, expected {}",
                values[i],
                grad32[i],
                grad64[i]
            );
        }
        // mish(0) = 0, mish'(0) = tanh(ln 2) = 0.6; large x: mish(x) = x, mish'(x) = 1.
        assert!(
            (grad32[4] - 0.6).abs() < 1e-6
                && (grad32[9] - 1.0).abs() < 1e-6
                && y32.to_vec1::<f32>().unwrap()[9] == 300.0
        );
    }
}
