//! The run of a launch plan in one process: the env, policy and prompt
//! services' library code called in turn, no transport. With the same seeds
//! it gives the multi-process run's episode results bit for bit (the
//! integration tests and `check_in_process = true` compare them).

use pd_env::EnvBatch;
use pd_policy::PolicyCore;
use pd_prompt::{DatasetPrompts, PromptBackend};
use pd_protocol::{EpisodeResult, Message, ObservationBatch, Prompt};

use crate::{LaunchError, LaunchPlan};

/// Every episode of `plan`, in the order they ended.
pub fn run_in_process(plan: &LaunchPlan) -> Result<Vec<EpisodeResult>, LaunchError> {
    let mut env = EnvBatch::new(plan.env_config(Vec::new()))?;
    let backend = plan.policy_backend.build(plan.suite, plan.policy_seed, plan.policy_threads);
    let mut policy = PolicyCore::new(plan.suite, plan.tasks.clone(), backend)?;
    let mut prompts = DatasetPrompts::new(&plan.prompt_data, plan.prompt_quality, plan.prompt_seed);
    let mut observations = Box::new(ObservationBatch::zeroed());
    let mut prompt = Box::new(Prompt::zeroed());
    let mut results = Vec::new();
    let mut request_id = 0;
    while !env.is_finished() {
        env.write_observations(&mut observations)?;
        for task in policy.missing_prompts(&observations) {
            request_id += 1;
            prompts.generate(&policy.prompt_request(request_id, task), &mut |_| Ok(()), &mut prompt)?;
            policy.add_prompt(&prompt);
        }
        let act_dim = policy.act_dim();
        let actions = policy.act(&observations)?;
        env.step(actions, act_dim, &mut results)?;
    }
    Ok(results)
}

/// Whether two runs ended the same episodes with bit-identical returns and
/// lengths (in any order).
pub fn same_returns(a: &[EpisodeResult], b: &[EpisodeResult]) -> bool {
    let key = |r: &EpisodeResult| (r.env, r.episode, r.task, r.episode_return.to_bits(), r.length);
    let mut a: Vec<_> = a.iter().map(key).collect();
    let mut b: Vec<_> = b.iter().map(key).collect();
    a.sort_unstable();
    b.sort_unstable();
    a == b
}
