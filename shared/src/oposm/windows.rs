//! OPOSM's training windows: every run of `horizon` consecutive steps (stride 1) inside an
//! episode, with the authors' filter (no x-y step longer than 0.5, which drops windows that
//! straddle a reset), the last episodes held out, and batches of raw observations.

use crate::Dataset;
use anyhow::{bail, Result};
use rand::seq::SliceRandom;
use rand::SeedableRng;

/// Windows of `T` raw states and `T` actions, batch-major: `obs [B][T][obs]`, `act [B][T][act]`.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct OposmBatch {
    pub size: usize,
    pub obs: Vec<f32>,
    pub act: Vec<f32>,
}

/// The start indices (into the dataset's flat arrays) of the training and held-out windows.
#[derive(Clone, Debug)]
pub struct OposmWindows {
    pub horizon: usize,
    pub train: Vec<usize>,
    pub val: Vec<usize>,
}

/// The longest x-y step a window may hold (the authors' `chunks` filter).
pub const MAX_XY_STEP: f32 = 0.5;

impl OposmWindows {
    pub fn cut(ds: &Dataset, horizon: usize, val_fraction: f64, source: &str) -> Result<Self> {
        if ds.obs_dim < 2 {
            bail!("{source}: OPOSM plans on x-y positions, and the observations have {} entries", ds.obs_dim);
        }
        let eps: Vec<std::ops::Range<usize>> = ds.episodes().into_iter().filter(|r| r.len() >= horizon).collect();
        if eps.len() < 2 {
            bail!("{source}: OPOSM needs at least 2 episodes of {horizon} steps (one to hold out), and the file has {}", eps.len());
        }
        let n_val = ((eps.len() as f64 * val_fraction).round() as usize).clamp(1, eps.len() - 1);
        let o = ds.obs_dim;
        let long_step = |i: usize| {
            let (a, b) = (&ds.observations[i * o..i * o + 2], &ds.observations[(i + 1) * o..(i + 1) * o + 2]);
            ((b[0] - a[0]).powi(2) + (b[1] - a[1]).powi(2)).sqrt() > MAX_XY_STEP
        };
        let (mut train, mut val) = (Vec::new(), Vec::new());
        for (i, r) in eps.iter().enumerate() {
            let dst = if i >= eps.len() - n_val { &mut val } else { &mut train };
            // Steps whose x-y move is too long, as a running count: a window is kept where it
            // holds none.
            let mut bad = vec![0usize; r.len()];
            for t in r.start..r.end - 1 {
                bad[t - r.start + 1] = bad[t - r.start] + long_step(t) as usize;
            }
            for s in r.start..=r.end - horizon {
                let (lo, hi) = (s - r.start, s - r.start + horizon - 1);
                if bad[hi] == bad[lo] {
                    dst.push(s);
                }
            }
        }
        if train.is_empty() || val.is_empty() {
            bail!("{source}: no {horizon}-step window without an x-y step over {MAX_XY_STEP} in the training or the held-out episodes");
        }
        Ok(OposmWindows { horizon, train, val })
    }

    /// Training steps in one pass over the training windows.
    pub fn steps_per_epoch(&self, batch: usize) -> u64 {
        (self.train.len() / batch).max(1) as u64
    }

    /// The training batch of step `step`: each epoch is its own shuffle of the windows (seeded
    /// by `seed` and the epoch), so a resumed run draws the batches it would have drawn.
    pub fn train_starts(&self, step: u64, batch: usize, seed: u64, order: &mut EpochOrder) -> Vec<usize> {
        let per = self.steps_per_epoch(batch);
        let (epoch, j) = (step / per, (step % per) as usize);
        if order.epoch != Some(epoch) {
            order.perm = self.train.clone();
            order.perm.shuffle(&mut rand_chacha::ChaCha8Rng::seed_from_u64(seed ^ epoch.wrapping_mul(0x9e37_79b9_7f4a_7c15)));
            order.epoch = Some(epoch);
        }
        let n = batch.min(order.perm.len());
        order.perm[j * n..(j + 1) * n].to_vec()
    }

    /// `count` held-out windows spread evenly over the held-out episodes (the same every time).
    pub fn val_starts(&self, count: usize) -> Vec<usize> {
        let n = count.min(self.val.len());
        (0..n).map(|i| self.val[i * self.val.len() / n]).collect()
    }

    pub fn batch(&self, ds: &Dataset, starts: &[usize]) -> OposmBatch {
        let (t, o, a) = (self.horizon, ds.obs_dim, ds.act_dim);
        let mut b = OposmBatch { size: starts.len(), obs: Vec::with_capacity(starts.len() * t * o), act: Vec::with_capacity(starts.len() * t * a) };
        for &s in starts {
            b.obs.extend_from_slice(&ds.observations[s * o..(s + t) * o]);
            b.act.extend_from_slice(&ds.actions[s * a..(s + t) * a]);
        }
        b
    }
}

/// The current epoch's shuffle, kept between steps.
#[derive(Clone, Debug, Default)]
pub struct EpochOrder {
    epoch: Option<u64>,
    perm: Vec<usize>,
}

impl OposmBatch {
    /// Split into `n` contiguous shards (some empty when `size < n`), reusing their buffers.
    pub fn split_into(&self, n: usize, shards: &mut Vec<OposmBatch>) {
        let per = self.size.div_ceil(n.max(1));
        let (o, a) = (self.obs.len() / self.size.max(1), self.act.len() / self.size.max(1));
        shards.resize_with(n, OposmBatch::default);
        for (i, sh) in shards.iter_mut().enumerate() {
            let (lo, hi) = ((i * per).min(self.size), ((i + 1) * per).min(self.size));
            sh.size = hi - lo;
            sh.obs.clear();
            sh.obs.extend_from_slice(&self.obs[lo * o..hi * o]);
            sh.act.clear();
            sh.act.extend_from_slice(&self.act[lo * a..hi * a]);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Three episodes of 12 steps moving 0.1 a step along x, the second with a 2 m jump at step 5.
    fn data() -> Dataset {
        let mut ds = Dataset::new(3, 1, 0, 0);
        for e in 0..3 {
            for t in 0..12 {
                let x = t as f32 * 0.1 + if e == 1 && t >= 5 { 2.0 } else { 0.0 };
                ds.observations.extend_from_slice(&[x, 0.0, e as f32]);
                ds.actions.push(t as f32);
                ds.rewards.push(0.0);
                ds.terminals.push(false);
                ds.timeouts.push(t == 11);
            }
        }
        ds
    }

    #[test]
    fn windows_skip_long_steps_hold_out_the_last_episode_and_batch_raw_values() {
        let ds = data();
        let w = OposmWindows::cut(&ds, 4, 0.34, "d").unwrap();
        // Episode 0: starts 0..=8 (9 windows). Episode 1 (12..24): the jump between t=4 and t=5
        // (indices 16, 17) rules out the windows holding both: starts 14, 15, 16.
        let ep1: Vec<usize> = (12..=20).filter(|s| !(14..=16).contains(s)).collect();
        assert_eq!(w.train, (0..=8).chain(ep1).collect::<Vec<_>>());
        assert_eq!(w.val, (24..=32).collect::<Vec<_>>(), "the last episode is held out");
        let b = w.batch(&ds, &[1, 24]);
        assert_eq!(b.obs.len(), 2 * 4 * 3);
        assert_eq!(&b.obs[..3], &[0.1, 0.0, 0.0]);
        assert_eq!(&b.obs[12..15], &[0.0, 0.0, 2.0], "raw, not normalised");
        assert_eq!(b.act, vec![1.0, 2.0, 3.0, 4.0, 0.0, 1.0, 2.0, 3.0]);
        assert!(OposmWindows::cut(&ds, 13, 0.34, "d.hdf5").unwrap_err().to_string().contains("d.hdf5"));
    }

    #[test]
    fn epochs_are_permutations_and_a_step_always_draws_the_same_batch() {
        let ds = data();
        let w = OposmWindows::cut(&ds, 4, 0.34, "d").unwrap();
        let (mut a, mut b) = (EpochOrder::default(), EpochOrder::default());
        let per = w.steps_per_epoch(3);
        let mut seen: Vec<usize> = (0..per).flat_map(|s| w.train_starts(s, 3, 7, &mut a)).collect();
        seen.sort_unstable();
        let mut want = w.train.clone();
        want.truncate(seen.len());
        assert_eq!(seen.len(), per as usize * 3);
        assert!(seen.windows(2).all(|p| p[0] != p[1]), "no window twice in one epoch");
        assert_eq!(w.train_starts(per + 1, 3, 7, &mut a), w.train_starts(per + 1, 3, 7, &mut b));
        assert_ne!(w.train_starts(1, 3, 7, &mut a), w.train_starts(per + 1, 3, 7, &mut b), "epochs differ");
    }
}
