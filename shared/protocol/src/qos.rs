//! Every quality-of-service number of the runtime, in one place, each with the
//! reason for its value, and the functions that open or create a channel's
//! services with them.
//!
//! iceoryx2 defaults to tiny queues (subscriber buffer 2, 2 publishers), so
//! everything is set explicitly. When a service exists, opening it checks that
//! it offers at least these numbers (and the same overflow behaviour), so a
//! process built with other numbers gets [`ProtocolError::IncompatibleQos`].
//!
//! Every channel runs with safe overflow on: a full subscriber buffer drops its
//! oldest sample instead of making the publisher wait. On the hot path the
//! buffers are sized so that lockstep (at most one batch in flight per
//! direction) never fills them; if a reader stalls anyway, the loss shows as a
//! gap in [`crate::MessageHeader::sequence`] and the writer never blocks on a
//! dead or stuck peer. On telemetry it is the rule of docs/design.md: a slow
//! viewer loses old frames and never holds up the hot path.

use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use iceoryx2::service::builder::event::{EventOpenError, EventOpenOrCreateError};
use iceoryx2::service::builder::publish_subscribe::{
    PublishSubscribeOpenError, PublishSubscribeOpenOrCreateError,
};
use iceoryx2::service::port_factory::{event, publish_subscribe};

use crate::cleanup;
use crate::error::{ProtocolError, Result};
use crate::messages::{MAX_ENVS, Message};
use crate::names::{Channel, RunId, iceoryx_service_name};
use crate::version::type_name_of;

/// The settings of one publish-subscribe channel.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PubSubQos {
    pub subscriber_max_buffer_size: usize,
    pub history_size: usize,
    pub max_publishers: usize,
    pub max_subscribers: usize,
    pub max_nodes: usize,
    pub enable_safe_overflow: bool,
    pub subscriber_max_borrowed_samples: usize,
    pub publisher_max_loaned_samples: usize,
}

/// Processes of one run: env, policy, prompt, viewer, the launcher (which
/// opens services to watch them) and a profiler or recorder, plus two slots
/// for a restarted process while the dead one's node is being reclaimed.
pub const MAX_NODES: usize = 8;

/// Publishers per channel: one process writes each channel (but the latency
/// channel, [`LATENCY_PUBLISHERS`]); the second slot is for its restarted
/// successor while the dead publisher is being reclaimed.
pub const MAX_PUBLISHERS: usize = 2;

/// Subscribers per channel: the consumer, a recorder, a profiler, a second viewer.
pub const MAX_SUBSCRIBERS: usize = 4;

/// Senders loan one sample, fill it, send it (see [`crate::Sender::send_with`]).
pub const PUBLISHER_MAX_LOANED_SAMPLES: usize = 1;

/// Hot path buffer: lockstep keeps one batch in flight per direction; four
/// leaves room for a reader that is a step late without any loss.
pub const HOT_BUFFER: usize = 4;

/// Hot path history: none. A lockstep sender sends only after it has an
/// answer, so history (which iceoryx2 hands a late subscriber on the sender's
/// next send) would arrive too late to help; the launcher instead starts the
/// loop once [`crate::Sender::subscribers`] shows the reader connected.
pub const HOT_HISTORY: usize = 0;

/// A hot-path reader holds the batch it is working on and may look at the next.
pub const HOT_BORROWED: usize = 2;

/// Prompt requests and prompts: the policy may ask for every env of a batch
/// at once (one request per env at a reset), so a burst is at most [`MAX_ENVS`].
pub const PROMPT_BUFFER: usize = MAX_ENVS;

/// Prompt channels: the policy subscribes before it asks, so no history.
pub const PROMPT_HISTORY: usize = 0;

/// Rollout frames: one per env per step; forty-eight full batches of slack
/// (a 32-environment cheetah batch steps in ~1.6 ms here: ~150 ms) for a
/// viewer that gets a core only when the run leaves one idle, and every
/// frame of the viewer's launch files (reach: 5 × 500) for one that gets
/// none until the run ends.
pub const ROLLOUT_BUFFER: usize = 48 * MAX_ENVS;

/// Episode results: rare (one per env per episode) but each one counts, so a
/// viewer that attaches late sees the last batch of them.
pub const EPISODES_BUFFER: usize = 2 * MAX_ENVS;
pub const EPISODES_HISTORY: usize = MAX_ENVS;

/// Denoise frames: one per reverse step k, a chain of N + 1 in a few
/// milliseconds, and the prompt service answers a batch's requests back to
/// back: eight whole chains of up to 128 steps for a viewer that is late.
pub const DENOISE_BUFFER: usize = 8 * 128;

/// Latency samples: a few hops per step at a thousand steps a second; a
/// second's worth for a profiler that reads in batches.
pub const LATENCY_BUFFER: usize = 4096;

/// Latency samples are the one channel every service writes (env, policy,
/// prompt), each with a slot for its restarted successor.
pub const LATENCY_PUBLISHERS: usize = 6;

/// Telemetry readers process a frame at a time.
pub const TELEMETRY_BORROWED: usize = 2;

/// Wake-up events carry no payload (the sample itself is on the pub-sub
/// service), so one event id suffices.
pub const WAKE_EVENT_ID_MAX: usize = 1;

/// How long a service waits for a message before it looks for a termination
/// request (SIGINT/SIGTERM) again: the bound on how late it notices one.
pub const POLL_INTERVAL: std::time::Duration = std::time::Duration::from_millis(100);

/// How often a policy with no observations repeats its hello (see
/// [`crate::ActionBatch::write_hello`]) and a policy with no prompt repeats
/// its request: a peer that starts (or restarts) later is served within this.
pub const RETRY_INTERVAL: std::time::Duration = std::time::Duration::from_millis(200);

const fn channel(buffer: usize, history: usize, borrowed: usize) -> PubSubQos {
    PubSubQos {
        subscriber_max_buffer_size: buffer,
        history_size: history,
        max_publishers: MAX_PUBLISHERS,
        max_subscribers: MAX_SUBSCRIBERS,
        max_nodes: MAX_NODES,
        enable_safe_overflow: true,
        subscriber_max_borrowed_samples: borrowed,
        publisher_max_loaned_samples: PUBLISHER_MAX_LOANED_SAMPLES,
    }
}

impl Channel {
    pub const fn qos(self) -> PubSubQos {
        match self {
            Self::Observations | Self::Actions => channel(HOT_BUFFER, HOT_HISTORY, HOT_BORROWED),
            Self::PromptRequests | Self::Prompts => {
                channel(PROMPT_BUFFER, PROMPT_HISTORY, HOT_BORROWED)
            }
            Self::Rollout => channel(ROLLOUT_BUFFER, 0, TELEMETRY_BORROWED),
            Self::Episodes => channel(EPISODES_BUFFER, EPISODES_HISTORY, TELEMETRY_BORROWED),
            Self::Denoise => channel(DENOISE_BUFFER, 0, TELEMETRY_BORROWED),
            Self::Latency => PubSubQos {
                max_publishers: LATENCY_PUBLISHERS,
                ..channel(LATENCY_BUFFER, 0, TELEMETRY_BORROWED)
            },
        }
    }
}

pub type PubSubService<T> = publish_subscribe::PortFactory<ipc::Service, T, ()>;
pub type EventService = event::PortFactory<ipc::Service>;

/// Opens `T`'s channel of the run, creating it with its QoS if it does not exist.
pub fn open_or_create<T: Message>(
    node: &Node<ipc::Service>,
    run_id: &RunId,
) -> Result<PubSubService<T>> {
    let name = T::CHANNEL.service_name(run_id);
    let qos = T::CHANNEL.qos();
    let service_name = iceoryx_service_name(&name)?;
    let open = || {
        node.service_builder(&service_name)
            .publish_subscribe::<T>()
            .subscriber_max_buffer_size(qos.subscriber_max_buffer_size)
            .history_size(qos.history_size)
            .max_publishers(qos.max_publishers)
            .max_subscribers(qos.max_subscribers)
            .max_nodes(qos.max_nodes)
            .enable_safe_overflow(qos.enable_safe_overflow)
            .subscriber_max_borrowed_samples(qos.subscriber_max_borrowed_samples)
            .open_or_create()
    };
    let hangs = PublishSubscribeOpenOrCreateError::PublishSubscribeOpenError(
        PublishSubscribeOpenError::HangsInCreation,
    );
    retry_after_unfinished_creation(node, run_id, open, hangs)?
        .map_err(|e| open_error::<T>(&name, e))
}

/// Runs `open`; if it fails with `hangs` (a service whose config a killed
/// creator left unfinished, see
/// [`cleanup::remove_unfinished_service_configs`]), removes the run's
/// unfinished configs older than iceoryx2's creation timeout (the open has
/// just waited that long) and runs it once more.
fn retry_after_unfinished_creation<R, E: PartialEq>(
    node: &Node<ipc::Service>,
    run_id: &RunId,
    open: impl Fn() -> std::result::Result<R, E>,
    hangs: E,
) -> Result<std::result::Result<R, E>> {
    match open() {
        Err(e) if e == hangs => {
            let timeout = node.config().global.creation_timeout;
            let removed = cleanup::remove_unfinished_service_configs(run_id, timeout)?;
            if removed.is_empty() {
                return Ok(Err(e));
            }
            crate::log_line(&format!(
                "{}: removed {} channel config(s) of run {run_id} a killed process left unfinished ({}); opening again",
                node.name(),
                removed.len(),
                removed[0].display()
            ));
            Ok(open())
        }
        opened => Ok(opened),
    }
}

/// Opens the wake-up event service of `channel`, creating it if needed.
pub fn open_or_create_wake_event(
    node: &Node<ipc::Service>,
    run_id: &RunId,
    channel: Channel,
) -> Result<EventService> {
    let name = channel.wake_event_name(run_id);
    let qos = channel.qos();
    let service_name = iceoryx_service_name(&name)?;
    let open = || {
        node.service_builder(&service_name)
            .event()
            .max_notifiers(qos.max_publishers)
            .max_listeners(qos.max_subscribers)
            .max_nodes(qos.max_nodes)
            .event_id_max_value(WAKE_EVENT_ID_MAX)
            // Nobody acts on port life-cycle events here; a dead publisher is the
            // launcher's to notice, and such events would only be spurious wake-ups.
            .disable_notifier_created_event()
            .disable_notifier_dropped_event()
            .disable_notifier_dead_event()
            .disable_deadline()
            .open_or_create()
    };
    let hangs = EventOpenOrCreateError::EventOpenError(EventOpenError::HangsInCreation);
    retry_after_unfinished_creation(node, run_id, open, hangs)?.map_err(|e| {
        ProtocolError::iceoryx(&name, "opening or creating the wake-up event service", e)
    })
}

pub(crate) fn create_publisher<T: Message>(
    service: &PubSubService<T>,
    name: &str,
) -> Result<Publisher<ipc::Service, T, ()>> {
    service
        .publisher_builder()
        .max_loaned_samples(T::CHANNEL.qos().publisher_max_loaned_samples)
        .create()
        .map_err(|e| ProtocolError::iceoryx(name, "creating a publisher", e))
}

pub(crate) fn create_subscriber<T: Message>(
    service: &PubSubService<T>,
    name: &str,
) -> Result<Subscriber<ipc::Service, T, ()>> {
    service
        .subscriber_builder()
        .buffer_size(T::CHANNEL.qos().subscriber_max_buffer_size)
        .create()
        .map_err(|e| ProtocolError::iceoryx(name, "creating a subscriber", e))
}

fn open_error<T: Message>(service: &str, e: PublishSubscribeOpenOrCreateError) -> ProtocolError {
    use PublishSubscribeOpenError as O;
    let incompatible = || ProtocolError::IncompatibleBuild {
        service: service.to_string(),
        this_build: format!("{} of {} bytes", type_name_of::<T>(), size_of::<T>()),
    };
    let qos = |detail: &str| ProtocolError::IncompatibleQos {
        service: service.to_string(),
        detail: detail.to_string(),
    };
    match e {
        PublishSubscribeOpenOrCreateError::PublishSubscribeOpenError(o) => match o {
            O::IncompatibleTypes | O::VersionMismatch => incompatible(),
            O::DoesNotSupportRequestedMinBufferSize => qos("subscriber buffer size"),
            O::DoesNotSupportRequestedMinHistorySize => qos("history size"),
            O::DoesNotSupportRequestedMinSubscriberBorrowedSamples => {
                qos("borrowed samples per subscriber")
            }
            O::DoesNotSupportRequestedAmountOfPublishers => qos("number of publishers"),
            O::DoesNotSupportRequestedAmountOfSubscribers => qos("number of subscribers"),
            O::DoesNotSupportRequestedAmountOfNodes => qos("number of nodes"),
            O::IncompatibleOverflowBehavior => qos("safe overflow"),
            O::Interrupt => ProtocolError::Interrupted,
            o => ProtocolError::iceoryx(service, "opening the service", o),
        },
        e => ProtocolError::iceoryx(service, "opening or creating the service", e),
    }
}
