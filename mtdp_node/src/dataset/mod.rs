//! Training datasets: the files users have, read into one in-memory replay buffer, and
//! diffusion_policy's sequence sampling over it.
//!
//! - [`ReplayBuffer`]: named arrays sharing one time axis (all episodes back to back) plus the
//!   cumulative `episode_ends`, like diffusion_policy's `ReplayBuffer`. `uint8` arrays (camera
//!   frames) stay `u8`; everything else is held as `f32`.
//! - [`replay_zarr`]: diffusion_policy's replay-buffer zarr (`data/<key>`, `meta/episode_ends`).
//! - [`robomimic_hdf5`]: robomimic HDF5 (`data/demo_N/obs/<key>`, `data/demo_N/actions`).
//! - [`frames`]: camera streams as published: `uint8`, or floats holding 0..255 (diffusion_policy's
//!   own PushT zarr) converted to `uint8` in bounded pieces; [`ReadOptions`] names the camera keys.
//! - [`view`]: which dataset arrays become which policy inputs (PushT lowdim / image layouts,
//!   or the keys of an [`ObsSpec`]).
//! - [`sequence`]: windows of `horizon` steps with edge padding, the train / validation split by
//!   episode, and seeded batches gathered into contiguous `Vec<f32>`.
//! - [`numpy_rng`]: numpy's `default_rng(seed).choice(..., replace=False)`, so the split picks the
//!   same episodes as diffusion_policy's `get_val_mask` / `downsample_mask`.
//!
//! [`ReplayBuffer::fit_normalizer`] fits the `LinearNormalizer` as diffusion_policy does (all steps).
//!
//! [`DatasetConfig`] ties them together for the trainer: [`DatasetConfig::load`] reads the file,
//! applies the layout and returns the train and validation [`sequence::SequenceDataset`]s.

pub mod frames;
pub mod numpy_rng;
pub mod replay_zarr;
pub mod robomimic_hdf5;
pub mod sequence;
pub mod view;

use std::collections::BTreeMap;
use std::ops::Range;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use candle_core::{Device, Tensor};
use serde::{Deserialize, Serialize};

use crate::config::ObsSpec;
use crate::normalizer::{Affine, LinearNormalizer, NormMode};
use crate::{Error, Result};

pub use sequence::{Batch, BatchArray, EpochPlan, SequenceConfig, SequenceDataset, Split};
pub use view::{Field, Layout, View};

/// The elements of one array.
#[derive(Clone, Debug, PartialEq)]
pub enum Elements {
    F32(Vec<f32>),
    /// Camera frames (and any other `uint8` array), kept as bytes to save memory.
    U8(Vec<u8>),
}

/// One named array of a replay buffer: shape `(T_total, ...)`, row-major.
#[derive(Clone, Debug, PartialEq)]
pub struct Array {
    shape: Vec<usize>,
    data: Elements,
}

impl Array {
    /// An `f32` array; `data.len()` must be the product of `shape`.
    pub fn from_f32(shape: Vec<usize>, data: Vec<f32>) -> Result<Self> {
        Self::new(shape, Elements::F32(data))
    }

    /// A `u8` array; `data.len()` must be the product of `shape`.
    pub fn from_u8(shape: Vec<usize>, data: Vec<u8>) -> Result<Self> {
        Self::new(shape, Elements::U8(data))
    }

    fn new(shape: Vec<usize>, data: Elements) -> Result<Self> {
        let n = match &data {
            Elements::F32(v) => v.len(),
            Elements::U8(v) => v.len(),
        };
        if shape.is_empty() || shape.iter().product::<usize>() != n {
            return Err(Error::input(format!(
                "array of shape {shape:?} cannot hold {n} elements"
            )));
        }
        Ok(Self { shape, data })
    }

    /// Full shape, the time axis first.
    pub fn shape(&self) -> &[usize] {
        &self.shape
    }

    /// Number of time steps (rows).
    pub fn len(&self) -> usize {
        self.shape[0]
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Elements per time step (product of the trailing dimensions).
    pub fn row_len(&self) -> usize {
        self.shape[1..].iter().product()
    }

    pub fn elements(&self) -> &Elements {
        &self.data
    }

    pub fn as_f32(&self) -> Option<&[f32]> {
        match &self.data {
            Elements::F32(v) => Some(v),
            Elements::U8(_) => None,
        }
    }

    pub fn as_u8(&self) -> Option<&[u8]> {
        match &self.data {
            Elements::U8(v) => Some(v),
            Elements::F32(_) => None,
        }
    }

    /// A camera stream: `uint8` of shape `(T, H, W, C)`.
    pub fn is_image(&self) -> bool {
        matches!(self.data, Elements::U8(_)) && self.shape.len() == 4
    }

    /// Row `t` converted to `f32` (bytes become their integer values, not scaled).
    fn row_f32(&self, t: usize, out: &mut Vec<f32>) {
        let r = self.row_len();
        match &self.data {
            Elements::F32(v) => out.extend_from_slice(&v[t * r..(t + 1) * r]),
            Elements::U8(v) => out.extend(v[t * r..(t + 1) * r].iter().map(|&b| f32::from(b))),
        }
    }
}

/// Episodes stored back to back: named arrays with one shared time axis and the cumulative
/// episode ends (episode `i` is rows `episode_ends[i-1] .. episode_ends[i]`).
#[derive(Clone, Debug)]
pub struct ReplayBuffer {
    source: PathBuf,
    arrays: BTreeMap<String, Arc<Array>>,
    episode_ends: Vec<usize>,
}

impl ReplayBuffer {
    /// Checks that `episode_ends` is strictly increasing, starts above 0 and ends at the length
    /// shared by every array. `source` names the file in errors.
    pub fn new(
        source: impl Into<PathBuf>,
        arrays: BTreeMap<String, Arc<Array>>,
        episode_ends: Vec<usize>,
    ) -> Result<Self> {
        let source = source.into();
        let ends: Vec<i64> = episode_ends.iter().map(|&e| e as i64).collect();
        let first = arrays.iter().next().map(|(k, a)| (k.clone(), a.len()));
        check_episode_ends(&source, "episode_ends", &ends, first.as_ref())?;
        for (k, a) in &arrays {
            if let Some((k0, n0)) = &first {
                if a.len() != *n0 {
                    return Err(Error::dataset(
                        &source,
                        format!(
                            "arrays of different lengths: `{k0}` has {n0} steps, `{k}` has {}",
                            a.len()
                        ),
                    ));
                }
            }
        }
        Ok(Self {
            source,
            arrays,
            episode_ends,
        })
    }

    /// The file this buffer was read from.
    pub fn source(&self) -> &Path {
        &self.source
    }

    /// Total number of steps over all episodes.
    pub fn n_steps(&self) -> usize {
        self.episode_ends.last().copied().unwrap_or(0)
    }

    pub fn n_episodes(&self) -> usize {
        self.episode_ends.len()
    }

    /// Cumulative episode ends.
    pub fn episode_ends(&self) -> &[usize] {
        &self.episode_ends
    }

    /// Rows of episode `i`.
    pub fn episode_range(&self, i: usize) -> Range<usize> {
        let start = if i == 0 { 0 } else { self.episode_ends[i - 1] };
        start..self.episode_ends[i]
    }

    pub fn keys(&self) -> impl Iterator<Item = &str> {
        self.arrays.keys().map(String::as_str)
    }

    pub fn contains(&self, key: &str) -> bool {
        self.arrays.contains_key(key)
    }

    /// The array `key`; the error names the file and the keys it has.
    pub fn get(&self, key: &str) -> Result<&Array> {
        self.get_arc(key).map(|a| a.as_ref())
    }

    fn get_arc(&self, key: &str) -> Result<&Arc<Array>> {
        self.arrays.get(key).ok_or_else(|| {
            Error::dataset(
                &self.source,
                format!(
                    "no array `{key}` (it has: {})",
                    self.keys().collect::<Vec<_>>().join(", ")
                ),
            )
        })
    }

    /// Every row of `key` as `f32` `(n_steps * row_len)` and the row length: the input of
    /// normalizer fitting. diffusion_policy fits on the whole buffer (train and validation).
    pub fn rows_f32(&self, key: &str) -> Result<(Vec<f32>, usize)> {
        let a = self.get(key)?;
        let mut out = Vec::with_capacity(a.len() * a.row_len());
        match a.as_f32() {
            Some(v) => out.extend_from_slice(v),
            None => (0..a.len()).for_each(|t| a.row_f32(t, &mut out)),
        }
        Ok((out, a.row_len()))
    }

    /// [`Self::rows_f32`] as an `(n_steps, row_len)` tensor, ready for
    /// [`Affine::fit`](crate::normalizer::Affine::fit).
    pub fn rows_tensor(&self, key: &str, dev: &Device) -> Result<Tensor> {
        let (v, d) = self.rows_f32(key)?;
        let n = v.len() / d.max(1);
        Ok(Tensor::from_vec(v, (n, d), dev)?)
    }

    /// diffusion_policy's `get_normalizer`: every non-camera key (observations and `action`)
    /// fitted on all its rows with `mode`, cameras the fixed [0, 1] -> [-1, 1] map.
    pub fn fit_normalizer(&self, mode: NormMode) -> Result<LinearNormalizer> {
        let dev = Device::Cpu;
        let mut n = LinearNormalizer::default();
        for (k, a) in &self.arrays {
            let affine = if a.is_image() {
                Affine::image(&dev)?
            } else {
                Affine::fit(&self.rows_tensor(k, &dev)?, mode)?
            };
            n.insert(k.clone(), affine);
        }
        Ok(n)
    }
}

/// Checks cumulative episode ends: positive, strictly increasing and, when `steps` names an
/// array and its length, ending exactly there. Errors name the file and `name`.
pub(crate) fn check_episode_ends(
    source: &Path,
    name: &str,
    ends: &[i64],
    steps: Option<&(String, usize)>,
) -> Result<Vec<usize>> {
    let fail = |m: String| Err(Error::dataset(source, m));
    if ends.is_empty() {
        return fail(format!("`{name}` is empty: the dataset has no episodes"));
    }
    let mut prev = 0i64;
    for (i, &e) in ends.iter().enumerate() {
        if e <= prev {
            return fail(if i == 0 {
                format!("`{name}`[0] = {e}: the first episode must have at least one step")
            } else {
                format!(
                    "`{name}` is not strictly increasing: `{name}`[{i}] = {e} follows {prev} \
                     (unsorted episode ends, or an empty episode)"
                )
            });
        }
        prev = e;
    }
    if let Some((arr, n)) = steps {
        if prev != *n as i64 {
            return fail(format!(
                "ragged dataset: `{name}` ends at {prev} but `{arr}` has {n} steps (the last \
                 episode end must equal the number of steps)"
            ));
        }
    }
    Ok(ends.iter().map(|&e| e as usize).collect())
}

/// Fails on the first non-finite value of `data` (rows of `row_len`), naming the file, the key and
/// the index. `row_offset` is added to the reported row (the step within the file's array).
pub(crate) fn check_finite(
    source: &Path,
    key: &str,
    data: &[f32],
    row_len: usize,
    row_offset: usize,
) -> Result<()> {
    if let Some(i) = data.iter().position(|v| !v.is_finite()) {
        let (row, col) = (i / row_len.max(1), i % row_len.max(1));
        return Err(Error::dataset(
            source,
            format!(
                "`{key}` has a non-finite value ({}) at step {} (element {col} of that step)",
                data[i],
                row + row_offset
            ),
        ));
    }
    Ok(())
}

/// How the readers load the keys asked for.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ReadOptions {
    /// The keys that are camera streams `(steps, height, width, 3)`: `uint8` frames, or float
    /// frames holding 0..255, which are converted to `uint8` (see [`frames`]). Other keys keep
    /// `uint8` as bytes and read every other numeric type as `f32`.
    pub cameras: Vec<String>,
    /// At most this many bytes of float frames are decoded at once (but at least one storage
    /// chunk of time steps); default [`frames::DEFAULT_PIECE_BYTES`] (64 MiB).
    pub piece_bytes: usize,
}

impl Default for ReadOptions {
    fn default() -> Self {
        Self {
            cameras: Vec::new(),
            piece_bytes: frames::DEFAULT_PIECE_BYTES,
        }
    }
}

impl ReadOptions {
    /// The options with `cameras` as the camera keys.
    pub fn with_cameras<S: AsRef<str>>(cameras: &[S]) -> Self {
        Self {
            cameras: cameras.iter().map(|c| c.as_ref().to_string()).collect(),
            ..Self::default()
        }
    }

    pub(crate) fn is_camera(&self, key: &str) -> bool {
        self.cameras.iter().any(|c| c == key)
    }
}

/// The file formats the readers understand.
#[derive(Serialize, Deserialize, Clone, Copy, Debug, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum Format {
    /// diffusion_policy's replay-buffer zarr (a directory).
    ReplayZarr,
    /// robomimic's HDF5 (`.hdf5` / `.h5`).
    RobomimicHdf5,
}

impl Format {
    /// Guesses the format from the path: a directory or `.zarr` is a zarr store, `.hdf5` / `.h5`
    /// is robomimic HDF5.
    pub fn infer(path: &Path) -> Result<Self> {
        let ext = path
            .extension()
            .and_then(|e| e.to_str())
            .map(str::to_ascii_lowercase);
        match ext.as_deref() {
            Some("hdf5" | "h5") => Ok(Format::RobomimicHdf5),
            Some("zarr") => Ok(Format::ReplayZarr),
            _ if path.is_dir() => Ok(Format::ReplayZarr),
            _ => Err(Error::dataset(
                path,
                "cannot tell the dataset format from the path: give `format: replay_zarr` or \
                 `format: robomimic_hdf5`",
            )),
        }
    }
}

/// The dataset section of a training config.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct DatasetConfig {
    pub path: PathBuf,
    /// Inferred from `path` when absent.
    #[serde(default)]
    pub format: Option<Format>,
    /// Which arrays become which policy inputs.
    #[serde(default)]
    pub layout: Layout,
    /// The action array's key in the file (`action` in zarr; robomimic's is always `actions`).
    #[serde(default)]
    pub action_key: Option<String>,
    /// Fraction of episodes held out for validation (diffusion_policy's `val_ratio`).
    #[serde(default)]
    pub val_ratio: f64,
    /// Seed of the split and of `max_train_episodes` subsampling (diffusion_policy's default 42).
    #[serde(default = "default_split_seed")]
    pub seed: u64,
    #[serde(default)]
    pub max_train_episodes: Option<usize>,
}

fn default_split_seed() -> u64 {
    42
}

/// What [`DatasetConfig::load`] returns.
pub struct LoadedDataset {
    /// The buffer after the layout: keys are the policy's observation names plus `action`.
    pub buffer: Arc<ReplayBuffer>,
    pub split: Split,
    pub train: SequenceDataset,
    pub val: SequenceDataset,
}

impl DatasetConfig {
    /// Reads the file, applies the layout checked against `obs`, splits by episode and builds the
    /// train / validation sequence datasets. The arrays that become the spec's cameras are read as
    /// camera streams (`uint8`, or float frames 0..255 converted to `uint8`).
    pub fn load(&self, obs: &ObsSpec, seq: &SequenceConfig) -> Result<LoadedDataset> {
        let view = View::new(&self.layout, obs, self.action_key.as_deref())?;
        let format = match self.format {
            Some(f) => f,
            None => Format::infer(&self.path)?,
        };
        let keys = view.source_keys();
        let opts = ReadOptions::with_cameras(&view.camera_source_keys(obs));
        let raw = match format {
            Format::ReplayZarr => replay_zarr::read_with(&self.path, &keys, &opts)?,
            Format::RobomimicHdf5 => robomimic_hdf5::read_with(&self.path, &keys, &opts)?.buffer,
        };
        let buffer = Arc::new(view.apply(&raw)?);
        view.check_against(&buffer, obs)?;
        let split = Split::new(
            buffer.n_episodes(),
            self.val_ratio,
            self.max_train_episodes,
            self.seed,
        )?;
        let train = SequenceDataset::new(buffer.clone(), seq, &split.train)?;
        let val = SequenceDataset::new(buffer.clone(), seq, &split.val)?;
        Ok(LoadedDataset {
            buffer,
            split,
            train,
            val,
        })
    }
}
