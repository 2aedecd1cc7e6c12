//! Typed ends of a channel: [`Sender`] stamps, sends and wakes; [`Receiver`]
//! waits with a [`WaitStrategy`] and reads the sample in place.
//!
//! Waking: each channel has an event service next to its publish-subscribe
//! service. The sender notifies it after every send; a blocked receiver waits
//! on it. A notification is kept until the listener collects it, so "no sample
//! yet → wait on the listener" cannot miss a sample sent in between.
//!
//! Cost, measured on the 2-core VM (docs/design.md): a hop read by busy
//! polling costs ~0.5 µs; any blocking wake-up between processes costs
//! ~39 µs (iceoryx2's event service and a Unix socket alike). A loop that
//! blocks on every hop pays ~80 µs a step, one that spins ~1 µs but burns a
//! core, and this machine has two: hence [`WaitStrategy::SpinThenBlock`].

use std::cell::Cell;
use std::ops::Deref;
use std::time::{Duration, Instant};

use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use iceoryx2::sample::Sample;

use crate::error::{ProtocolError, Result};
use crate::messages::{Hop, LatencySample, Message, MessageHeader};
use crate::monotonic_ns;
use crate::names::RunId;
use crate::qos::{self, EventService, PubSubService};

/// What one wait of a service loop for its next message gave.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Receipt<R> {
    /// A message arrived; what the reader made of it.
    Read(R),
    /// Nothing within the timeout.
    Timeout,
    /// The process was asked to stop (SIGINT or SIGTERM).
    Interrupted,
}

/// How a receiver waits for the next sample.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum WaitStrategy {
    /// Poll without sleeping: ~0.5 µs a hop, one core busy while waiting.
    Spin,
    /// Sleep on the channel's wake-up event: no CPU while waiting, ~39 µs a wake-up.
    Block,
    /// Poll for `spin`, then sleep: a quick answer costs a poll, a slow one a wake-up.
    SpinThenBlock { spin: Duration },
    /// Poll, handing the core to any other runnable process between polls
    /// (`sched_yield`): for processes that share one core, where the peer
    /// can only answer while the waiter does not run.
    Yield,
}

impl WaitStrategy {
    /// The env↔policy default (docs/design.md): spin a little longer than a
    /// blocking wake-up costs, so an answer that comes within that time is
    /// caught spinning, then block.
    pub const HOT_PATH: Self = Self::SpinThenBlock {
        spin: Duration::from_micros(50),
    };
    /// Rare traffic (prompts, telemetry): never spin.
    pub const RARE: Self = Self::Block;
}

/// `spin`, `block`, `yield`, or `spin-then-block:<µs>` (the spin budget in microseconds).
impl std::str::FromStr for WaitStrategy {
    type Err = ProtocolError;

    fn from_str(text: &str) -> Result<Self> {
        let invalid = || ProtocolError::InvalidWaitStrategy {
            value: text.to_string(),
        };
        match text {
            "spin" => Ok(Self::Spin),
            "block" => Ok(Self::Block),
            "yield" => Ok(Self::Yield),
            _ => {
                let micros = text.strip_prefix("spin-then-block:").ok_or_else(invalid)?;
                let micros: u64 = micros.parse().map_err(|_| invalid())?;
                Ok(Self::SpinThenBlock {
                    spin: Duration::from_micros(micros),
                })
            }
        }
    }
}

impl std::fmt::Display for WaitStrategy {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::Spin => f.write_str("spin"),
            Self::Block => f.write_str("block"),
            Self::Yield => f.write_str("yield"),
            Self::SpinThenBlock { spin } => write!(f, "spin-then-block:{}", spin.as_micros()),
        }
    }
}

/// A process's iceoryx2 node of a run (what [`create_node`] makes), which
/// remembers a termination request: once SIGINT or SIGTERM has come, every
/// later [`RunNode::wait`] says so. iceoryx2's own `Node::wait` reports a
/// signal only once (it takes it off a process-wide flag), so a service that
/// leaves its main loop on the signal and then waits for the launcher to end
/// the run would wait for a second signal.
pub struct RunNode {
    node: Node<ipc::Service>,
    stopped: Cell<bool>,
}

impl RunNode {
    /// Sleeps `cycle_time`; [`ProtocolError::Interrupted`] once a SIGINT or
    /// SIGTERM has reached the process, then at once on every later call.
    pub fn wait(&self, cycle_time: Duration) -> Result<()> {
        if !self.stopped.get() && self.node.wait(cycle_time).is_err() {
            self.stopped.set(true);
        }
        if self.stopped.get() {
            Err(ProtocolError::Interrupted)
        } else {
            Ok(())
        }
    }
}

impl Deref for RunNode {
    type Target = Node<ipc::Service>;

    fn deref(&self) -> &Node<ipc::Service> {
        &self.node
    }
}

/// A node of the run: all its iceoryx2 files are named `<run file prefix>...`
/// ([`RunId::file_prefix`]), so runs are apart even below the service names
/// and a run's leftovers can be found by name.
///
/// It installs iceoryx2's SIGINT/SIGTERM handler before it returns, so a
/// process that is stopped from then on sees the request at its next wait.
/// iceoryx2 installs it lazily, at the first wait: until then a SIGTERM
/// kills outright, and a process that opens its channels (which tells the
/// launcher it is there) and then works a while before its first wait, such
/// as a viewer starting at SCHED_IDLE on busy cores, could be killed
/// before it had cleaned up (a viewer's `.partial` recording left behind).
pub fn create_node(run_id: &RunId, node_name: &str) -> Result<RunNode> {
    // iceoryx2's defaults, not a config file: every process of a run must
    // agree on the config, and a file present for one of them would split the run.
    let mut config = Config::default();
    config.global.prefix = run_id.file_prefix_name()?;
    let name = NodeName::new(node_name)
        .map_err(|e| ProtocolError::iceoryx(node_name, "making the node name", e))?;
    let node = NodeBuilder::new()
        .name(&name)
        .config(&config)
        .create::<ipc::Service>()
        .map_err(|e| ProtocolError::iceoryx(node_name, "creating the node", e))?;
    let node = RunNode {
        node,
        stopped: Cell::new(false),
    };
    // The wait that installs the handler; a request it sees is kept by the node.
    let _ = node.wait(Duration::ZERO);
    Ok(node)
}

/// The writing end of `T`'s channel.
///
/// Keep it alive until its last messages are read: in iceoryx2 0.10 a
/// subscriber that has not called `receive` since the publisher connected
/// loses that publisher's unread samples when it is dropped (iceoryx2 issue
/// #39, open; checked here: two sends, drop, both gone). An env process that
/// sends its last `EpisodeResult` and exits at once loses it.
///
/// Like every `ipc::Service` port it is not `Send`: make it on the thread that uses it.
pub struct Sender<T: Message> {
    name: String,
    service: PubSubService<T>,
    publisher: Publisher<ipc::Service, T, ()>,
    _wake: EventService,
    notifier: Notifier<ipc::Service>,
    next_sequence: u64,
}

impl<T: Message> Sender<T> {
    pub fn new(node: &Node<ipc::Service>, run_id: &RunId) -> Result<Self> {
        let name = T::CHANNEL.service_name(run_id);
        let service = qos::open_or_create::<T>(node, run_id)?;
        let publisher = qos::create_publisher(&service, &name)?;
        let wake = qos::open_or_create_wake_event(node, run_id, T::CHANNEL)?;
        let notifier = wake
            .notifier_builder()
            .create()
            .map_err(|e| ProtocolError::iceoryx(&name, "creating the wake-up notifier", e))?;
        Ok(Self {
            name,
            service,
            publisher,
            _wake: wake,
            notifier,
            next_sequence: 0,
        })
    }

    /// Loans a zeroed message in shared memory, lets `fill` write it in place,
    /// stamps the header, sends and wakes the receivers. If `fill` fails,
    /// nothing is sent and its error is returned.
    pub fn send_with(&mut self, fill: impl FnOnce(&mut T) -> Result<()>) -> Result<MessageHeader> {
        let mut sample = self
            .publisher
            .loan_uninit()
            .map_err(|e| ProtocolError::iceoryx(&self.name, "loaning a sample", e))?;
        // SAFETY: `Message` guarantees all-zero bytes are a valid `T`.
        let mut sample = unsafe {
            sample.payload_mut().as_mut_ptr().write_bytes(0, 1);
            sample.assume_init()
        };
        fill(sample.payload_mut())?;
        self.stamp_and_send(sample)
    }

    /// Copies `message` into shared memory, stamps the header, sends and wakes.
    pub fn send(&mut self, message: &T) -> Result<MessageHeader> {
        let sample = self
            .publisher
            .loan_uninit()
            .map_err(|e| ProtocolError::iceoryx(&self.name, "loaning a sample", e))?;
        self.stamp_and_send(sample.write_payload(*message))
    }

    /// [`Sender::send`] without the wake-up: for readers that poll and read
    /// in batches (latency samples), where a wake-up per message would only
    /// cost the sender a system call on the hot path.
    pub fn send_quietly(&mut self, message: &T) -> Result<MessageHeader> {
        let sample = self
            .publisher
            .loan_uninit()
            .map_err(|e| ProtocolError::iceoryx(&self.name, "loaning a sample", e))?;
        self.stamp_and_publish(sample.write_payload(*message))
    }

    fn stamp_and_send(
        &mut self,
        sample: iceoryx2::sample_mut::SampleMut<ipc::Service, T, ()>,
    ) -> Result<MessageHeader> {
        let header = self.stamp_and_publish(sample)?;
        self.notifier
            .notify()
            .map_err(|e| ProtocolError::iceoryx(&self.name, "waking the receivers", e))?;
        Ok(header)
    }

    fn stamp_and_publish(
        &mut self,
        mut sample: iceoryx2::sample_mut::SampleMut<ipc::Service, T, ()>,
    ) -> Result<MessageHeader> {
        let header = MessageHeader {
            sequence: self.next_sequence,
            send_time_ns: monotonic_ns(),
        };
        *sample.payload_mut().header_mut() = header;
        sample
            .send()
            .map_err(|e| ProtocolError::iceoryx(&self.name, "sending", e))?;
        self.next_sequence += 1;
        Ok(header)
    }

    /// Subscribers connected to the channel now (the launcher starts a
    /// lockstep loop once the reader is there; the hot path keeps no history).
    pub fn subscribers(&self) -> usize {
        self.service.dynamic_config().number_of_subscribers()
    }

    pub fn service_name(&self) -> &str {
        &self.name
    }
}

/// Whether a [`Receiver`] of `T`'s channel of the run is wholly set up (its
/// subscriber and its wake-up listener, which it makes last), seen from a
/// process with no port on the channel: the launcher waits with it for the
/// viewer. A service another process is still creating reads as not ready.
pub fn reader_ready<T: Message>(node: &Node<ipc::Service>, run_id: &RunId) -> bool {
    let subscribed = qos::open_or_create::<T>(node, run_id)
        .is_ok_and(|s| s.dynamic_config().number_of_subscribers() > 0);
    subscribed
        && qos::open_or_create_wake_event(node, run_id, T::CHANNEL)
            .is_ok_and(|e| e.dynamic_config().number_of_listeners() > 0)
}

/// Publishes [`LatencySample`]s when profiling is on, and does nothing
/// (not even open the channel) when it is off.
pub struct LatencyLog(Option<Sender<LatencySample>>);

impl LatencyLog {
    pub fn new(node: &Node<ipc::Service>, run_id: &RunId, enabled: bool) -> Result<Self> {
        Ok(Self(if enabled {
            Some(Sender::new(node, run_id)?)
        } else {
            None
        }))
    }

    /// Records that `hop` of message `sequence` began at `start_ns` and ended at `end_ns`.
    pub fn record(&mut self, hop: Hop, sequence: u64, start_ns: u64, end_ns: u64) -> Result<()> {
        match &mut self.0 {
            Some(sender) => sender
                .send_quietly(&LatencySample::new(hop, sequence, start_ns, end_ns))
                .map(|_| ()),
            None => Ok(()),
        }
    }
}

/// A received message, read in place in shared memory until dropped.
pub struct Received<T: Message> {
    sample: Sample<ipc::Service, T, ()>,
    /// When it was taken off the channel (CLOCK_MONOTONIC ns).
    pub receive_ns: u64,
}

impl<T: Message> Received<T> {
    /// Receive time minus send time.
    pub fn latency_ns(&self) -> u64 {
        self.receive_ns.saturating_sub(self.header().send_time_ns)
    }
}

impl<T: Message> Deref for Received<T> {
    type Target = T;
    fn deref(&self) -> &T {
        self.sample.payload()
    }
}

/// The reading end of `T`'s channel.
pub struct Receiver<T: Message> {
    name: String,
    _service: PubSubService<T>,
    subscriber: Subscriber<ipc::Service, T, ()>,
    _wake: EventService,
    listener: Listener<ipc::Service>,
    strategy: WaitStrategy,
}

impl<T: Message> Receiver<T> {
    pub fn new(node: &Node<ipc::Service>, run_id: &RunId, strategy: WaitStrategy) -> Result<Self> {
        let name = T::CHANNEL.service_name(run_id);
        let service = qos::open_or_create::<T>(node, run_id)?;
        let subscriber = qos::create_subscriber(&service, &name)?;
        let wake = qos::open_or_create_wake_event(node, run_id, T::CHANNEL)?;
        let listener = wake
            .listener_builder()
            .create()
            .map_err(|e| ProtocolError::iceoryx(&name, "creating the wake-up listener", e))?;
        Ok(Self {
            name,
            _service: service,
            subscriber,
            _wake: wake,
            listener,
            strategy,
        })
    }

    /// The next sample if one is there, without waiting.
    pub fn try_receive(&self) -> Result<Option<Received<T>>> {
        let sample = self
            .subscriber
            .receive()
            .map_err(|e| ProtocolError::iceoryx(&self.name, "receiving", e))?;
        Ok(sample.map(|sample| Received {
            sample,
            receive_ns: monotonic_ns(),
        }))
    }

    /// The next sample, waiting at most `timeout` with the receiver's strategy;
    /// `None` when none came in time.
    pub fn receive(&self, timeout: Duration) -> Result<Option<Received<T>>> {
        let start = Instant::now();
        let spin = match self.strategy {
            WaitStrategy::Spin | WaitStrategy::Yield => timeout,
            WaitStrategy::Block => Duration::ZERO,
            WaitStrategy::SpinThenBlock { spin } => spin.min(timeout),
        };
        loop {
            if let Some(received) = self.try_receive()? {
                return Ok(Some(received));
            }
            let elapsed = start.elapsed();
            if elapsed >= timeout {
                return Ok(None);
            }
            if elapsed < spin {
                if self.strategy == WaitStrategy::Yield {
                    std::thread::yield_now();
                } else {
                    std::hint::spin_loop();
                }
                continue;
            }
            // Collects every pending wake-up; a stale one (for a sample already
            // read while spinning) only costs one more empty `try_receive`.
            self.listener
                .timed_wait(|_| {}, timeout - elapsed)
                .map_err(|e| match e {
                    iceoryx2::port::listener::ListenerWaitError::InterruptSignal => {
                        ProtocolError::Interrupted
                    }
                    e => ProtocolError::iceoryx(&self.name, "waiting for a wake-up", e),
                })?;
        }
    }

    /// [`receive`](Receiver::receive) as a service loop reads it: the sample
    /// and its receive time given to `read` in place, a stop signal as
    /// [`Receipt::Interrupted`] rather than an error.
    pub fn receive_receipt<R>(
        &self,
        timeout: Duration,
        read: impl FnOnce(&T, u64) -> R,
    ) -> Result<Receipt<R>> {
        match self.receive(timeout) {
            Err(ProtocolError::Interrupted) => Ok(Receipt::Interrupted),
            Err(e) => Err(e),
            Ok(None) => Ok(Receipt::Timeout),
            Ok(Some(sample)) => Ok(Receipt::Read(read(&sample, sample.receive_ns))),
        }
    }

    pub fn strategy(&self) -> WaitStrategy {
        self.strategy
    }

    pub fn service_name(&self) -> &str {
        &self.name
    }
}
