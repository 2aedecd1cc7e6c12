//! The Prompt Decision Transformer (Xu et al. 2022): a GPT-2 decoder without
//! positional embeddings over (return-to-go, state, action) tokens, the
//! trajectory prompt's tokens placed before the history's. Read top to
//! bottom like nanoGPT's `model.py`: the config, attention, MLP, block, model.
//!
//! The prompt enters as tensors ([`Tokens`]), not as dataset indices, so a
//! soft prompt or a generated prompt can carry gradients through the frozen
//! model. With no prompt the same network is MT-ORL. [`Adaptor`] is the seam
//! for per-layer adaptor modules.
//!
//! candle's fused `LayerNorm` and `softmax_last_dim` drop gradients
//! (docs/design.md): linear and layer-norm layers and, where gradients flow,
//! self-attention's softmax-weighted sum are our own fused operations with
//! hand-written gradients (`fused.rs`); evaluation over cached keys and
//! values takes `ops::softmax`.

use candle_core::{DType, Device, Module, Result, Tensor};
use candle_nn::{Embedding, VarBuilder, embedding};
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use pd_numerics::kernels::needs_grad;

use crate::fused::{LayerNorm, Linear, QueryRows, RowSums, cached_self_attention, self_attention};
use crate::fused_block::{self, BlockOp};

/// The model's hyper-parameters (docs/design.md).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PromptDtConfig {
    pub state_dim: usize,
    pub act_dim: usize,
    pub hidden: usize,
    pub n_layer: usize,
    pub n_head: usize,
    pub n_inner: usize,
    pub dropout: f64,
    /// Size of the timestep embedding tables.
    pub max_ep_len: usize,
}

impl PromptDtConfig {
    pub fn new(state_dim: usize, act_dim: usize) -> PromptDtConfig {
        PromptDtConfig {
            state_dim,
            act_dim,
            hidden: 128,
            n_layer: 3,
            n_head: 1,
            n_inner: 512,
            dropout: 0.1,
            max_ep_len: 1000,
        }
    }

    /// Floating-point operations (a multiply-add counts 2) of one forward
    /// pass ([`PromptDt::forward`]) for one sequence of `history_len` steps
    /// and `prompt_len` prompt steps: the token embeddings, every block's
    /// projections, attention scores and weighted sums (as the fused block
    /// computes them, over the keys each block of queries sees; the last
    /// block's queries and everything after them for the history's state
    /// tokens alone, its keys and values for all), and the action head.
    /// Element-wise work (layer norms, softmax, activations) is left out.
    pub fn forward_flops(&self, history_len: usize, prompt_len: usize) -> u64 {
        let (h, inner) = (self.hidden as u64, self.n_inner as u64);
        let (states, steps) = (history_len as u64, (history_len + prompt_len) as u64);
        let tokens = 3 * steps;
        let attended = |queries| fused_block::attended_pairs(queries) as u64;
        let state_rows = StateTokens {
            first: 3 * prompt_len,
            steps: history_len,
        }
        .rows();
        let embed = 2 * steps * h * (1 + self.state_dim as u64 + self.act_dim as u64);
        let layer = 2 * tokens * h * (3 * h + h + 2 * inner)
            + 2 * 2 * attended(QueryRows::all(tokens as usize)) * h;
        // The last block's queries are the state tokens'; keys and values are every token's.
        let last_layer = 2 * tokens * h * 2 * h
            + 2 * states * h * h
            + 2 * 2 * attended(state_rows) * h
            + 2 * states * h * (h + 2 * inner);
        let head = 2 * states * h * self.act_dim as u64;
        embed + (self.n_layer as u64 - 1) * layer + last_layer + head
    }

    /// Floating-point operations of [`PromptDt::next_action`] for one
    /// sequence, counted as [`PromptDtConfig::forward_flops`] counts them:
    /// the history's tokens attend over all keys (candle's attention, the
    /// encoded prompt's keys and the history's), and the last layer
    /// finishes only the one token the action is read from.
    pub fn next_action_flops(&self, history_len: usize, prompt_len: usize) -> u64 {
        let (h, inner) = (self.hidden as u64, self.n_inner as u64);
        let tokens = 3 * history_len as u64;
        let keys = tokens + 3 * prompt_len as u64;
        let embed = 2 * history_len as u64 * h * (1 + self.state_dim as u64 + self.act_dim as u64);
        let full_layer = 2 * tokens * h * (3 * h + h + 2 * inner) + 2 * 2 * tokens * keys * h;
        let last_layer = 2 * tokens * h * 3 * h + 2 * h * (h + 2 * inner) + 2 * 2 * keys * h;
        let head = 2 * h * self.act_dim as u64;
        embed + (self.n_layer as u64 - 1) * full_layer + last_layer + head
    }
}

/// A batch of token sequences: `states [B, T, S]`, `actions [B, T, A]`,
/// `returns_to_go [B, T, 1]`, `timesteps [B, T]` (u32), `mask [B, T]` (1 for
/// real steps, 0 for left padding).
#[derive(Debug, Clone)]
pub struct Tokens {
    pub states: Tensor,
    pub actions: Tensor,
    pub returns_to_go: Tensor,
    pub timesteps: Tensor,
    pub mask: Tensor,
}

impl Tokens {
    /// Sequences `start..start + len` of the batch.
    pub fn rows(&self, start: usize, len: usize) -> Result<Tokens> {
        let rows = |t: &Tensor| t.narrow(0, start, len);
        Ok(Tokens {
            states: rows(&self.states)?,
            actions: rows(&self.actions)?,
            returns_to_go: rows(&self.returns_to_go)?,
            timesteps: rows(&self.timesteps)?,
            mask: rows(&self.mask)?,
        })
    }
}

/// The Adaptor baseline's adaptors' shape (`baselines::adaptor`), stored in the adapted checkpoint's `config.json`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct AdaptorConfig {
    pub bottleneck: usize,
}

/// Per-layer modules applied to each block's output (Adaptor baseline).
/// `Sync`: [`PromptDt::next_action`] runs parts of a batch on several threads.
pub trait Adaptor: Sync {
    fn adapt(&self, layer: usize, hidden: &Tensor) -> Result<Tensor>;
}

/// `hidden`, the output of block `layer`, through the adaptor if there is one.
fn adapted(adaptor: Option<&dyn Adaptor>, layer: usize, hidden: Tensor) -> Result<Tensor> {
    match adaptor {
        Some(adaptor) => adaptor.adapt(layer, &hidden),
        None => Ok(hidden),
    }
}

/// Training draws dropout masks from a seeded generator; evaluation has none.
pub enum Mode<'a> {
    Train(&'a mut ChaCha8Rng),
    Eval,
}

impl Mode<'_> {
    /// A dropout mask of `len` values at rate `p`, each 0 or 1/(1 − p); none
    /// in evaluation or at p = 0.
    fn dropout_mask(&mut self, len: usize, p: f64) -> Option<Vec<f32>> {
        match self {
            Mode::Train(rng) if p > 0.0 => {
                let keep = 1.0 - p;
                // One 32-bit draw per value: P(draw < keep·2³²) = keep.
                let threshold = (keep * 4_294_967_296.0) as u64;
                let mut draws = vec![0u32; len];
                rng.fill(&mut draws[..]);
                Some(
                    draws
                        .into_iter()
                        .map(|d| {
                            if u64::from(d) < threshold {
                                (1.0 / keep) as f32
                            } else {
                                0.0
                            }
                        })
                        .collect(),
                )
            }
            _ => None,
        }
    }

    fn dropout(&mut self, x: &Tensor, p: f64) -> Result<Tensor> {
        match self.dropout_mask(x.elem_count(), p) {
            None => Ok(x.clone()),
            Some(mask) => x * Tensor::from_vec(mask, x.shape(), x.device())?.to_dtype(x.dtype())?,
        }
    }
}

struct CausalSelfAttention {
    c_attn: Linear,
    c_proj: Linear,
    n_head: usize,
    dropout: f64,
}

impl CausalSelfAttention {
    fn new(config: &PromptDtConfig, vb: VarBuilder) -> Result<CausalSelfAttention> {
        let h = config.hidden;
        Ok(CausalSelfAttention {
            c_attn: Linear::new(h, 3 * h, vb.pp("c_attn"))?,
            c_proj: Linear::new(h, h, vb.pp("c_proj"))?,
            n_head: config.n_head,
            dropout: config.dropout,
        })
    }

    /// The attention output `[B, Lq, H]` for the `queries` tokens of `x`
    /// `[B, L, H]` over all of its tokens; `bias` is `[B, 1, Lq, L]`: 0
    /// where a query may attend, −∞-like elsewhere.
    fn forward(
        &self,
        x: &Tensor,
        bias: &Tensor,
        queries: QueryRows,
        mode: &mut Mode,
    ) -> Result<Tensor> {
        let qkv = self.c_attn.forward(x)?;
        let (b, l, _) = qkv.dims3()?;
        let kept = mode.dropout_mask(b * self.n_head * queries.count * l, self.dropout);
        let mixed = self_attention(&qkv, self.n_head, bias, queries, kept)?;
        mode.dropout(&self.c_proj.forward(&mixed)?, self.dropout)
    }

    /// The keys and values in `c_attn`'s output `qkv` `[B, L, 3H]`, each `[B, heads, L, H/heads]`.
    fn keys_values(&self, qkv: &Tensor) -> Result<KeyValues> {
        let (b, l, three_h) = qkv.dims3()?;
        let h = three_h / 3;
        let split = |i: usize| {
            qkv.narrow(2, i * h, h)?
                .reshape((b, l, self.n_head, h / self.n_head))?
                .transpose(1, 2)?
                .contiguous()
        };
        Ok(KeyValues {
            keys: split(1)?,
            values: split(2)?,
        })
    }
}

/// One layer's attention keys and values, `[B, heads, L, H/heads]` each.
#[derive(Debug, Clone)]
struct KeyValues {
    keys: Tensor,
    values: Tensor,
}

impl KeyValues {
    /// The batch rows of `caches` stacked, in order.
    fn stack_rows(caches: &[&KeyValues]) -> Result<KeyValues> {
        let keys: Vec<&Tensor> = caches.iter().map(|c| &c.keys).collect();
        let values: Vec<&Tensor> = caches.iter().map(|c| &c.values).collect();
        Ok(KeyValues {
            keys: Tensor::cat(&keys, 0)?,
            values: Tensor::cat(&values, 0)?,
        })
    }
}

struct Mlp {
    c_fc: Linear,
    c_proj: Linear,
    dropout: f64,
}

impl Mlp {
    fn new(config: &PromptDtConfig, vb: VarBuilder) -> Result<Mlp> {
        Ok(Mlp {
            c_fc: Linear::new(config.hidden, config.n_inner, vb.pp("c_fc"))?,
            c_proj: Linear::new(config.n_inner, config.hidden, vb.pp("c_proj"))?,
            dropout: config.dropout,
        })
    }

    fn forward(&self, x: &Tensor, mode: &mut Mode) -> Result<Tensor> {
        mode.dropout(
            &self.c_proj.forward(&self.c_fc.forward_relu(x)?)?,
            self.dropout,
        )
    }
}

struct Block {
    ln_1: LayerNorm,
    attn: CausalSelfAttention,
    ln_2: LayerNorm,
    mlp: Mlp,
}

impl Block {
    fn new(config: &PromptDtConfig, vb: VarBuilder) -> Result<Block> {
        Ok(Block {
            ln_1: LayerNorm::new(config.hidden, vb.pp("ln_1"))?,
            attn: CausalSelfAttention::new(config, vb.pp("attn"))?,
            ln_2: LayerNorm::new(config.hidden, vb.pp("ln_2"))?,
            mlp: Mlp::new(config, vb.pp("mlp"))?,
        })
    }

    /// The block's output `[B, L, H]` for every token of `x`, or `[B, T, H]`
    /// for the `states` tokens alone; `bias` `[B, 1, L, L]`. f32 runs it as
    /// one operation ([`Block::fused`]), other dtypes as the layers' own
    /// operations, one node of candle's graph each (the same maths).
    fn forward(
        &self,
        x: &Tensor,
        bias: &Tensor,
        states: Option<StateTokens>,
        mode: &mut Mode,
    ) -> Result<Tensor> {
        let (bias, queries) = match states {
            Some(states) => (states.of(bias, 2)?, states.rows()),
            None => (bias.clone(), QueryRows::all(x.dim(1)?)),
        };
        if x.dtype() == DType::F32 {
            return self.fused(x, &bias, queries, mode);
        }
        let residual = match states {
            Some(states) => states.of(x, 1)?,
            None => x.clone(),
        };
        let x = (residual
            + self
                .attn
                .forward(&self.ln_1.forward(x)?, &bias, queries, mode)?)?;
        &x + self.mlp.forward(&self.ln_2.forward(&x)?, mode)?
    }

    /// The block for the `queries` tokens of `x` as one operation
    /// (`fused_block.rs`), `bias` `[B, 1, Lq, L]`, its dropout masks
    /// drawn in the order the layers draw them.
    fn fused(
        &self,
        x: &Tensor,
        bias: &Tensor,
        queries: QueryRows,
        mode: &mut Mode,
    ) -> Result<Tensor> {
        let (b, l, hidden) = x.dims3()?;
        let (attn, mlp) = (&self.attn, &self.mlp);
        let kept_weights = mode.dropout_mask(b * attn.n_head * queries.count * l, attn.dropout);
        let kept_attn = mode.dropout_mask(b * queries.count * hidden, attn.dropout);
        let kept_mlp = mode.dropout_mask(b * queries.count * hidden, mlp.dropout);
        let [ln_1, ln_1_bias] = self.ln_1.parameters();
        let [c_attn, c_attn_bias] = attn.c_attn.parameters();
        let [attn_proj, attn_proj_bias] = attn.c_proj.parameters();
        let [ln_2, ln_2_bias] = self.ln_2.parameters();
        let [c_fc, c_fc_bias] = mlp.c_fc.parameters();
        let [mlp_proj, mlp_proj_bias] = mlp.c_proj.parameters();
        let packed = fused_block::pack(&[
            ln_1,
            ln_1_bias,
            c_attn,
            c_attn_bias,
            attn_proj,
            attn_proj_bias,
            ln_2,
            ln_2_bias,
            c_fc,
            c_fc_bias,
            mlp_proj,
            mlp_proj_bias,
        ])?;
        let inner = c_fc.dim(0)?;
        let sums = RowSums::for_pass(needs_grad(x) || needs_grad(&packed));
        let op = BlockOp::new(
            hidden,
            inner,
            attn.n_head,
            queries,
            bias,
            kept_weights,
            kept_attn,
            kept_mlp,
            sums,
        )?;
        x.contiguous()?.apply_op2(&packed, op)
    }

    /// Evaluation over all the tokens of `x` `[B, L, H]` (a prompt, which no
    /// cached keys precede): the block's output and `x`'s own keys and
    /// values, `bias` `[B, 1, L, L]`.
    fn encode(&self, x: &Tensor, bias: &Tensor) -> Result<(Tensor, KeyValues)> {
        let qkv = self.qkv(x)?;
        let mixed = self.mix_after(&qkv, None, bias, 0)?;
        Ok((self.finish(x, &mixed)?, self.attn.keys_values(&qkv)?))
    }

    /// Evaluation over `x` `[B, L, H]`, the tokens that follow those whose
    /// keys and values are `past`, up to the attention's output projection:
    /// the `Q` query tokens of `x` from `first_query` on (`bias` `[B, 1, Q,
    /// past + L]`) and their attention-weighted values. What remains is
    /// token by token ([`Block::finish`]).
    fn attend_after(
        &self,
        x: &Tensor,
        past: Option<&KeyValues>,
        bias: &Tensor,
        first_query: usize,
    ) -> Result<(Tensor, Tensor)> {
        let mixed = self.mix_after(&self.qkv(x)?, past, bias, first_query)?;
        Ok((x.narrow(1, first_query, bias.dim(2)?)?, mixed))
    }

    /// `c_attn`'s output for `x`: queries, keys and values side by side.
    fn qkv(&self, x: &Tensor) -> Result<Tensor> {
        self.attn.c_attn.forward(&self.ln_1.forward(x)?)
    }

    /// The attention-weighted values of `qkv`'s queries from `first_query`
    /// on (`bias` `[B, 1, Q, past + L]`) over `past` and `qkv`'s own keys,
    /// read in place ([`cached_self_attention`]).
    fn mix_after(
        &self,
        qkv: &Tensor,
        past: Option<&KeyValues>,
        bias: &Tensor,
        first_query: usize,
    ) -> Result<Tensor> {
        cached_self_attention(
            qkv,
            self.attn.n_head,
            past.map(|p| (&p.keys, &p.values)),
            bias,
            first_query,
            bias.dim(2)?,
        )
    }

    /// The block's output in evaluation for tokens `x` whose attention-weighted values are `mixed`.
    fn finish(&self, x: &Tensor, mixed: &Tensor) -> Result<Tensor> {
        let x = (x + self.attn.c_proj.forward(mixed)?)?;
        &x + self.mlp.forward(&self.ln_2.forward(&x)?, &mut Mode::Eval)?
    }
}

/// Where the history's state tokens lie in a sequence: `steps` of them,
/// every third token from `first + 1` on (the prompt's `first` tokens come
/// before the history's (R, s, a) triples).
#[derive(Debug, Clone, Copy)]
struct StateTokens {
    first: usize,
    steps: usize,
}

impl StateTokens {
    /// The state tokens of `x` along its token dimension `dim`.
    fn of(self, x: &Tensor, dim: usize) -> Result<Tensor> {
        let mut triples = x.dims().to_vec();
        triples.splice(dim..=dim, [self.steps, 3]);
        x.narrow(dim, self.first, 3 * self.steps)?
            .reshape(triples)?
            .narrow(dim + 1, 1, 1)?
            .squeeze(dim + 1)
    }

    fn rows(self) -> QueryRows {
        QueryRows {
            first: self.first + 1,
            stride: 3,
            count: self.steps,
        }
    }
}

/// The embeddings of one token stream (history or prompt).
struct TokenEmbeddings {
    timestep: Embedding,
    ret: Linear,
    state: Linear,
    action: Linear,
}

impl TokenEmbeddings {
    fn new(config: &PromptDtConfig, vb: VarBuilder) -> Result<TokenEmbeddings> {
        let h = config.hidden;
        Ok(TokenEmbeddings {
            timestep: embedding(config.max_ep_len, h, vb.pp("timestep"))?,
            ret: Linear::new(1, h, vb.pp("return"))?,
            state: Linear::new(config.state_dim, h, vb.pp("state"))?,
            action: Linear::new(config.act_dim, h, vb.pp("action"))?,
        })
    }

    /// `[B, 3T, H]` in the order (R_1, s_1, a_1, R_2, ...), and the mask `[B, 3T]`.
    fn forward(&self, tokens: &Tokens) -> Result<(Tensor, Tensor)> {
        let (b, t) = tokens.mask.dims2()?;
        let time = self.timestep.forward(&tokens.timesteps)?;
        let r = (self.ret.forward(&tokens.returns_to_go)? + &time)?;
        let s = (self.state.forward(&tokens.states)? + &time)?;
        let a = (self.action.forward(&tokens.actions)? + &time)?;
        let h = r.dim(2)?;
        let stacked = Tensor::stack(&[r, s, a], 2)?.reshape((b, 3 * t, h))?;
        let mask =
            Tensor::stack(&[&tokens.mask, &tokens.mask, &tokens.mask], 2)?.reshape((b, 3 * t))?;
        Ok((stacked, mask))
    }
}

/// The model. Build it on a `VarBuilder` of a `VarMap` to train or load it.
pub struct PromptDt {
    config: PromptDtConfig,
    history: TokenEmbeddings,
    prompt: TokenEmbeddings,
    embed_ln: LayerNorm,
    blocks: Vec<Block>,
    ln_f: LayerNorm,
    predict_action: Linear,
}

/// What a masked-out key adds to an attention score.
const MASKED: f32 = -1e9;

/// candle 0.11 runs an element-wise operation on at least this many values
/// on its own thread pool (`PAR_ELEMWISE_MIN` in its CPU backend), below it
/// on the calling thread.
pub const CANDLE_SERIAL_ELEMENTS: usize = 64 * 1024;

impl PromptDt {
    pub fn new(config: PromptDtConfig, vb: VarBuilder) -> Result<PromptDt> {
        Ok(PromptDt {
            history: TokenEmbeddings::new(&config, vb.pp("embed"))?,
            prompt: TokenEmbeddings::new(&config, vb.pp("prompt_embed"))?,
            embed_ln: LayerNorm::new(config.hidden, vb.pp("embed_ln"))?,
            blocks: (0..config.n_layer)
                .map(|i| Block::new(&config, vb.pp(format!("h.{i}"))))
                .collect::<Result<_>>()?,
            ln_f: LayerNorm::new(config.hidden, vb.pp("ln_f"))?,
            predict_action: Linear::new(config.hidden, config.act_dim, vb.pp("predict_action"))?,
            config,
        })
    }

    pub fn config(&self) -> &PromptDtConfig {
        &self.config
    }

    /// The predicted action `[B, T, A]` at every history step.
    pub fn forward(
        &self,
        history: &Tokens,
        prompt: Option<&Tokens>,
        adaptor: Option<&dyn Adaptor>,
        mode: &mut Mode,
    ) -> Result<Tensor> {
        let t = history.mask.dim(1)?;
        let (stacked, mask) = self.history.forward(history)?;
        let stacked = self.embed_ln.forward(&stacked)?;
        let (x, mask, prompt_len) = match prompt {
            Some(prompt) => {
                let (p, p_mask) = self.prompt.forward(prompt)?;
                let prompt_len = p.dim(1)?;
                (
                    Tensor::cat(&[&p, &stacked], 1)?,
                    Tensor::cat(&[&p_mask, &mask], 1)?,
                    prompt_len,
                )
            }
            None => (stacked, mask, 0),
        };
        let bias = attention_bias(&mask)?;
        let mut x = mode.dropout(&x, self.config.dropout)?;
        let (last, blocks) = self
            .blocks
            .split_last()
            .ok_or_else(|| candle_core::Error::Msg("Prompt-DT has no layers".into()))?;
        for (layer, block) in blocks.iter().enumerate() {
            x = adapted(adaptor, layer, block.forward(&x, &bias, None, mode)?)?;
        }
        // Actions are read from the history's state tokens alone: the last
        // block finishes only those (a third of its tokens, and 19 % of the
        // pass's products at the cpu scale's lengths).
        let states = StateTokens {
            first: prompt_len,
            steps: t,
        };
        let x = adapted(
            adaptor,
            blocks.len(),
            last.forward(&x, &bias, Some(states), mode)?,
        )?;
        self.predict_action.forward(&self.ln_f.forward(&x)?)?.tanh()
    }

    /// Evaluation's half of [`PromptDt::forward`] that depends on the prompt
    /// alone: the prompt's keys and values at every layer. Attention is
    /// causal and the prompt comes first, so its tokens never see the
    /// history; an episode's prompt is encoded once, not at every step.
    pub fn encode_prompt(
        &self,
        prompt: &Tokens,
        adaptor: Option<&dyn Adaptor>,
    ) -> Result<EncodedPrompt> {
        let (p, mask) = self.prompt.forward(prompt)?;
        let bias = attention_bias(&mask)?;
        let mut x = p;
        let mut layers = Vec::with_capacity(self.blocks.len());
        for (layer, block) in self.blocks.iter().enumerate() {
            let (out, keys) = block.encode(&x, &bias)?;
            x = adapted(adaptor, layer, out)?;
            layers.push(keys);
        }
        Ok(EncodedPrompt { layers, mask })
    }

    /// The action `[B, A]` predicted at the last history step, as
    /// [`PromptDt::forward`] in evaluation gives it (within float rounding),
    /// from the prompt's encoding: the last layer computes only the token
    /// the action is read from.
    ///
    /// With several of candle's threads (`RAYON_NUM_THREADS`) the batch is
    /// split into runs of a few consecutive environments that the threads
    /// take in turn, so that every operation of the pass runs side by side,
    /// not only the large products ([`PromptDt::next_action_in_parts`]).
    /// A run stays below [`CANDLE_SERIAL_ELEMENTS`] per element-wise
    /// operation: above it candle hands the operation to its own pool, one
    /// caller at a time, and the threads wait on each other there
    /// (docs/performance.md, "Thresholds").
    pub fn next_action(
        &self,
        history: &Tokens,
        prompt: Option<&EncodedPrompt>,
        adaptor: Option<&dyn Adaptor>,
    ) -> Result<Tensor> {
        let (batch, steps) = history.mask.dims2()?;
        let threads = pd_numerics::threads::candle_threads();
        if threads < 2 {
            return self.next_action_in_parts(history, prompt, adaptor, 1);
        }
        // The widest element-wise operation left: a residual sum over the tokens (the MLP's ReLU is fused).
        let widest = 3 * steps * self.config.hidden;
        let per_part =
            (CANDLE_SERIAL_ELEMENTS / widest.max(1)).clamp(1, batch.div_ceil(threads).max(1));
        self.next_action_in_parts(history, prompt, adaptor, batch.div_ceil(per_part))
    }

    /// [`PromptDt::next_action`] with the batch split into at most `parts`
    /// runs of consecutive environments, side by side on rayon's threads,
    /// each up to the last layer's attention; the rest, a few products with
    /// one row per environment, runs on the whole batch. gemm picks its
    /// kernel, and so the order of its sums, by the product's shape, and a
    /// part's products have at least one environment's 20 steps of rows or
    /// one row per matrix in every split: every action is the unsplit
    /// batch's bit for bit, whatever the thread count.
    pub fn next_action_in_parts(
        &self,
        history: &Tokens,
        prompt: Option<&EncodedPrompt>,
        adaptor: Option<&dyn Adaptor>,
        parts: usize,
    ) -> Result<Tensor> {
        let batch = history.mask.dim(0)?;
        let parts = parts.clamp(1, batch.max(1));
        let (x, mixed) = if parts == 1 {
            self.last_attention(history, prompt, adaptor)?
        } else {
            let split = (0..parts)
                .into_par_iter()
                .map(|part| {
                    let (start, end) = (part * batch / parts, (part + 1) * batch / parts);
                    let prompt = prompt.map(|p| p.rows(start, end - start)).transpose()?;
                    self.last_attention(
                        &history.rows(start, end - start)?,
                        prompt.as_ref(),
                        adaptor,
                    )
                })
                .collect::<Result<Vec<(Tensor, Tensor)>>>()?;
            let (xs, mixed): (Vec<Tensor>, Vec<Tensor>) = split.into_iter().unzip();
            (Tensor::cat(&xs, 0)?, Tensor::cat(&mixed, 0)?)
        };
        let last = self.blocks.len() - 1;
        let x = adapted(adaptor, last, self.blocks[last].finish(&x, &mixed)?)?;
        self.predict_action
            .forward(&self.ln_f.forward(&x)?.squeeze(1)?)?
            .tanh()
    }

    /// [`PromptDt::next_action`] up to the last layer's attention: that
    /// layer's input at the token the action is read from, `[B, 1, H]`, and
    /// its attention-weighted values there.
    fn last_attention(
        &self,
        history: &Tokens,
        prompt: Option<&EncodedPrompt>,
        adaptor: Option<&dyn Adaptor>,
    ) -> Result<(Tensor, Tensor)> {
        let (stacked, mask) = self.history.forward(history)?;
        let mut x = self.embed_ln.forward(&stacked)?;
        let tokens = x.dim(1)?;
        let (mask, prompt_len) = match prompt {
            Some(prompt) => (Tensor::cat(&[&prompt.mask, &mask], 1)?, prompt.mask.dim(1)?),
            None => (mask, 0),
        };
        let bias = attention_bias(&mask)?.narrow(2, prompt_len, tokens)?;
        let (last, blocks) = self
            .blocks
            .split_last()
            .ok_or_else(|| candle_core::Error::Msg("Prompt-DT has no layers".into()))?;
        for (layer, block) in blocks.iter().enumerate() {
            let (queried, mixed) =
                block.attend_after(&x, prompt.map(|p| &p.layers[layer]), &bias, 0)?;
            x = adapted(adaptor, layer, block.finish(&queried, &mixed)?)?;
        }
        let last_state = tokens - 2;
        let (x, mixed) = last.attend_after(
            &x,
            prompt.map(|p| &p.layers[blocks.len()]),
            &bias.narrow(2, last_state, 1)?,
            last_state,
        )?;
        Ok((x, mixed))
    }

    /// The action-prediction loss: mean squared error over unmasked steps.
    pub fn action_loss(
        &self,
        history: &Tokens,
        prompt: Option<&Tokens>,
        adaptor: Option<&dyn Adaptor>,
        mode: &mut Mode,
    ) -> Result<Tensor> {
        self.action_squared_error(history, prompt, adaptor, mode)? / self.action_terms(history)?
    }

    /// [`PromptDt::action_loss`] before the mean: the squared error summed
    /// over the unmasked steps' action dimensions.
    pub fn action_squared_error(
        &self,
        history: &Tokens,
        prompt: Option<&Tokens>,
        adaptor: Option<&dyn Adaptor>,
        mode: &mut Mode,
    ) -> Result<Tensor> {
        let predicted = self.forward(history, prompt, adaptor, mode)?;
        (predicted - &history.actions)?
            .sqr()?
            .broadcast_mul(&history.mask.unsqueeze(2)?)?
            .sum_all()
    }

    /// How many terms [`PromptDt::action_loss`] averages over `history`'s
    /// squared errors: unmasked steps times action dimensions (at least 1).
    pub fn action_terms(&self, history: &Tokens) -> Result<f64> {
        Ok((history
            .mask
            .sum_all()?
            .to_dtype(DType::F64)?
            .to_scalar::<f64>()?
            * self.config.act_dim as f64)
            .max(1.0))
    }
}

/// A prompt's keys and values at every layer ([`PromptDt::encode_prompt`]).
#[derive(Debug, Clone)]
pub struct EncodedPrompt {
    layers: Vec<KeyValues>,
    /// `[B, 3K*]`: 1 for the tokens of real prompt steps.
    mask: Tensor,
}

impl EncodedPrompt {
    /// Prompts `start..start + len` of the batch.
    fn rows(&self, start: usize, len: usize) -> Result<EncodedPrompt> {
        let layers = self
            .layers
            .iter()
            .map(|kv| {
                Ok(KeyValues {
                    keys: kv.keys.narrow(0, start, len)?,
                    values: kv.values.narrow(0, start, len)?,
                })
            })
            .collect::<Result<_>>()?;
        Ok(EncodedPrompt {
            layers,
            mask: self.mask.narrow(0, start, len)?,
        })
    }

    /// The batch rows of `prompts` as one batch, in order.
    pub fn stack(prompts: &[&EncodedPrompt]) -> Result<EncodedPrompt> {
        let first = prompts
            .first()
            .ok_or_else(|| candle_core::Error::Msg("stacking no prompts".into()))?;
        let layers = (0..first.layers.len())
            .map(|layer| {
                KeyValues::stack_rows(&prompts.iter().map(|p| &p.layers[layer]).collect::<Vec<_>>())
            })
            .collect::<Result<_>>()?;
        let masks: Vec<&Tensor> = prompts.iter().map(|p| &p.mask).collect();
        Ok(EncodedPrompt {
            layers,
            mask: Tensor::cat(&masks, 0)?,
        })
    }
}

/// Causal attention that also skips padded keys: `[B, 1, L, L]`.
fn attention_bias(mask: &Tensor) -> Result<Tensor> {
    let (b, l) = mask.dims2()?;
    let causal: Vec<f32> = (0..l * l)
        .map(|i| if i % l <= i / l { 0.0 } else { MASKED })
        .collect();
    let causal = Tensor::from_vec(causal, (1, 1, l, l), mask.device())?.to_dtype(mask.dtype())?;
    let keys = mask
        .affine(-(MASKED as f64), MASKED as f64)?
        .reshape((b, 1, 1, l))?;
    causal.broadcast_add(&keys)?.clamp(MASKED, 0.0)
}

/// Tokens from flat row-major vectors (as `pd_data::Segments` holds them).
pub fn tokens_from_segments(segments: &pd_data::Segments, device: &Device) -> Result<Tokens> {
    let (n, t) = (segments.count, segments.len);
    Ok(Tokens {
        states: Tensor::from_slice(&segments.states, (n, t, segments.obs_dim), device)?,
        actions: Tensor::from_slice(&segments.actions, (n, t, segments.act_dim), device)?,
        returns_to_go: Tensor::from_slice(&segments.returns_to_go, (n, t, 1), device)?,
        timesteps: Tensor::from_slice(&segments.timesteps, (n, t), device)?,
        mask: Tensor::from_slice(&segments.mask, (n, t), device)?.to_dtype(DType::F32)?,
    })
}
