//! diffusion_policy's replay-buffer zarr, read with the `zarrs` crate.
//!
//! Layout (a directory store, zarr v2 as diffusion_policy writes it with `zarr<3`, usually Blosc
//! lz4 chunks; zarr v3 stores read too): `data/<key>` arrays sharing their first (time) axis, and
//! `meta/episode_ends`, the cumulative end of each episode. PushT has `data/img` (N, 96, 96, 3)
//! uint8, `data/state` (N, 5), `data/keypoint` (N, 9, 2), `data/action` (N, 2).
//!
//! diffusion_policy's own published PushT zarr (`pusht_cchi_v7_replay.zarr`) stores `data/img` as
//! `float32` holding 0..255 (and `data/n_contacts` besides): [`read_with`] reads the camera keys
//! of its [`ReadOptions`] as `uint8` frames whether they are stored as `uint8` or as floats
//! (converted in pieces of whole chunks, see [`super::frames`]).
//!
//! [`read`] loads the keys asked for, `uint8` as bytes and every other numeric type as `f32`, and
//! validates: a missing key, `episode_ends` not strictly increasing or not ending at the arrays'
//! length, arrays of different lengths, and non-finite values, each error naming the file and
//! the key.

use std::collections::BTreeMap;
use std::path::Path;
use std::sync::Arc;

use zarrs::array::data_type as zdt;
use zarrs::array::{Array as ZArray, ArraySubset};
use zarrs::filesystem::FilesystemStore;

use super::frames::{self, FloatFrames, FloatSample};
use super::{check_finite, Array, ReadOptions, ReplayBuffer};
use crate::{Error, Result};

const EPISODE_ENDS: &str = "meta/episode_ends";

type Store = ZArray<FilesystemStore>;

/// Reads `data/<key>` for each of `keys` and `meta/episode_ends` from the zarr at `path`, with no
/// key taken as a camera (`uint8` arrays stay bytes, float ones `f32`).
pub fn read(path: &Path, keys: &[&str]) -> Result<ReplayBuffer> {
    read_with(path, keys, &ReadOptions::default())
}

/// [`read`], the keys in `opts.cameras` read as camera frames: `uint8`, or float 0..255
/// converted to `uint8` (values outside [0, 255], non-finite ones and [0, 1]-scaled arrays are
/// refused, naming the key, the value and its index).
pub fn read_with(path: &Path, keys: &[&str], opts: &ReadOptions) -> Result<ReplayBuffer> {
    let fail = |m: String| Error::dataset(path, m);
    if !path.is_dir() {
        return Err(fail(
            "not a zarr directory store (diffusion_policy's replay buffer is a directory with \
             `data/` and `meta/`)"
                .into(),
        ));
    }
    let store = Arc::new(
        FilesystemStore::new(path).map_err(|e| fail(format!("cannot open the zarr store: {e}")))?,
    );
    let open = |name: &str| -> Result<Store> {
        ZArray::open(store.clone(), &format!("/{name}")).map_err(|e| {
            let (dir, _) = name.rsplit_once('/').unwrap_or(("", name));
            let have = list_arrays(&path.join(dir));
            if have.is_empty() && !path.join(name).exists() {
                fail(format!("missing array `{name}` (`{dir}/` holds no arrays)"))
            } else if !have.iter().any(|h| format!("{dir}/{h}") == name) {
                fail(format!(
                    "missing array `{name}` (`{dir}/` has: {})",
                    have.join(", ")
                ))
            } else {
                fail(format!("cannot open array `{name}`: {e}"))
            }
        })
    };

    let ends_arr = open(EPISODE_ENDS)?;
    let ends = read_ints(&ends_arr, path, EPISODE_ENDS)?;

    let mut arrays = BTreeMap::new();
    let mut n_steps: Option<(String, usize)> = None;
    for &key in keys {
        let name = format!("data/{key}");
        let arr = open(&name)?;
        let a = if opts.is_camera(key) {
            read_camera(&arr, path, &name, opts.piece_bytes)?
        } else {
            read_array(&arr, path, &name)?
        };
        if let Some(v) = a.as_f32() {
            check_finite(path, &name, v, a.row_len(), 0)?;
        }
        match &n_steps {
            Some((first, n)) if *n != a.len() => {
                return Err(fail(format!(
                    "arrays of different lengths: `{first}` has {n} steps, `{name}` has {}",
                    a.len()
                )))
            }
            None => n_steps = Some((name.clone(), a.len())),
            _ => {}
        }
        arrays.insert(key.to_string(), Arc::new(a));
    }
    let ends = super::check_episode_ends(path, EPISODE_ENDS, &ends, n_steps.as_ref())?;
    ReplayBuffer::new(path, arrays, ends)
}

/// The arrays directly under `dir` (zarr v2 `.zarray` or v3 `zarr.json` of node type array).
fn list_arrays(dir: &Path) -> Vec<String> {
    let Ok(rd) = std::fs::read_dir(dir) else {
        return Vec::new();
    };
    let mut out: Vec<String> = rd
        .filter_map(|e| e.ok())
        .filter(|e| {
            let p = e.path();
            p.join(".zarray").is_file()
                || std::fs::read_to_string(p.join("zarr.json"))
                    .map(|s| s.contains("\"array\""))
                    .unwrap_or(false)
        })
        .filter_map(|e| e.file_name().to_str().map(str::to_string))
        .collect();
    out.sort();
    out
}

fn shape_usize(arr: &Store) -> Vec<usize> {
    arr.shape().iter().map(|&d| d as usize).collect()
}

fn retrieve<T: zarrs::array::ElementOwned>(arr: &Store, path: &Path, name: &str) -> Result<Vec<T>> {
    arr.retrieve_array_subset::<Vec<T>>(&arr.subset_all())
        .map_err(|e| Error::dataset(path, format!("cannot read array `{name}`: {e}")))
}

/// Reads any integer or float array as `f64` (exact for the integers a dataset holds).
fn read_f64(arr: &Store, path: &Path, name: &str) -> Result<Option<Vec<f64>>> {
    let dt = arr.data_type();
    macro_rules! conv {
        ($($zt:ty => $rt:ty),*) => {
            $(if dt.is::<$zt>() {
                return Ok(Some(retrieve::<$rt>(arr, path, name)?.into_iter().map(|v| v as f64).collect()));
            })*
        };
    }
    conv!(zdt::Float64DataType => f64, zdt::Float32DataType => f32,
        zdt::Int64DataType => i64, zdt::Int32DataType => i32, zdt::Int16DataType => i16,
        zdt::Int8DataType => i8, zdt::UInt64DataType => u64, zdt::UInt32DataType => u32,
        zdt::UInt16DataType => u16, zdt::UInt8DataType => u8);
    Ok(None)
}

fn unsupported(arr: &Store, path: &Path, name: &str) -> Error {
    Error::dataset(
        path,
        format!(
            "array `{name}` has data type {}, expected an integer or float type",
            arr.data_type()
        ),
    )
}

fn read_ints(arr: &Store, path: &Path, name: &str) -> Result<Vec<i64>> {
    if arr.dimensionality() != 1 {
        return Err(Error::dataset(
            path,
            format!("`{name}` must be 1-D, found shape {:?}", arr.shape()),
        ));
    }
    let v = read_f64(arr, path, name)?.ok_or_else(|| unsupported(arr, path, name))?;
    v.into_iter()
        .enumerate()
        .map(|(i, x)| {
            if x.fract() == 0.0 && x.is_finite() {
                Ok(x as i64)
            } else {
                Err(Error::dataset(
                    path,
                    format!("`{name}`[{i}] = {x} is not an integer"),
                ))
            }
        })
        .collect()
}

fn read_array(arr: &Store, path: &Path, name: &str) -> Result<Array> {
    let shape = shape_usize(arr);
    if shape.is_empty() {
        return Err(Error::dataset(
            path,
            format!("`{name}` is a scalar; expected (steps, ...)"),
        ));
    }
    let dt = arr.data_type();
    if dt.is::<zdt::UInt8DataType>() {
        return Array::from_u8(shape, retrieve::<u8>(arr, path, name)?);
    }
    if dt.is::<zdt::Float32DataType>() {
        return Array::from_f32(shape, retrieve::<f32>(arr, path, name)?);
    }
    let v = read_f64(arr, path, name)?.ok_or_else(|| unsupported(arr, path, name))?;
    Array::from_f32(shape, v.into_iter().map(|x| x as f32).collect())
}

/// A camera stream: `uint8` frames as they are, float frames converted piece by piece.
fn read_camera(arr: &Store, path: &Path, name: &str, piece_bytes: usize) -> Result<Array> {
    let shape = shape_usize(arr);
    let dt = arr.data_type();
    if shape.len() == 4 {
        if dt.is::<zdt::UInt8DataType>() {
            return Array::from_u8(shape, retrieve::<u8>(arr, path, name)?);
        }
        if dt.is::<zdt::Float32DataType>() {
            return float_frames::<f32>(arr, path, name, shape, piece_bytes);
        }
        if dt.is::<zdt::Float64DataType>() {
            return float_frames::<f64>(arr, path, name, shape, piece_bytes);
        }
    }
    Err(frames::unsupported_camera(
        path,
        name,
        &shape,
        &dt.to_string(),
    ))
}

/// Float frames read in pieces of whole chunks of time steps (at most `piece_bytes` of floats
/// unless one chunk is larger) and converted to `uint8`.
fn float_frames<T: FloatSample + zarrs::array::ElementOwned>(
    arr: &Store,
    path: &Path,
    name: &str,
    shape: Vec<usize>,
    piece_bytes: usize,
) -> Result<Array> {
    let n = shape[0];
    let row: usize = shape[1..].iter().product();
    // the chunk grid's steps per chunk (regular grids: every chunk but the last)
    let align = if n == 0 {
        1
    } else {
        arr.chunk_shape(&vec![0; shape.len()])
            .ok()
            .and_then(|c| c.first().map(|d| d.get() as usize))
            .unwrap_or(1)
    };
    let step = frames::piece_rows(row, std::mem::size_of::<T>(), align, piece_bytes);
    let mut conv = FloatFrames::<T>::new(path, name, shape.clone());
    let mut t = 0;
    while t < n {
        let end = (t + step).min(n);
        let ranges: Vec<std::ops::Range<u64>> = std::iter::once(t as u64..end as u64)
            .chain(shape[1..].iter().map(|&d| 0..d as u64))
            .collect();
        let piece = arr
            .retrieve_array_subset::<Vec<T>>(&ArraySubset::new_with_ranges(&ranges))
            .map_err(|e| {
                Error::dataset(
                    path,
                    format!("cannot read steps {t}..{end} of array `{name}`: {e}"),
                )
            })?;
        conv.push(&piece)?;
        t = end;
    }
    conv.finish()
}
