//! Peers refused for want of the credentials, logged and counted. Zenoh refuses them during the
//! link handshake and says so only through `tracing` (at debug level, in
//! `zenoh_transport::unicast::establishment`): this layer picks those events out, writes one line
//! to the bridge's log (its stderr) and counts them for `BridgeCounters::refused_peers`.

use std::sync::atomic::{AtomicU64, Ordering};
use tracing_subscriber::layer::{Context, SubscriberExt};
use tracing_subscriber::Layer;

static REFUSED: AtomicU64 = AtomicU64::new(0);

/// Peers refused since this process started.
pub fn refused_peers() -> u64 {
    REFUSED.load(Ordering::Relaxed)
}

/// Where Zenoh's user/password handshake reports its failures.
const HANDSHAKE_TARGET: &str = "zenoh_transport::unicast::establishment";

/// Whether one of Zenoh's handshake messages is an authentication refusal (a wrong user or
/// password, or a peer that presented none).
pub fn is_refusal(message: &str) -> bool {
    message.contains("UsrPwd extension") && ["Invalid user", "Invalid password", "Expected extension"].iter().any(|m| message.contains(m))
}

struct Refusals;

#[derive(Default)]
struct Message(String);

impl tracing::field::Visit for Message {
    fn record_debug(&mut self, field: &tracing::field::Field, value: &dyn std::fmt::Debug) {
        if field.name() == "message" {
            self.0 = format!("{value:?}");
        }
    }
}

impl<S: tracing::Subscriber> Layer<S> for Refusals {
    fn on_event(&self, event: &tracing::Event<'_>, _ctx: Context<'_, S>) {
        let mut m = Message::default();
        event.record(&mut m);
        if is_refusal(&m.0) {
            let n = REFUSED.fetch_add(1, Ordering::Relaxed) + 1;
            eprintln!("bridge: refused a peer without this run's credentials ({n} so far): {}", m.0);
        }
    }
}

/// Install the layer for this process (once; later calls and a subscriber already set are no-ops).
pub fn log_refusals() {
    let filter = tracing_subscriber::filter::Targets::new().with_target(HANDSHAKE_TARGET, tracing::Level::DEBUG);
    let _ = tracing::subscriber::set_global_default(tracing_subscriber::registry().with(Refusals.with_filter(filter)));
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn zenohs_refusals_are_told_from_other_handshake_failures() {
        assert!(is_refusal("UsrPwd extension - Recv OpenSyn. Invalid password."));
        assert!(is_refusal("UsrPwd extension - Recv OpenSyn. Invalid user."));
        assert!(is_refusal("UsrPwd extension - Recv InitSyn. Expected extension."));
        assert!(!is_refusal("Received a close message (reason MAX_LINKS) instead of an OpenSyn"));
        assert!(!is_refusal("UsrPwd extension - Send OpenSyn. Encoding error."));
    }
}
