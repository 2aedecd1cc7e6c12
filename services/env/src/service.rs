//! The environment service's loop and protocol, over any [`EnvChannels`]:
//! wait for a policy's hello, publish observations, step with the actions
//! that answer them, publish episode results, rollout frames and latency
//! samples. `pd-env` runs it on iceoryx2 ([`ShmChannels`]); the unit tests
//! run it on plain queues.
//!
//! The protocol's rules, each tested below:
//! - a hello from a policy instance not seen before gets the current
//!   observations; one in the middle of a run (a restarted policy) first
//!   reruns the interrupted episodes from their seeds;
//! - actions for another step than the current one are dropped (late
//!   answers in realtime mode, or answers to the observations a restart
//!   made stale);
//! - in realtime mode a step whose deadline passes without actions is taken
//!   with the last actions received (and counted as missed).

use std::time::{Duration, Instant};

use pd_protocol::qos::POLL_INTERVAL;
use pd_protocol::{
    ActionBatch, EpisodeResult, Hop, LatencyLog, Message, MessageHeader, ObservationBatch, Receipt,
    Receiver, RolloutFrame, RunId, RunNode, Sender, WaitStrategy, create_node, monotonic_ns,
};

use crate::{EnvBatch, EnvError, Pacing};

/// The channels of the environment service.
pub trait EnvChannels {
    /// Whether the run goes on (false once the launcher ends it).
    fn running(&self) -> bool;
    /// Waits up to `timeout` for an action batch and gives it, with its
    /// receive time (CLOCK_MONOTONIC ns), to `read` while it is still in
    /// place (in shared memory for iceoryx2).
    fn receive_actions<R>(
        &mut self,
        timeout: Duration,
        read: impl FnOnce(&ActionBatch, u64) -> R,
    ) -> Result<Receipt<R>, EnvError>;
    /// Publishes `env`'s current observations; the header they were sent with.
    fn send_observations(&mut self, env: &EnvBatch) -> Result<MessageHeader, EnvError>;
    fn send_result(&mut self, result: &EpisodeResult) -> Result<(), EnvError>;
    fn send_rollout(&mut self, frame: &RolloutFrame) -> Result<(), EnvError>;
    fn record_latency(
        &mut self,
        hop: Hop,
        sequence: u64,
        start_ns: u64,
        end_ns: u64,
    ) -> Result<(), EnvError>;
    /// Keeps the publishers alive until the launcher ends the run (iceoryx2
    /// drops the unread samples of a publisher that goes away).
    fn linger(&mut self);
}

/// What the loop made of one action batch.
enum Handled {
    /// A hello that wants the current observations.
    Hello,
    /// A repeated hello, or actions for another step.
    Dropped,
    /// The batch stepped the environments.
    Stepped {
        sequence: u64,
        send_time_ns: u64,
        receive_ns: u64,
        step_started_ns: u64,
        step_finished_ns: u64,
    },
}

/// How a run of the service ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct EnvSummary {
    pub steps: u64,
    /// Realtime steps taken with held actions because none came in time.
    pub missed_deadlines: u64,
    /// Whether every environment played all its episodes (false: interrupted).
    pub finished: bool,
}

/// The environment service: its batch and the protocol's state.
pub struct EnvService {
    env: EnvBatch,
    pacing: Pacing,
    /// The policy instance whose hello was answered last.
    policy: Option<u64>,
    /// The last actions received, for a realtime step that gets none.
    held: Vec<f32>,
    missed: u64,
    deadline: Option<Instant>,
    finished: Vec<EpisodeResult>,
}

impl EnvService {
    pub fn new(env: EnvBatch, pacing: Pacing) -> EnvService {
        EnvService {
            held: vec![0.0; env.len() * env.act_dim()],
            env,
            pacing,
            policy: None,
            missed: 0,
            deadline: None,
            finished: Vec::new(),
        }
    }

    /// Serves until every episode is played or the run is stopped, then
    /// lingers until the launcher ends it.
    pub fn run(&mut self, channels: &mut impl EnvChannels) -> Result<EnvSummary, EnvError> {
        let mut sent = MessageHeader::default();
        while !self.env.is_finished() && channels.running() {
            let timeout = self.deadline.map_or(POLL_INTERVAL, |d| {
                d.saturating_duration_since(Instant::now())
                    .min(POLL_INTERVAL)
            });
            let receipt = channels
                .receive_actions(timeout, |batch, receive_ns| self.handle(batch, receive_ns))?;
            match receipt {
                Receipt::Interrupted => break,
                Receipt::Read(handled) => match handled? {
                    Handled::Hello => {
                        sent = channels.send_observations(&self.env)?;
                        self.deadline = self.pacing.period().map(|p| Instant::now() + p);
                        continue;
                    }
                    Handled::Dropped => continue,
                    Handled::Stepped {
                        sequence,
                        send_time_ns,
                        receive_ns,
                        step_started_ns,
                        step_finished_ns,
                    } => {
                        channels.record_latency(
                            Hop::Actions,
                            sequence,
                            send_time_ns,
                            receive_ns,
                        )?;
                        channels.record_latency(
                            Hop::StepRoundTrip,
                            sent.sequence,
                            sent.send_time_ns,
                            receive_ns,
                        )?;
                        channels.record_latency(
                            Hop::EnvStep,
                            sent.sequence,
                            step_started_ns,
                            step_finished_ns,
                        )?;
                    }
                },
                Receipt::Timeout => match self.deadline {
                    Some(d) if Instant::now() >= d => {
                        self.missed += 1;
                        let step_started_ns = monotonic_ns();
                        let act_dim = self.env.act_dim();
                        self.env.step(&self.held, act_dim, &mut self.finished)?;
                        channels.record_latency(
                            Hop::EnvStep,
                            sent.sequence,
                            step_started_ns,
                            monotonic_ns(),
                        )?;
                    }
                    _ => continue,
                },
            }
            for frame in self.env.rollout_frames() {
                channels.send_rollout(frame)?;
            }
            for result in self.finished.drain(..) {
                channels.send_result(&result)?;
            }
            if self.env.is_finished() {
                break;
            }
            if let Some(d) = self.deadline {
                std::thread::sleep(d.saturating_duration_since(Instant::now()));
                self.deadline = Some(d + self.pacing.period().unwrap_or_default());
            }
            sent = channels.send_observations(&self.env)?;
        }
        let summary = EnvSummary {
            steps: self.env.step_index(),
            missed_deadlines: self.missed,
            finished: self.env.is_finished(),
        };
        if let Pacing::Realtime { hz } = self.pacing {
            pd_protocol::log_line(&format!(
                "pd-env: realtime at {hz} steps/s: {} steps, {} deadlines missed (the last actions were held)",
                summary.steps, summary.missed_deadlines
            ));
        }
        channels.linger();
        Ok(summary)
    }

    /// One action batch, read in place: a hello, a stale answer, or a step.
    fn handle(&mut self, batch: &ActionBatch, receive_ns: u64) -> Result<Handled, EnvError> {
        match batch.hello_instance() {
            Some(instance) if self.policy != Some(instance) => {
                if self.policy.is_some() {
                    let rerun = self.env.restart_episodes();
                    pd_protocol::log_line(&format!(
                        "pd-env: a new policy process answered at step {}: rerunning the interrupted episodes {rerun:?} (env, episode)",
                        self.env.step_index()
                    ));
                }
                self.policy = Some(instance);
                Ok(Handled::Hello)
            }
            Some(_) => Ok(Handled::Dropped),
            None if batch.step() != self.env.step_index() || self.policy.is_none() => {
                Ok(Handled::Dropped)
            }
            None => {
                let step_started_ns = monotonic_ns();
                self.env
                    .step(batch.actions(), batch.act_dim(), &mut self.finished)?;
                let step_finished_ns = monotonic_ns();
                self.held.copy_from_slice(batch.actions());
                Ok(Handled::Stepped {
                    sequence: batch.header().sequence,
                    send_time_ns: batch.header().send_time_ns,
                    receive_ns,
                    step_started_ns,
                    step_finished_ns,
                })
            }
        }
    }
}

/// The service's channels on iceoryx2 shared memory.
pub struct ShmChannels {
    node: RunNode,
    observations: Sender<ObservationBatch>,
    actions: Receiver<ActionBatch>,
    episodes: Sender<EpisodeResult>,
    rollout: Option<Sender<RolloutFrame>>,
    latency: LatencyLog,
}

impl ShmChannels {
    /// Opens the run's channels as its env process; `rollout` and
    /// `latency` publish those topics too.
    pub fn open(
        run: &RunId,
        wait: WaitStrategy,
        rollout: bool,
        latency: bool,
    ) -> Result<ShmChannels, EnvError> {
        let node = create_node(run, "env")?;
        Ok(ShmChannels {
            observations: Sender::new(&node, run)?,
            actions: Receiver::new(&node, run, wait)?,
            episodes: Sender::new(&node, run)?,
            rollout: if rollout {
                Some(Sender::new(&node, run)?)
            } else {
                None
            },
            latency: LatencyLog::new(&node, run, latency)?,
            node,
        })
    }
}

impl EnvChannels for ShmChannels {
    fn running(&self) -> bool {
        self.node.wait(Duration::ZERO).is_ok()
    }

    fn receive_actions<R>(
        &mut self,
        timeout: Duration,
        read: impl FnOnce(&ActionBatch, u64) -> R,
    ) -> Result<Receipt<R>, EnvError> {
        Ok(self.actions.receive_receipt(timeout, read)?)
    }

    fn send_observations(&mut self, env: &EnvBatch) -> Result<MessageHeader, EnvError> {
        Ok(self.observations.send_with(|o| env.write_observations(o))?)
    }

    fn send_result(&mut self, result: &EpisodeResult) -> Result<(), EnvError> {
        self.episodes.send(result)?;
        Ok(())
    }

    fn send_rollout(&mut self, frame: &RolloutFrame) -> Result<(), EnvError> {
        if let Some(rollout) = &mut self.rollout {
            rollout.send(frame)?;
        }
        Ok(())
    }

    fn record_latency(
        &mut self,
        hop: Hop,
        sequence: u64,
        start_ns: u64,
        end_ns: u64,
    ) -> Result<(), EnvError> {
        Ok(self.latency.record(hop, sequence, start_ns, end_ns)?)
    }

    fn linger(&mut self) {
        while self.node.wait(POLL_INTERVAL).is_ok() {}
    }
}

#[cfg(test)]
mod tests {
    use std::collections::VecDeque;

    use pd_sim::Suite;

    use super::*;
    use crate::EnvConfig;

    /// What the scripted policy does with the observations of a step.
    type Answer = Box<dyn FnMut(&ObservationBatch, &mut VecDeque<ActionBatch>)>;

    /// Channels on plain queues, with a scripted policy on the other end.
    struct Loopback {
        inbox: VecDeque<ActionBatch>,
        answer: Answer,
        results: Vec<EpisodeResult>,
        hops: Vec<Hop>,
        observation_steps: Vec<u64>,
        /// Interrupt the run at the receive with this index.
        interrupt_at: Option<usize>,
        receives: usize,
        timeouts: usize,
        lingered: bool,
    }

    impl Loopback {
        fn new(answer: Answer) -> Loopback {
            Loopback {
                inbox: VecDeque::from([hello(1)]),
                answer,
                results: Vec::new(),
                hops: Vec::new(),
                observation_steps: Vec::new(),
                interrupt_at: None,
                receives: 0,
                timeouts: 0,
                lingered: false,
            }
        }

        fn returns(&self) -> Vec<(u32, u32, f32)> {
            let mut returns: Vec<_> = self
                .results
                .iter()
                .map(|r| (r.env, r.episode, r.episode_return))
                .collect();
            returns.sort_by_key(|&(env, episode, _)| (env, episode));
            returns
        }
    }

    impl EnvChannels for Loopback {
        fn running(&self) -> bool {
            true
        }

        fn receive_actions<R>(
            &mut self,
            timeout: Duration,
            read: impl FnOnce(&ActionBatch, u64) -> R,
        ) -> Result<Receipt<R>, EnvError> {
            self.receives += 1;
            if self.interrupt_at == Some(self.receives) {
                return Ok(Receipt::Interrupted);
            }
            Ok(match self.inbox.pop_front() {
                Some(batch) => Receipt::Read(read(&batch, monotonic_ns())),
                None => {
                    // Waits as a channel would, so the count of timeouts does not
                    // depend on how fast the host spins.
                    std::thread::sleep(timeout.min(Duration::from_millis(1)));
                    self.timeouts += 1;
                    // A test whose policy stopped answering fails instead of hanging.
                    assert!(
                        self.timeouts < 10_000,
                        "the env waits for actions that never come"
                    );
                    Receipt::Timeout
                }
            })
        }

        fn send_observations(&mut self, env: &EnvBatch) -> Result<MessageHeader, EnvError> {
            let mut batch = Box::new(ObservationBatch::zeroed());
            env.write_observations(&mut batch)?;
            self.observation_steps.push(batch.step());
            (self.answer)(&batch, &mut self.inbox);
            Ok(MessageHeader::default())
        }

        fn send_result(&mut self, result: &EpisodeResult) -> Result<(), EnvError> {
            self.results.push(*result);
            Ok(())
        }

        fn send_rollout(&mut self, _frame: &RolloutFrame) -> Result<(), EnvError> {
            Ok(())
        }

        fn record_latency(
            &mut self,
            hop: Hop,
            _sequence: u64,
            _start_ns: u64,
            _end_ns: u64,
        ) -> Result<(), EnvError> {
            self.hops.push(hop);
            Ok(())
        }

        fn linger(&mut self) {
            self.lingered = true;
        }
    }

    fn hello(instance: u64) -> ActionBatch {
        let mut batch = ActionBatch::zeroed();
        batch.write_hello(instance);
        batch
    }

    /// A deterministic policy that depends on the observations, so a rerun
    /// from the wrong state would show in the returns.
    fn actions_for(observations: &ObservationBatch) -> ActionBatch {
        let obs_dim = observations.obs_dim();
        let actions: Vec<f32> = (0..observations.num_envs())
            .flat_map(|env| {
                let o = &observations.observations()[env * obs_dim..(env + 1) * obs_dim];
                (0..6).map(move |j| (o[j % obs_dim] * 3.0 + j as f32).sin() * 0.8)
            })
            .collect();
        let mut batch = ActionBatch::zeroed();
        batch.write(observations.step(), 6, &actions).unwrap();
        batch
    }

    fn batch(episodes: u32) -> EnvBatch {
        EnvBatch::new(EnvConfig {
            suite: Suite::CheetahVel,
            tasks: vec![2, 7],
            episodes,
            seed: 4,
            completed: Vec::new(),
            threads: 1,
        })
        .unwrap()
    }

    fn answering() -> Answer {
        Box::new(|o, inbox| inbox.push_back(actions_for(o)))
    }

    #[test]
    fn every_answer_steps_once_and_repeated_hellos_and_stale_answers_are_dropped() {
        let mut plain = Loopback::new(answering());
        let summary = EnvService::new(batch(2), Pacing::Lockstep)
            .run(&mut plain)
            .unwrap();
        assert_eq!(summary.steps, 400);
        assert!(summary.finished && plain.lingered);
        assert_eq!(plain.results.len(), 4);
        // Every step's three hops.
        assert_eq!(plain.hops.len(), 3 * 400);

        // Before each answer: the same hello again, and an answer to the step before.
        let mut noisy = Loopback::new(Box::new(|o, inbox| {
            inbox.push_back(hello(1));
            let mut stale = actions_for(o);
            stale
                .write(o.step().wrapping_sub(1), 6, &[0.9; 12])
                .unwrap();
            inbox.push_back(stale);
            inbox.push_back(actions_for(o));
        }));
        EnvService::new(batch(2), Pacing::Lockstep)
            .run(&mut noisy)
            .unwrap();
        assert_eq!(noisy.returns(), plain.returns());
        assert_eq!(noisy.observation_steps, plain.observation_steps);
    }

    #[test]
    fn actions_before_any_hello_are_dropped() {
        let mut early = Loopback::new(answering());
        let mut first = ActionBatch::zeroed();
        first.write(0, 6, &[0.5; 12]).unwrap();
        early.inbox.push_front(first);
        EnvService::new(batch(1), Pacing::Lockstep)
            .run(&mut early)
            .unwrap();
        let mut plain = Loopback::new(answering());
        EnvService::new(batch(1), Pacing::Lockstep)
            .run(&mut plain)
            .unwrap();
        assert_eq!(early.returns(), plain.returns());
    }

    #[test]
    fn a_new_policy_mid_run_reruns_the_interrupted_episodes_to_the_same_returns() {
        let mut unbroken = Loopback::new(answering());
        EnvService::new(batch(2), Pacing::Lockstep)
            .run(&mut unbroken)
            .unwrap();

        // At step 250 (in both envs' second episode) the policy "restarts":
        // its answer never comes, a new instance says hello instead.
        let mut restarts = 0;
        let mut restarted = Loopback::new(Box::new(move |o, inbox| {
            if o.step() == 250 && restarts == 0 {
                restarts += 1;
                inbox.push_back(hello(2));
            } else {
                inbox.push_back(actions_for(o));
            }
        }));
        let summary = EnvService::new(batch(2), Pacing::Lockstep)
            .run(&mut restarted)
            .unwrap();
        assert_eq!(restarted.returns(), unbroken.returns());
        assert_eq!(restarted.results.len(), 4);
        // The second episodes ran 50 steps more: from their start again.
        assert_eq!(summary.steps, 450);
    }

    #[test]
    fn a_realtime_step_without_actions_holds_the_last_ones() {
        // Answers for the first 3 steps only; the rest of the episode runs on
        // the third answer's actions, one missed deadline per step.
        let mut answers = 0;
        let mut sparse = Loopback::new(Box::new(move |o, inbox| {
            if answers < 3 {
                answers += 1;
                inbox.push_back(actions_for(o));
            }
        }));
        let summary = EnvService::new(batch(1), Pacing::Realtime { hz: 4000.0 })
            .run(&mut sparse)
            .unwrap();
        assert!(summary.finished);
        assert_eq!(summary.steps, 200);
        assert_eq!(summary.missed_deadlines, 197);
        assert_eq!(sparse.results.len(), 2);
    }

    #[test]
    fn an_interrupted_run_stops_unfinished_and_still_lingers() {
        let mut stopped = Loopback::new(answering());
        stopped.interrupt_at = Some(11);
        let summary = EnvService::new(batch(1), Pacing::Lockstep)
            .run(&mut stopped)
            .unwrap();
        assert_eq!(summary.steps, 9);
        assert!(!summary.finished && stopped.lingered);
        assert!(stopped.results.is_empty());
    }
}
