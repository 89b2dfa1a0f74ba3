//! diffusion_policy's sequence sampling: windows of `horizon` steps inside each episode, padded
//! before by `pad_before` (To - 1) and after by `pad_after` (Ta - 1) steps that repeat the
//! episode's first / last frame; the train / validation split by episode; seeded batches.
//!
//! [`create_indices`] yields the same `(buffer_start, buffer_end, sample_start, sample_end)` rows,
//! in the same order, as `diffusion_policy.common.sampler.create_indices`; [`val_mask`] and
//! [`downsample_mask`] choose the same episodes as `get_val_mask` / `downsample_mask` for the
//! same seed (see [`numpy_rng`](super::numpy_rng)). As in diffusion_policy, the validation set is
//! every episode not in the (possibly downsampled) training set.
//!
//! Batches are gathered with index arithmetic into one contiguous `Vec<f32>` per key, reusing
//! the batch's buffers: low-dim keys `(B, S, D)`, cameras `(B, S, C, H, W)` in [0, 1] (the file's
//! `(H, W, C)` bytes divided by 255), action `(B, horizon, Da)`. `S` is `horizon`, or the first
//! `obs_steps` steps when set (diffusion_policy's `key_first_k`: the policy only looks at the
//! first To observation steps).

use std::collections::BTreeMap;
use std::sync::Arc;

use candle_core::{Device, Tensor};
use rand::seq::SliceRandom;
use rand::SeedableRng;

use super::numpy_rng::NumpyRng;
use super::view::ACTION;
use super::{Array, Elements, ReplayBuffer};
use crate::config::PolicyConfig;
use crate::{Error, Result};

/// One window: buffer rows `buffer_start..buffer_end` fill window steps
/// `sample_start..sample_end`; steps before repeat row `buffer_start`, steps after repeat row
/// `buffer_end - 1`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Window {
    pub buffer_start: usize,
    pub buffer_end: usize,
    pub sample_start: usize,
    pub sample_end: usize,
}

impl Window {
    /// The buffer row shown at window step `t`.
    #[inline]
    pub fn row(&self, t: usize) -> usize {
        if t < self.sample_start {
            self.buffer_start
        } else if t >= self.sample_end {
            self.buffer_end - 1
        } else {
            self.buffer_start + (t - self.sample_start)
        }
    }
}

/// The windows of every episode whose `episode_mask` is true, episode by episode, start by start.
/// Pads are clamped to `[0, horizon - 1]`; an episode shorter than
/// `horizon - pad_before - pad_after` gives no window.
pub fn create_indices(
    episode_ends: &[usize],
    horizon: usize,
    episode_mask: &[bool],
    pad_before: usize,
    pad_after: usize,
) -> Vec<Window> {
    assert!(horizon >= 1, "horizon must be at least 1");
    assert_eq!(
        episode_ends.len(),
        episode_mask.len(),
        "one mask entry per episode"
    );
    let pad_before = pad_before.min(horizon - 1) as i64;
    let pad_after = pad_after.min(horizon - 1) as i64;
    let h = horizon as i64;
    let mut out = Vec::new();
    let mut start = 0usize;
    for (&end, &keep) in episode_ends.iter().zip(episode_mask) {
        let ep_start = start;
        start = end;
        if !keep {
            continue;
        }
        let len = (end - ep_start) as i64;
        for idx in -pad_before..=(len - h + pad_after) {
            let b0 = idx.max(0);
            let b1 = (idx + h).min(len);
            out.push(Window {
                buffer_start: ep_start + b0 as usize,
                buffer_end: ep_start + b1 as usize,
                sample_start: (b0 - idx) as usize,
                sample_end: (h - (idx + h - b1)) as usize,
            });
        }
    }
    out
}

/// diffusion_policy's `get_val_mask`: `round(n * val_ratio)` episodes (at least 1, at most
/// `n - 1`) chosen with `default_rng(seed)`; none when `val_ratio <= 0`.
pub fn val_mask(n_episodes: usize, val_ratio: f64, seed: u64) -> Vec<bool> {
    let mut mask = vec![false; n_episodes];
    if val_ratio <= 0.0 || n_episodes == 0 {
        return mask;
    }
    // Python's round() rounds halves to even
    let want = (n_episodes as f64 * val_ratio).round_ties_even().max(1.0) as usize;
    let n_val = want.min(n_episodes - 1);
    for i in NumpyRng::new(seed).choice_set(n_episodes, n_val) {
        mask[i] = true;
    }
    mask
}

/// diffusion_policy's `downsample_mask`: keeps `max_n` of the true entries, chosen with
/// `default_rng(seed)`, when there are more.
pub fn downsample_mask(mask: &[bool], max_n: Option<usize>, seed: u64) -> Vec<bool> {
    let on: Vec<usize> = (0..mask.len()).filter(|&i| mask[i]).collect();
    match max_n {
        Some(n) if on.len() > n => {
            let mut out = vec![false; mask.len()];
            for k in NumpyRng::new(seed).choice_set(on.len(), n) {
                out[on[k]] = true;
            }
            out
        }
        _ => mask.to_vec(),
    }
}

/// The episodes of the training and validation sets.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Split {
    pub train: Vec<bool>,
    /// Every episode not in `train` (as diffusion_policy's `get_validation_dataset`).
    pub val: Vec<bool>,
}

impl Split {
    /// `val_mask`, then `downsample_mask` of the rest to `max_train_episodes`, same seed.
    pub fn new(
        n_episodes: usize,
        val_ratio: f64,
        max_train_episodes: Option<usize>,
        seed: u64,
    ) -> Result<Self> {
        if !val_ratio.is_finite() || !(0.0..1.0).contains(&val_ratio) {
            return Err(Error::config(format!(
                "val_ratio must be in [0, 1), got {val_ratio}"
            )));
        }
        let val = val_mask(n_episodes, val_ratio, seed);
        let rest: Vec<bool> = val.iter().map(|v| !v).collect();
        let train = downsample_mask(&rest, max_train_episodes, seed);
        let val = train.iter().map(|t| !t).collect();
        Ok(Self { train, val })
    }

    /// Indices of the training episodes.
    pub fn train_episodes(&self) -> Vec<usize> {
        (0..self.train.len()).filter(|&i| self.train[i]).collect()
    }

    /// Indices of the validation episodes.
    pub fn val_episodes(&self) -> Vec<usize> {
        (0..self.val.len()).filter(|&i| self.val[i]).collect()
    }
}

/// Window length and padding.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct SequenceConfig {
    pub horizon: usize,
    pub pad_before: usize,
    pub pad_after: usize,
    /// Gather only the first `obs_steps` steps of observation keys (`None`: all `horizon`).
    pub obs_steps: Option<usize>,
}

impl SequenceConfig {
    /// diffusion_policy's padding: `pad_before = To - 1`, `pad_after = Ta - 1`.
    pub fn new(horizon: usize, n_obs_steps: usize, n_action_steps: usize) -> Self {
        Self {
            horizon,
            pad_before: n_obs_steps.saturating_sub(1),
            pad_after: n_action_steps.saturating_sub(1),
            obs_steps: None,
        }
    }

    /// [`Self::new`] from a policy's horizon / To / Ta, gathering only To observation steps.
    pub fn for_policy(cfg: &PolicyConfig) -> Self {
        Self::new(cfg.horizon, cfg.n_obs_steps, cfg.n_action_steps).with_obs_steps(cfg.n_obs_steps)
    }

    pub fn with_obs_steps(mut self, k: usize) -> Self {
        self.obs_steps = Some(k);
        self
    }
}

/// One key of a batch: contiguous row-major `f32`.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct BatchArray {
    pub shape: Vec<usize>,
    pub data: Vec<f32>,
}

impl BatchArray {
    pub fn to_tensor(&self, dev: &Device) -> Result<Tensor> {
        Ok(Tensor::from_slice(&self.data, self.shape.as_slice(), dev)?)
    }
}

/// A batch of windows.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Batch {
    /// Per observation key: `(B, S, D)` low-dim, `(B, S, C, H, W)` cameras in [0, 1].
    pub obs: BTreeMap<String, BatchArray>,
    /// `(B, horizon, Da)` in the dataset's units.
    pub action: BatchArray,
    /// The sample indices the batch holds.
    pub samples: Vec<usize>,
}

impl Batch {
    pub fn len(&self) -> usize {
        self.samples.len()
    }

    pub fn is_empty(&self) -> bool {
        self.samples.is_empty()
    }
}

/// The order and grouping of one epoch's samples.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct EpochPlan {
    order: Vec<usize>,
    batch_size: usize,
    drop_last: bool,
}

impl EpochPlan {
    /// All `n_samples` in order, or shuffled by `(seed, epoch)` (the same pair always gives the
    /// same order, so a resumed run sees the same batches). `drop_last` drops a short last batch.
    pub fn new(
        n_samples: usize,
        batch_size: usize,
        shuffle: Option<(u64, u64)>,
        drop_last: bool,
    ) -> Self {
        let mut order: Vec<usize> = (0..n_samples).collect();
        if let Some((seed, epoch)) = shuffle {
            let mut key = [0u8; 32];
            key[..8].copy_from_slice(&seed.to_le_bytes());
            key[8..16].copy_from_slice(&epoch.to_le_bytes());
            key[16..24].copy_from_slice(b"mtdp-epo");
            order.shuffle(&mut rand::rngs::StdRng::from_seed(key));
        }
        Self {
            order,
            batch_size: batch_size.max(1),
            drop_last,
        }
    }

    pub fn n_batches(&self) -> usize {
        if self.drop_last {
            self.order.len() / self.batch_size
        } else {
            self.order.len().div_ceil(self.batch_size)
        }
    }

    /// The sample indices of batch `b` (`b < n_batches()`).
    pub fn batch(&self, b: usize) -> &[usize] {
        let s = b * self.batch_size;
        &self.order[s..(s + self.batch_size).min(self.order.len())]
    }

    /// Every sample index, in epoch order.
    pub fn order(&self) -> &[usize] {
        &self.order
    }
}

#[derive(Clone, Debug)]
struct Key {
    name: String,
    array: Arc<Array>,
    steps: usize,
}

/// The windows of some episodes of a replay buffer, ready to batch.
#[derive(Clone, Debug)]
pub struct SequenceDataset {
    buffer: Arc<ReplayBuffer>,
    windows: Vec<Window>,
    horizon: usize,
    obs: Vec<Key>,
    action: Key,
}

/// 0..=255 / 255 computed in f64 then rounded, as numpy's `uint8 / 255` then `float32`.
fn byte_scale() -> [f32; 256] {
    let mut t = [0f32; 256];
    for (i, v) in t.iter_mut().enumerate() {
        *v = (i as f64 / 255.0) as f32;
    }
    t
}

/// One `(H, W, C)` byte frame into `(C, H, W)` floats through `lut`.
fn hwc_to_chw(src: &[u8], dst: &mut [f32], hw: usize, c: usize, lut: &[f32; 256]) {
    if c == 3 {
        let (p0, rest) = dst.split_at_mut(hw);
        let (p1, p2) = rest.split_at_mut(hw);
        for (((px, a), b), d) in src.chunks_exact(3).zip(p0).zip(p1).zip(p2) {
            *a = lut[px[0] as usize];
            *b = lut[px[1] as usize];
            *d = lut[px[2] as usize];
        }
    } else {
        for (ch, plane) in dst.chunks_exact_mut(hw).enumerate() {
            for (d, px) in plane.iter_mut().zip(src.chunks_exact(c)) {
                *d = lut[px[ch] as usize];
            }
        }
    }
}

impl SequenceDataset {
    /// The windows of the episodes whose `episode_mask` entry is true. The buffer must hold
    /// `action`; every other key is an observation.
    pub fn new(
        buffer: Arc<ReplayBuffer>,
        cfg: &SequenceConfig,
        episode_mask: &[bool],
    ) -> Result<Self> {
        if cfg.horizon == 0 {
            return Err(Error::config("horizon must be at least 1"));
        }
        if episode_mask.len() != buffer.n_episodes() {
            return Err(Error::input(format!(
                "episode mask has {} entries for {} episodes",
                episode_mask.len(),
                buffer.n_episodes()
            )));
        }
        let steps = cfg.obs_steps.unwrap_or(cfg.horizon).clamp(1, cfg.horizon);
        let action = Key {
            name: ACTION.into(),
            array: buffer.get_arc(ACTION)?.clone(),
            steps: cfg.horizon,
        };
        if action.array.is_image() {
            return Err(Error::dataset(
                buffer.source(),
                "`action` is a uint8 image stream",
            ));
        }
        let obs = buffer
            .arrays
            .iter()
            .filter(|(k, _)| k.as_str() != ACTION)
            .map(|(k, a)| Key {
                name: k.clone(),
                array: a.clone(),
                steps,
            })
            .collect();
        let windows = create_indices(
            buffer.episode_ends(),
            cfg.horizon,
            episode_mask,
            cfg.pad_before,
            cfg.pad_after,
        );
        Ok(Self {
            buffer,
            windows,
            horizon: cfg.horizon,
            obs,
            action,
        })
    }

    pub fn len(&self) -> usize {
        self.windows.len()
    }

    pub fn is_empty(&self) -> bool {
        self.windows.is_empty()
    }

    pub fn horizon(&self) -> usize {
        self.horizon
    }

    pub fn windows(&self) -> &[Window] {
        &self.windows
    }

    pub fn buffer(&self) -> &Arc<ReplayBuffer> {
        &self.buffer
    }

    /// Observation keys, sorted.
    pub fn obs_keys(&self) -> impl Iterator<Item = &str> {
        self.obs.iter().map(|k| k.name.as_str())
    }

    /// Fills `out` with the windows `samples` (indices into [`Self::windows`]), reusing its
    /// buffers.
    pub fn gather(&self, samples: &[usize], out: &mut Batch) -> Result<()> {
        if let Some(&bad) = samples.iter().find(|&&i| i >= self.windows.len()) {
            return Err(Error::input(format!(
                "sample {bad} out of range: the dataset has {} windows",
                self.windows.len()
            )));
        }
        out.samples.clear();
        out.samples.extend_from_slice(samples);
        out.obs.retain(|k, _| self.obs.iter().any(|o| &o.name == k));
        for k in &self.obs {
            let dst = out.obs.entry(k.name.clone()).or_default();
            self.gather_key(k, samples, dst);
        }
        self.gather_key(&self.action, samples, &mut out.action);
        Ok(())
    }

    /// A new batch of `samples`.
    pub fn batch(&self, samples: &[usize]) -> Result<Batch> {
        let mut b = Batch::default();
        self.gather(samples, &mut b)?;
        Ok(b)
    }

    /// Iterates over the batches of `plan`, reusing nothing (one allocation per key and batch).
    pub fn iter<'a>(&'a self, plan: &'a EpochPlan) -> impl Iterator<Item = Result<Batch>> + 'a {
        (0..plan.n_batches()).map(move |b| self.batch(plan.batch(b)))
    }

    fn gather_key(&self, k: &Key, samples: &[usize], dst: &mut BatchArray) {
        let a = k.array.as_ref();
        let r = a.row_len();
        let shape = a.shape();
        dst.shape.clear();
        dst.shape.extend([samples.len(), k.steps]);
        match a.elements() {
            Elements::F32(v) => {
                dst.shape.extend_from_slice(&shape[1..]);
                dst.data.clear();
                dst.data.reserve(samples.len() * k.steps * r);
                for &s in samples {
                    let w = &self.windows[s];
                    for t in 0..k.steps {
                        let row = w.row(t);
                        dst.data.extend_from_slice(&v[row * r..(row + 1) * r]);
                    }
                }
            }
            Elements::U8(v) if a.is_image() => {
                // (H, W, C) bytes -> (C, H, W) floats
                let (h, wd, c) = (shape[1], shape[2], shape[3]);
                let hw = h * wd;
                dst.shape.extend([c, h, wd]);
                dst.data.resize(samples.len() * k.steps * r, 0.0);
                let lut = byte_scale();
                let mut frames = dst.data.chunks_exact_mut(r);
                for &s in samples {
                    let w = &self.windows[s];
                    for t in 0..k.steps {
                        let row = w.row(t);
                        if let Some(frame) = frames.next() {
                            hwc_to_chw(&v[row * r..(row + 1) * r], frame, hw, c, &lut);
                        }
                    }
                }
            }
            Elements::U8(v) => {
                dst.shape.extend_from_slice(&shape[1..]);
                dst.data.clear();
                for &s in samples {
                    let w = &self.windows[s];
                    for t in 0..k.steps {
                        let row = w.row(t);
                        dst.data
                            .extend(v[row * r..(row + 1) * r].iter().map(|&b| f32::from(b)));
                    }
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn epoch_plan_is_a_seeded_permutation() {
        let a = EpochPlan::new(10, 4, Some((1, 0)), false);
        let b = EpochPlan::new(10, 4, Some((1, 0)), false);
        let c = EpochPlan::new(10, 4, Some((1, 1)), false);
        assert_eq!(a, b);
        assert_ne!(a.order(), c.order());
        let mut s = a.order().to_vec();
        s.sort_unstable();
        assert_eq!(s, (0..10).collect::<Vec<_>>());
        assert_eq!(a.n_batches(), 3);
        assert_eq!(a.batch(2).len(), 2);
        assert_eq!(EpochPlan::new(10, 4, None, true).n_batches(), 2);
        assert_eq!(EpochPlan::new(10, 4, None, true).batch(1), &[4, 5, 6, 7]);
    }
}
