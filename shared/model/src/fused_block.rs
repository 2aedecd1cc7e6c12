//! A whole GPT-2 block of Prompt-DT (`prompt_dt::Block`) as one candle
//! operation with a hand-written backward pass, for f32.
//!
//! Built from the fused layers (`fused.rs`), a block was nine nodes of
//! candle's graph, and candle's backward pass allocates a zeroed gradient
//! for every node and adds each contribution into it; the last block also
//! copied out its state tokens. Here the block is one node whose inputs are
//! its tokens and its twelve parameters packed into one vector ([`pack`]),
//! built of the fused layers' pieces. It computes queries for the asking
//! tokens alone (the last block asks for the state tokens), and its
//! attention reads q, k and v in place and leaves out the keys causality
//! masks, by blocks of queries
//! (in a profile of a batch-128 training step, the attention's forward
//! pass alone took 5 % of the step, its products a twelfth of all). The
//! docs/bench/ has what these changes gained.
//! `the_fused_blocks_give_the_layers_loss_and_gradients` checks the loss and
//! every gradient against the layers' own operations in f64.

use std::sync::{Mutex, MutexGuard};

use candle_core::{CpuStorage, CustomOp2, Device, Layout, Result, Shape, Tensor};
use pd_numerics::kernels::{Strided, contiguous_f32, matmul_strided, needs_grad};

use crate::fused::{
    QueryRows, RowSums, Wanted, exp_or_zero, layer_norm_backward, layer_norm_rows, linear_backward,
    linear_rows, with_values,
};

/// Queries that the attention's mix takes together: a block of them
/// attends only to the keys up to its last query's token, since every
/// later key is masked (attention is causal), and for Prompt-DT's 75 tokens
/// blocks of 8 compute 55 % of the full weights.
const QUERY_BLOCK: usize = 8;

/// The most a key's bias may be for the mix to leave it out: its weight
/// is then 0 in f32 wherever the row has a key that is not masked.
const SKIPPED_KEY_BIAS: f32 = -1e6;

/// One sequence's sizes: `queries` × `keys` weights, rows of `width`.
#[derive(Clone, Copy)]
struct MixDims {
    queries: usize,
    keys: usize,
    width: usize,
}

/// Where sequence `s` (head `s % heads` of batch row `s / heads`) has its
/// queries in `q` `[B, Lq, H]` (the asking tokens' alone), its keys and
/// values in `kv` `[B, L, 2H]` (and their gradients in tensors of those
/// shapes), and its output rows in `[B, Lq, H]`.
#[derive(Clone, Copy)]
struct HeadRows {
    heads: usize,
    tokens: usize,
    hidden: usize,
    width: usize,
    queries: QueryRows,
}

impl HeadRows {
    /// Where the sequences' rows lie for `l` tokens of width `hidden`, `heads` heads and `queries` asking, and one sequence's sizes.
    fn new(
        l: usize,
        hidden: usize,
        heads: usize,
        queries: QueryRows,
    ) -> Result<(HeadRows, MixDims)> {
        if heads == 0
            || !hidden.is_multiple_of(heads)
            || queries.count == 0
            || queries.row(queries.count - 1) >= l
        {
            candle_core::bail!(
                "self-attention of {heads} heads and queries {queries:?} over {l} tokens of width {hidden}"
            );
        }
        let width = hidden / heads;
        Ok((
            HeadRows {
                heads,
                tokens: l,
                hidden,
                width,
                queries,
            },
            MixDims {
                queries: queries.count,
                keys: l,
                width,
            },
        ))
    }

    /// Sequence `s`'s rows from its `i`-th query on, in `q`, in the output and in their gradients.
    fn queries_from(self, s: usize, i: usize) -> Strided {
        Strided::rows(
            ((s / self.heads) * self.queries.count + i) * self.hidden
                + (s % self.heads) * self.width,
            self.hidden,
        )
    }

    fn keys(self, s: usize) -> Strided {
        Strided::rows(
            (s / self.heads) * self.tokens * 2 * self.hidden + (s % self.heads) * self.width,
            2 * self.hidden,
        )
    }

    fn values(self, s: usize) -> Strided {
        Strided {
            offset: self.keys(s).offset + self.hidden,
            ..self.keys(s)
        }
    }
}

/// The query blocks of a sequence: the first query of each, how many it
/// holds and how many keys (from the first) its queries see.
fn query_blocks(queries: QueryRows) -> impl Iterator<Item = (usize, usize, usize)> {
    (0..queries.count).step_by(QUERY_BLOCK).map(move |i| {
        let count = QUERY_BLOCK.min(queries.count - i);
        (i, count, queries.row(i + count - 1) + 1)
    })
}

/// How many (query, key) scores the mix computes for `queries` (and as
/// many weights it sums values by): each block's queries times the keys
/// its queries see.
pub(crate) fn attended_pairs(queries: QueryRows) -> usize {
    query_blocks(queries)
        .map(|(_, count, seen)| count * seen)
        .sum()
}

/// Self-attention's mix, softmax(q·kᵀ/√d + bias)·v, its weights times the
/// dropout mask `kept` (each 0 or 1/(1 − p)) if there is one, sequence by
/// sequence and query block by query block, reading q, k and v in place.
/// The bias, `[B, 1, Lq, L]`, must leave out every key after its query's
/// token ([`Mix::check`]); rows whose keys are all masked (left padding
/// attending to padding) then average their seen keys, where over all
/// keys they would average every key, and nothing that is not padding
/// reads them. The softmax's weights (before dropout) are kept for the
/// backward pass.
struct Mix {
    bias: Tensor,
    kept: Option<Vec<f32>>,
    weights: Mutex<Vec<f32>>,
}

impl Mix {
    fn new(bias: &Tensor, kept: Option<Vec<f32>>) -> Result<Mix> {
        Ok(Mix {
            bias: bias.contiguous()?,
            kept,
            weights: Mutex::new(Vec::new()),
        })
    }

    fn weights(&self) -> Result<MutexGuard<'_, Vec<f32>>> {
        self.weights
            .lock()
            .map_err(|_| candle_core::Error::Msg("an attention's weights were poisoned".into()))
    }

    /// Checks the bias against `batch` sequences of `dims` and that it masks the keys the blocks leave out.
    fn check(&self, batch: usize, rows: HeadRows, dims: MixDims) -> Result<()> {
        if self.bias.dims() != [batch, 1, dims.queries, dims.keys] {
            candle_core::bail!(
                "attention of {batch} × {} queries over {} keys given a bias of {:?}",
                dims.queries,
                dims.keys,
                self.bias.dims()
            );
        }
        with_values(&self.bias, |bias| {
            for (i, row) in bias.chunks_exact(dims.keys).enumerate() {
                let token = rows.queries.row(i % dims.queries);
                if let Some(key) = row[token + 1..].iter().position(|&b| b > SKIPPED_KEY_BIAS) {
                    candle_core::bail!(
                        "a causal attention's bias lets query {} (token {token}) see the later key {}",
                        i % dims.queries,
                        token + 1 + key
                    );
                }
            }
            Ok(())
        })
    }

    /// The weighted sum's left operand for the query block from `first`
    /// (`m` queries seeing `seen` keys) of a sequence whose weights `w`
    /// start at `at` of all sequences': `w`'s own rows, or with dropout
    /// their product with the mask's, written into `dropped`; and where
    /// the operand's rows lie.
    #[allow(clippy::too_many_arguments)]
    fn weights_times_mask<'a>(
        &self,
        w: &'a [f32],
        at: usize,
        first: usize,
        m: usize,
        seen: usize,
        keys: usize,
        dropped: &'a mut [f32],
    ) -> (&'a [f32], Strided) {
        match &self.kept {
            Some(mask) => {
                for r in 0..m {
                    let (w, mask) = (
                        &w[(first + r) * keys..][..seen],
                        &mask[at + (first + r) * keys..][..seen],
                    );
                    dropped[r * seen..][..seen]
                        .iter_mut()
                        .zip(w.iter().zip(mask))
                        .for_each(|(d, (w, m))| *d = w * m);
                }
                (dropped, Strided::rows(0, seen))
            }
            None => (w, Strided::rows(first * keys, keys)),
        }
    }

    /// The mix of `sequences` sequences (`heads` to a batch row) of `q` and `kv` into `out` `[B, Lq, H]`.
    fn forward(
        &self,
        q: &[f32],
        kv: &[f32],
        sequences: usize,
        rows: HeadRows,
        dims: MixDims,
        out: &mut [f32],
    ) -> Result<()> {
        let MixDims {
            queries,
            keys,
            width,
        } = dims;
        let scale = 1.0 / (width as f32).sqrt();
        let mut weights = vec![0.0; sequences * queries * keys];
        let mut dropped = vec![0.0; QUERY_BLOCK * keys];
        with_values(&self.bias, |bias| {
            for s in 0..sequences {
                let at = s * queries * keys;
                let w = &mut weights[at..at + queries * keys];
                let bias = &bias[(s / rows.heads) * queries * keys..][..queries * keys];
                for (first, m, seen) in query_blocks(rows.queries) {
                    matmul_strided(
                        w,
                        Strided::rows(first * keys, keys),
                        q,
                        rows.queries_from(s, first),
                        kv,
                        rows.keys(s).t(),
                        m,
                        width,
                        seen,
                        false,
                    );
                    for i in first..first + m {
                        let (row, bias) = (&mut w[i * keys..][..seen], &bias[i * keys..][..seen]);
                        row.iter_mut()
                            .zip(bias)
                            .for_each(|(x, b)| *x = *x * scale + b);
                        let max = row.iter().fold(f32::NEG_INFINITY, |m, &x| m.max(x));
                        row.iter_mut().for_each(|x| *x = exp_or_zero(*x - max));
                        let sum: f32 = row.iter().sum();
                        row.iter_mut().for_each(|x| *x /= sum);
                    }
                    let (left, place) =
                        self.weights_times_mask(w, at, first, m, seen, keys, &mut dropped);
                    matmul_strided(
                        out,
                        rows.queries_from(s, first),
                        left,
                        place,
                        kv,
                        rows.values(s),
                        m,
                        seen,
                        width,
                        false,
                    );
                }
            }
            Ok(())
        })?;
        *self.weights()? = weights;
        Ok(())
    }

    /// The backward pass: from the gradient `g` of the output `[B, Lq, H]`,
    /// the gradients of `q` into `g_q` and of `kv` added into `g_kv` (zeros before, shaped like `kv`).
    #[allow(clippy::too_many_arguments)]
    fn backward(
        &self,
        q: &[f32],
        kv: &[f32],
        g: &[f32],
        sequences: usize,
        rows: HeadRows,
        dims: MixDims,
        g_q: &mut [f32],
        g_kv: &mut [f32],
    ) -> Result<()> {
        let MixDims {
            queries,
            keys,
            width,
        } = dims;
        let scale = 1.0 / (width as f32).sqrt();
        let weights = self.weights()?;
        let (mut dropped, mut g_weights) =
            (vec![0.0; QUERY_BLOCK * keys], vec![0.0; QUERY_BLOCK * keys]);
        for s in 0..sequences {
            let at = s * queries * keys;
            let w = &weights[at..at + queries * keys];
            for (first, m, seen) in query_blocks(rows.queries) {
                // out = (P ⊙ M)·v: dv = (P ⊙ M)ᵀ·g, dP = (g·vᵀ) ⊙ M.
                let (left, place) =
                    self.weights_times_mask(w, at, first, m, seen, keys, &mut dropped);
                matmul_strided(
                    g_kv,
                    rows.values(s),
                    left,
                    place.t(),
                    g,
                    rows.queries_from(s, first),
                    seen,
                    m,
                    width,
                    true,
                );
                matmul_strided(
                    &mut g_weights,
                    Strided::rows(0, seen),
                    g,
                    rows.queries_from(s, first),
                    kv,
                    rows.values(s).t(),
                    m,
                    width,
                    seen,
                    false,
                );
                for (r, gw) in g_weights.chunks_exact_mut(seen).take(m).enumerate() {
                    let i = first + r;
                    if let Some(mask) = &self.kept {
                        gw.iter_mut()
                            .zip(&mask[at + i * keys..][..seen])
                            .for_each(|(g, m)| *g *= m);
                    }
                    // Through the softmax: dS = P ⊙ (dP − Σ dP ⊙ P) per row, then the scale.
                    let p = &w[i * keys..][..seen];
                    let dot: f32 = gw.iter().zip(p).map(|(g, p)| g * p).sum();
                    gw.iter_mut()
                        .zip(p)
                        .for_each(|(g, p)| *g = p * (*g - dot) * scale);
                }
                matmul_strided(
                    g_q,
                    rows.queries_from(s, first),
                    &g_weights,
                    Strided::rows(0, seen),
                    kv,
                    rows.keys(s),
                    m,
                    seen,
                    width,
                    false,
                );
                matmul_strided(
                    g_kv,
                    rows.keys(s),
                    &g_weights,
                    Strided::rows(0, seen).t(),
                    q,
                    rows.queries_from(s, first),
                    seen,
                    m,
                    width,
                    true,
                );
            }
        }
        Ok(())
    }
}

/// The sizes of a block's parameters in packed order: `ln_1` weight and
/// bias, `c_attn` weight `[3H, H]` and bias, the attention's `c_proj`
/// `[H, H]` and bias, `ln_2`, the MLP's `c_fc` `[I, H]` and bias, its
/// `c_proj` `[H, I]` and bias.
fn parameter_sizes(hidden: usize, inner: usize) -> [usize; 12] {
    let h = hidden;
    [
        h,
        h,
        3 * h * h,
        3 * h,
        h * h,
        h,
        h,
        h,
        inner * h,
        inner,
        h * inner,
        h,
    ]
}

/// The block's parameters (in [`parameter_sizes`]' order) as one vector:
/// what [`BlockOp`] takes, its gradient split back among them by candle.
pub(crate) fn pack(parameters: &[&Tensor; 12]) -> Result<Tensor> {
    let flat = parameters
        .iter()
        .map(|p| p.flatten_all())
        .collect::<Result<Vec<Tensor>>>()?;
    Tensor::cat(&flat, 0)
}

/// The packed parameters, split.
struct Parameters<'a> {
    ln_1: (&'a [f32], &'a [f32]),
    attn: (&'a [f32], &'a [f32]),
    attn_proj: (&'a [f32], &'a [f32]),
    ln_2: (&'a [f32], &'a [f32]),
    fc: (&'a [f32], &'a [f32]),
    mlp_proj: (&'a [f32], &'a [f32]),
}

impl<'a> Parameters<'a> {
    fn split(packed: &'a [f32], hidden: usize, inner: usize) -> Result<Parameters<'a>> {
        let sizes = parameter_sizes(hidden, inner);
        if packed.len() != sizes.iter().sum::<usize>() {
            candle_core::bail!(
                "a block of width {hidden} and inner width {inner} given {} packed parameters, not {}",
                packed.len(),
                sizes.iter().sum::<usize>()
            );
        }
        let mut rest = packed;
        let mut parts = sizes.map(|n| {
            let (part, after) = rest.split_at(n);
            rest = after;
            part
        });
        let mut pair = |i: usize| {
            (
                std::mem::take(&mut parts[2 * i]),
                std::mem::take(&mut parts[2 * i + 1]),
            )
        };
        Ok(Parameters {
            ln_1: pair(0),
            attn: pair(1),
            attn_proj: pair(2),
            ln_2: pair(3),
            fc: pair(4),
            mlp_proj: pair(5),
        })
    }
}

/// What the forward pass keeps for the backward one.
struct Saved {
    ln_1: Vec<f32>,
    moments_1: Vec<(f32, f32)>,
    /// The asking tokens' rows of `ln_1` (`None`: all tokens ask).
    ln_1_asking: Option<Vec<f32>>,
    q: Vec<f32>,
    kv: Vec<f32>,
    mixed: Vec<f32>,
    /// The query rows after the attention's residual sum.
    x1: Vec<f32>,
    ln_2: Vec<f32>,
    moments_2: Vec<(f32, f32)>,
    /// The MLP's hidden layer after its ReLU.
    fc: Vec<f32>,
}

/// The block for the `queries` tokens of `x` `[B, L, H]` over all of its
/// tokens: `[B, Lq, H]`. `mix` holds the attention's bias and dropout;
/// `kept_attn` and `kept_mlp` are the dropout masks on the outputs of the
/// attention's and the MLP's projections.
pub(crate) struct BlockOp {
    hidden: usize,
    inner: usize,
    heads: usize,
    queries: QueryRows,
    mix: Mix,
    kept_attn: Option<Vec<f32>>,
    kept_mlp: Option<Vec<f32>>,
    /// How the layer norms sum their rows.
    sums: RowSums,
    saved: Mutex<Option<Saved>>,
}

impl BlockOp {
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn new(
        hidden: usize,
        inner: usize,
        heads: usize,
        queries: QueryRows,
        bias: &Tensor,
        kept_weights: Option<Vec<f32>>,
        kept_attn: Option<Vec<f32>>,
        kept_mlp: Option<Vec<f32>>,
        sums: RowSums,
    ) -> Result<BlockOp> {
        Ok(BlockOp {
            hidden,
            inner,
            heads,
            queries,
            mix: Mix::new(bias, kept_weights)?,
            kept_attn,
            kept_mlp,
            sums,
            saved: Mutex::new(None),
        })
    }

    fn saved(&self) -> Result<MutexGuard<'_, Option<Saved>>> {
        self.saved.lock().map_err(|_| {
            candle_core::Error::Msg("a block's saved activations were poisoned".into())
        })
    }

    /// The batch size, where the sequences' rows lie and one sequence's sizes, for `x`'s shape.
    fn dims(&self, x: &Shape) -> Result<(usize, HeadRows, MixDims)> {
        let (b, l, h) = x.dims3()?;
        if h != self.hidden {
            candle_core::bail!("a block of width {} given tokens of width {h}", self.hidden);
        }
        let (rows, dims) = HeadRows::new(l, h, self.heads, self.queries)?;
        Ok((b, rows, dims))
    }

    /// Adds `rows` `[B·Lq, H]` into the asking rows of `into` `[B, L, H]`.
    fn add_to_query_rows(&self, into: &mut [f32], rows: &[f32], b: usize, l: usize) {
        let (h, q) = (self.hidden, self.queries.count);
        for s in 0..b {
            for i in 0..q {
                sum_into(
                    &mut into[(s * l + self.queries.row(i)) * h..][..h],
                    &rows[(s * q + i) * h..][..h],
                );
            }
        }
    }

    /// The rows of `x` `[B, L, H]` that ask, `[B·Lq, H]`.
    fn query_rows(&self, x: &[f32], b: usize, l: usize) -> Vec<f32> {
        let (h, q) = (self.hidden, self.queries.count);
        let mut rows = Vec::with_capacity(b * q * h);
        for s in 0..b {
            for i in 0..q {
                rows.extend_from_slice(&x[(s * l + self.queries.row(i)) * h..][..h]);
            }
        }
        rows
    }
}

/// `v ⊙ kept`, if there is a mask.
fn masked(v: &mut [f32], kept: &Option<Vec<f32>>) -> Result<()> {
    if let Some(mask) = kept {
        if mask.len() != v.len() {
            candle_core::bail!(
                "a dropout mask of {} values for {} outputs",
                mask.len(),
                v.len()
            );
        }
        v.iter_mut().zip(mask).for_each(|(v, m)| *v *= m);
    }
    Ok(())
}

fn sum_into(into: &mut [f32], other: &[f32]) {
    into.iter_mut().zip(other).for_each(|(a, b)| *a += b);
}

impl CustomOp2 for BlockOp {
    fn name(&self) -> &'static str {
        "pd-gpt2-block"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (x, packed) = (contiguous_f32(s1, l1)?, contiguous_f32(s2, l2)?);
        let (b, rows, dims) = self.dims(l1.shape())?;
        self.mix.check(b, rows, dims)?;
        let p = Parameters::split(packed, self.hidden, self.inner)?;
        let (h, l, q) = (self.hidden, rows.tokens, dims.queries);

        let (ln_1, moments_1) = layer_norm_rows(x, p.ln_1.0, p.ln_1.1, self.sums);
        // Queries for the asking tokens alone (the last block asks for a
        // third of them), keys and values for all: c_attn's rows split.
        let ln_1_asking = (q < l).then(|| self.query_rows(&ln_1, b, l));
        let (w_q, w_kv) = p.attn.0.split_at(h * h);
        let (b_q, b_kv) = p.attn.1.split_at(h);
        let queries = linear_rows(
            ln_1_asking.as_ref().unwrap_or(&ln_1),
            w_q,
            b_q,
            b * q,
            h,
            h,
            false,
        );
        let kv = linear_rows(&ln_1, w_kv, b_kv, b * l, h, 2 * h, false);
        let mut mixed = vec![0.0; b * q * h];
        self.mix
            .forward(&queries, &kv, b * self.heads, rows, dims, &mut mixed)?;
        let mut attended = linear_rows(&mixed, p.attn_proj.0, p.attn_proj.1, b * q, h, h, false);
        masked(&mut attended, &self.kept_attn)?;
        let mut x1 = self.query_rows(x, b, l);
        sum_into(&mut x1, &attended);

        let (ln_2, moments_2) = layer_norm_rows(&x1, p.ln_2.0, p.ln_2.1, self.sums);
        let mut fc = linear_rows(&ln_2, p.fc.0, p.fc.1, b * q, h, self.inner, false);
        fc.iter_mut().for_each(|v| *v = v.max(0.0));
        let mut out = linear_rows(&fc, p.mlp_proj.0, p.mlp_proj.1, b * q, self.inner, h, false);
        masked(&mut out, &self.kept_mlp)?;
        sum_into(&mut out, &x1);

        *self.saved()? = Some(Saved {
            ln_1,
            moments_1,
            ln_1_asking,
            q: queries,
            kv,
            mixed,
            x1,
            ln_2,
            moments_2,
            fc,
        });
        Ok((CpuStorage::F32(out), Shape::from((b, q, h))))
    }

    fn bwd(
        &self,
        x: &Tensor,
        packed: &Tensor,
        _out: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let (want_x, want_p) = (needs_grad(x), needs_grad(packed));
        if !want_x && !want_p {
            return Ok((None, None));
        }
        let (b, rows, dims) = self.dims(x.shape())?;
        let (h, inner, l, q) = (self.hidden, self.inner, rows.tokens, dims.queries);
        let guard = self.saved()?;
        let saved = guard.as_ref().ok_or_else(|| {
            candle_core::Error::Msg("a block's backward pass before its forward pass".into())
        })?;
        let weights = Wanted {
            input: true,
            weight: want_p,
            bias: want_p,
        };
        let (gx, gp) = with_values(x, |xs| {
            with_values(packed, |ps| {
                with_values(grad, |g_out| {
                    let p = Parameters::split(ps, h, inner)?;
                    // The MLP: out = x1 + (relu(ln_2(x1)·W_fcᵀ + b)·W_projᵀ + b) ⊙ kept.
                    let mut g = g_out.to_vec();
                    masked(&mut g, &self.kept_mlp)?;
                    let (g_fc, gw_mlp_proj, gb_mlp_proj) =
                        linear_backward(&saved.fc, p.mlp_proj.0, &g, b * q, inner, h, weights);
                    let mut g_fc = g_fc.unwrap_or_default();
                    // A select, not a conditional store, so that the loop vectorises.
                    g_fc.iter_mut()
                        .zip(&saved.fc)
                        .for_each(|(g, &y)| *g = if y <= 0.0 { 0.0 } else { *g });
                    let (g_ln_2, gw_fc, gb_fc) =
                        linear_backward(&saved.ln_2, p.fc.0, &g_fc, b * q, h, inner, weights);
                    let (mut g_x1, gw_ln_2, gb_ln_2) = layer_norm_backward(
                        &saved.x1,
                        p.ln_2.0,
                        &g_ln_2.unwrap_or_default(),
                        &saved.moments_2,
                    );
                    sum_into(&mut g_x1, g_out);

                    // The attention: x1 = x[queries] + (mixed·W_projᵀ + b) ⊙ kept.
                    let mut g = g_x1.clone();
                    masked(&mut g, &self.kept_attn)?;
                    let (g_mixed, gw_attn_proj, gb_attn_proj) =
                        linear_backward(&saved.mixed, p.attn_proj.0, &g, b * q, h, h, weights);
                    let g_mixed = g_mixed.unwrap_or_default();
                    let (mut g_q, mut g_kv) = (vec![0.0; b * q * h], vec![0.0; b * l * 2 * h]);
                    self.mix.backward(
                        &saved.q,
                        &saved.kv,
                        &g_mixed,
                        b * self.heads,
                        rows,
                        dims,
                        &mut g_q,
                        &mut g_kv,
                    )?;
                    // ln_1's weights need the gradient of its output as much as the tokens do.
                    let (w_q, w_kv) = p.attn.0.split_at(h * h);
                    let asking = saved.ln_1_asking.as_ref().unwrap_or(&saved.ln_1);
                    let (g_asking, gw_q, gb_q) =
                        linear_backward(asking, w_q, &g_q, b * q, h, h, weights);
                    let (g_ln_1, gw_kv, gb_kv) =
                        linear_backward(&saved.ln_1, w_kv, &g_kv, b * l, h, 2 * h, weights);
                    let mut g_ln_1 = g_ln_1.unwrap_or_default();
                    self.add_to_query_rows(&mut g_ln_1, &g_asking.unwrap_or_default(), b, l);
                    let (mut gx, gw_ln_1, gb_ln_1) =
                        layer_norm_backward(xs, p.ln_1.0, &g_ln_1, &saved.moments_1);
                    self.add_to_query_rows(&mut gx, &g_x1, b, l);
                    let gp = want_p.then(|| {
                        // c_attn's weight rows and bias are the queries' first, then the keys' and values'.
                        let parts = [
                            Some(gw_ln_1),
                            Some(gb_ln_1),
                            gw_q,
                            gw_kv,
                            gb_q,
                            gb_kv,
                            gw_attn_proj,
                            gb_attn_proj,
                            Some(gw_ln_2),
                            Some(gb_ln_2),
                            gw_fc,
                            gb_fc,
                            gw_mlp_proj,
                            gb_mlp_proj,
                        ];
                        let mut packed = Vec::with_capacity(ps.len());
                        parts
                            .iter()
                            .flatten()
                            .for_each(|part| packed.extend_from_slice(part));
                        packed
                    });
                    let gx = want_x.then_some(gx);
                    Ok((gx, gp))
                })
            })
        })?;
        let tensor = |values: Option<Vec<f32>>, like: &Tensor| {
            values
                .map(|v| Tensor::from_vec(v, like.shape(), &Device::Cpu))
                .transpose()
        };
        Ok((tensor(gx, x)?, tensor(gp, packed)?))
    }
}
