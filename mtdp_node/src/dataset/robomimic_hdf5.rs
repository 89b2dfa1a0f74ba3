//! robomimic's HDF5 datasets, read with the `hdf5` crate.
//!
//! Layout: `data/demo_N/actions` (T, Da), `data/demo_N/obs/<key>` (T, ...) — cameras such as
//! `agentview_image` (T, 84, 84, 3) uint8, low-dim vectors such as `robot0_eef_pos` (T, 3) —,
//! the attribute `data.attrs["env_args"]` (JSON), and optional `mask/<filter>` datasets listing
//! demo names as byte strings (`mask/train`, `mask/valid`).
//!
//! Demos are concatenated in the order of their number (`demo_2` before `demo_10`), as
//! diffusion_policy's conversion to a replay buffer does. The key `action` reads
//! `data/demo_N/actions`; any other key reads `data/demo_N/obs/<key>` (or, failing that, a
//! dataset of that name directly in the demo, e.g. `rewards`). `uint8` stays bytes; every other
//! numeric type becomes `f32`. Errors name the file and the full key (`data/demo_3/actions`).
//!
//! robomimic's released files (`image.hdf5` of v0.1 / v1.4.1) are read as they are: cameras
//! `obs/<camera>_image` uint8 `(T, H, W, 3)` beside `obs/object` and the proprioception,
//! `mask/<filter>` demo names as fixed-length byte strings (`|S8`, what `np.array(names,
//! dtype="S")` stores) or as variable-length strings (ASCII or UTF-8), and `env_args` as a
//! variable- or fixed-length string of any length. [`read_with`] reads the camera keys of its
//! [`ReadOptions`] as `uint8` frames, converting float frames holding 0..255 (see
//! [`super::frames`]).

use std::collections::BTreeMap;
use std::path::Path;
use std::sync::Arc;

use hdf5::types::{
    FixedAscii, FixedUnicode, FloatSize, IntSize, TypeDescriptor, VarLenAscii, VarLenUnicode,
};

use super::frames::{self, FloatFrames, FloatSample};
use super::view::ACTION;
use super::{check_episode_ends, check_finite, Array, Elements, ReadOptions, ReplayBuffer};
use crate::{Error, Result};

/// A robomimic file, read.
#[derive(Clone, Debug)]
pub struct Robomimic {
    /// Episodes in demo-number order; `action` plus the requested keys.
    pub buffer: ReplayBuffer,
    /// Demo names in buffer order (`demo_0`, `demo_1`, ...).
    pub demos: Vec<String>,
    /// The `mask/<filter>` lists of demo names, when the file has them.
    pub masks: BTreeMap<String, Vec<String>>,
    /// `data.attrs["env_args"]`, the JSON environment description, when present.
    pub env_args: Option<String>,
}

impl Robomimic {
    /// An episode mask from the file's `mask/<filter>` (e.g. `train`, `valid`).
    pub fn episode_mask(&self, filter: &str) -> Result<Vec<bool>> {
        let names = self.masks.get(filter).ok_or_else(|| {
            Error::dataset(
                self.buffer.source(),
                format!(
                    "no `mask/{filter}` (masks: {})",
                    self.masks.keys().cloned().collect::<Vec<_>>().join(", ")
                ),
            )
        })?;
        let mut mask = vec![false; self.demos.len()];
        for n in names {
            let i = self.demos.iter().position(|d| d == n).ok_or_else(|| {
                Error::dataset(
                    self.buffer.source(),
                    format!("`mask/{filter}` names `{n}`, which is not in `data/`"),
                )
            })?;
            mask[i] = true;
        }
        Ok(mask)
    }

    /// `env_args` parsed as JSON (`None` when the file has none); the error names the attribute.
    pub fn env_meta(&self) -> Result<Option<serde_json::Value>> {
        self.env_args
            .as_deref()
            .map(|s| {
                serde_json::from_str(s).map_err(|e| {
                    Error::dataset(
                        self.buffer.source(),
                        format!("`data.attrs[\"env_args\"]` is not JSON: {e}"),
                    )
                })
            })
            .transpose()
    }
}

fn h5err(path: &Path, what: &str, e: hdf5::Error) -> Error {
    Error::dataset(path, format!("{what}: {e}"))
}

/// Demo names of `data`, sorted by their number.
fn demo_names(path: &Path, data: &hdf5::Group) -> Result<Vec<String>> {
    let mut demos: Vec<(u64, String)> = data
        .member_names()
        .map_err(|e| h5err(path, "cannot list `data`", e))?
        .into_iter()
        .filter_map(|n| {
            let k = n.strip_prefix("demo_")?.parse::<u64>().ok()?;
            Some((k, n))
        })
        .collect();
    if demos.is_empty() {
        return Err(Error::dataset(path, "`data` holds no `demo_N` groups"));
    }
    demos.sort();
    Ok(demos.into_iter().map(|(_, n)| n).collect())
}

/// Reads `action` (`data/demo_N/actions`) and each other key of `keys` from every demo, with no
/// key taken as a camera (`uint8` datasets stay bytes, float ones `f32`).
pub fn read(path: &Path, keys: &[&str]) -> Result<Robomimic> {
    read_with(path, keys, &ReadOptions::default())
}

/// [`read`], the keys in `opts.cameras` read as camera frames: `uint8`, or float 0..255
/// converted to `uint8` (values outside [0, 255], non-finite ones and [0, 1]-scaled datasets are
/// refused, naming the dataset, the value and its index).
pub fn read_with(path: &Path, keys: &[&str], opts: &ReadOptions) -> Result<Robomimic> {
    let file = hdf5::File::open(path).map_err(|e| h5err(path, "cannot open as HDF5", e))?;
    let data = file
        .group("data")
        .map_err(|_| Error::dataset(path, "missing group `data` (not a robomimic file?)"))?;
    let demos = demo_names(path, &data)?;
    let env_args = if data
        .attr_names()
        .map(|n| n.iter().any(|a| a == "env_args"))
        .unwrap_or(false)
    {
        let a = data
            .attr("env_args")
            .map_err(|e| h5err(path, "cannot open `data` attribute `env_args`", e))?;
        read_strings(&a, path, "data.attrs[env_args]")?
            .into_iter()
            .next()
    } else {
        None
    };

    let mut keys: Vec<&str> = keys.to_vec();
    if !keys.contains(&ACTION) {
        keys.insert(0, ACTION);
    }
    let mut parts: BTreeMap<&str, (Vec<usize>, Elements)> = BTreeMap::new();
    let mut ends = Vec::with_capacity(demos.len());
    let mut total = 0usize;
    for demo in &demos {
        let g = data
            .group(demo)
            .map_err(|e| h5err(path, &format!("cannot open `data/{demo}`"), e))?;
        let mut steps: Option<(String, usize)> = None;
        for &key in &keys {
            let name = dataset_name(&g, demo, key);
            let ds = g
                .dataset(name.strip_prefix(&format!("data/{demo}/")).unwrap_or(&name))
                .map_err(|_| missing(path, &g, demo, key, &name))?;
            let (shape, el) = if opts.is_camera(key) {
                read_camera(&ds, path, &name, opts.piece_bytes)?
            } else {
                read_dataset(&ds, path, &name)?
            };
            if let Elements::F32(v) = &el {
                check_finite(path, &name, v, shape[1..].iter().product(), 0)?;
            }
            match &steps {
                Some((first, t)) if *t != shape[0] => {
                    return Err(Error::dataset(
                        path,
                        format!(
                            "`{name}` has {} steps but `{first}` has {t} (every key of a demo \
                             needs one row per step)",
                            shape[0]
                        ),
                    ))
                }
                None => steps = Some((name.clone(), shape[0])),
                _ => {}
            }
            append(parts.entry(key), shape, el, path, &name)?;
        }
        let t = steps.map(|(_, t)| t).unwrap_or(0);
        if t == 0 {
            return Err(Error::dataset(
                path,
                format!("`data/{demo}/actions` is empty: a demo needs at least one step"),
            ));
        }
        total += t;
        ends.push(total as i64);
    }
    let ends = check_episode_ends(path, "episode ends", &ends, None)?;
    let mut arrays = BTreeMap::new();
    for (k, (shape, el)) in parts {
        let a = match el {
            Elements::F32(v) => Array::from_f32(shape, v)?,
            Elements::U8(v) => Array::from_u8(shape, v)?,
        };
        arrays.insert(k.to_string(), Arc::new(a));
    }
    let buffer = ReplayBuffer::new(path, arrays, ends)?;
    let masks = read_masks(&file, path)?;
    Ok(Robomimic {
        buffer,
        demos,
        masks,
        env_args,
    })
}

/// The file's name for `key` in `demo`.
fn dataset_name(g: &hdf5::Group, demo: &str, key: &str) -> String {
    if key == ACTION {
        format!("data/{demo}/actions")
    } else if !g.link_exists(&format!("obs/{key}")) && g.link_exists(key) {
        format!("data/{demo}/{key}")
    } else {
        format!("data/{demo}/obs/{key}")
    }
}

fn missing(path: &Path, g: &hdf5::Group, demo: &str, key: &str, name: &str) -> Error {
    let have = g
        .group("obs")
        .and_then(|o| o.member_names())
        .map(|v| v.join(", "))
        .unwrap_or_default();
    let what = if key.ends_with("image") {
        "camera"
    } else {
        "key"
    };
    Error::dataset(
        path,
        format!("missing {what} `{key}`: no dataset `{name}` (`data/{demo}/obs` has: {have})"),
    )
}

/// Appends one demo's rows to a key's accumulated rows, checking the per-step shape and type.
fn append(
    entry: std::collections::btree_map::Entry<'_, &str, (Vec<usize>, Elements)>,
    shape: Vec<usize>,
    el: Elements,
    path: &Path,
    name: &str,
) -> Result<()> {
    use std::collections::btree_map::Entry;
    match entry {
        Entry::Vacant(v) => {
            v.insert((shape, el));
        }
        Entry::Occupied(mut o) => {
            let (acc_shape, acc) = o.get_mut();
            if acc_shape[1..] != shape[1..] {
                return Err(Error::dataset(
                    path,
                    format!(
                        "`{name}` has per-step shape {:?} but earlier demos have {:?}",
                        &shape[1..],
                        &acc_shape[1..]
                    ),
                ));
            }
            acc_shape[0] += shape[0];
            match (acc, el) {
                (Elements::F32(a), Elements::F32(b)) => a.extend_from_slice(&b),
                (Elements::U8(a), Elements::U8(b)) => a.extend_from_slice(&b),
                _ => {
                    return Err(Error::dataset(
                        path,
                        format!("`{name}` has a different data type than in earlier demos"),
                    ))
                }
            }
        }
    }
    Ok(())
}

fn read_dataset(ds: &hdf5::Dataset, path: &Path, name: &str) -> Result<(Vec<usize>, Elements)> {
    let fail = |m: String| Error::dataset(path, m);
    let shape = ds.shape();
    if shape.is_empty() {
        return Err(fail(format!("`{name}` is a scalar; expected (steps, ...)")));
    }
    let td = ds
        .dtype()
        .and_then(|t| t.to_descriptor())
        .map_err(|e| h5err(path, &format!("cannot read the type of `{name}`"), e))?;
    let rd = |e| h5err(path, &format!("cannot read `{name}`"), e);
    let el = match td {
        TypeDescriptor::Unsigned(IntSize::U1) => Elements::U8(ds.read_raw::<u8>().map_err(rd)?),
        TypeDescriptor::Float(FloatSize::U4) => Elements::F32(ds.read_raw::<f32>().map_err(rd)?),
        TypeDescriptor::Float(_) => Elements::F32(
            ds.read_raw::<f64>()
                .map_err(rd)?
                .into_iter()
                .map(|v| v as f32)
                .collect(),
        ),
        TypeDescriptor::Integer(_) | TypeDescriptor::Unsigned(_) | TypeDescriptor::Boolean => {
            Elements::F32(
                ds.read_raw::<i64>()
                    .map_err(rd)?
                    .into_iter()
                    .map(|v| v as f32)
                    .collect(),
            )
        }
        other => {
            return Err(fail(format!(
                "`{name}` has type {other}, expected an integer or float type"
            )))
        }
    };
    Ok((shape, el))
}

/// A camera dataset of one demo: `uint8` frames as they are, float frames converted piece by
/// piece (whole storage chunks of steps, at most `piece_bytes` of floats unless one chunk is
/// larger).
fn read_camera(
    ds: &hdf5::Dataset,
    path: &Path,
    name: &str,
    piece_bytes: usize,
) -> Result<(Vec<usize>, Elements)> {
    let shape = ds.shape();
    let td = ds
        .dtype()
        .and_then(|t| t.to_descriptor())
        .map_err(|e| h5err(path, &format!("cannot read the type of `{name}`"), e))?;
    if shape.len() == 4 {
        let a = match td {
            TypeDescriptor::Unsigned(IntSize::U1) => {
                let v = ds
                    .read_raw::<u8>()
                    .map_err(|e| h5err(path, &format!("cannot read `{name}`"), e))?;
                return Ok((shape, Elements::U8(v)));
            }
            TypeDescriptor::Float(FloatSize::U4) => {
                float_frames::<f32>(ds, path, name, shape, piece_bytes)?
            }
            TypeDescriptor::Float(FloatSize::U8) => {
                float_frames::<f64>(ds, path, name, shape, piece_bytes)?
            }
            other => {
                return Err(frames::unsupported_camera(
                    path,
                    name,
                    &shape,
                    &other.to_string(),
                ))
            }
        };
        let Array { shape, data } = a;
        return Ok((shape, data));
    }
    Err(frames::unsupported_camera(
        path,
        name,
        &shape,
        &td.to_string(),
    ))
}

fn float_frames<T: FloatSample + hdf5::H5Type>(
    ds: &hdf5::Dataset,
    path: &Path,
    name: &str,
    shape: Vec<usize>,
    piece_bytes: usize,
) -> Result<Array> {
    let n = shape[0];
    let row: usize = shape[1..].iter().product();
    let align = ds.chunk().and_then(|c| c.first().copied()).unwrap_or(1);
    let step = frames::piece_rows(row, std::mem::size_of::<T>(), align, piece_bytes);
    let mut conv = FloatFrames::<T>::new(path, name, shape);
    let mut t = 0;
    while t < n {
        let end = (t + step).min(n);
        let piece = read_steps::<T>(ds, t..end).map_err(|e| {
            h5err(
                path,
                &format!("cannot read steps {t}..{end} of `{name}`"),
                e,
            )
        })?;
        conv.push(&piece)?;
        t = end;
    }
    conv.finish()
}

/// Steps `rows` of a 4-D dataset, row-major.
fn read_steps<T: hdf5::H5Type + Copy>(
    ds: &hdf5::Dataset,
    rows: std::ops::Range<usize>,
) -> hdf5::Result<Vec<T>> {
    // `hdf5` returns slices as `ndarray` arrays, a crate this one does not name: `same` gives
    // the slice the array type of `read_dyn` (n-dimensional), whose iterator is row-major.
    fn same<A>(_: fn(&hdf5::Container) -> hdf5::Result<A>, a: hdf5::Result<A>) -> hdf5::Result<A> {
        a
    }
    let a = same(
        hdf5::Container::read_dyn::<T>,
        ds.read_slice((rows, .., .., ..)),
    )?;
    Ok(a.iter().copied().collect())
}

/// Fixed-length strings of `c`, read through a buffer of `N` bytes per string (`N` at least the
/// file's length); bytes that are not UTF-8 are replaced.
fn fixed_strings<const N: usize>(c: &hdf5::Container, unicode: bool) -> hdf5::Result<Vec<String>> {
    let lossy = |b: &[u8]| {
        String::from_utf8_lossy(b)
            .trim_end_matches('\0')
            .to_string()
    };
    Ok(if unicode {
        c.read_raw::<FixedUnicode<N>>()?
            .iter()
            .map(|s| lossy(s.as_bytes()))
            .collect()
    } else {
        c.read_raw::<FixedAscii<N>>()?
            .iter()
            .map(|s| lossy(s.as_bytes()))
            .collect()
    })
}

/// The longest fixed-length string read (64 KiB).
const MAX_FIXED_STRING: usize = 1 << 16;

/// Strings of a dataset or attribute: fixed-length (any length up to 64 KiB; `|S8` demo names, a
/// long `env_args`) or variable-length, ASCII or UTF-8.
fn read_strings(c: &hdf5::Container, path: &Path, name: &str) -> Result<Vec<String>> {
    let td = c
        .dtype()
        .and_then(|t| t.to_descriptor())
        .map_err(|e| h5err(path, &format!("cannot read the type of `{name}`"), e))?;
    let rd = |e| h5err(path, &format!("cannot read `{name}`"), e);
    Ok(match td {
        TypeDescriptor::FixedAscii(n) | TypeDescriptor::FixedUnicode(n) => {
            let unicode = matches!(td, TypeDescriptor::FixedUnicode(_));
            match n {
                0..=16 => fixed_strings::<16>(c, unicode),
                17..=256 => fixed_strings::<256>(c, unicode),
                257..=4096 => fixed_strings::<4096>(c, unicode),
                4097..=MAX_FIXED_STRING => fixed_strings::<MAX_FIXED_STRING>(c, unicode),
                _ => {
                    return Err(Error::dataset(
                        path,
                        format!(
                            "`{name}` holds fixed-length strings of {n} bytes; at most \
                             {MAX_FIXED_STRING} are read"
                        ),
                    ))
                }
            }
            .map_err(rd)?
        }
        TypeDescriptor::VarLenAscii => c
            .read_raw::<VarLenAscii>()
            .map_err(rd)?
            .iter()
            .map(|s| String::from_utf8_lossy(s.as_bytes()).into_owned())
            .collect(),
        TypeDescriptor::VarLenUnicode => c
            .read_raw::<VarLenUnicode>()
            .map_err(rd)?
            .iter()
            .map(|s| s.as_str().to_string())
            .collect(),
        other => {
            return Err(Error::dataset(
                path,
                format!("`{name}` has type {other}, expected strings"),
            ))
        }
    })
}

fn read_masks(file: &hdf5::File, path: &Path) -> Result<BTreeMap<String, Vec<String>>> {
    let mut out = BTreeMap::new();
    let Ok(mask) = file.group("mask") else {
        return Ok(out);
    };
    let names = mask
        .member_names()
        .map_err(|e| h5err(path, "cannot list `mask`", e))?;
    for n in names {
        let full = format!("mask/{n}");
        let ds = mask
            .dataset(&n)
            .map_err(|e| h5err(path, &format!("cannot open `{full}`"), e))?;
        out.insert(n, read_strings(&ds, path, &full)?);
    }
    Ok(out)
}
