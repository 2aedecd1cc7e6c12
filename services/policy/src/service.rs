//! The policy service's loop and protocol, over any [`ObservationSource`]
//! and [`PolicyLinks`]: say hello until observations come, ask the prompt
//! service for the prompts of the tasks whose episodes start, and answer
//! every observation batch with one action batch. `pd-policy` runs it on
//! iceoryx2 ([`ShmObservations`], [`ShmLinks`]); the unit tests on queues.
//!
//! The protocol's rules, each tested below:
//! - a hello goes out every [`RETRY_INTERVAL`] while no observations come
//!   (the env process may not be listening yet, or may have restarted);
//! - each task's prompt is asked for once, when its first episode starts,
//!   and asked again every [`RETRY_INTERVAL`] until it comes (a prompt
//!   service that starts or restarts late misses an ask); answers to other
//!   requests are ignored;
//! - the observation batch is answered, read in place, only once every
//!   prompt it needs is there.

use std::collections::BTreeMap;
use std::time::{Duration, Instant};

use pd_protocol::qos::{POLL_INTERVAL, RETRY_INTERVAL};
use pd_protocol::{
    ActionBatch, Hop, LatencyLog, Message, MessageHeader, ObservationBatch, Prompt, PromptRequest,
    Receipt, Receiver, RunId, RunNode, Sender, WaitStrategy, create_node,
};

use crate::{PolicyCore, PolicyError};

/// Where the observation batches come from.
pub trait ObservationSource {
    /// Waits up to `timeout` for a batch and gives it, with its receive
    /// time (CLOCK_MONOTONIC ns), to `read` while it is still in place.
    fn receive<R>(
        &mut self,
        timeout: Duration,
        read: impl FnOnce(&ObservationBatch, u64) -> R,
    ) -> Result<Receipt<R>, PolicyError>;
}

/// The policy's other channels: actions out, prompts in, latency samples.
pub trait PolicyLinks {
    /// Whether the run goes on.
    fn running(&self) -> bool;
    fn send_hello(&mut self, instance: u64) -> Result<(), PolicyError>;
    fn send_actions(
        &mut self,
        step: u64,
        act_dim: usize,
        actions: &[f32],
    ) -> Result<MessageHeader, PolicyError>;
    fn send_prompt_request(
        &mut self,
        request: &PromptRequest,
    ) -> Result<MessageHeader, PolicyError>;
    /// Waits up to `timeout` for a prompt; the prompt and its receive time.
    fn receive_prompt(&mut self, timeout: Duration) -> Result<Receipt<(Prompt, u64)>, PolicyError>;
    fn record_latency(
        &mut self,
        hop: Hop,
        sequence: u64,
        start_ns: u64,
        end_ns: u64,
    ) -> Result<(), PolicyError>;
}

/// What answering one observation batch came to.
enum Answered {
    Sent,
    /// A stop request came while prompts were awaited.
    Stopped,
}

/// The policy service: its core and the protocol's state.
pub struct PolicyService {
    core: PolicyCore,
    /// Unique per process start: tells the env process a policy (re)started.
    instance: u64,
    next_request_id: u64,
    answered: u64,
}

impl PolicyService {
    /// `instance` names this process start in its hellos; request ids
    /// count up from `first_request_id` (a predecessor's must not collide).
    pub fn new(core: PolicyCore, instance: u64, first_request_id: u64) -> PolicyService {
        PolicyService {
            core,
            instance,
            next_request_id: first_request_id,
            answered: 0,
        }
    }

    pub fn core(&self) -> &PolicyCore {
        &self.core
    }

    /// Serves until the run is stopped; the number of batches answered.
    pub fn run(
        &mut self,
        observations: &mut impl ObservationSource,
        links: &mut impl PolicyLinks,
    ) -> Result<u64, PolicyError> {
        let mut last_heard: Option<Instant> = None;
        while links.running() {
            if last_heard.is_none_or(|t| t.elapsed() >= RETRY_INTERVAL) {
                links.send_hello(self.instance)?;
                last_heard = Some(Instant::now());
            }
            let receipt = observations
                .receive(POLL_INTERVAL.min(RETRY_INTERVAL), |batch, at| {
                    self.answer(batch, at, links)
                })?;
            match receipt {
                Receipt::Interrupted => break,
                Receipt::Timeout => continue,
                Receipt::Read(answered) => match answered? {
                    Answered::Sent => last_heard = Some(Instant::now()),
                    Answered::Stopped => break,
                },
            }
        }
        Ok(self.answered)
    }

    /// Answers `batch` (received at `received_ns`), fetching the prompts it needs first.
    fn answer(
        &mut self,
        batch: &ObservationBatch,
        received_ns: u64,
        links: &mut impl PolicyLinks,
    ) -> Result<Answered, PolicyError> {
        let header = *batch.header();
        links.record_latency(
            Hop::Observations,
            header.sequence,
            header.send_time_ns,
            received_ns,
        )?;
        let missing = self.core.missing_prompts(batch);
        if !missing.is_empty() && !self.fetch_prompts(&missing, links)? {
            return Ok(Answered::Stopped);
        }
        let act_dim = self.core.act_dim();
        let actions = self.core.act(batch)?;
        let sent = links.send_actions(batch.step(), act_dim, actions)?;
        links.record_latency(
            Hop::PolicyCompute,
            header.sequence,
            received_ns,
            sent.send_time_ns,
        )?;
        self.answered += 1;
        Ok(Answered::Sent)
    }

    /// Asks for the prompts of `tasks` until all have come, again every
    /// [`RETRY_INTERVAL`]; `false` when a stop request came first.
    fn fetch_prompts(
        &mut self,
        tasks: &[usize],
        links: &mut impl PolicyLinks,
    ) -> Result<bool, PolicyError> {
        let mut pending: BTreeMap<u64, (usize, MessageHeader)> = BTreeMap::new();
        for &task in tasks {
            self.next_request_id += 1;
            let id = self.next_request_id;
            let sent = links.send_prompt_request(&self.core.prompt_request(id, task)?)?;
            pending.insert(id, (task, sent));
        }
        let mut asked = Instant::now();
        while !pending.is_empty() {
            if !links.running() {
                return Ok(false);
            }
            if asked.elapsed() >= RETRY_INTERVAL {
                for (&id, (task, sent)) in pending.iter_mut() {
                    *sent = links.send_prompt_request(&self.core.prompt_request(id, *task)?)?;
                }
                asked = Instant::now();
            }
            let (prompt, received_ns) = match links.receive_prompt(RETRY_INTERVAL)? {
                Receipt::Interrupted => return Ok(false),
                Receipt::Timeout => continue,
                Receipt::Read(received) => received,
            };
            if let Some((_, sent)) = pending.remove(&prompt.request_id) {
                links.record_latency(
                    Hop::Prompt,
                    prompt.header().sequence,
                    prompt.header().send_time_ns,
                    received_ns,
                )?;
                links.record_latency(
                    Hop::PromptRoundTrip,
                    sent.sequence,
                    sent.send_time_ns,
                    received_ns,
                )?;
                self.core.add_prompt(&prompt);
            }
        }
        Ok(true)
    }
}

/// The observation channel on iceoryx2 shared memory.
pub struct ShmObservations(Receiver<ObservationBatch>);

impl ObservationSource for ShmObservations {
    fn receive<R>(
        &mut self,
        timeout: Duration,
        read: impl FnOnce(&ObservationBatch, u64) -> R,
    ) -> Result<Receipt<R>, PolicyError> {
        Ok(self.0.receive_receipt(timeout, read)?)
    }
}

/// The policy's other channels on iceoryx2 shared memory.
pub struct ShmLinks {
    node: RunNode,
    actions: Sender<ActionBatch>,
    requests: Sender<PromptRequest>,
    prompts: Receiver<Prompt>,
    latency: LatencyLog,
}

/// Opens the run's channels as its policy process.
pub fn open_shm_channels(
    run: &RunId,
    wait: WaitStrategy,
    latency: bool,
) -> Result<(ShmObservations, ShmLinks), PolicyError> {
    let node = create_node(run, "policy")?;
    let observations = ShmObservations(Receiver::new(&node, run, wait)?);
    let links = ShmLinks {
        actions: Sender::new(&node, run)?,
        requests: Sender::new(&node, run)?,
        prompts: Receiver::new(&node, run, WaitStrategy::RARE)?,
        latency: LatencyLog::new(&node, run, latency)?,
        node,
    };
    Ok((observations, links))
}

impl PolicyLinks for ShmLinks {
    fn running(&self) -> bool {
        self.node.wait(Duration::ZERO).is_ok()
    }

    fn send_hello(&mut self, instance: u64) -> Result<(), PolicyError> {
        self.actions.send_with(|a| {
            a.write_hello(instance);
            Ok(())
        })?;
        Ok(())
    }

    fn send_actions(
        &mut self,
        step: u64,
        act_dim: usize,
        actions: &[f32],
    ) -> Result<MessageHeader, PolicyError> {
        Ok(self
            .actions
            .send_with(|a| a.write(step, act_dim, actions))?)
    }

    fn send_prompt_request(
        &mut self,
        request: &PromptRequest,
    ) -> Result<MessageHeader, PolicyError> {
        Ok(self.requests.send(request)?)
    }

    fn receive_prompt(&mut self, timeout: Duration) -> Result<Receipt<(Prompt, u64)>, PolicyError> {
        Ok(self
            .prompts
            .receive_receipt(timeout, |prompt, at| (*prompt, at))?)
    }

    fn record_latency(
        &mut self,
        hop: Hop,
        sequence: u64,
        start_ns: u64,
        end_ns: u64,
    ) -> Result<(), PolicyError> {
        Ok(self.latency.record(hop, sequence, start_ns, end_ns)?)
    }
}

#[cfg(test)]
mod tests {
    use std::collections::VecDeque;

    use pd_env::{EnvBatch, EnvConfig};
    use pd_protocol::GeneratorId;
    use pd_sim::Suite;

    use super::*;
    use crate::{BackendKind, BackendSpec};

    /// The env's side: batches to hand out, after some empty waits.
    struct Source {
        empty_waits: usize,
        batches: VecDeque<Box<ObservationBatch>>,
    }

    impl ObservationSource for Source {
        fn receive<R>(
            &mut self,
            timeout: Duration,
            read: impl FnOnce(&ObservationBatch, u64) -> R,
        ) -> Result<Receipt<R>, PolicyError> {
            if self.empty_waits > 0 {
                self.empty_waits -= 1;
                std::thread::sleep(timeout);
                return Ok(Receipt::Timeout);
            }
            Ok(match self.batches.pop_front() {
                Some(batch) => Receipt::Read(read(&batch, 0)),
                None => Receipt::Interrupted,
            })
        }
    }

    /// The prompt service's side and the action channel, on queues. The
    /// prompt service answers a request from its `answer_from`-th ask on,
    /// each answer after one to a request nobody made.
    struct Links {
        hellos: usize,
        actions: Vec<(u64, Vec<f32>)>,
        asks: BTreeMap<u64, (u32, usize)>,
        answer_from: usize,
        outbox: VecDeque<Prompt>,
        prompt_waits: usize,
        stop_after_prompt_waits: Option<usize>,
    }

    impl Links {
        fn new(answer_from: usize) -> Links {
            Links {
                hellos: 0,
                actions: Vec::new(),
                asks: BTreeMap::new(),
                answer_from,
                outbox: VecDeque::new(),
                prompt_waits: 0,
                stop_after_prompt_waits: None,
            }
        }
    }

    fn prompt_answering(request_id: u64, suite: u32, task: u32) -> Prompt {
        let mut prompt = Prompt::zeroed();
        prompt
            .reset(request_id, suite, task, GeneratorId::Dataset, 20, 6)
            .unwrap();
        prompt
    }

    impl PolicyLinks for Links {
        fn running(&self) -> bool {
            self.stop_after_prompt_waits
                .is_none_or(|n| self.prompt_waits < n)
        }

        fn send_hello(&mut self, _instance: u64) -> Result<(), PolicyError> {
            self.hellos += 1;
            Ok(())
        }

        fn send_actions(
            &mut self,
            step: u64,
            _act_dim: usize,
            actions: &[f32],
        ) -> Result<MessageHeader, PolicyError> {
            self.actions.push((step, actions.to_vec()));
            Ok(MessageHeader::default())
        }

        fn send_prompt_request(
            &mut self,
            request: &PromptRequest,
        ) -> Result<MessageHeader, PolicyError> {
            let asks = self
                .asks
                .entry(request.request_id)
                .or_insert((request.task, 0));
            asks.1 += 1;
            if asks.1 == self.answer_from {
                let suite = request.suite;
                self.outbox
                    .push_back(prompt_answering(request.request_id + 1000, suite, 5));
                self.outbox
                    .push_back(prompt_answering(request.request_id, suite, request.task));
            }
            Ok(MessageHeader::default())
        }

        fn receive_prompt(
            &mut self,
            timeout: Duration,
        ) -> Result<Receipt<(Prompt, u64)>, PolicyError> {
            self.prompt_waits += 1;
            Ok(match self.outbox.pop_front() {
                Some(prompt) => Receipt::Read((prompt, 0)),
                None => {
                    std::thread::sleep(timeout);
                    Receipt::Timeout
                }
            })
        }

        fn record_latency(
            &mut self,
            _hop: Hop,
            _sequence: u64,
            _start_ns: u64,
            _end_ns: u64,
        ) -> Result<(), PolicyError> {
            Ok(())
        }
    }

    const TASKS: [usize; 3] = [7, 2, 7];

    fn core() -> PolicyCore {
        let backend = BackendSpec::new(BackendKind::Random, 3, 1)
            .build(Suite::CheetahVel)
            .unwrap();
        PolicyCore::new(Suite::CheetahVel, TASKS.to_vec(), backend).unwrap()
    }

    /// The first observations of the three environments.
    fn first_batch() -> Box<ObservationBatch> {
        let env = EnvBatch::new(EnvConfig {
            suite: Suite::CheetahVel,
            tasks: TASKS.to_vec(),
            episodes: 1,
            seed: 1,
            completed: Vec::new(),
            threads: 1,
        })
        .unwrap();
        let mut batch = Box::new(ObservationBatch::zeroed());
        env.write_observations(&mut batch).unwrap();
        batch
    }

    #[test]
    fn hellos_repeat_while_no_observations_come() {
        // Six empty waits of 100 ms: at least two retry intervals pass, and
        // there is never more than one hello per wait.
        let mut source = Source {
            empty_waits: 6,
            batches: VecDeque::new(),
        };
        let mut links = Links::new(1);
        let answered = PolicyService::new(core(), 1, 0)
            .run(&mut source, &mut links)
            .unwrap();
        assert_eq!(answered, 0);
        assert!((2..=6).contains(&links.hellos), "{} hellos", links.hellos);
    }

    #[test]
    fn each_task_prompt_is_asked_once_and_again_until_it_comes() {
        let mut source = Source {
            empty_waits: 0,
            batches: VecDeque::from([first_batch(), first_batch()]),
        };
        // The first ask of each is lost: the answers come to the second.
        let mut links = Links::new(2);
        let mut service = PolicyService::new(core(), 1, 40);
        let answered = service.run(&mut source, &mut links).unwrap();
        assert_eq!(answered, 2);
        // Tasks 2 and 7, one request each (ids 41 and 42), each asked twice;
        // the second batch, whose episodes also start, asks nothing.
        let asks: Vec<(u64, (u32, usize))> = links.asks.clone().into_iter().collect();
        assert_eq!(asks, vec![(41, (2, 2)), (42, (7, 2))]);
        // The actions are the core's for the batch, with the prompts it asked for.
        let mut reference = core();
        for (task, id) in [(2, 41), (7, 42)] {
            let request = reference.prompt_request(id, task).unwrap();
            assert!(reference.add_prompt(&prompt_answering(id, request.suite, task as u32)));
        }
        let expected = reference.act(&first_batch()).unwrap().to_vec();
        assert_eq!(links.actions.len(), 2);
        assert_eq!(links.actions[0], (0, expected));
    }

    #[test]
    fn a_stop_while_prompts_are_awaited_ends_the_service_unanswered() {
        let mut source = Source {
            empty_waits: 0,
            batches: VecDeque::from([first_batch()]),
        };
        let mut links = Links::new(usize::MAX);
        links.stop_after_prompt_waits = Some(3);
        let answered = PolicyService::new(core(), 1, 0)
            .run(&mut source, &mut links)
            .unwrap();
        assert_eq!(answered, 0);
        assert!(links.actions.is_empty());
    }
}
