//! The weights' crossing, on a thread of the bridge of its own. At the paper's sizes a version
//! is 28 MB: copying it out of the learner's sample, sending it (which waits for the link) and
//! copying it into the other host's service takes tens of milliseconds on loopback and a
//! quarter of a second on a 1 Gbit/s link, which must not hold up skill replies. Zenoh sends
//! them at its background priority, so their fragments give way to the other messages on the
//! same link.
//!
//! The main host sends the newest version at most once per `weights_every` and keeps it for a
//! query; the other host asks for it whenever its link to the main host comes up (a late joiner,
//! or after a partition), and publishes each newer version to its workers (history 1).

use crate::link::{has_peer, publisher_at, subscriber, take, zerr, BridgeOptions, FifoSubscriber, Side};
use crate::wire::encode;
use anyhow::Result;
use salt_shared::ipc::services::ipc_error;
use salt_shared::ipc::{BridgeCounters, RunServices, Svc, WeightsHeader};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Mutex;
use std::time::{Duration, Instant};
use zenoh::Wait;

/// How often the thread looks for a new version (a version comes at most every EM step).
const POLL: Duration = Duration::from_millis(5);

/// Carry the weights for this side until `stop` or `done`; the counts go into `counters`.
pub(crate) fn run(
    opts: &BridgeOptions,
    session: &zenoh::Session,
    stop: &AtomicBool,
    done: &AtomicBool,
    counters: &Mutex<BridgeCounters>,
) -> Result<()> {
    let svc = RunServices::open_in(&opts.run, &format!("bridge-weights-{}", std::process::id()), opts.domain.as_deref())?;
    let mut side = match opts.side {
        Side::Main => Weights::Main(MainWeights::new(opts, &svc, session)?),
        Side::Remote => Weights::Remote(RemoteWeights::new(opts, &svc, session)?),
    };
    let mut c = BridgeCounters::default();
    while !stop.load(Ordering::Relaxed) && !done.load(Ordering::Relaxed) {
        match &mut side {
            Weights::Main(w) => w.pump(opts, &mut c)?,
            Weights::Remote(w) => w.pump(opts, session, &mut c)?,
        }
        *counters.lock().unwrap_or_else(|e| e.into_inner()) = c;
        std::thread::sleep(POLL);
    }
    Ok(())
}

enum Weights<'a> {
    Main(MainWeights<'a>),
    Remote(RemoteWeights),
}

struct MainWeights<'a> {
    weights: iceoryx2::port::subscriber::Subscriber<Svc, [f32], WeightsHeader>,
    out: zenoh::pubsub::Publisher<'a>,
    /// The newest version as sent, for a remote bridge whose link comes up later.
    latest: Option<zenoh::bytes::ZBytes>,
    sent: Option<Instant>,
    queries: zenoh::query::Queryable<zenoh::handlers::FifoChannelHandler<zenoh::query::Query>>,
}

impl<'a> MainWeights<'a> {
    fn new(opts: &BridgeOptions, svc: &RunServices, session: &'a zenoh::Session) -> Result<Self> {
        let key = format!("salt/{}/weights", opts.run);
        Ok(MainWeights {
            weights: svc.weights()?.subscriber_builder().create().map_err(ipc_error("bridge weights subscriber"))?,
            out: publisher_at(session, key.clone(), zenoh::qos::Priority::Background)?,
            latest: None,
            sent: None,
            queries: session.declare_queryable(key).wait().map_err(zerr("cannot declare the weights queryable"))?,
        })
    }

    fn pump(&mut self, opts: &BridgeOptions, c: &mut BridgeCounters) -> Result<()> {
        // At most one version per `weights_every` (the service keeps only the newest).
        if self.sent.is_none_or(|t| t.elapsed() >= opts.weights_every) {
            if let Some(w) = self.weights.receive().map_err(ipc_error("receiving weights"))? {
                if w.payload().len() == opts.dims.num_params {
                    // One copy of the version: the put and the kept version share the bytes.
                    let bytes = zenoh::bytes::ZBytes::from(encode(w.user_header(), w.payload()));
                    drop(w);
                    self.out.put(bytes.clone()).wait().map_err(zerr("sending weights"))?;
                    self.latest = Some(bytes);
                    self.sent = Some(Instant::now());
                    c.weights += 1;
                } else {
                    c.dropped_malformed += 1;
                }
            }
        }
        while let Some(q) = self.queries.try_recv().map_err(zerr("receiving weight queries"))? {
            if let Some(w) = &self.latest {
                let _ = q.reply(q.key_expr().clone(), w.clone()).wait();
            }
        }
        Ok(())
    }
}

struct RemoteWeights {
    weights_in: FifoSubscriber,
    weights_pub: iceoryx2::port::publisher::Publisher<Svc, [f32], WeightsHeader>,
    /// The query for the main host's newest version, asked whenever the link comes up.
    asked: Option<zenoh::handlers::FifoChannelHandler<zenoh::query::Reply>>,
    version: u64,
    linked: bool,
}

impl RemoteWeights {
    fn new(opts: &BridgeOptions, svc: &RunServices, session: &zenoh::Session) -> Result<Self> {
        Ok(RemoteWeights {
            weights_in: subscriber(session, "salt/*/weights".into())?,
            weights_pub: svc
                .weights()?
                .publisher_builder()
                .initial_max_slice_len(opts.dims.num_params)
                .create()
                .map_err(ipc_error("bridge weights publisher"))?,
            asked: None,
            version: 0,
            linked: false,
        })
    }

    fn pump(&mut self, opts: &BridgeOptions, session: &zenoh::Session, c: &mut BridgeCounters) -> Result<()> {
        let (run, floats) = (opts.run.as_str(), opts.dims.num_params);
        let linked = has_peer(session);
        if linked && !self.linked {
            let asked = session.get(format!("salt/{run}/weights")).timeout(opts.skill_timeout).wait();
            self.asked = Some(asked.map_err(zerr("cannot ask for the current weights"))?);
        }
        self.linked = linked;
        let mut newest: Option<(WeightsHeader, Vec<f32>)> = None;
        if let Some(asked) = &self.asked {
            match asked.try_recv() {
                Ok(Some(reply)) => {
                    if let Ok(sample) = reply.result() {
                        newest = take::<WeightsHeader>(sample, run, Some(floats), c);
                    }
                }
                Ok(None) => {}
                Err(_) => self.asked = None, // the query is over
            }
        }
        while let Some(sample) = self.weights_in.try_recv().map_err(zerr("receiving weights"))? {
            if let Some(w) = take::<WeightsHeader>(&sample, run, Some(floats), c) {
                newest = Some(w);
            }
        }
        // Only versions newer than the one published here go to the workers.
        if let Some((h, w)) = newest.filter(|(h, _)| h.version > self.version || self.version == 0) {
            let mut s = self.weights_pub.loan_slice_uninit(w.len()).map_err(ipc_error("cannot loan a weights sample"))?;
            *s.user_header_mut() = h;
            s.write_from_slice(&w).send().map_err(ipc_error("cannot publish bridged weights"))?;
            self.version = h.version;
            c.weights += 1;
        }
        Ok(())
    }
}
