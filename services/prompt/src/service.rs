//! The prompt service's loop over any [`PromptChannels`]: every request is
//! answered by the backend, its denoise frames published as they come, the
//! prompt after them. `pd-prompt` runs it on iceoryx2 ([`ShmChannels`]); the
//! unit tests on queues.

use std::time::Duration;

use pd_protocol::qos::POLL_INTERVAL;
use pd_protocol::{
    DenoiseFrame, Hop, LatencyLog, Message, Prompt, PromptRequest, ProtocolError, Receipt,
    Receiver, RunId, RunNode, Sender, WaitStrategy, create_node,
};

use crate::{PromptBackend, PromptError};

/// The channels of the prompt service.
pub trait PromptChannels {
    /// Whether the run goes on.
    fn running(&self) -> bool;
    /// Waits up to `timeout` for a request; the request and its receive time.
    fn receive_request(
        &mut self,
        timeout: Duration,
    ) -> Result<Receipt<(PromptRequest, u64)>, PromptError>;
    fn send_frame(&mut self, frame: &DenoiseFrame) -> Result<(), ProtocolError>;
    fn send_prompt(&mut self, prompt: &Prompt) -> Result<(), PromptError>;
    fn record_latency(
        &mut self,
        hop: Hop,
        sequence: u64,
        start_ns: u64,
        end_ns: u64,
    ) -> Result<(), PromptError>;
}

/// Answers requests with `backend` until the run is stopped; the number answered.
pub fn serve_prompts(
    backend: &mut dyn PromptBackend,
    channels: &mut impl PromptChannels,
) -> Result<u64, PromptError> {
    let mut prompt = Prompt::zeroed();
    let mut answered = 0;
    while channels.running() {
        let (request, received_ns) = match channels.receive_request(POLL_INTERVAL)? {
            Receipt::Interrupted => break,
            Receipt::Timeout => continue,
            Receipt::Read(received) => received,
        };
        channels.record_latency(
            Hop::PromptRequest,
            request.header().sequence,
            request.header().send_time_ns,
            received_ns,
        )?;
        backend.generate(
            &request,
            &mut |frame| channels.send_frame(frame),
            &mut prompt,
        )?;
        channels.send_prompt(&prompt)?;
        answered += 1;
    }
    Ok(answered)
}

/// The prompt service's channels on iceoryx2 shared memory.
pub struct ShmChannels {
    node: RunNode,
    requests: Receiver<PromptRequest>,
    prompts: Sender<Prompt>,
    denoise: Sender<DenoiseFrame>,
    latency: LatencyLog,
}

impl ShmChannels {
    /// Opens the run's channels as its prompt process.
    pub fn open(run: &RunId, latency: bool) -> Result<ShmChannels, PromptError> {
        let node = create_node(run, "prompt")?;
        Ok(ShmChannels {
            requests: Receiver::new(&node, run, WaitStrategy::RARE)?,
            prompts: Sender::new(&node, run)?,
            denoise: Sender::new(&node, run)?,
            latency: LatencyLog::new(&node, run, latency)?,
            node,
        })
    }
}

impl PromptChannels for ShmChannels {
    fn running(&self) -> bool {
        self.node.wait(Duration::ZERO).is_ok()
    }

    fn receive_request(
        &mut self,
        timeout: Duration,
    ) -> Result<Receipt<(PromptRequest, u64)>, PromptError> {
        Ok(self
            .requests
            .receive_receipt(timeout, |request, at| (*request, at))?)
    }

    fn send_frame(&mut self, frame: &DenoiseFrame) -> Result<(), ProtocolError> {
        self.denoise.send(frame).map(|_| ())
    }

    fn send_prompt(&mut self, prompt: &Prompt) -> Result<(), PromptError> {
        self.prompts.send(prompt)?;
        Ok(())
    }

    fn record_latency(
        &mut self,
        hop: Hop,
        sequence: u64,
        start_ns: u64,
        end_ns: u64,
    ) -> Result<(), PromptError> {
        Ok(self.latency.record(hop, sequence, start_ns, end_ns)?)
    }
}

#[cfg(test)]
mod tests {
    use std::collections::VecDeque;
    use std::path::Path;

    use pd_data::Quality;
    use pd_protocol::GeneratorId;

    use super::*;
    use crate::DatasetPrompts;

    /// Requests to hand out (`None`: an empty wait), then a stop.
    struct Queues {
        requests: VecDeque<Option<PromptRequest>>,
        prompts: Vec<Prompt>,
        hops: Vec<Hop>,
    }

    impl PromptChannels for Queues {
        fn running(&self) -> bool {
            true
        }

        fn receive_request(
            &mut self,
            _timeout: Duration,
        ) -> Result<Receipt<(PromptRequest, u64)>, PromptError> {
            Ok(match self.requests.pop_front() {
                Some(Some(request)) => Receipt::Read((request, 0)),
                Some(None) => Receipt::Timeout,
                None => Receipt::Interrupted,
            })
        }

        fn send_frame(&mut self, _frame: &DenoiseFrame) -> Result<(), ProtocolError> {
            Ok(())
        }

        fn send_prompt(&mut self, prompt: &Prompt) -> Result<(), PromptError> {
            self.prompts.push(*prompt);
            Ok(())
        }

        fn record_latency(
            &mut self,
            hop: Hop,
            _sequence: u64,
            _start_ns: u64,
            _end_ns: u64,
        ) -> Result<(), PromptError> {
            self.hops.push(hop);
            Ok(())
        }
    }

    fn fewshot() -> DatasetPrompts {
        let data = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../data/fewshot");
        DatasetPrompts::new(&data, Quality::Expert, 0)
    }

    fn request(id: u64, task: u32) -> PromptRequest {
        // Suite 1 is cheetah-vel; tasks 2 and 7 are in its committed few-shot data.
        PromptRequest::new(id, 1, task, 0.0, 5, GeneratorId::Dataset).unwrap()
    }

    #[test]
    fn every_request_gets_the_backends_prompt_in_order_until_a_stop() {
        let mut queues = Queues {
            requests: VecDeque::from([Some(request(11, 2)), None, Some(request(12, 7))]),
            prompts: Vec::new(),
            hops: Vec::new(),
        };
        let answered = serve_prompts(&mut fewshot(), &mut queues).unwrap();
        assert_eq!(answered, 2);
        assert_eq!(queues.hops, vec![Hop::PromptRequest; 2]);
        let mut direct = fewshot();
        for (sent, (id, task)) in queues.prompts.iter().zip([(11, 2), (12, 7)]) {
            let mut expected = Prompt::zeroed();
            direct
                .generate(&request(id, task), &mut |_| Ok(()), &mut expected)
                .unwrap();
            assert_eq!((sent.request_id, sent.task), (id, task));
            assert_eq!(sent, &expected);
        }
    }

    #[test]
    fn a_request_the_backend_cannot_answer_is_its_error() {
        let mut queues = Queues {
            requests: VecDeque::from([Some(request(1, 39))]),
            prompts: Vec::new(),
            hops: Vec::new(),
        };
        let err = serve_prompts(&mut fewshot(), &mut queues).unwrap_err();
        assert!(err.to_string().contains("39"), "{err}");
        assert!(queues.prompts.is_empty());
    }
}
