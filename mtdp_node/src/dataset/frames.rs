//! Camera frames as the published datasets store them: `uint8`, or floats holding 0..255.
//!
//! diffusion_policy's own PushT replay zarr (`pusht_cchi_v7_replay.zarr`) stores `data/img` as
//! `float32` frames with integer values 0..255; the datasets our collectors and robomimic write
//! hold `uint8`. The readers keep every camera stream as `uint8`: float frames are converted in
//! bounded pieces ([`ReadOptions::piece_bytes`](super::ReadOptions::piece_bytes), at least one
//! storage chunk of time steps, so the whole array is never held as floats), each value rounded
//! half to even.
//!
//! Refused, with the key, the offending value and its index `[step, row, column, channel]`:
//! non-finite values, values outside [0, 255], and float arrays whose maximum is at most 1.0 (a
//! [0, 1]-scaled image, which would otherwise train on black frames).

use std::fmt::Display;
use std::path::Path;

use super::Array;
use crate::{Error, Result};

/// Decoded float bytes per piece by default (64 MiB).
pub const DEFAULT_PIECE_BYTES: usize = 64 << 20;

/// Time steps per piece: as many whole storage chunks (`align` steps each) as fit in `budget`
/// bytes of elements of `elem_bytes`, and at least one chunk.
pub(crate) fn piece_rows(
    row_elems: usize,
    elem_bytes: usize,
    align: usize,
    budget: usize,
) -> usize {
    let row_bytes = row_elems.saturating_mul(elem_bytes).max(1);
    let align = align.max(1);
    let chunks = (budget / row_bytes.saturating_mul(align)).max(1);
    chunks.saturating_mul(align)
}

/// A float element type camera frames may be stored in.
pub(crate) trait FloatSample: Copy + Display + PartialOrd {
    /// The type's name in errors (`float32`).
    const NAME: &'static str;
    fn to_f64(self) -> f64;
}

impl FloatSample for f32 {
    const NAME: &'static str = "float32";
    fn to_f64(self) -> f64 {
        f64::from(self)
    }
}

impl FloatSample for f64 {
    const NAME: &'static str = "float64";
    fn to_f64(self) -> f64 {
        self
    }
}

/// Converts one float camera array, piece by piece, into `uint8` frames.
pub(crate) struct FloatFrames<'a, F: FloatSample> {
    source: &'a Path,
    key: &'a str,
    shape: Vec<usize>,
    /// Elements of `shape`.
    len: usize,
    out: Vec<u8>,
    /// The largest value so far and its flat index.
    max: Option<(F, usize)>,
}

impl<'a, F: FloatSample> FloatFrames<'a, F> {
    /// A conversion of the array `key` of `source` with `shape` `(steps, ...)`; only the `uint8`
    /// output is allocated whole.
    pub(crate) fn new(source: &'a Path, key: &'a str, shape: Vec<usize>) -> Self {
        let len = shape.iter().product();
        Self {
            source,
            key,
            shape,
            len,
            out: Vec::with_capacity(len),
            max: None,
        }
    }

    /// Converts the next elements (row-major, following the previous piece).
    pub(crate) fn push(&mut self, piece: &[F]) -> Result<()> {
        let base = self.out.len();
        if base + piece.len() > self.len {
            return Err(Error::dataset(
                self.source,
                format!(
                    "camera `{}`: read {} values for an array of shape {:?}",
                    self.key,
                    base + piece.len(),
                    self.shape
                ),
            ));
        }
        let mut max = self.max;
        for (i, &v) in piece.iter().enumerate() {
            let x = v.to_f64();
            // NaN fails the range test too
            if !(0.0..=255.0).contains(&x) {
                return Err(self.bad_value(base + i, v));
            }
            if max.is_none_or(|(m, _)| v > m) {
                max = Some((v, base + i));
            }
            // exact: x is in [0, 255] after rounding
            self.out.push(x.round_ties_even() as u8);
        }
        self.max = max;
        Ok(())
    }

    /// The frames, once every element was pushed; refuses a [0, 1]-scaled array.
    pub(crate) fn finish(self) -> Result<Array> {
        let n = self.len;
        if self.out.len() != n {
            return Err(Error::dataset(
                self.source,
                format!(
                    "camera `{}`: read {} of the {n} values of shape {:?}",
                    self.key,
                    self.out.len(),
                    self.shape
                ),
            ));
        }
        if let Some((m, i)) = self.max {
            if m.to_f64() <= 1.0 {
                return Err(Error::dataset(
                    self.source,
                    format!(
                        "camera `{}` is {} with maximum {m} (at index {}): frames scaled to \
                         [0, 1], which would train on black frames; store the frames as 0..255 \
                         (multiply by 255) or as uint8",
                        self.key,
                        F::NAME,
                        self.index(i)
                    ),
                ));
            }
        }
        Array::from_u8(self.shape, self.out)
    }

    fn bad_value(&self, i: usize, v: F) -> Error {
        let what = if v.to_f64().is_finite() {
            format!("the value {v}, outside [0, 255]")
        } else {
            format!("a non-finite value ({v})")
        };
        Error::dataset(
            self.source,
            format!(
                "camera `{}` ({}) has {what} at index {} (step {}): float frames must hold \
                 0..255; fix the frames or store them as uint8",
                self.key,
                F::NAME,
                self.index(i),
                i / self.shape[1..].iter().product::<usize>().max(1)
            ),
        )
    }

    /// The flat index `i` as `[step, ...]`.
    fn index(&self, mut i: usize) -> String {
        let mut idx = vec![0usize; self.shape.len()];
        for (k, &d) in self.shape.iter().enumerate().rev() {
            let d = d.max(1);
            idx[k] = i % d;
            i /= d;
        }
        format!("{idx:?}")
    }
}

/// The refusal of a camera array of another shape or element type. `dtype` is the file's name
/// for its type.
pub(crate) fn unsupported_camera(source: &Path, key: &str, shape: &[usize], dtype: &str) -> Error {
    if shape.len() != 4 {
        Error::dataset(
            source,
            format!(
                "camera `{key}` has shape {shape:?}; expected frames (steps, height, width, 3)"
            ),
        )
    } else {
        Error::dataset(
            source,
            format!(
                "camera `{key}` has data type {dtype}; expected uint8 frames, or float32 / \
                 float64 frames holding 0..255"
            ),
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn convert(shape: Vec<usize>, data: &[f32], piece: usize) -> Result<Array> {
        let p = Path::new("x.zarr");
        let mut c = FloatFrames::<f32>::new(p, "data/img", shape);
        for part in data.chunks(piece.max(1)) {
            c.push(part)?;
        }
        c.finish()
    }

    fn err(r: Result<Array>) -> String {
        match r {
            Ok(_) => panic!("expected an error"),
            Err(e) => e.to_string(),
        }
    }

    #[test]
    fn rounds_half_to_even_in_any_piece_size() {
        let data = [0.0, 0.5, 1.5, 2.5, 3.49, 254.5, 255.0, 17.0];
        for piece in [1, 3, 8] {
            let a = convert(vec![2, 1, 2, 2], &data, piece).unwrap_or_else(|e| panic!("{e}"));
            assert_eq!(a.as_u8(), Some(&[0u8, 0, 2, 2, 3, 254, 255, 17][..]));
        }
    }

    #[test]
    fn refuses_out_of_range_non_finite_and_unit_scaled_frames() {
        let shape = vec![2, 1, 2, 2];
        let mut d = [10.0f32; 8];
        d[5] = 255.5;
        let e = err(convert(shape.clone(), &d, 3));
        for want in [
            "data/img",
            "255.5",
            "[1, 0, 0, 1]",
            "step 1",
            "outside [0, 255]",
        ] {
            assert!(e.contains(want), "`{e}` lacks `{want}`");
        }
        d[5] = -0.25;
        assert!(err(convert(shape.clone(), &d, 8)).contains("-0.25"));
        d[5] = f32::NAN;
        let e = err(convert(shape.clone(), &d, 8));
        assert!(e.contains("non-finite value (NaN)"), "{e}");
        d[5] = f32::INFINITY;
        assert!(err(convert(shape.clone(), &d, 8)).contains("inf"));
        let unit = [0.0, 0.25, 1.0, 0.5, 0.0, 0.0, 0.0, 0.0];
        let e = err(convert(shape, &unit, 2));
        for want in [
            "data/img",
            "float32",
            "maximum 1",
            "[0, 0, 1, 0]",
            "multiply by 255",
        ] {
            assert!(e.contains(want), "`{e}` lacks `{want}`");
        }
    }

    #[test]
    fn pieces_are_whole_chunks_within_the_budget() {
        // 27648 floats per 96x96x3 frame: 110592 bytes
        assert_eq!(piece_rows(27648, 4, 161, 64 << 20), 161 * 3);
        assert_eq!(piece_rows(27648, 4, 1, 64 << 20), 606);
        // one chunk even when it is larger than the budget
        assert_eq!(piece_rows(27648, 4, 1000, 1 << 20), 1000);
        assert_eq!(piece_rows(0, 4, 0, 0), 1);
    }
}
