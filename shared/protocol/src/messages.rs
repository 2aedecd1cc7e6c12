//! The messages of the runtime: fixed-capacity `#[repr(C)]` payloads that are
//! written once into shared memory and read in place.
//!
//! Each holds its used length next to a fixed-size array, so one service has
//! one payload size for every suite. The arrays are private: the setters take
//! slices and refuse (with [`ProtocolError`]) what does not fit, and the getters
//! clamp a length read from shared memory to the capacity, so no size sent by
//! a peer can make a reader panic. Flags are `u8` (0 or 1), never `bool`: any
//! bit pattern in shared memory must be a valid value. Every message begins
//! with a [`MessageHeader`] that [`crate::Sender`] stamps on send.

use core::fmt::Debug;

use iceoryx2::prelude::ZeroCopySend;

use crate::error::{ProtocolError, Result};
use crate::names::Channel;
use crate::version::{FNV_OFFSET, LAYOUT_REVISION, fnv_u64, layout_hash, zero_copy_message};

/// Largest observation of any suite: reach (Meta-World reach-v2) has 39; cheetah 20, ant 27.
pub const MAX_OBS_DIM: usize = 39;
/// Largest action of any suite: the ant has 8; cheetah 6, reach 4.
pub const MAX_ACT_DIM: usize = 8;
/// The most (return-to-go, state, action) tokens a trajectory prompt holds:
/// the longest K* of the paper's prompt-length ablation (2, 5, 10, 40; its
/// default is 5). A request says how many it wants.
pub const MAX_PROMPT_TOKENS: usize = 40;
/// Environments in one batch: one env process steps up to this many in lockstep.
pub const MAX_ENVS: usize = 64;
/// Bodies drawn per rollout frame: the Sawyer reach scene has about 40 (world
/// excluded), the ant 13, the cheetah 7.
pub const MAX_BODIES: usize = 64;
/// Values per prompt token in a denoise frame: state, action and return-to-go.
pub const DENOISE_TOKEN_CAPACITY: usize = MAX_OBS_DIM + MAX_ACT_DIM + 1;

/// A message that travels on one channel of the runtime.
///
/// # Safety
/// The all-zero bit pattern must be a valid value of the type (only numbers and
/// arrays of numbers), so [`Message::zeroed`] and in-place loans are sound.
pub unsafe trait Message: ZeroCopySend + Copy + Debug + Send + 'static {
    /// The one channel this message travels on.
    const CHANNEL: Channel;
    fn header(&self) -> &MessageHeader;
    fn header_mut(&mut self) -> &mut MessageHeader;
    /// An empty message: every length zero.
    fn zeroed() -> Self {
        // SAFETY: the trait's contract.
        unsafe { core::mem::zeroed() }
    }
}

/// Stamped by the sender: a per-sender sequence number (0, 1, 2, ... so a
/// receiver sees a gap) and the send time in CLOCK_MONOTONIC nanoseconds, which
/// every process of the machine reads alike, so a hop is measured where it is received.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, ZeroCopySend)]
pub struct MessageHeader {
    pub sequence: u64,
    pub send_time_ns: u64,
}
layout_hash!(MessageHeader {
    sequence,
    send_time_ns
});

fn check_capacity(what: &'static str, len: usize, capacity: usize) -> Result<()> {
    if len > capacity {
        Err(ProtocolError::Capacity {
            what,
            len,
            capacity,
        })
    } else {
        Ok(())
    }
}

fn check_index(what: &'static str, index: usize, len: usize) -> Result<()> {
    if index >= len {
        Err(ProtocolError::OutOfRange { what, index, len })
    } else {
        Ok(())
    }
}

/// Rows of `width` values packed in `values`: how many, or why not.
fn rows(
    what: &'static str,
    values: &[f32],
    width: usize,
    width_capacity: usize,
    max_rows: usize,
) -> Result<usize> {
    check_capacity(what, width, width_capacity)?;
    if width == 0 {
        return Err(ProtocolError::Shape {
            what,
            detail: "the width of a row is 0".into(),
        });
    }
    if !values.len().is_multiple_of(width) {
        return Err(ProtocolError::Shape {
            what,
            detail: format!(
                "{} values are not a whole number of rows of {width}",
                values.len()
            ),
        });
    }
    let n = values.len() / width;
    check_capacity(what, n, max_rows)?;
    Ok(n)
}

macro_rules! impl_message {
    ($ty:ident, $channel:expr) => {
        // SAFETY: every field is a number or an array of numbers.
        unsafe impl Message for $ty {
            const CHANNEL: Channel = $channel;
            fn header(&self) -> &MessageHeader {
                &self.header
            }
            fn header_mut(&mut self) -> &mut MessageHeader {
                &mut self.header
            }
        }
    };
}

/// One lockstep step of a batch of environments: env process → policy.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ObservationBatch {
    header: MessageHeader,
    step: u64,
    num_envs: u32,
    obs_dim: u32,
    /// Per env, the episode index (counted per env from 0).
    episode: [u32; MAX_ENVS],
    /// Per env, 1 when this observation is the first of an episode (just reset).
    episode_start: [u8; MAX_ENVS],
    /// Per env, 1 when the episode ended on the step that led here.
    done: [u8; MAX_ENVS],
    /// Per env, the reward of the step that led here (0 on the first
    /// observation of a run): a return-conditioned policy (Prompt-DT) needs
    /// it for its returns-to-go.
    reward: [f32; MAX_ENVS],
    /// `num_envs` rows of `obs_dim` values, packed.
    observations: [f32; MAX_ENVS * MAX_OBS_DIM],
}
zero_copy_message!(ObservationBatch {
    header,
    step,
    num_envs,
    obs_dim,
    episode,
    episode_start,
    done,
    reward,
    observations
});
impl_message!(ObservationBatch, Channel::Observations);

impl ObservationBatch {
    /// Sets the step and the observations (`obs_dim` values per env, packed);
    /// the per-env flags are cleared to "not started, not done, episode 0, reward 0".
    pub fn write(&mut self, step: u64, obs_dim: usize, observations: &[f32]) -> Result<()> {
        let n = rows(
            "observation batch",
            observations,
            obs_dim,
            MAX_OBS_DIM,
            MAX_ENVS,
        )?;
        self.step = step;
        self.num_envs = n as u32;
        self.obs_dim = obs_dim as u32;
        self.observations[..observations.len()].copy_from_slice(observations);
        self.episode = [0; MAX_ENVS];
        self.episode_start = [0; MAX_ENVS];
        self.done = [0; MAX_ENVS];
        self.reward = [0.0; MAX_ENVS];
        Ok(())
    }

    /// Sets env `env`'s episode index and flags.
    pub fn set_episode(
        &mut self,
        env: usize,
        episode: u32,
        episode_start: bool,
        done: bool,
    ) -> Result<()> {
        check_index("observation batch env", env, self.num_envs())?;
        self.episode[env] = episode;
        self.episode_start[env] = episode_start as u8;
        self.done[env] = done as u8;
        Ok(())
    }

    /// Sets the reward of the step that led to env `env`'s observation.
    pub fn set_reward(&mut self, env: usize, reward: f32) -> Result<()> {
        check_index("observation batch env", env, self.num_envs())?;
        self.reward[env] = reward;
        Ok(())
    }

    pub fn step(&self) -> u64 {
        self.step
    }
    pub fn num_envs(&self) -> usize {
        (self.num_envs as usize).min(MAX_ENVS)
    }
    pub fn obs_dim(&self) -> usize {
        (self.obs_dim as usize).min(MAX_OBS_DIM)
    }
    /// All observations, `num_envs` rows of `obs_dim`, packed.
    pub fn observations(&self) -> &[f32] {
        &self.observations[..self.num_envs() * self.obs_dim()]
    }
    pub fn observation(&self, env: usize) -> Option<&[f32]> {
        (env < self.num_envs())
            .then(|| &self.observations()[env * self.obs_dim()..(env + 1) * self.obs_dim()])
    }
    pub fn episode(&self, env: usize) -> Option<u32> {
        (env < self.num_envs()).then(|| self.episode[env])
    }
    pub fn episode_start(&self, env: usize) -> Option<bool> {
        (env < self.num_envs()).then(|| self.episode_start[env] != 0)
    }
    pub fn done(&self, env: usize) -> Option<bool> {
        (env < self.num_envs()).then(|| self.done[env] != 0)
    }
    pub fn reward(&self, env: usize) -> Option<f32> {
        (env < self.num_envs()).then(|| self.reward[env])
    }
}

/// The policy's answer to the observation batch of `step`: policy → env process.
///
/// A batch of no environments is a policy's *hello* ([`ActionBatch::write_hello`]):
/// it has subscribed to the observations and waits for the current ones. A
/// policy repeats it until observations come (the env process may not be
/// listening yet); a hello from an instance the env has not seen before, in
/// the middle of a run, tells it that the policy was restarted.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ActionBatch {
    header: MessageHeader,
    step: u64,
    num_envs: u32,
    act_dim: u32,
    /// `num_envs` rows of `act_dim` values, packed.
    actions: [f32; MAX_ENVS * MAX_ACT_DIM],
}
zero_copy_message!(ActionBatch {
    header,
    step,
    num_envs,
    act_dim,
    actions
});
impl_message!(ActionBatch, Channel::Actions);

impl ActionBatch {
    /// Sets the step answered and the actions (`act_dim` values per env, packed).
    pub fn write(&mut self, step: u64, act_dim: usize, actions: &[f32]) -> Result<()> {
        let n = rows("action batch", actions, act_dim, MAX_ACT_DIM, MAX_ENVS)?;
        self.step = step;
        self.num_envs = n as u32;
        self.act_dim = act_dim as u32;
        self.actions[..actions.len()].copy_from_slice(actions);
        Ok(())
    }
    /// Makes this a hello from policy instance `instance` (unique per process start).
    pub fn write_hello(&mut self, instance: u64) {
        self.step = instance;
        self.num_envs = 0;
        self.act_dim = 0;
    }
    /// The instance of the policy that sent this hello; `None` for actions.
    pub fn hello_instance(&self) -> Option<u64> {
        (self.num_envs == 0).then_some(self.step)
    }
    pub fn step(&self) -> u64 {
        self.step
    }
    pub fn num_envs(&self) -> usize {
        (self.num_envs as usize).min(MAX_ENVS)
    }
    pub fn act_dim(&self) -> usize {
        (self.act_dim as usize).min(MAX_ACT_DIM)
    }
    pub fn actions(&self) -> &[f32] {
        &self.actions[..self.num_envs() * self.act_dim()]
    }
    pub fn action(&self, env: usize) -> Option<&[f32]> {
        (env < self.num_envs())
            .then(|| &self.actions()[env * self.act_dim()..(env + 1) * self.act_dim()])
    }
}

/// Who made a prompt.
#[repr(u8)]
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum GeneratorId {
    /// A segment of an expert trajectory from the task's dataset (Prompt-DT's own prompt).
    Dataset = 0,
    /// The conditional diffusion model, from noise (Prompt Diffuser).
    Diffuser = 1,
    /// A prompt tuned for the task by a baseline (Soft Prompt, Prompt-Tuning DT).
    Tuned = 2,
    /// The conditional VAE of the generator ablation, from noise.
    Vae = 3,
}

impl GeneratorId {
    pub fn from_u8(value: u8) -> Result<Self> {
        match value {
            0 => Ok(Self::Dataset),
            1 => Ok(Self::Diffuser),
            2 => Ok(Self::Tuned),
            3 => Ok(Self::Vae),
            v => Err(ProtocolError::UnknownValue {
                what: "generator id",
                value: v as u32,
            }),
        }
    }
}

/// Policy → prompt service: a prompt of `prompt_len` tokens for `task` of
/// `suite`, conditioned on `target_return`.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PromptRequest {
    header: MessageHeader,
    pub request_id: u64,
    pub task: u32,
    /// The suite's wire id ([`crate::suite_wire_id`]).
    pub suite: u32,
    /// The condition y: the return the prompt should lead to.
    pub target_return: f32,
    /// K*: the tokens the policy's model reads (1 to [`MAX_PROMPT_TOKENS`]).
    prompt_len: u32,
    /// [`GeneratorId`] asked for, as `u8`.
    generator: u8,
    _pad: [u8; 7],
}
zero_copy_message!(PromptRequest {
    header,
    request_id,
    task,
    suite,
    target_return,
    prompt_len,
    generator,
    _pad
});
impl_message!(PromptRequest, Channel::PromptRequests);

impl PromptRequest {
    /// Refuses a `prompt_len` of 0 or over [`MAX_PROMPT_TOKENS`].
    pub fn new(
        request_id: u64,
        suite: u32,
        task: u32,
        target_return: f32,
        prompt_len: usize,
        generator: GeneratorId,
    ) -> Result<Self> {
        let request = Self {
            request_id,
            suite,
            task,
            target_return,
            prompt_len: prompt_len.min(u32::MAX as usize) as u32,
            generator: generator as u8,
            ..Self::zeroed()
        };
        request.prompt_len().map(|_| request)
    }
    pub fn generator(&self) -> Result<GeneratorId> {
        GeneratorId::from_u8(self.generator)
    }
    /// K*, or why a peer's value is not one.
    pub fn prompt_len(&self) -> Result<usize> {
        match self.prompt_len as usize {
            0 => Err(ProtocolError::UnknownValue {
                what: "prompt length (K*, at least 1)",
                value: 0,
            }),
            len => check_capacity("prompt length (K*)", len, MAX_PROMPT_TOKENS).map(|()| len),
        }
    }
}

/// One (return-to-go, state, action, timestep) token of a prompt; `Prompt`
/// holds the used dimensions.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
pub struct PromptToken {
    rtg: f32,
    timestep: u32,
    state: [f32; MAX_OBS_DIM],
    action: [f32; MAX_ACT_DIM],
}
layout_hash!(PromptToken {
    rtg,
    timestep,
    state,
    action
});

/// A token of a received prompt, cut to the prompt's dimensions.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TokenView<'a> {
    pub rtg: f32,
    pub timestep: u32,
    pub state: &'a [f32],
    pub action: &'a [f32],
}

/// Prompt service → policy: the K* tokens that answer request `request_id`.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Prompt {
    header: MessageHeader,
    pub request_id: u64,
    pub suite: u32,
    pub task: u32,
    obs_dim: u32,
    act_dim: u32,
    num_tokens: u32,
    generator: u8,
    _pad: [u8; 3],
    tokens: [PromptToken; MAX_PROMPT_TOKENS],
}
zero_copy_message!(Prompt {
    header,
    request_id,
    suite,
    task,
    obs_dim,
    act_dim,
    num_tokens,
    generator,
    _pad,
    tokens
});
impl_message!(Prompt, Channel::Prompts);

impl Prompt {
    /// Starts an empty prompt (no tokens) with the given dimensions.
    pub fn reset(
        &mut self,
        request_id: u64,
        suite: u32,
        task: u32,
        generator: GeneratorId,
        obs_dim: usize,
        act_dim: usize,
    ) -> Result<()> {
        check_capacity("prompt obs_dim", obs_dim, MAX_OBS_DIM)?;
        check_capacity("prompt act_dim", act_dim, MAX_ACT_DIM)?;
        let header = self.header;
        *self = Self::zeroed();
        self.header = header;
        self.request_id = request_id;
        self.suite = suite;
        self.task = task;
        self.generator = generator as u8;
        self.obs_dim = obs_dim as u32;
        self.act_dim = act_dim as u32;
        Ok(())
    }

    /// Appends a token; `state` and `action` must have the prompt's dimensions.
    pub fn push_token(
        &mut self,
        rtg: f32,
        state: &[f32],
        action: &[f32],
        timestep: u32,
    ) -> Result<()> {
        let n = self.num_tokens();
        check_capacity("prompt tokens", n + 1, MAX_PROMPT_TOKENS)?;
        for (what, got, want) in [
            ("prompt token state", state.len(), self.obs_dim()),
            ("prompt token action", action.len(), self.act_dim()),
        ] {
            if got != want {
                return Err(ProtocolError::Shape {
                    what,
                    detail: format!("has {got} values, the prompt's dimension is {want}"),
                });
            }
        }
        let token = &mut self.tokens[n];
        token.rtg = rtg;
        token.timestep = timestep;
        token.state[..state.len()].copy_from_slice(state);
        token.action[..action.len()].copy_from_slice(action);
        self.num_tokens += 1;
        Ok(())
    }

    pub fn generator(&self) -> Result<GeneratorId> {
        GeneratorId::from_u8(self.generator)
    }
    pub fn obs_dim(&self) -> usize {
        (self.obs_dim as usize).min(MAX_OBS_DIM)
    }
    pub fn act_dim(&self) -> usize {
        (self.act_dim as usize).min(MAX_ACT_DIM)
    }
    pub fn num_tokens(&self) -> usize {
        (self.num_tokens as usize).min(MAX_PROMPT_TOKENS)
    }
    pub fn token(&self, i: usize) -> Option<TokenView<'_>> {
        (i < self.num_tokens()).then(|| {
            let t = &self.tokens[i];
            TokenView {
                rtg: t.rtg,
                timestep: t.timestep,
                state: &t.state[..self.obs_dim()],
                action: &t.action[..self.act_dim()],
            }
        })
    }
    pub fn tokens(&self) -> impl Iterator<Item = TokenView<'_>> {
        (0..self.num_tokens()).filter_map(|i| self.token(i))
    }
}

/// One environment step, for the viewer: env process → telemetry.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RolloutFrame {
    header: MessageHeader,
    pub env: u32,
    pub suite: u32,
    pub task: u32,
    pub episode: u32,
    pub step: u32,
    pub reward: f32,
    pub return_so_far: f32,
    act_dim: u32,
    action: [f32; MAX_ACT_DIM],
    num_bodies: u32,
    /// `num_bodies` world positions (x, y, z), packed.
    body_positions: [f32; MAX_BODIES * 3],
}
zero_copy_message!(RolloutFrame {
    header,
    env,
    suite,
    task,
    episode,
    step,
    reward,
    return_so_far,
    act_dim,
    action,
    num_bodies,
    body_positions
});
impl_message!(RolloutFrame, Channel::Rollout);

impl RolloutFrame {
    pub fn set_action(&mut self, action: &[f32]) -> Result<()> {
        check_capacity("rollout frame action", action.len(), MAX_ACT_DIM)?;
        self.action[..action.len()].copy_from_slice(action);
        self.act_dim = action.len() as u32;
        Ok(())
    }
    /// Sets the body positions, (x, y, z) per body, packed.
    pub fn set_body_positions(&mut self, positions: &[f32]) -> Result<()> {
        let n = rows("rollout frame body positions", positions, 3, 3, MAX_BODIES)?;
        self.body_positions[..positions.len()].copy_from_slice(positions);
        self.num_bodies = n as u32;
        Ok(())
    }
    pub fn action(&self) -> &[f32] {
        &self.action[..(self.act_dim as usize).min(MAX_ACT_DIM)]
    }
    pub fn num_bodies(&self) -> usize {
        (self.num_bodies as usize).min(MAX_BODIES)
    }
    pub fn body_positions(&self) -> &[f32] {
        &self.body_positions[..self.num_bodies() * 3]
    }
}

/// One finished episode: env process → telemetry.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EpisodeResult {
    header: MessageHeader,
    pub env: u32,
    pub suite: u32,
    pub task: u32,
    pub episode: u32,
    pub episode_return: f32,
    pub length: u32,
    success: u8,
    _pad: [u8; 7],
}
zero_copy_message!(EpisodeResult {
    header,
    env,
    suite,
    task,
    episode,
    episode_return,
    length,
    success,
    _pad
});
impl_message!(EpisodeResult, Channel::Episodes);

impl EpisodeResult {
    pub fn set_success(&mut self, success: bool) {
        self.success = success as u8;
    }
    /// Whether the suite's success criterion held (reach: goal reached); false where it has none.
    pub fn success(&self) -> bool {
        self.success != 0
    }
}

/// Step `k` of `total_steps` of the reverse diffusion chain that makes the
/// prompt answering `request_id`: prompt service → telemetry.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DenoiseFrame {
    header: MessageHeader,
    pub request_id: u64,
    pub task: u32,
    /// The chain step, counting down from `total_steps` (pure noise) to 0 (the prompt).
    pub k: u32,
    pub total_steps: u32,
    obs_dim: u32,
    act_dim: u32,
    num_tokens: u32,
    /// 1 when `values` holds x̂⁰ after x^k, 0 when it holds x^k alone.
    has_estimate: u8,
    _pad: [u8; 3],
    /// `num_tokens` rows of (state, action, reward), each `obs_dim + act_dim + 1`
    /// values, packed: x^k, then (where `has_estimate`) as many of x̂⁰, the
    /// estimate of the prompt the denoiser makes from x^k (the one step k's
    /// posterior mean is built on). Both fit where the prompt takes at most
    /// half the capacity: K* up to 20 tokens of any suite (the committed
    /// diffusers' K* is 5).
    values: [f32; MAX_PROMPT_TOKENS * DENOISE_TOKEN_CAPACITY],
}
zero_copy_message!(DenoiseFrame {
    header,
    request_id,
    task,
    k,
    total_steps,
    obs_dim,
    act_dim,
    num_tokens,
    has_estimate,
    _pad,
    values
});
impl_message!(DenoiseFrame, Channel::Denoise);

impl DenoiseFrame {
    /// Sets x^k: `values` holds tokens of (state, action, reward), `obs_dim + act_dim + 1` values each.
    pub fn write(&mut self, obs_dim: usize, act_dim: usize, values: &[f32]) -> Result<()> {
        check_capacity("denoise frame obs_dim", obs_dim, MAX_OBS_DIM)?;
        check_capacity("denoise frame act_dim", act_dim, MAX_ACT_DIM)?;
        let n = rows(
            "denoise frame",
            values,
            obs_dim + act_dim + 1,
            DENOISE_TOKEN_CAPACITY,
            MAX_PROMPT_TOKENS,
        )?;
        self.obs_dim = obs_dim as u32;
        self.act_dim = act_dim as u32;
        self.num_tokens = n as u32;
        self.values[..values.len()].copy_from_slice(values);
        self.has_estimate = 0;
        Ok(())
    }
    /// Whether x̂⁰ fits beside the x^k that [`Self::write`] set.
    pub fn estimate_fits(&self) -> bool {
        2 * self.values().len() <= self.values.len()
    }
    /// Sets x̂⁰ beside the x^k that [`Self::write`] set: as many values, laid
    /// out alike; refused where both do not fit ([`Self::estimate_fits`]).
    pub fn write_estimate(&mut self, estimate: &[f32]) -> Result<()> {
        let n = self.values().len();
        if estimate.len() != n {
            return Err(ProtocolError::Shape {
                what: "denoise frame estimate",
                detail: format!("{} values, x^k has {n}", estimate.len()),
            });
        }
        check_capacity("denoise frame x^k and estimate", 2 * n, self.values.len())?;
        self.values[n..2 * n].copy_from_slice(estimate);
        self.has_estimate = 1;
        Ok(())
    }
    /// x̂⁰ at this step, where the frame has one.
    pub fn estimate(&self) -> Option<&[f32]> {
        let n = self.values().len();
        (self.has_estimate != 0 && 2 * n <= self.values.len()).then(|| &self.values[n..2 * n])
    }
    pub fn obs_dim(&self) -> usize {
        (self.obs_dim as usize).min(MAX_OBS_DIM)
    }
    pub fn act_dim(&self) -> usize {
        (self.act_dim as usize).min(MAX_ACT_DIM)
    }
    pub fn num_tokens(&self) -> usize {
        (self.num_tokens as usize).min(MAX_PROMPT_TOKENS)
    }
    pub fn values(&self) -> &[f32] {
        &self.values[..self.num_tokens() * (self.obs_dim() + self.act_dim() + 1)]
    }
}

/// Which hop a latency sample measures.
#[repr(u8)]
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Hop {
    /// Env process publishes observations → policy receives them.
    Observations = 0,
    /// Policy publishes actions → env process receives them.
    Actions = 1,
    /// Policy sends a prompt request → prompt service receives it.
    PromptRequest = 2,
    /// Prompt service sends a prompt → policy receives it.
    Prompt = 3,
    /// Env process publishes observations → receives the actions that answer them.
    StepRoundTrip = 4,
    /// Policy receives observations → publishes the actions (its compute time).
    PolicyCompute = 5,
    /// Env process starts stepping the batch → has the next observations.
    EnvStep = 6,
    /// Policy sends a prompt request → receives the prompt.
    PromptRoundTrip = 7,
}

impl Hop {
    pub const ALL: [Hop; 8] = [
        Self::Observations,
        Self::PolicyCompute,
        Self::Actions,
        Self::EnvStep,
        Self::StepRoundTrip,
        Self::PromptRequest,
        Self::Prompt,
        Self::PromptRoundTrip,
    ];

    /// A short name for reports.
    pub const fn name(self) -> &'static str {
        match self {
            Self::Observations => "env→policy transport",
            Self::Actions => "policy→env transport",
            Self::PromptRequest => "prompt request transport",
            Self::Prompt => "prompt transport",
            Self::StepRoundTrip => "step round trip",
            Self::PolicyCompute => "policy compute",
            Self::EnvStep => "env step",
            Self::PromptRoundTrip => "prompt request round trip",
        }
    }

    pub fn from_u8(value: u8) -> Result<Self> {
        Ok(match value {
            0 => Self::Observations,
            1 => Self::Actions,
            2 => Self::PromptRequest,
            3 => Self::Prompt,
            4 => Self::StepRoundTrip,
            5 => Self::PolicyCompute,
            6 => Self::EnvStep,
            7 => Self::PromptRoundTrip,
            v => {
                return Err(ProtocolError::UnknownValue {
                    what: "hop id",
                    value: v as u32,
                });
            }
        })
    }
}

/// One measured hop: where it was received, the message's send and receive times.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LatencySample {
    header: MessageHeader,
    /// The measured message's own sequence number.
    pub message_sequence: u64,
    pub send_ns: u64,
    pub receive_ns: u64,
    hop: u8,
    _pad: [u8; 7],
}
zero_copy_message!(LatencySample {
    header,
    message_sequence,
    send_ns,
    receive_ns,
    hop,
    _pad
});
impl_message!(LatencySample, Channel::Latency);

impl LatencySample {
    pub fn new(hop: Hop, message_sequence: u64, send_ns: u64, receive_ns: u64) -> Self {
        Self {
            message_sequence,
            send_ns,
            receive_ns,
            hop: hop as u8,
            ..Self::zeroed()
        }
    }
    pub fn hop(&self) -> Result<Hop> {
        Hop::from_u8(self.hop)
    }
    /// Receive minus send time, 0 where the clocks say otherwise.
    pub fn latency_ns(&self) -> u64 {
        self.receive_ns.saturating_sub(self.send_ns)
    }
}

/// The fingerprint of this build's protocol; part of every message's iceoryx2 type name.
pub const PROTOCOL_FINGERPRINT: u64 = {
    let parts = [
        MessageHeader::LAYOUT_HASH,
        ObservationBatch::LAYOUT_HASH,
        ActionBatch::LAYOUT_HASH,
        PromptRequest::LAYOUT_HASH,
        PromptToken::LAYOUT_HASH,
        Prompt::LAYOUT_HASH,
        RolloutFrame::LAYOUT_HASH,
        EpisodeResult::LAYOUT_HASH,
        DenoiseFrame::LAYOUT_HASH,
        LatencySample::LAYOUT_HASH,
    ];
    let mut h = fnv_u64(FNV_OFFSET, LAYOUT_REVISION);
    let mut i = 0;
    while i < parts.len() {
        h = fnv_u64(h, parts[i]);
        i += 1;
    }
    h
};
