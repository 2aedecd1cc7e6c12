//! The run of a launch plan in one process: the env, policy and prompt
//! services' library code called in turn, no transport. With the same seeds
//! it gives the multi-process run's episode results bit for bit (the
//! integration tests and `check_in_process = true` compare them).

use pd_env::{EnvBatch, EnvConfig};
use pd_policy::PolicyCore;
use pd_prompt::PromptBackend;
use pd_protocol::{EpisodeResult, Message, ObservationBatch, Prompt};

use crate::{LaunchError, LaunchPlan};

/// The policy and prompt services of a plan, called directly: prompts are
/// asked for (and cached) as the policy process asks for them.
pub struct LocalPolicy {
    core: PolicyCore,
    prompts: Box<dyn PromptBackend>,
    prompt: Box<Prompt>,
    request_id: u64,
}

impl LocalPolicy {
    pub fn new(plan: &LaunchPlan) -> Result<LocalPolicy, LaunchError> {
        let core = PolicyCore::new(
            plan.suite,
            plan.tasks.clone(),
            plan.policy.build(plan.suite)?,
        )?;
        Ok(LocalPolicy::from_parts(core, plan.prompt.build()))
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
    pub fn answer(&mut self, observations: &ObservationBatch) -> Result<&[f32], LaunchError> {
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

/// Every episode of `plan`, in the order they ended.
pub fn run_in_process(plan: &LaunchPlan) -> Result<Vec<EpisodeResult>, LaunchError> {
    run_local(plan.env_config(Vec::new()), &mut LocalPolicy::new(plan)?)
}

/// Every episode of the environments of `env`, answered by `policy`, in the order they ended.
pub fn run_local(
    env: EnvConfig,
    policy: &mut LocalPolicy,
) -> Result<Vec<EpisodeResult>, LaunchError> {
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
