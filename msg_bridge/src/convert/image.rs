//! `sensor_msgs/Image` to the policy's image layout: 3 x H x W (CHW), RGB, `f32` in [0, 1].
//!
//! The source is first center-cropped to the target's aspect ratio (nothing is cropped when the
//! ratios agree), then resampled bilinearly with pixel-center alignment (the convention of
//! OpenCV's `INTER_LINEAR` and PyTorch's `align_corners=False`). A source already of the
//! target size is copied exactly. `mono8` is replicated to three channels; alpha is dropped.

use super::ConvertError;
use crate::msg::sensor_msgs::Image;

/// A CHW image: `data[c * height * width + y * width + x]`, 3 channels (RGB).
#[derive(Clone, Debug, PartialEq)]
pub struct ImageTensor {
    pub data: Vec<f32>,
    pub height: usize,
    pub width: usize,
}

impl ImageTensor {
    pub const CHANNELS: usize = 3;
}

/// Byte offsets of R, G, B inside one pixel, and the bytes per pixel.
fn layout(encoding: &str) -> Result<([usize; 3], usize), ConvertError> {
    Ok(match encoding {
        "rgb8" => ([0, 1, 2], 3),
        "bgr8" => ([2, 1, 0], 3),
        "rgba8" => ([0, 1, 2], 4),
        "bgra8" => ([2, 1, 0], 4),
        "mono8" | "8UC1" => ([0, 0, 0], 1),
        other => return Err(ConvertError::UnknownEncoding(other.to_string())),
    })
}

/// Converts `img` to a `3 x out_h x out_w` RGB image in [0, 1].
pub fn image_to_chw(img: &Image, out_h: usize, out_w: usize) -> Result<ImageTensor, ConvertError> {
    let (rgb, bpp) = layout(&img.encoding)?;
    if img.width == 0 || img.height == 0 {
        return Err(ConvertError::EmptyImage {
            width: img.width,
            height: img.height,
        });
    }
    if out_h == 0 || out_w == 0 {
        return Err(ConvertError::EmptyTarget(out_h, out_w));
    }
    let (w, h, step) = (img.width as usize, img.height as usize, img.step as usize);
    let row = w as u64 * bpp as u64;
    if (step as u64) < row {
        return Err(ConvertError::StepTooSmall {
            step: img.step,
            needed: row,
        });
    }
    let needed = step as u64 * h as u64;
    if (img.data.len() as u64) < needed {
        return Err(ConvertError::DataTooShort {
            len: img.data.len(),
            needed,
        });
    }
    // center crop to the target aspect ratio (in source pixels, possibly fractional)
    let (src_ar, dst_ar) = (w as f64 / h as f64, out_w as f64 / out_h as f64);
    let (crop_w, crop_h) = if src_ar > dst_ar {
        (h as f64 * dst_ar, h as f64)
    } else {
        (w as f64, w as f64 / dst_ar)
    };
    let (x0, y0) = ((w as f64 - crop_w) / 2.0, (h as f64 - crop_h) / 2.0);
    let (sx, sy) = (crop_w / out_w as f64, crop_h / out_h as f64);
    let px = |x: usize, y: usize, c: usize| img.data[y * step + x * bpp + rgb[c]] as f32;
    let plane = out_h * out_w;
    let mut data = vec![0f32; 3 * plane];
    let exact = out_w == w && out_h == h;
    // per-output-column source coordinates, computed once
    let axis = |n_out: usize, start: f64, scale: f64, n_src: usize| -> Vec<(usize, usize, f32)> {
        (0..n_out)
            .map(|i| {
                let s = (start + (i as f64 + 0.5) * scale - 0.5).clamp(0.0, (n_src - 1) as f64);
                let i0 = s.floor() as usize;
                let i1 = (i0 + 1).min(n_src - 1);
                (i0, i1, (s - i0 as f64) as f32)
            })
            .collect()
    };
    let xs = axis(out_w, x0, sx, w);
    let ys = axis(out_h, y0, sy, h);
    for (oy, &(y0i, y1i, fy)) in ys.iter().enumerate() {
        for (ox, &(x0i, x1i, fx)) in xs.iter().enumerate() {
            for c in 0..3 {
                let v = if exact {
                    px(ox, oy, c)
                } else {
                    let top = px(x0i, y0i, c) * (1.0 - fx) + px(x1i, y0i, c) * fx;
                    let bot = px(x0i, y1i, c) * (1.0 - fx) + px(x1i, y1i, c) * fx;
                    top * (1.0 - fy) + bot * fy
                };
                data[c * plane + oy * out_w + ox] = v / 255.0;
            }
        }
    }
    Ok(ImageTensor {
        data,
        height: out_h,
        width: out_w,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn image(
        w: u32,
        h: u32,
        enc: &str,
        bpp: u32,
        pad: u32,
        f: impl Fn(u32, u32) -> Vec<u8>,
    ) -> Image {
        let step = w * bpp + pad;
        let mut data = Vec::new();
        for y in 0..h {
            for x in 0..w {
                data.extend(f(x, y));
            }
            data.extend(std::iter::repeat_n(0xEE, pad as usize));
        }
        Image {
            height: h,
            width: w,
            encoding: enc.into(),
            step,
            data,
            ..Default::default()
        }
    }

    #[test]
    fn encodings_give_the_same_rgb() {
        let rgb = |x: u32, y: u32| [(x * 10) as u8, (y * 20) as u8, 255u8];
        let a = image(3, 2, "rgb8", 3, 0, |x, y| rgb(x, y).to_vec());
        let b = image(3, 2, "bgr8", 3, 5, |x, y| {
            let p = rgb(x, y);
            vec![p[2], p[1], p[0]]
        });
        let c = image(3, 2, "rgba8", 4, 2, |x, y| {
            let p = rgb(x, y);
            vec![p[0], p[1], p[2], 7]
        });
        let d = image(3, 2, "bgra8", 4, 0, |x, y| {
            let p = rgb(x, y);
            vec![p[2], p[1], p[0], 7]
        });
        let ta = image_to_chw(&a, 2, 3).unwrap();
        for m in [&b, &c, &d] {
            assert_eq!(image_to_chw(m, 2, 3).unwrap(), ta);
        }
        // pixel (x=2, y=1): R = 20/255 (channel 0), G = 20/255, B = 1
        assert_eq!(ta.data[5], 20.0 / 255.0);
        assert_eq!(ta.data[6 + 5], 20.0 / 255.0);
        assert_eq!(ta.data[12 + 5], 1.0);
        assert_eq!(ta.data[1], 10.0 / 255.0);
    }

    #[test]
    fn mono_is_replicated() {
        let m = image(2, 2, "mono8", 1, 3, |x, y| vec![(x + 2 * y) as u8 * 51]);
        let t = image_to_chw(&m, 2, 2).unwrap();
        for c in 0..3 {
            assert_eq!(&t.data[c * 4..c * 4 + 4], &[0.0, 0.2, 0.4, 0.6]);
        }
    }

    #[test]
    fn downscale_and_center_crop() {
        // 4x2 source, target 1x1: crop the central 2x2, average its 4 pixels
        let img = image(4, 2, "mono8", 1, 0, |x, _| {
            vec![[0u8, 100, 200, 255][x as usize]]
        });
        let t = image_to_chw(&img, 1, 1).unwrap();
        assert!((t.data[0] - 150.0 / 255.0).abs() < 1e-6, "{}", t.data[0]);
        // 2x upscale of a 2-pixel ramp: 0, 0.25, 0.75, 1 (pixel-center alignment, edge clamp)
        let img = image(2, 1, "mono8", 1, 0, |x, _| {
            vec![if x == 0 { 0 } else { 255 }]
        });
        let t = image_to_chw(&img, 1, 4).unwrap();
        // target aspect 4:1 is wider than 2:1 -> crop rows to 0.5 px high; values along x:
        let want = [0.0, 0.25, 0.75, 1.0];
        for (g, w) in t.data[..4].iter().zip(want) {
            assert!((g - w).abs() < 1e-6, "{:?}", &t.data[..4]);
        }
    }

    #[test]
    fn bad_images_are_rejected() {
        let ok = image(4, 4, "rgb8", 3, 0, |_, _| vec![1, 2, 3]);
        let mut bad = ok.clone();
        bad.encoding = "yuv422".into();
        assert_eq!(
            image_to_chw(&bad, 4, 4),
            Err(ConvertError::UnknownEncoding("yuv422".into()))
        );
        let mut bad = ok.clone();
        bad.data.truncate(47);
        assert!(matches!(
            image_to_chw(&bad, 4, 4),
            Err(ConvertError::DataTooShort {
                len: 47,
                needed: 48
            })
        ));
        let mut bad = ok.clone();
        bad.step = 11;
        assert!(matches!(
            image_to_chw(&bad, 4, 4),
            Err(ConvertError::StepTooSmall {
                step: 11,
                needed: 12
            })
        ));
        let mut bad = ok.clone();
        bad.width = 0;
        assert!(matches!(
            image_to_chw(&bad, 4, 4),
            Err(ConvertError::EmptyImage { .. })
        ));
        assert!(matches!(
            image_to_chw(&ok, 0, 4),
            Err(ConvertError::EmptyTarget(0, 4))
        ));
    }
}
