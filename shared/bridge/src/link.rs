//! What every part of the bridge speaks in: which end a host is, the payload lengths of a run's
//! model, the bridge's options, and the Zenoh publishers, subscribers and decoding that the
//! bridge, the weights' thread and attaching from another host share.

use crate::wire::{decode, WireError};
use anyhow::{anyhow, Result};
use bytemuck::Pod;
use salt_shared::ipc::BridgeCounters;
use std::time::Duration;
use zenoh::qos::CongestionControl;
use zenoh::Wait;

/// Which end of the bridge this host is.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Side {
    /// The host of the learner and the planner.
    Main,
    /// A host of sim workers only.
    Remote,
}

/// Payload lengths of this run's model: messages of other lengths are dropped and counted.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Dims {
    pub chunk_floats: usize,
    pub num_params: usize,
    /// A skill request: the abstract state and the goal.
    pub request_floats: usize,
    pub skill_floats: usize,
    pub obs_dim: usize,
    pub act_dim: usize,
}

impl Dims {
    pub fn of(m: &salt_shared::salt::ModelConfig) -> Self {
        Dims {
            chunk_floats: m.chunk_floats(),
            num_params: salt_shared::salt::SaltModel::new(m).num_params(),
            request_floats: m.state_dim + m.goal_dim,
            skill_floats: m.skill_dim,
            obs_dim: m.obs_dim,
            act_dim: m.act_dim,
        }
    }
}

pub struct BridgeOptions {
    pub run: String,
    pub side: Side,
    pub dims: Dims,
    /// Where to listen or connect, and how peers authenticate.
    pub zenoh: zenoh::Config,
    /// The iceoryx2 domain of this host's processes (None: the default one).
    pub domain: Option<String>,
    /// How long a skill request may wait for the other side's answer.
    pub skill_timeout: Duration,
    /// SHA-256 of this host's `salt` executable: a remote host that runs another is refused.
    pub binary: [u8; 32],
    /// The main host sends at most one weights version per this interval.
    pub weights_every: Duration,
}

pub(crate) fn zerr(what: &str) -> impl FnOnce(zenoh::Error) -> anyhow::Error + '_ {
    move |e| anyhow!("{what}: {e}")
}

pub(crate) type FifoSubscriber = zenoh::pubsub::Subscriber<zenoh::handlers::FifoChannelHandler<zenoh::sample::Sample>>;

/// Whether the session has a link to another bridge.
pub fn has_peer(session: &zenoh::Session) -> bool {
    session.info().peers_zid().wait().next().is_some()
}

/// The run name a key expression `salt/<run>/<service>` names.
pub(crate) fn run_of(key: &str) -> Option<&str> {
    key.split('/').nth(1)
}

/// A message from Zenoh for this run, decoded; None (and counted) when it is not.
pub(crate) fn take<H: Pod>(
    sample: &zenoh::sample::Sample,
    run: &str,
    expected: Option<usize>,
    counters: &mut BridgeCounters,
) -> Option<(H, Vec<f32>)> {
    if run_of(sample.key_expr().as_str()) != Some(run) {
        counters.dropped_foreign_run += 1;
        return None;
    }
    match decode::<H>(&sample.payload().to_bytes(), expected) {
        Ok(m) => Some(m),
        Err(WireError::Malformed { .. } | WireError::WrongLength { .. }) => {
            counters.dropped_malformed += 1;
            None
        }
    }
}

pub(crate) fn publisher<'a>(session: &'a zenoh::Session, key: String) -> Result<zenoh::pubsub::Publisher<'a>> {
    publisher_at(session, key, zenoh::qos::Priority::default())
}

/// A publisher that waits for the link rather than drop (nothing is lost on the way), at `priority`.
pub(crate) fn publisher_at<'a>(session: &'a zenoh::Session, key: String, priority: zenoh::qos::Priority) -> Result<zenoh::pubsub::Publisher<'a>> {
    session
        .declare_publisher(key)
        .congestion_control(CongestionControl::Block)
        .priority(priority)
        .wait()
        .map_err(zerr("cannot declare a Zenoh publisher"))
}

pub(crate) fn subscriber(session: &zenoh::Session, key: String) -> Result<FifoSubscriber> {
    session.declare_subscriber(key).wait().map_err(zerr("cannot declare a Zenoh subscriber"))
}
