//! Camera frames in, encoder input out: interleaved 8-bit pixels (a `sensor_msgs/Image`'s
//! `data`) -> (1, 3, H, W) f32 in [0, 1], then [`fit`] to the size a camera of the checkpoint
//! expects.

use candle_core::{Device, Tensor};

use super::crop::{fit, ResizeMode};
use crate::config::CameraSpec;
use crate::{Error, Result};

/// Pixel layouts accepted by [`frame_to_tensor`] (ROS `sensor_msgs/Image` encoding names).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PixelFormat {
    Rgb8,
    Bgr8,
    Rgba8,
    Bgra8,
    /// One channel, copied to R, G and B.
    Mono8,
}

impl PixelFormat {
    /// From a ROS encoding string (`rgb8`, `bgr8`, `rgba8`, `bgra8`, `mono8`).
    pub fn from_ros(encoding: &str) -> Result<Self> {
        Ok(match encoding {
            "rgb8" => Self::Rgb8,
            "bgr8" => Self::Bgr8,
            "rgba8" => Self::Rgba8,
            "bgra8" => Self::Bgra8,
            "mono8" | "8UC1" => Self::Mono8,
            other => {
                return Err(Error::Unknown {
                    kind: "image encoding",
                    name: other.to_string(),
                    expected: "rgb8, bgr8, rgba8, bgra8, mono8".into(),
                })
            }
        })
    }

    /// Bytes per pixel.
    pub fn channels(self) -> usize {
        match self {
            Self::Rgb8 | Self::Bgr8 => 3,
            Self::Rgba8 | Self::Bgra8 => 4,
            Self::Mono8 => 1,
        }
    }

    /// Byte offsets of R, G and B within a pixel.
    fn rgb_offsets(self) -> [usize; 3] {
        match self {
            Self::Rgb8 | Self::Rgba8 => [0, 1, 2],
            Self::Bgr8 | Self::Bgra8 => [2, 1, 0],
            Self::Mono8 => [0, 0, 0],
        }
    }
}

/// Interleaved rows of `height` x `width` pixels (`step` bytes per row, at least
/// `width * channels`) -> (1, 3, height, width) f32 in [0, 1], RGB order.
pub fn frame_to_tensor(
    data: &[u8],
    height: usize,
    width: usize,
    step: usize,
    format: PixelFormat,
    device: &Device,
) -> Result<Tensor> {
    let ch = format.channels();
    if height == 0 || width == 0 || step < width * ch {
        return Err(Error::input(format!(
            "image {height}x{width} with {ch} bytes per pixel: bad size or row step {step}"
        )));
    }
    let needed = (height - 1) * step + width * ch;
    if data.len() < needed {
        return Err(Error::input(format!(
            "image {height}x{width} (step {step}) needs {needed} bytes, got {}",
            data.len()
        )));
    }
    let plane = height * width;
    let mut out = vec![0f32; 3 * plane];
    let offsets = format.rgb_offsets();
    for y in 0..height {
        let row = &data[y * step..y * step + width * ch];
        for (x, px) in row.chunks_exact(ch).enumerate() {
            for (c, &o) in offsets.iter().enumerate() {
                out[c * plane + y * width + x] = px[o] as f32 / 255.0;
            }
        }
    }
    Ok(Tensor::from_vec(out, (1, 3, height, width), device)?)
}

/// Brings images (N, 3, H, W) to `camera`'s configured size: unchanged when they already have
/// it, else center crop to its aspect ratio and resize ([`fit`]).
pub fn fit_to_camera(images: &Tensor, camera: &CameraSpec, mode: ResizeMode) -> Result<Tensor> {
    let (_, _, h, w) = images.dims4().map_err(|_| {
        Error::input(format!(
            "camera `{}`: expected images (N, 3, H, W), got {:?}",
            camera.name,
            images.shape()
        ))
    })?;
    if (h, w) == (camera.height, camera.width) {
        return Ok(images.clone());
    }
    fit(images, camera.height, camera.width, mode)
}
