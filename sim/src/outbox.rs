//! A sim worker's outbox: every chunk it made, kept until the learner acknowledges it.
//!
//! Flow control: at most `credit` chunks are in flight (published and not yet acknowledged), so
//! that the learner's subscriber buffer, shared by every worker of the run, cannot overflow
//! however many environments a worker steps. The rest wait their turn in order. A chunk in
//! flight for longer than `resend_after` is presumed lost (the learner restarted and never saw
//! it) and is published again; at most `credit` chunks are resent per `resend_after`, so the
//! resend rate stays bounded while the learner is down.

use anyhow::Result;
use salt_shared::ipc::ChunkHeader;
use std::collections::{BTreeMap, VecDeque};
use std::time::{Duration, Instant};

struct Held {
    header: ChunkHeader,
    data: Vec<f32>,
}

/// What one `pump` did.
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq)]
pub struct Pumped {
    /// Chunks published for the first time.
    pub sent: usize,
    /// Chunks published again because no acknowledgement came in time.
    pub resent: usize,
}

impl Pumped {
    pub fn published(&self) -> bool {
        self.sent + self.resent > 0
    }
}

pub struct Outbox {
    credit: usize,
    /// Not yet published, oldest first.
    waiting: VecDeque<Held>,
    /// Published, not yet acknowledged: by sequence number, with the time of the last publish.
    in_flight: BTreeMap<u64, (Held, Instant)>,
}

impl Outbox {
    /// `credit`: chunks in flight at most (at least 1).
    pub fn new(credit: usize) -> Self {
        Outbox { credit: credit.max(1), waiting: VecDeque::new(), in_flight: BTreeMap::new() }
    }

    /// Queue a chunk; it is published by a later `pump` when there is credit.
    pub fn push(&mut self, header: ChunkHeader, data: Vec<f32>) {
        self.waiting.push_back(Held { header, data });
    }

    /// The learner has stored chunk `seq`: forget it. Returns whether it was in flight (an
    /// acknowledgement of a resent chunk can come twice).
    pub fn acknowledge(&mut self, seq: u64) -> bool {
        self.in_flight.remove(&seq).is_some()
    }

    /// Chunks not yet acknowledged, waiting or in flight.
    pub fn len(&self) -> usize {
        self.waiting.len() + self.in_flight.len()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    pub fn in_flight(&self) -> usize {
        self.in_flight.len()
    }

    /// The lowest sequence number not yet acknowledged, waiting or in flight (chunks are pushed
    /// in sequence order); `None` when everything is acknowledged.
    pub fn oldest_unacked(&self) -> Option<u64> {
        let in_flight = self.in_flight.keys().next().copied();
        let waiting = self.waiting.front().map(|h| h.header.seq);
        in_flight.into_iter().chain(waiting).min()
    }

    /// Resend what is overdue, then publish waiting chunks while there is credit. `publish`
    /// sends one chunk; an error from it stops the pump and is returned (the chunk stays held).
    pub fn pump(&mut self, now: Instant, resend_after: Duration, mut publish: impl FnMut(&ChunkHeader, &[f32]) -> Result<()>) -> Result<Pumped> {
        let mut done = Pumped::default();
        for (held, sent) in self.in_flight.values_mut() {
            if now.duration_since(*sent) > resend_after {
                publish(&held.header, &held.data)?;
                *sent = now;
                done.resent += 1;
            }
        }
        while self.in_flight.len() < self.credit {
            let Some(held) = self.waiting.pop_front() else { break };
            if let Err(e) = publish(&held.header, &held.data) {
                self.waiting.push_front(held);
                return Err(e);
            }
            self.in_flight.insert(held.header.seq, (held, now));
            done.sent += 1;
        }
        Ok(done)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::BTreeSet;

    fn chunk(worker: u32, seq: u64) -> (ChunkHeader, Vec<f32>) {
        (ChunkHeader { worker, seq, ..Default::default() }, vec![seq as f32; 3])
    }

    /// Workers that each queue a burst far larger than the learner's buffer, a learner whose
    /// bounded buffer drops the oldest sample on overflow (as the chunk service does), and
    /// acknowledgements of what it stored: every chunk is stored and nothing is resent, because
    /// the credits of all workers together fit the buffer.
    #[test]
    fn bursts_larger_than_the_buffer_are_delivered_without_loss_or_resends() {
        let (workers, burst, buffer) = (16u32, 2400u64, 256usize);
        let mut outboxes: Vec<Outbox> = (0..workers).map(|_| Outbox::new(buffer / workers as usize)).collect();
        for (w, o) in outboxes.iter_mut().enumerate() {
            for s in 0..burst {
                let (h, d) = chunk(w as u32, s);
                o.push(h, d);
            }
        }
        let (mut channel, mut stored, mut overflowed) = (VecDeque::<ChunkHeader>::new(), BTreeSet::new(), 0usize);
        let t0 = Instant::now();
        let mut resent = 0;
        for round in 0..100_000u64 {
            let now = t0 + Duration::from_millis(round);
            for o in outboxes.iter_mut() {
                let p = o
                    .pump(now, Duration::from_secs(5), |h, _| {
                        if channel.len() == buffer {
                            channel.pop_front();
                            overflowed += 1;
                        }
                        channel.push_back(*h);
                        Ok(())
                    })
                    .unwrap();
                resent += p.resent;
            }
            // The learner takes a few chunks per round (it is busy with EM steps in between).
            for _ in 0..40 {
                let Some(h) = channel.pop_front() else { break };
                stored.insert((h.worker, h.seq));
                outboxes[h.worker as usize].acknowledge(h.seq);
            }
            if outboxes.iter().all(Outbox::is_empty) {
                break;
            }
        }
        assert_eq!(overflowed, 0);
        assert_eq!(resent, 0);
        assert_eq!(stored.len() as u64, workers as u64 * burst);
        assert!(outboxes.iter().all(|o| o.is_empty() && o.oldest_unacked().is_none()));
    }

    /// While nobody acknowledges (the learner is down), only the chunks in flight are resent,
    /// once per `resend_after`; when acknowledgements resume, the rest follows in order.
    #[test]
    fn a_silent_learner_gets_bounded_resends_and_then_everything() {
        let mut o = Outbox::new(4);
        for s in 0..10 {
            let (h, d) = chunk(0, s);
            o.push(h, d);
        }
        let t0 = Instant::now();
        let mut published = Vec::new();
        let after = Duration::from_secs(1);
        let mut total = Pumped::default();
        for ms in (0..10_000).step_by(100) {
            let p = o
                .pump(t0 + Duration::from_millis(ms), after, |h, _| {
                    published.push(h.seq);
                    Ok(())
                })
                .unwrap();
            total.sent += p.sent;
            total.resent += p.resent;
        }
        assert_eq!(total.sent, 4, "only the credit is ever in flight");
        // 10 s of silence with a 1 s resend period: each of the 4 resent about 9 times.
        assert!((4 * 8..=4 * 10).contains(&total.resent), "{total:?}");
        assert_eq!(o.len(), 10);
        assert_eq!(o.oldest_unacked(), Some(0));
        // Acknowledgements out of order (resends cross): the oldest is the lowest one left.
        for (s, oldest) in [(1, 0), (3, 0), (0, 2), (2, 4)] {
            assert!(o.acknowledge(s));
            assert!(!o.acknowledge(s), "a second acknowledgement is ignored");
            assert_eq!(o.oldest_unacked(), Some(oldest), "after the acknowledgement of {s}");
        }
        published.clear();
        let p = o
            .pump(t0 + Duration::from_secs(11), after, |h, _| {
                published.push(h.seq);
                Ok(())
            })
            .unwrap();
        assert_eq!((p.sent, p.resent), (4, 0));
        assert_eq!(published, vec![4, 5, 6, 7], "waiting chunks go out in order");
    }

    #[test]
    fn a_failed_publish_keeps_the_chunk() {
        let mut o = Outbox::new(2);
        let (h, d) = chunk(0, 7);
        o.push(h, d);
        assert!(o.pump(Instant::now(), Duration::from_secs(1), |_, _| anyhow::bail!("no sample to loan")).is_err());
        assert_eq!((o.len(), o.in_flight()), (1, 0));
        let mut seen = vec![];
        o.pump(Instant::now(), Duration::from_secs(1), |h, d| {
            seen.push((h.seq, d.len()));
            Ok(())
        })
        .unwrap();
        assert_eq!(seen, vec![(7, 3)]);
    }
}
