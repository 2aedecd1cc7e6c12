//! A run in one process: the env, policy and prompt services' library code
//! called in turn, no transport. With the same seeds it gives the
//! multi-process run's episode results bit for bit (the integration tests
//! and a launch file's `check_in_process = true` compare them).

use pd_env::{EnvBatch, EnvConfig};
use pd_policy::{BackendSpec, PolicyCore};
use pd_prompt::{PromptBackend, PromptSpec};
use pd_protocol::{EpisodeResult, Message, ObservationBatch, Prompt};
use pd_sim::Suite;

use crate::HarnessError;

/// The policy and prompt services of a run, called directly: prompts are
/// asked for (and cached) as the policy process asks for them.
pub struct LocalPolicy {
    core: PolicyCore,
    prompts: Box<dyn PromptBackend>,
    prompt: Box<Prompt>,
    request_id: u64,
}

impl LocalPolicy {
    /// The backend of `policy` acting in `suite`'s `tasks` (one per
    /// environment), with the prompts of `prompt`.
    pub fn new(
        suite: Suite,
        tasks: Vec<usize>,
        policy: &BackendSpec,
        prompt: &PromptSpec,
    ) -> Result<LocalPolicy, HarnessError> {
        let core = PolicyCore::new(suite, tasks, policy.build(suite)?)?;
        Ok(LocalPolicy::from_parts(core, prompt.build()))
    }

    /// A policy core answered by `prompts`.
    pub fn from_parts(core: PolicyCore, prompts: Box<dyn PromptBackend>) -> LocalPolicy {
        LocalPolicy {
            core,
            prompts,
            prompt: Box::new(Prompt::zeroed()),
            request_id: 0,
        }
    }

    pub fn act_dim(&self) -> usize {
        self.core.act_dim()
    }

    /// The actions that answer `observations` (`act_dim` per environment).
    pub fn answer(&mut self, observations: &ObservationBatch) -> Result<&[f32], HarnessError> {
        for task in self.core.missing_prompts(observations) {
            self.request_id += 1;
            self.prompts.generate(
                &self.core.prompt_request(self.request_id, task)?,
                &mut |_| Ok(()),
                &mut self.prompt,
            )?;
            self.core.add_prompt(&self.prompt);
        }
        Ok(self.core.act(observations)?)
    }
}

/// Every episode of the environments of `env`, answered by `policy`, in the order they ended.
pub fn run_local(
    env: EnvConfig,
    policy: &mut LocalPolicy,
) -> Result<Vec<EpisodeResult>, HarnessError> {
    let mut env = EnvBatch::new(env)?;
    let mut observations = Box::new(ObservationBatch::zeroed());
    let mut results = Vec::new();
    while !env.is_finished() {
        env.write_observations(&mut observations)?;
        let act_dim = policy.act_dim();
        env.step(policy.answer(&observations)?, act_dim, &mut results)?;
    }
    Ok(results)
}

/// Whether two runs ended the same episodes with bit-identical returns and
/// lengths (in any order).
pub fn same_returns(a: &[EpisodeResult], b: &[EpisodeResult]) -> bool {
    let key = |r: &EpisodeResult| {
        (
            r.env,
            r.episode,
            r.task,
            r.episode_return.to_bits(),
            r.length,
        )
    };
    let mut a: Vec<_> = a.iter().map(key).collect();
    let mut b: Vec<_> = b.iter().map(key).collect();
    a.sort_unstable();
    b.sort_unstable();
    a == b
}
