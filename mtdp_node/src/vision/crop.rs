//! Crops and resizing of image batches (N, C, H, W).
//!
//! - [`random_crop`]: training augmentation, an independent uniformly drawn window per image
//!   (top in `0..=H-h`, left in `0..=W-w`, as torchvision's `RandomCrop`), from the caller's RNG.
//! - [`center_crop`]: evaluation; top `(H-h)/2`, left `(W-w)/2`, rounded as
//!   [`CenterRounding`] says: down (our own training's convention), or half to even as
//!   torchvision's `CenterCrop` does (`int(round((H - h) / 2))`, what LeRobot and
//!   diffusion_policy evaluate with). The two differ only when `(H-h)/2` is an odd number plus
//!   one half (`H-h` = 3, 7, 11, ...).
//! - [`resize`]: separable resampling by two small matrices (`R_h · x · R_wᵀ`), bilinear
//!   (PyTorch `interpolate(mode="bilinear", align_corners=False)`, no antialias), bilinear with
//!   antialiasing (torchvision's `Resize` on tensors, `antialias=True`: the triangle filter
//!   widened by the shrink factor, as PIL does) or area (exact box filter with fractional
//!   overlaps, like OpenCV's `INTER_AREA` when shrinking; integer factors equal average
//!   pooling).
//! - [`fit`]: what a camera whose image size differs from the checkpoint's needs: the largest
//!   centered window with the target aspect ratio ([`center_crop_to_aspect`]), then [`resize`].
//!
//! Crops are views (`narrow`), not copies; all functions are differentiable.

use candle_core::{DType, Tensor};
use rand::Rng;

use crate::{Error, Result};

/// How [`resize`] interpolates.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum ResizeMode {
    /// Bilinear, half-pixel centers (PyTorch `align_corners=False`), no antialiasing.
    Bilinear,
    /// Box filter over the exact source footprint of each output pixel (best when shrinking).
    #[default]
    Area,
    /// Bilinear with antialiasing: torchvision's `Resize(interpolation=BILINEAR,
    /// antialias=True)` (PyTorch's `_upsample_bilinear2d_aa`). When enlarging it equals
    /// [`ResizeMode::Bilinear`].
    BilinearAntialias,
}

/// How [`center_crop_with`] rounds an odd margin.
#[derive(serde::Serialize, serde::Deserialize, Clone, Copy, Debug, PartialEq, Eq, Default)]
#[serde(rename_all = "snake_case")]
pub enum CenterRounding {
    /// `(H - h) / 2` rounded down.
    #[default]
    Floor,
    /// `round((H - h) / 2)` with ties to even, as torchvision's `CenterCrop`.
    HalfEven,
}

impl CenterRounding {
    /// The offset of a centered window of `n` in `n_in`.
    pub fn offset(self, n_in: usize, n: usize) -> usize {
        let m = n_in.saturating_sub(n);
        match self {
            CenterRounding::Floor => m / 2,
            // m / 2 is a tie exactly when m is odd: round to the even neighbour.
            CenterRounding::HalfEven if !m.is_multiple_of(2) => {
                let down = m / 2;
                if down.is_multiple_of(2) {
                    down
                } else {
                    down + 1
                }
            }
            CenterRounding::HalfEven => m / 2,
        }
    }
}

fn dims(x: &Tensor, what: &str) -> Result<(usize, usize, usize, usize)> {
    x.dims4().map_err(|_| {
        Error::input(format!(
            "{what} expects images (N, C, H, W), got {:?}",
            x.shape()
        ))
    })
}

fn check_fits(h_in: usize, w_in: usize, h: usize, w: usize, what: &str) -> Result<()> {
    if h == 0 || w == 0 || h > h_in || w > w_in {
        return Err(Error::input(format!(
            "{what}: cannot crop {h}x{w} from {h_in}x{w_in} images"
        )));
    }
    Ok(())
}

/// Top-left corner of the center crop of (h, w) from (h_in, w_in), rounded down.
pub fn center_offsets(h_in: usize, w_in: usize, h: usize, w: usize) -> (usize, usize) {
    (
        CenterRounding::Floor.offset(h_in, h),
        CenterRounding::Floor.offset(w_in, w),
    )
}

/// Center crop (N, C, H, W) -> (N, C, h, w), odd margins rounded down.
pub fn center_crop(x: &Tensor, h: usize, w: usize) -> Result<Tensor> {
    center_crop_with(x, h, w, CenterRounding::Floor)
}

/// Center crop (N, C, H, W) -> (N, C, h, w) with the given rounding of odd margins.
pub fn center_crop_with(
    x: &Tensor,
    h: usize,
    w: usize,
    rounding: CenterRounding,
) -> Result<Tensor> {
    let (_, _, h_in, w_in) = dims(x, "center_crop")?;
    check_fits(h_in, w_in, h, w, "center_crop")?;
    if (h, w) == (h_in, w_in) {
        return Ok(x.clone());
    }
    let (top, left) = (rounding.offset(h_in, h), rounding.offset(w_in, w));
    Ok(x.narrow(2, top, h)?.narrow(3, left, w)?)
}

/// Random crop (N, C, H, W) -> (N, C, h, w), one window per image, drawn from `rng` in image
/// order (top first, then left): the same seed gives the same crops.
pub fn random_crop<R: Rng + ?Sized>(x: &Tensor, h: usize, w: usize, rng: &mut R) -> Result<Tensor> {
    let (n, _, h_in, w_in) = dims(x, "random_crop")?;
    check_fits(h_in, w_in, h, w, "random_crop")?;
    if (h, w) == (h_in, w_in) {
        return Ok(x.clone());
    }
    let crops = (0..n)
        .map(|i| {
            let top = rng.gen_range(0..=h_in - h);
            let left = rng.gen_range(0..=w_in - w);
            Ok(x.narrow(0, i, 1)?.narrow(2, top, h)?.narrow(3, left, w)?)
        })
        .collect::<Result<Vec<_>>>()?;
    Ok(Tensor::cat(&crops, 0)?)
}

/// The largest centered window of aspect ratio h:w (the crop [`fit`] makes before resizing).
pub fn center_crop_to_aspect(x: &Tensor, h: usize, w: usize) -> Result<Tensor> {
    let (_, _, h_in, w_in) = dims(x, "center_crop_to_aspect")?;
    if h == 0 || w == 0 || h_in == 0 || w_in == 0 {
        return Err(Error::input(format!(
            "center_crop_to_aspect: bad sizes {h_in}x{w_in} -> {h}x{w}"
        )));
    }
    // Compare h_in/w_in with h/w in integers.
    let (ch, cw) = if h_in * w > h * w_in {
        // too tall: keep the width
        (((w_in * h) as f64 / w as f64).round() as usize, w_in)
    } else {
        (h_in, ((h_in * w) as f64 / h as f64).round() as usize)
    };
    center_crop(x, ch.clamp(1, h_in), cw.clamp(1, w_in))
}

/// Center crop to the aspect ratio of (h, w), then resize to (h, w).
pub fn fit(x: &Tensor, h: usize, w: usize, mode: ResizeMode) -> Result<Tensor> {
    resize(&center_crop_to_aspect(x, h, w)?, h, w, mode)
}

/// Resize (N, C, H, W) -> (N, C, h, w).
pub fn resize(x: &Tensor, h: usize, w: usize, mode: ResizeMode) -> Result<Tensor> {
    let (_, _, h_in, w_in) = dims(x, "resize")?;
    if h == 0 || w == 0 || h_in == 0 || w_in == 0 {
        return Err(Error::input(format!(
            "resize: bad sizes {h_in}x{w_in} -> {h}x{w}"
        )));
    }
    let mut y = x.clone();
    if w != w_in {
        let rw = resample_matrix(w_in, w, mode, x.dtype(), x.device())?; // (w, W)
        y = y.broadcast_matmul(&rw.t()?)?;
    }
    if h != h_in {
        let rh = resample_matrix(h_in, h, mode, x.dtype(), x.device())?; // (h, H)
        y = rh.broadcast_matmul(&y)?;
    }
    Ok(y)
}

/// The (n_out, n_in) matrix whose rows are the 1-D interpolation weights.
pub fn resample_matrix(
    n_in: usize,
    n_out: usize,
    mode: ResizeMode,
    dtype: DType,
    device: &candle_core::Device,
) -> Result<Tensor> {
    let mut m = vec![0f64; n_out * n_in];
    let scale = n_in as f64 / n_out as f64;
    for i in 0..n_out {
        let row = &mut m[i * n_in..(i + 1) * n_in];
        match mode {
            ResizeMode::Bilinear => {
                let src = ((i as f64 + 0.5) * scale - 0.5).max(0.0);
                let i0 = (src.floor() as usize).min(n_in - 1);
                let i1 = (i0 + 1).min(n_in - 1);
                let l1 = src - i0 as f64;
                row[i0] += 1.0 - l1;
                row[i1] += l1;
            }
            ResizeMode::BilinearAntialias => {
                // The triangle filter, widened by the shrink factor (support 1 when enlarging);
                // taps are the source pixels whose centers fall inside the support, weights
                // renormalized to sum to 1 (PyTorch's `_compute_indices_weights_aa`).
                let support = scale.max(1.0);
                let inv = 1.0 / support;
                let center = scale * (i as f64 + 0.5);
                let lo = ((center - support + 0.5).trunc().max(0.0)) as usize;
                let hi = ((center + support + 0.5).trunc() as usize).min(n_in);
                let mut total = 0.0;
                for (j, r) in row.iter_mut().enumerate().take(hi).skip(lo) {
                    let d = ((j as f64 - center + 0.5) * inv).abs();
                    let wgt = if d < 1.0 { 1.0 - d } else { 0.0 };
                    *r = wgt;
                    total += wgt;
                }
                if total > 0.0 {
                    for r in row.iter_mut().take(hi).skip(lo) {
                        *r /= total;
                    }
                }
            }
            ResizeMode::Area => {
                let (lo, hi) = (i as f64 * scale, (i + 1) as f64 * scale);
                let first = lo.floor() as usize;
                let last = (hi.ceil() as usize).min(n_in);
                for (j, r) in row.iter_mut().enumerate().take(last).skip(first) {
                    let overlap = (hi.min(j as f64 + 1.0) - lo.max(j as f64)).max(0.0);
                    *r = overlap / scale;
                }
            }
        }
    }
    let m: Vec<f32> = m.into_iter().map(|v| v as f32).collect();
    Ok(Tensor::from_vec(m, (n_out, n_in), device)?.to_dtype(dtype)?)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn half_even_rounding_matches_python_round() {
        // int(round(m / 2)) in Python for margins 0..12
        let python = [0, 0, 1, 2, 2, 2, 3, 4, 4, 4, 5, 6, 6];
        for (m, want) in python.iter().enumerate() {
            assert_eq!(
                CenterRounding::HalfEven.offset(10 + m, 10),
                *want,
                "margin {m}"
            );
            assert_eq!(
                CenterRounding::Floor.offset(10 + m, 10),
                m / 2,
                "margin {m}"
            );
        }
    }

    #[test]
    fn antialiased_bilinear_rows_sum_to_one_and_equal_bilinear_when_enlarging() {
        let dev = candle_core::Device::Cpu;
        for (n_in, n_out) in [(96, 84), (100, 37), (5, 2), (7, 13)] {
            let m = resample_matrix(n_in, n_out, ResizeMode::BilinearAntialias, DType::F64, &dev)
                .unwrap()
                .to_vec2::<f64>()
                .unwrap();
            // the matrix is built in f64 and stored as f32
            for row in &m {
                assert!((row.iter().sum::<f64>() - 1.0).abs() < 1e-6);
                assert!(row.iter().all(|w| *w >= 0.0));
            }
            if n_out > n_in {
                let plain = resample_matrix(n_in, n_out, ResizeMode::Bilinear, DType::F64, &dev)
                    .unwrap()
                    .to_vec2::<f64>()
                    .unwrap();
                for (a, b) in m.iter().zip(&plain) {
                    for (x, y) in a.iter().zip(b) {
                        assert!((x - y).abs() < 1e-6);
                    }
                }
            }
        }
        // halving: each output is the triangle over 4 taps (1, 3, 3, 1) / 8 inside the image
        let m = resample_matrix(8, 4, ResizeMode::BilinearAntialias, DType::F64, &dev)
            .unwrap()
            .to_vec2::<f64>()
            .unwrap();
        let want = [0.125, 0.375, 0.375, 0.125];
        for (x, w) in m[1][1..5].iter().zip(want) {
            assert!((x - w).abs() < 1e-12, "{:?}", m[1]);
        }
    }
}
