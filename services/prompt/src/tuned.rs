//! The baselines' prompts: each task's prompt as a prompt-tuning baseline
//! (Soft Prompt, Prompt-Tuning DT) left it, from `prompt.json` in the
//! folder (one prompt for every task) or in its `task{III}` folders.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use pd_model::baselines::TunedPrompt;
use pd_protocol::{DenoiseFrame, GeneratorId, Prompt, PromptRequest, ProtocolError};

use crate::{PromptBackend, PromptError, task_dir};

pub struct TunedPrompts {
    dir: PathBuf,
    prompts: BTreeMap<(u32, u32), TunedPrompt>,
}

impl TunedPrompts {
    pub fn new(dir: &Path) -> TunedPrompts {
        TunedPrompts {
            dir: dir.to_path_buf(),
            prompts: BTreeMap::new(),
        }
    }
}

impl PromptBackend for TunedPrompts {
    fn name(&self) -> &'static str {
        "tuned"
    }

    fn generate(
        &mut self,
        request: &PromptRequest,
        _on_frame: &mut dyn FnMut(&DenoiseFrame) -> Result<(), ProtocolError>,
        prompt: &mut Prompt,
    ) -> Result<(), PromptError> {
        let suite = crate::request_suite(request)?;
        let key = (request.suite, request.task);
        if !self.prompts.contains_key(&key) {
            let dir = task_dir(
                &self.dir,
                request.task as usize,
                pd_model::baselines::PROMPT_FILE,
            );
            let tuned = TunedPrompt::load(&dir, suite, request.task as usize).map_err(|e| {
                PromptError::Tuned {
                    dir: dir.clone(),
                    task: request.task,
                    source: Box::new(e),
                }
            })?;
            self.prompts.insert(key, tuned);
        }
        let tuned = &self.prompts[&key];
        PromptError::check_length(request, tuned.timesteps.len(), "tuned prompt")?;
        let info = suite.info();
        prompt.reset(
            request.request_id,
            request.suite,
            request.task,
            GeneratorId::Tuned,
            info.obs_dim,
            info.act_dim,
        )?;
        for (k, &timestep) in tuned.timesteps.iter().enumerate() {
            prompt.push_token(
                tuned.returns_to_go[k],
                &tuned.states[k * info.obs_dim..(k + 1) * info.obs_dim],
                &tuned.actions[k * info.act_dim..(k + 1) * info.act_dim],
                timestep,
            )?;
        }
        Ok(())
    }
}
