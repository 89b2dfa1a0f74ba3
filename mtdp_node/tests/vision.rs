//! The image encoder: ResNet-18 parity with torchvision (fixture `resnet18_gn.safetensors`),
//! crops and resizing, the SpatialSoftmax head, the observation encoder's layout, and the
//! backward pass.

use std::collections::{BTreeMap, HashMap};
use std::path::PathBuf;

use anyhow::{Context, Result};
use candle_core::{DType, Device, Tensor, Var};
use candle_nn::{VarBuilder, VarMap};
use rand::rngs::StdRng;
use rand::SeedableRng;

use mtdp::config::{CameraSpec, LowDimSpec, ObsSpec};
use mtdp::vision::conv::Conv2d;
use mtdp::vision::crop::{
    center_crop, center_crop_to_aspect, fit, random_crop, resample_matrix, resize, ResizeMode,
};
use mtdp::vision::group_norm::GroupNorm;
use mtdp::vision::resnet::{feature_map_size, max_pool_3x3_s2};
use mtdp::vision::spatial_softmax::SpatialSoftmax;
use mtdp::vision::{ObsEncoder, PoolHead, ResNet18, VisionConfig, VisionNorm};

fn fixture(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures")
        .join(name)
}

/// The fixture's keys (sorted state_dict order) with shapes, its tensors, and the weights its
/// metadata formula describes.
struct ResnetFixture {
    keys: Vec<(String, Vec<usize>)>,
    tensors: HashMap<String, Tensor>,
    weights: HashMap<String, Tensor>,
}

fn resnet_fixture() -> Result<ResnetFixture> {
    let path = fixture("resnet18_gn.safetensors");
    let bytes = std::fs::read(&path).with_context(|| format!("reading {}", path.display()))?;
    let (_, meta) = safetensors::SafeTensors::read_metadata(&bytes)?;
    let md = meta.metadata().clone().context("fixture has no metadata")?;
    let keys: Vec<(String, Vec<usize>)> =
        serde_json::from_str(md.get("keys").context("metadata `keys`")?)?;
    let tensors = candle_core::safetensors::load_buffer(&bytes, &Device::Cpu)?;
    let mut weights = HashMap::new();
    for (i, (key, shape)) in keys.iter().enumerate() {
        let numel: usize = shape.iter().product();
        let fan_in: usize = shape[1..].iter().product();
        let data: Vec<f32> = (0..numel)
            .map(|j| {
                let w = (0.37 * j as f64 + 1.3 * i as f64).sin();
                let v = if shape.len() == 1 {
                    if key.ends_with(".weight") {
                        1.0 + 0.1 * w
                    } else {
                        0.05 * w
                    }
                } else {
                    w * (3.0 / fan_in as f64).sqrt()
                };
                v as f32
            })
            .collect();
        weights.insert(
            key.clone(),
            Tensor::from_vec(data, shape.as_slice(), &Device::Cpu)?,
        );
    }
    Ok(ResnetFixture {
        keys,
        tensors,
        weights,
    })
}

fn max_rel_err(a: &Tensor, reference: &Tensor) -> Result<f32> {
    let a = a.flatten_all()?.to_vec1::<f32>()?;
    let r = reference.flatten_all()?.to_vec1::<f32>()?;
    anyhow::ensure!(a.len() == r.len(), "sizes {} vs {}", a.len(), r.len());
    Ok(a.iter()
        .zip(&r)
        .map(|(x, y)| (x - y).abs() / y.abs().max(1.0))
        .fold(0.0, f32::max))
}

fn mean_abs_diff(a: &Tensor, b: &Tensor) -> Result<f32> {
    Ok((a - b)?.abs()?.mean_all()?.to_scalar::<f32>()?)
}

/// Parity with torchvision (the fixture's PyTorch output).
///
/// The fixture's weights (sines of the flat index) make the network extremely ill-conditioned:
/// its convolutions cancel almost exactly, and a relative input perturbation of 1e-7 (below
/// one f32 ulp) moves the exact output by ~1.6e-3 relative (see
/// `resnet18_fixture_is_ill_conditioned`). f32 rounding, whose pattern depends on the
/// summation order of each convolution, therefore moves the output by several 1e-2 relative, in
/// PyTorch as here. So:
/// - the network evaluated in f64 (rounding negligible) is compared with PyTorch's f32 output:
///   their difference is PyTorch's own rounding, measured 3.8e-2 max relative / 7.6e-3 mean
///   absolute; bound 6e-2 / 1.2e-2;
/// - the f32 paths (eval: fused kernels; train: composed GroupNorm and max pool) are
///   compared with PyTorch and with the f64 evaluation under bounds ~1.5x their measured
///   errors (against PyTorch: eval 8.4e-2 / 1.6e-2, train 9.3e-2 / 1.7e-2; candle's own
///   conv2d gave 3.0e-2 / 6.6e-3: the spread is summation order, nothing else).
///
/// The 1e-4 tolerance is out of reach of any f32 implementation that does not repeat PyTorch's
/// summation order. Structural mistakes are far outside these bounds (GroupNorm eps 1e-6 in
/// place of 1e-5 alone gives a mean error of 0.1; wrong weights or layers give O(1)).
#[test]
fn resnet18_gn_matches_torchvision() -> Result<()> {
    let fx = resnet_fixture()?;
    let image = &fx.tensors["input.image"];
    let reference = &fx.tensors["output"];
    assert_eq!(image.dims(), &[2, 3, 84, 84]);
    let w64 = fx
        .weights
        .iter()
        .map(|(k, v)| Ok((k.clone(), v.to_dtype(DType::F64)?)))
        .collect::<Result<HashMap<_, _>>>()?;
    let net64 = ResNet18::new(
        VisionNorm::GroupNorm,
        VarBuilder::from_tensors(w64, DType::F64, &Device::Cpu),
    )?;
    let out64 = net64
        .forward_t(&image.to_dtype(DType::F64)?, false)?
        .to_dtype(DType::F32)?;
    let err = max_rel_err(&out64, reference)?;
    let mean = mean_abs_diff(&out64, reference)?;
    println!("resnet18_gn parity, f64 network vs PyTorch: max err {err:.3e}, mean abs {mean:.3e}");
    assert!(err <= 6e-2 && mean <= 1.2e-2, "f64: {err} / {mean}");

    let vb = VarBuilder::from_tensors(fx.weights.clone(), DType::F32, &Device::Cpu);
    let net = ResNet18::new(VisionNorm::GroupNorm, vb)?;
    for train in [false, true] {
        let out = net.forward_t(image, train)?;
        assert_eq!(out.dims(), &[2, 512]);
        let err = max_rel_err(&out, reference)?;
        let mean = mean_abs_diff(&out, reference)?;
        let err64 = max_rel_err(&out, &out64)?;
        let mean64 = mean_abs_diff(&out, &out64)?;
        println!(
            "resnet18_gn parity, f32 train={train}: vs PyTorch max err {err:.3e}, mean abs \
             {mean:.3e}; vs f64 max err {err64:.3e}, mean abs {mean64:.3e}"
        );
        assert!(
            err <= 0.15 && mean <= 2.5e-2,
            "train={train}: {err} / {mean}"
        );
        assert!(
            err64 <= 0.15 && mean64 <= 2.5e-2,
            "train={train}: {err64} / {mean64}"
        );
    }
    // The feature map the heads see.
    let fmap = net.forward_features(image, false)?;
    assert_eq!(fmap.dims(), &[2, 512, 3, 3]);
    assert_eq!(feature_map_size(84, 84), (3, 3));
    Ok(())
}

/// Why the parity bound is loose: in exact-ish (f64) arithmetic, a sub-ulp relative change of
/// the input (1e-7) already moves the fixture network's output by more than 1e-4 relative.
#[test]
fn resnet18_fixture_is_ill_conditioned() -> Result<()> {
    let fx = resnet_fixture()?;
    let w64 = fx
        .weights
        .iter()
        .map(|(k, v)| Ok((k.clone(), v.to_dtype(DType::F64)?)))
        .collect::<Result<HashMap<_, _>>>()?;
    let net = ResNet18::new(
        VisionNorm::GroupNorm,
        VarBuilder::from_tensors(w64, DType::F64, &Device::Cpu),
    )?;
    let x = fx.tensors["input.image"].to_dtype(DType::F64)?;
    // deterministic +-1e-7 relative perturbation
    let n = x.elem_count();
    let signs: Vec<f64> = (0..n)
        .map(|i| if (i * 7919) % 13 < 6 { 1e-7 } else { -1e-7 })
        .collect();
    let xp = (&x * (Tensor::from_vec(signs, x.dims(), &Device::Cpu)? + 1.0)?)?;
    let a = net.forward_t(&x, false)?.to_dtype(DType::F32)?;
    let b = net.forward_t(&xp, false)?.to_dtype(DType::F32)?;
    let change = max_rel_err(&b, &a)?;
    println!("1e-7 input perturbation moves the f64 output by {change:.3e} (max rel)");
    assert!(change > 1e-4, "{change}");
    Ok(())
}

#[test]
fn resnet18_names_and_shapes_are_torchvision_state_dict() -> Result<()> {
    let fx = resnet_fixture()?;
    let varmap = VarMap::new();
    let vb = VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu);
    ResNet18::new(VisionNorm::GroupNorm, vb)?;
    let ours: BTreeMap<String, Vec<usize>> = varmap
        .data()
        .lock()
        .map_err(|_| anyhow::anyhow!("poisoned"))?
        .iter()
        .map(|(k, v)| (k.clone(), v.dims().to_vec()))
        .collect();
    let theirs: BTreeMap<String, Vec<usize>> = fx.keys.into_iter().collect();
    assert_eq!(ours, theirs);
    Ok(())
}

#[test]
fn resnet18_train_path_equals_eval_on_non_square_images() -> Result<()> {
    let dev = Device::Cpu;
    let net = ResNet18::new(
        VisionNorm::GroupNorm,
        VarBuilder::from_varmap(&VarMap::new(), DType::F32, &dev),
    )?;
    let x = Tensor::rand(0f32, 1.0, (2, 3, 48, 40), &dev)?;
    let a = net.forward_features(&x, false)?;
    let b = net.forward_features(&x, true)?;
    assert_eq!(a.dims(), &[2, 512, 2, 2]);
    assert_eq!(feature_map_size(48, 40), (2, 2));
    let d = (a - b)?.abs()?.max_all()?.to_scalar::<f32>()?;
    assert!(d < 1e-5, "{d}");
    Ok(())
}

#[test]
fn conv_inference_path_equals_candle_conv2d() -> Result<()> {
    let dev = Device::Cpu;
    let vm = VarMap::new();
    let vb = VarBuilder::from_varmap(&vm, DType::F32, &dev);
    // (c_in, c_out, kernel, stride, padding, h, w): the ResNet's convolutions, odd sizes too
    let cases = [
        (3, 16, 7, 2, 3, 23, 18),
        (16, 16, 3, 1, 1, 9, 7),
        (16, 32, 3, 2, 1, 9, 8),
        (16, 32, 1, 2, 0, 9, 8),
        (8, 8, 3, 1, 1, 1, 1),
    ];
    for (i, &(ci, co, k, s, p, h, w)) in cases.iter().enumerate() {
        let conv = Conv2d::new(ci, co, k, s, p, vb.pp(format!("c{i}")))?;
        // a non-contiguous input: a window of a larger batch
        let big = Tensor::randn(0f32, 1.0, (3, ci, h + 3, w + 2), &dev)?;
        let x = big.narrow(0, 1, 2)?.narrow(2, 2, h)?.narrow(3, 1, w)?;
        let fast = conv.forward_t(&x, false)?;
        let reference = x.conv2d(&conv.weight, p, s, 1, 1)?;
        assert_eq!(fast.dims(), reference.dims());
        let scale = reference.abs()?.max_all()?.to_scalar::<f32>()?.max(1.0);
        let d = (fast - &reference)?.abs()?.max_all()?.to_scalar::<f32>()?;
        assert!(d <= 1e-5 * scale, "case {i}: {d} (scale {scale})");
        // batch 1 takes the plain matmul branch
        let one = conv.forward_t(&x.narrow(0, 1, 1)?, false)?;
        let d = (one - reference.narrow(0, 1, 1)?)?
            .abs()?
            .max_all()?
            .to_scalar::<f32>()?;
        assert!(d <= 1e-5 * scale, "case {i}, batch 1: {d}");

        // Training path: same values, and the gradients (im2col's backward is col2im) equal
        // candle conv2d's. candle's backward needs equal H / W remainders: pad like forward_t.
        let xv = Var::from_tensor(&x.contiguous()?)?;
        let wv = Var::from_tensor(&conv.weight)?;
        let trained = Conv2d {
            weight: wv.as_tensor().clone(),
            stride: s,
            padding: p,
        };
        let y = trained.forward_t(xv.as_tensor(), true)?;
        let probe = Tensor::randn(0f32, 1.0, y.dims(), &dev)?;
        let g = (&y * &probe)?.sum_all()?.backward()?;
        let rem = |n: usize| (n + 2 * p - k) % s;
        let r = rem(h).max(rem(w));
        let xp = xv
            .as_tensor()
            .pad_with_zeros(2, 0, r - rem(h))?
            .pad_with_zeros(3, 0, r - rem(w))?;
        let y_ref = xp.conv2d(wv.as_tensor(), p, s, 1, 1)?;
        let d = (&y - &y_ref)?.abs()?.max_all()?.to_scalar::<f32>()?;
        assert!(d <= 1e-5 * scale, "case {i}, train forward: {d}");
        let g_ref = (&y_ref * &probe)?.sum_all()?.backward()?;
        for (what, t) in [("input", xv.as_tensor()), ("weight", wv.as_tensor())] {
            let a = g.get(t).context("gradient")?;
            let b = g_ref.get(t).context("reference gradient")?;
            let scale = b.abs()?.max_all()?.to_scalar::<f32>()?.max(1.0);
            let d = (a - b)?.abs()?.max_all()?.to_scalar::<f32>()?;
            assert!(
                d <= 1e-5 * scale,
                "case {i}, {what} gradient: {d} (scale {scale})"
            );
        }
    }
    Ok(())
}

#[test]
fn fused_group_norm_equals_composed() -> Result<()> {
    let dev = Device::Cpu;
    let mut ts = HashMap::new();
    let c = 32;
    ts.insert("weight".to_string(), Tensor::randn(1f32, 0.3, c, &dev)?);
    ts.insert("bias".to_string(), Tensor::randn(0f32, 0.3, c, &dev)?);
    let gn = GroupNorm::new(c, 2, VarBuilder::from_tensors(ts, DType::F32, &dev))?;
    // offset mean and a transposed (non-contiguous) view
    let x = (Tensor::randn(0f32, 2.0, (3, c, 7, 5), &dev)? + 3.0)?;
    let xt = x.transpose(2, 3)?;
    for input in [&x, &xt] {
        for relu in [false, true] {
            let fused = gn.forward_t(input, relu, false)?;
            let composed = gn.forward_t(input, relu, true)?;
            assert_eq!(fused.dims(), input.dims());
            let d = (fused - composed)?.abs()?.max_all()?.to_scalar::<f32>()?;
            assert!(d < 1e-5, "relu={relu}: {d}");
        }
    }
    let y = gn.forward_t(&x, true, false)?;
    assert!(y.min_all()?.to_scalar::<f32>()? >= 0.0);
    let err = gn
        .forward_t(&x.narrow(1, 0, 16)?, false, false)
        .unwrap_err()
        .to_string();
    assert!(err.contains("32 channels"), "{err}");
    Ok(())
}

#[test]
fn feature_map_sizes() {
    assert_eq!(feature_map_size(76, 76), (3, 3));
    assert_eq!(feature_map_size(96, 96), (3, 3));
    assert_eq!(feature_map_size(224, 224), (7, 7));
    assert_eq!(feature_map_size(240, 320), (8, 10));
}

#[test]
fn max_pool_train_path_equals_kernel_and_routes_gradient_to_the_max() -> Result<()> {
    let dev = Device::Cpu;
    // Non-negative input (the pool follows a ReLU), odd and even sizes.
    for (h, w) in [(7usize, 6usize), (8, 9), (1, 1)] {
        let data: Vec<f32> = (0..2 * 3 * h * w)
            .map(|i| ((i as f32 * 0.731).sin() + 1.0) * 2.0)
            .collect();
        let x = Tensor::from_vec(data, (2, 3, h, w), &dev)?;
        let a = max_pool_3x3_s2(&x, false)?;
        let b = max_pool_3x3_s2(&x, true)?;
        assert_eq!(a.dims(), &[2, 3, (h - 1) / 2 + 1, (w - 1) / 2 + 1]);
        let diff = (a - b)?.abs()?.max_all()?.to_scalar::<f32>()?;
        assert_eq!(diff, 0.0, "{h}x{w}");
    }
    // Gradient: a single 3x3 map with a unique maximum gets all of the output's gradient there.
    let v = Var::from_vec(
        vec![0.1f32, 0.2, 0.3, 0.4, 5.0, 0.6, 0.7, 0.8, 0.9],
        (1, 1, 3, 3),
        &dev,
    )?;
    let y = max_pool_3x3_s2(v.as_tensor(), true)?; // (1, 1, 2, 2), every window holds (1, 1)
    assert_eq!(y.flatten_all()?.to_vec1::<f32>()?, vec![5.0; 4]);
    let grads = y.sum_all()?.backward()?;
    let g = grads
        .get(v.as_tensor())
        .context("no gradient")?
        .flatten_all()?
        .to_vec1::<f32>()?;
    assert_eq!(g, vec![0.0, 0.0, 0.0, 0.0, 4.0, 0.0, 0.0, 0.0, 0.0]);
    Ok(())
}

/// (N, C, H, W) whose value encodes the position: 1000 n + 100 c + H-row * W + col.
fn position_image(n: usize, c: usize, h: usize, w: usize) -> Result<Tensor> {
    let mut data = Vec::with_capacity(n * c * h * w);
    for i in 0..n {
        for k in 0..c {
            for r in 0..h {
                for q in 0..w {
                    data.push((1000 * i + 100 * k + r * w + q) as f32);
                }
            }
        }
    }
    Ok(Tensor::from_vec(data, (n, c, h, w), &Device::Cpu)?)
}

#[test]
fn center_crop_shape_and_values() -> Result<()> {
    let x = position_image(2, 3, 10, 12)?;
    let y = center_crop(&x, 6, 7)?;
    assert_eq!(y.dims(), &[2, 3, 6, 7]);
    // top (10-6)/2 = 2, left (12-7)/2 = 2 (rounded down)
    let y = y.contiguous()?;
    let at = |n: usize, c: usize, r: usize, q: usize| -> Result<f32> {
        Ok(y.get(n)?.get(c)?.get(r)?.get(q)?.to_scalar::<f32>()?)
    };
    assert_eq!(at(0, 0, 0, 0)?, (2 * 12 + 2) as f32);
    assert_eq!(at(1, 2, 5, 6)?, (1000 + 200 + 7 * 12 + 8) as f32);
    // crop of the full size is the identity; too large is an error naming the sizes
    assert_eq!(center_crop(&x, 10, 12)?.dims(), &[2, 3, 10, 12]);
    let err = center_crop(&x, 11, 12).unwrap_err().to_string();
    assert!(err.contains("11x12") && err.contains("10x12"), "{err}");
    Ok(())
}

#[test]
fn random_crop_is_seeded_and_in_bounds() -> Result<()> {
    let (n, h_in, w_in, h, w) = (64, 9, 8, 5, 6);
    let x = position_image(n, 2, h_in, w_in)?;
    let crop = |seed: u64| -> Result<Tensor> {
        let mut rng = StdRng::seed_from_u64(seed);
        Ok(random_crop(&x, h, w, &mut rng)?)
    };
    let a = crop(7)?;
    assert_eq!(a.dims(), &[n, 2, h, w]);
    let b = crop(7)?;
    let c = crop(8)?;
    assert_eq!(
        (&a - &b)?.abs()?.max_all()?.to_scalar::<f32>()?,
        0.0,
        "same seed, same crops"
    );
    assert!((&a - &c)?.abs()?.max_all()?.to_scalar::<f32>()? > 0.0);
    let a = a.contiguous()?;
    let (mut tops, mut lefts) = (Vec::new(), Vec::new());
    for i in 0..n {
        let img = a.get(i)?;
        let first = img.get(0)?.get(0)?.get(0)?.to_scalar::<f32>()? as usize - 1000 * i;
        let (top, left) = (first / w_in, first % w_in);
        assert!(top <= h_in - h && left <= w_in - w, "({top}, {left})");
        // the window is contiguous in the source: the last pixel matches the offsets
        let last = img.get(1)?.get(h - 1)?.get(w - 1)?.to_scalar::<f32>()? as usize;
        assert_eq!(last, 1000 * i + 100 + (top + h - 1) * w_in + left + w - 1);
        tops.push(top);
        lefts.push(left);
    }
    // every offset range is used to its ends (64 draws over 5 and 3 values)
    assert_eq!(tops.iter().min(), Some(&0));
    assert_eq!(tops.iter().max(), Some(&(h_in - h)));
    assert_eq!(lefts.iter().min(), Some(&0));
    assert_eq!(lefts.iter().max(), Some(&(w_in - w)));
    Ok(())
}

#[test]
fn resize_bilinear_area_and_fit() -> Result<()> {
    let dev = Device::Cpu;
    // Bilinear 2x of [0, 1] with half-pixel centers: [0, 0.25, 0.75, 1] (PyTorch's values).
    let m = resample_matrix(2, 4, ResizeMode::Bilinear, DType::F32, &dev)?;
    let row = m.matmul(&Tensor::new(&[[0f32], [1.0]], &dev)?)?;
    assert_eq!(
        row.flatten_all()?.to_vec1::<f32>()?,
        vec![0.0, 0.25, 0.75, 1.0]
    );
    // Bilinear shrink by 3 from 9 samples of a ramp: centers 1, 4, 7.
    let m = resample_matrix(9, 3, ResizeMode::Bilinear, DType::F32, &dev)?;
    let ramp = Tensor::arange(0f32, 9.0, &dev)?.reshape((9, 1))?;
    assert_eq!(
        m.matmul(&ramp)?.flatten_all()?.to_vec1::<f32>()?,
        vec![1.0, 4.0, 7.0]
    );
    // Area with an integer factor is average pooling.
    let x = position_image(2, 3, 8, 12)?;
    let a = resize(&x, 4, 3, ResizeMode::Area)?;
    let p = x.avg_pool2d((2, 4))?;
    assert!((a - p)?.abs()?.max_all()?.to_scalar::<f32>()? < 1e-3);
    // Area with a fractional factor: 3 -> 2 weights [2/3, 1/3], [1/3, 2/3].
    let m = resample_matrix(3, 2, ResizeMode::Area, DType::F32, &dev)?;
    let m = m.to_vec2::<f32>()?;
    for (got, want) in m
        .iter()
        .flatten()
        .zip([2. / 3., 1. / 3., 0., 0., 1. / 3., 2. / 3.])
    {
        assert!((got - want).abs() < 1e-6, "{m:?}");
    }
    // Rows sum to one: a constant image stays constant.
    let ones = Tensor::ones((1, 3, 480, 640), DType::F32, &dev)?;
    for mode in [ResizeMode::Area, ResizeMode::Bilinear] {
        let y = resize(&ones, 37, 53, mode)?;
        assert_eq!(y.dims(), &[1, 3, 37, 53]);
        let dev_from_one = (y - 1.0)?.abs()?.max_all()?.to_scalar::<f32>()?;
        assert!(dev_from_one < 1e-5, "{mode:?}: {dev_from_one}");
    }
    // fit: 640x480 -> 96x96 keeps the central 480x480 square.
    let x = position_image(1, 1, 6, 8)?;
    let sq = center_crop_to_aspect(&x, 3, 3)?.contiguous()?;
    assert_eq!(sq.dims(), &[1, 1, 6, 6]);
    assert_eq!(sq.get(0)?.get(0)?.get(0)?.get(0)?.to_scalar::<f32>()?, 1.0);
    let wide = center_crop_to_aspect(&x, 1, 4)?;
    assert_eq!(wide.dims(), &[1, 1, 2, 8]);
    assert_eq!(
        fit(&ones, 96, 96, ResizeMode::Area)?.dims(),
        &[1, 3, 96, 96]
    );
    Ok(())
}

#[test]
fn spatial_softmax_finds_peaks() -> Result<()> {
    let dev = Device::Cpu;
    // Identity 1x1 conv, zero bias: keypoint k is channel k's soft-argmax.
    let mut ts = HashMap::new();
    ts.insert(
        "nets.weight".to_string(),
        Tensor::eye(2, DType::F32, &dev)?.reshape((2, 2, 1, 1))?,
    );
    ts.insert("nets.bias".to_string(), Tensor::zeros(2, DType::F32, &dev)?);
    let ss = SpatialSoftmax::new(2, 2, VarBuilder::from_tensors(ts, DType::F32, &dev))?;
    let (h, w) = (5usize, 7usize);
    let mut data = vec![0f32; 2 * h * w];
    data[w + 5] = 50.0; // channel 0: row 1, col 5
    data[h * w + 4 * w] = 50.0; // channel 1: row 4, col 0
    let x = Tensor::from_vec(data, (1, 2, h, w), &dev)?;
    for train in [false, true] {
        let kp = ss.forward_t(&x, train)?.flatten_all()?.to_vec1::<f32>()?;
        let want = [-1.0 + 2.0 * 5.0 / 6.0, -0.5, -1.0, 1.0];
        for (g, e) in kp.iter().zip(want) {
            assert!((g - e).abs() < 1e-5, "train={train}: {kp:?} vs {want:?}");
        }
    }
    // A flat map puts every keypoint at the center.
    let flat = Tensor::zeros((3, 2, 4, 6), DType::F32, &dev)?;
    let kp = ss.forward_t(&flat, false)?;
    assert_eq!(kp.dims(), &[3, 4]);
    assert!(kp.abs()?.max_all()?.to_scalar::<f32>()? < 1e-6);
    Ok(())
}

fn two_camera_spec(pool: PoolHead, share: bool) -> ObsSpec {
    ObsSpec {
        cameras: vec![
            CameraSpec {
                name: "agentview_image".into(),
                height: 84,
                width: 84,
                crop: Some((76, 76)),
                resize: None,
                resize_antialias: true,
                center_rounding: Default::default(),
            },
            CameraSpec {
                name: "robot0_eye_in_hand_image".into(),
                height: 72,
                width: 80,
                crop: None,
                resize: None,
                resize_antialias: true,
                center_rounding: Default::default(),
            },
        ],
        low_dim: vec![
            LowDimSpec {
                name: "robot0_eef_pos".into(),
                dim: 3,
            },
            LowDimSpec {
                name: "robot0_gripper_qpos".into(),
                dim: 2,
            },
        ],
        vision: Some(VisionConfig {
            norm: VisionNorm::GroupNorm,
            pool,
            share_rgb_model: share,
            width: 64,
            image_norm: Default::default(),
        }),
    }
}

fn rand_images(spec: &ObsSpec, n: usize, seed: u64) -> Result<Vec<Tensor>> {
    let dev = Device::Cpu;
    spec.cameras
        .iter()
        .enumerate()
        .map(|(i, c)| {
            let t = Tensor::rand(0f32, 1.0, (n, 3, c.height, c.width), &dev)?;
            // decorrelate cameras deterministically enough for the checks below
            Ok((t * (1.0 - 0.1 * (i as f64 + seed as f64 % 3.0)))?)
        })
        .collect()
}

/// A narrower trunk (`obs.vision.width`): torchvision's names, every channel count scaled,
/// features of 8 x width (global average) and the SpatialSoftmax head reading 8 x width maps.
#[test]
fn narrow_resnet_keeps_names_and_scales_channels() -> Result<()> {
    let dev = Device::Cpu;
    let varmap = VarMap::new();
    let net = ResNet18::with_width(
        VisionNorm::GroupNorm,
        32,
        VarBuilder::from_varmap(&varmap, DType::F32, &dev),
    )?;
    assert_eq!(net.out_channels(), 256);
    let shapes: HashMap<String, Vec<usize>> = varmap
        .data()
        .lock()
        .map_err(|_| anyhow::anyhow!("varmap lock poisoned"))?
        .iter()
        .map(|(k, v)| (k.clone(), v.dims().to_vec()))
        .collect();
    // the same 60 torchvision names as the full-width trunk
    assert_eq!(shapes.len(), 60);
    assert_eq!(shapes["conv1.weight"], vec![32, 3, 7, 7]);
    assert_eq!(shapes["layer1.0.conv1.weight"], vec![32, 32, 3, 3]);
    assert_eq!(shapes["layer2.0.downsample.0.weight"], vec![64, 32, 1, 1]);
    assert_eq!(shapes["layer4.1.bn2.weight"], vec![256]);
    let params: usize = shapes.values().map(|s| s.iter().product::<usize>()).sum();
    // a quarter of torchvision's 11,176,512 trunk parameters (norms scale linearly)
    assert!(
        (2_790_000..2_800_000).contains(&params),
        "width-32 trunk has {params} parameters"
    );
    let x = Tensor::rand(0f32, 1.0, (2, 3, 58, 58), &dev)?;
    let y = net.forward_t(&x, false)?;
    assert_eq!(y.dims(), &[2, 256]);

    let mut spec = two_camera_spec(
        PoolHead::SpatialSoftmax {
            num_keypoints: 16,
            out_dim: 32,
            temperature: 1.0,
        },
        false,
    );
    let mut gap_spec = two_camera_spec(PoolHead::GlobalAvg, false);
    for s in [&mut spec, &mut gap_spec] {
        if let Some(v) = s.vision.as_mut() {
            v.width = 32;
        }
    }
    assert_eq!(gap_spec.feature_dim(), 2 * 256 + 5);
    let varmap = VarMap::new();
    let enc = ObsEncoder::new(&spec, VarBuilder::from_varmap(&varmap, DType::F32, &dev))?;
    assert_eq!(enc.feature_dim(), 2 * 32 + 5);
    let out = enc.forward_t(
        &rand_images(&spec, 1, 0)?,
        Some(&Tensor::zeros((1, 5), DType::F32, &dev)?),
        false,
        None,
    )?;
    assert_eq!(out.dims(), &[1, 2 * 32 + 5]);

    // a width GroupNorm(C / 16) cannot divide is refused with the parameter's name
    let err = ResNet18::with_width(
        VisionNorm::GroupNorm,
        24,
        VarBuilder::from_varmap(&VarMap::new(), DType::F32, &dev),
    )
    .err()
    .map(|e| e.to_string())
    .unwrap_or_default();
    assert!(err.contains("obs.vision.width"), "{err}");
    Ok(())
}

#[test]
fn obs_encoder_layout_two_cameras_and_low_dim() -> Result<()> {
    let dev = Device::Cpu;
    let ss = PoolHead::SpatialSoftmax {
        num_keypoints: 32,
        out_dim: 64,
        temperature: 1.0,
    };
    for (pool, cam_dim) in [(PoolHead::GlobalAvg, 512usize), (ss, 64)] {
        let spec = two_camera_spec(pool, false);
        let varmap = VarMap::new();
        let enc = ObsEncoder::new(&spec, VarBuilder::from_varmap(&varmap, DType::F32, &dev))?;
        assert_eq!(enc.feature_dim(), 2 * cam_dim + 5);
        assert_eq!(enc.feature_dim(), spec.feature_dim());
        let images = rand_images(&spec, 2, 0)?;
        let low = Tensor::new(
            &[[0.1f32, 0.2, 0.3, 0.4, 0.5], [-0.1, -0.2, -0.3, -0.4, -0.5]],
            &dev,
        )?;
        let out = enc.forward_t(&images, Some(&low), false, None)?;
        assert_eq!(out.dims(), &[2, spec.feature_dim()]);
        // layout: camera 0, camera 1, then low-dim verbatim
        let cam0 = enc.encode_camera(0, &images[0], false, None)?;
        let cam1 = enc.encode_camera(1, &images[1], false, None)?;
        let d0 = (out.narrow(1, 0, cam_dim)? - cam0)?.abs()?.max_all()?;
        let d1 = (out.narrow(1, cam_dim, cam_dim)? - cam1)?
            .abs()?
            .max_all()?;
        assert_eq!(d0.to_scalar::<f32>()?, 0.0);
        assert_eq!(d1.to_scalar::<f32>()?, 0.0);
        let tail = out.narrow(1, 2 * cam_dim, 5)?;
        assert_eq!(tail.to_vec2::<f32>()?, low.to_vec2::<f32>()?);
        // names: one trunk per camera under obs_nets.<camera>
        let data = varmap
            .data()
            .lock()
            .map_err(|_| anyhow::anyhow!("poisoned"))?;
        for cam in ["agentview_image", "robot0_eye_in_hand_image"] {
            assert!(data.contains_key(&format!("obs_nets.{cam}.conv1.weight")));
            assert!(data.contains_key(&format!("obs_nets.{cam}.layer4.1.bn2.bias")));
        }
        if cam_dim == 64 {
            assert_eq!(
                data["obs_nets.agentview_image.pool.nets.weight"].dims(),
                &[32, 512, 1, 1]
            );
            assert_eq!(
                data["obs_nets.agentview_image.out.weight"].dims(),
                &[64, 64]
            );
            assert_eq!(data.len(), 2 * (60 + 4));
        } else {
            assert_eq!(data.len(), 2 * 60);
        }
    }
    Ok(())
}

#[test]
fn obs_encoder_shared_trunk_batches_cameras() -> Result<()> {
    let dev = Device::Cpu;
    let mut spec = two_camera_spec(PoolHead::GlobalAvg, true);
    // same post-crop size for both cameras: the batched path
    spec.cameras[1].height = 76;
    spec.cameras[1].width = 76;
    let varmap = VarMap::new();
    let enc = ObsEncoder::new(&spec, VarBuilder::from_varmap(&varmap, DType::F32, &dev))?;
    {
        let data = varmap
            .data()
            .lock()
            .map_err(|_| anyhow::anyhow!("poisoned"))?;
        assert_eq!(data.len(), 60);
        assert!(data.contains_key("obs_nets.rgb.conv1.weight"));
    }
    let images = rand_images(&spec, 3, 1)?;
    let low = Tensor::zeros((3, 5), DType::F32, &dev)?;
    let out = enc.forward_t(&images, Some(&low), false, None)?;
    let cam1 = enc.encode_camera(1, &images[1], false, None)?;
    let d = (out.narrow(1, 512, 512)? - cam1)?
        .abs()?
        .max_all()?
        .to_scalar::<f32>()?;
    assert!(d < 1e-5, "batched vs single: {d}");
    Ok(())
}

#[test]
fn obs_encoder_errors_name_the_problem() -> Result<()> {
    let dev = Device::Cpu;
    let spec = two_camera_spec(PoolHead::GlobalAvg, false);
    let enc = ObsEncoder::new(&spec, VarBuilder::zeros(DType::F32, &dev))?;
    let mut images = rand_images(&spec, 1, 0)?;
    let low = Tensor::zeros((1, 5), DType::F32, &dev)?;
    images[1] = Tensor::zeros((1, 3, 80, 72), DType::F32, &dev)?;
    let err = enc
        .forward_t(&images, Some(&low), false, None)
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("robot0_eye_in_hand_image")
            && err.contains("72, 80")
            && err.contains("80, 72"),
        "{err}"
    );
    let images = rand_images(&spec, 1, 0)?;
    let err = enc
        .forward_t(&images, None, false, None)
        .unwrap_err()
        .to_string();
    assert!(err.contains("low-dim"), "{err}");
    let bad_low = Tensor::zeros((1, 4), DType::F32, &dev)?;
    let err = enc
        .forward_t(&images, Some(&bad_low), false, None)
        .unwrap_err()
        .to_string();
    assert!(err.contains("(1, 5)"), "{err}");
    let err = enc
        .forward_t(&images[..1], Some(&low), false, None)
        .unwrap_err()
        .to_string();
    assert!(err.contains("expected 2 camera"), "{err}");
    let err = enc
        .forward_t(&images, Some(&low), true, None)
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("agentview_image") && err.contains("RNG"),
        "{err}"
    );
    let mut bad = spec.clone();
    bad.cameras[0].crop = Some((90, 76));
    let err = ObsEncoder::new(&bad, VarBuilder::zeros(DType::F32, &dev))
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("agentview_image") && err.contains("90x76"),
        "{err}"
    );
    Ok(())
}

#[test]
fn obs_encoder_backward_reaches_every_parameter() -> Result<()> {
    let dev = Device::Cpu;
    let mut spec = two_camera_spec(
        PoolHead::SpatialSoftmax {
            num_keypoints: 8,
            out_dim: 16,
            temperature: 1.0,
        },
        false,
    );
    // small images keep the test fast; the feature maps stay larger than 1x1 (a softmax over
    // one position is constant and passes no gradient back); 48x40 has height and width of
    // different parity after layer2, the case candle's strided-conv backward gets wrong unless
    // the input is padded (see `Conv2d::forward_t`)
    spec.cameras[0].height = 40;
    spec.cameras[0].width = 40;
    spec.cameras[0].crop = Some((36, 36));
    spec.cameras[1].height = 48;
    spec.cameras[1].width = 40;
    let varmap = VarMap::new();
    let enc = ObsEncoder::new(&spec, VarBuilder::from_varmap(&varmap, DType::F32, &dev))?;
    let images = rand_images(&spec, 2, 2)?;
    let low = Tensor::ones((2, 5), DType::F32, &dev)?;
    let mut rng = StdRng::seed_from_u64(3);
    let out = enc.forward_t(&images, Some(&low), true, Some(&mut rng))?;
    assert_eq!(out.dims(), &[2, 2 * 16 + 5]);
    // a target that is not a function of the output's sign keeps every ReLU's gradient alive
    let target = Tensor::rand(0f32, 1.0, out.dims(), &dev)?;
    let loss = (out - target)?.sqr()?.mean_all()?;
    let grads = loss.backward()?;
    let data = varmap
        .data()
        .lock()
        .map_err(|_| anyhow::anyhow!("poisoned"))?;
    assert_eq!(data.len(), 2 * (60 + 4));
    let mut missing = Vec::new();
    for (name, var) in data.iter() {
        // The keypoint conv's bias adds one constant per keypoint map before a softmax over
        // the map's positions, which a constant does not change: its gradient is zero by
        // construction (what is left is rounding), so only its presence is checked.
        if name.ends_with(".pool.nets.bias") {
            assert!(grads.get(var.as_tensor()).is_some(), "{name}: no gradient");
            continue;
        }
        match grads.get(var.as_tensor()) {
            Some(g) => {
                assert_eq!(g.dims(), var.dims(), "{name}");
                let norm = g.abs()?.sum_all()?.to_scalar::<f32>()?;
                if !(norm > 0.0 && norm.is_finite()) {
                    missing.push(format!("{name} (|grad| = {norm})"));
                }
            }
            None => missing.push(name.clone()),
        }
    }
    assert!(missing.is_empty(), "no gradient for: {missing:?}");
    // the train path's crop drew from the RNG: another seed gives other features
    let mut rng2 = StdRng::seed_from_u64(4);
    let a = enc.encode_camera(0, &images[0], true, Some(&mut StdRng::seed_from_u64(3)))?;
    let b = enc.encode_camera(0, &images[0], true, Some(&mut rng2))?;
    let c = enc.encode_camera(0, &images[0], true, Some(&mut StdRng::seed_from_u64(3)))?;
    assert!((&a - &b)?.abs()?.max_all()?.to_scalar::<f32>()? > 0.0);
    assert_eq!((&a - &c)?.abs()?.max_all()?.to_scalar::<f32>()?, 0.0);
    Ok(())
}
