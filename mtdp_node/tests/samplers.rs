//! Parity of the noise schedule and the samplers with diffusers (0.43.0), against
//! `tests/fixtures/schedulers.safetensors`: betas, cumulative alphas, timestep lists, and full
//! sampling loops driven by the exact noise predictor of a Gaussian toy distribution.

mod common;

use std::collections::HashMap;
use std::path::PathBuf;

use candle_core::{DType, Device, Tensor};
use mtdp::diffusion::{
    make_sampler, NoiseSchedule, Sampler, SamplerKind, SamplerSpec, ScheduleConfig, TimestepSpacing,
};

const T: usize = 100;
const NS: [usize; 5] = [8, 10, 16, 60, 100];
const SPACINGS: [(TimestepSpacing, &str); 3] = [
    (TimestepSpacing::Leading, "leading"),
    (TimestepSpacing::Trailing, "trailing"),
    (TimestepSpacing::Linspace, "linspace"),
];

struct Fixture {
    tensors: HashMap<String, Tensor>,
    meta: HashMap<String, String>,
}

impl Fixture {
    fn load(name: &str) -> Self {
        let path = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
            .join("tests/fixtures")
            .join(name);
        let bytes = std::fs::read(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
        let (_, md) = safetensors::SafeTensors::read_metadata(&bytes).unwrap();
        let meta = md.metadata().clone().unwrap_or_default();
        let tensors = candle_core::safetensors::load_buffer(&bytes, &Device::Cpu).unwrap();
        Self { tensors, meta }
    }

    fn get(&self, key: &str) -> &Tensor {
        self.tensors
            .get(key)
            .unwrap_or_else(|| panic!("fixture has no `{key}`"))
    }

    fn vec_f64(&self, key: &str) -> Vec<f64> {
        self.get(key)
            .to_dtype(DType::F64)
            .unwrap()
            .to_vec1()
            .unwrap()
    }

    fn timesteps(&self, key: &str) -> Vec<usize> {
        self.get(key)
            .to_vec1::<i64>()
            .unwrap()
            .into_iter()
            .map(|t| t as usize)
            .collect()
    }
}

/// diffusion_policy's schedule: 100 steps, squaredcos_cap_v2, clip_sample, epsilon.
fn dp_schedule() -> NoiseSchedule {
    NoiseSchedule::new(&ScheduleConfig::default()).unwrap()
}

/// The exact noise predictor of data ~ N(mu, s^2) (fixture metadata `toy_eps`), evaluated with
/// the fixture's alphas_cumprod.
struct ToyEps {
    mu: f64,
    s: f64,
    ab: Vec<f64>,
}

impl ToyEps {
    fn from_fixture(f: &Fixture) -> Self {
        let desc = f.meta.get("toy_eps").expect("metadata toy_eps");
        // "... N(mu=0.5, s=0.2): sqrt(1-ab_t)*(x - sqrt(ab_t)*mu)/(ab_t*s^2 + 1 - ab_t) ..."
        assert!(
            desc.contains("sqrt(1-ab_t)*(x - sqrt(ab_t)*mu)/(ab_t*s^2 + 1 - ab_t)"),
            "toy_eps formula changed: {desc}"
        );
        let num = |tag: &str| -> f64 {
            let rest = &desc[desc.find(tag).unwrap() + tag.len()..];
            let end = rest.find([',', ')']).unwrap();
            rest[..end].trim().parse().unwrap()
        };
        Self {
            mu: num("mu="),
            s: num("s="),
            ab: f.vec_f64("ddpm.alphas_cumprod"),
        }
    }

    fn eps(&self, x: &Tensor, t: usize) -> Tensor {
        let ab = self.ab[t];
        let k = (1.0 - ab).sqrt() / (ab * self.s * self.s + 1.0 - ab);
        x.affine(k, -k * ab.sqrt() * self.mu).unwrap()
    }
}

/// Runs a full sampling loop from `init`, taking the k-th step's noise from `noises(k)`.
fn run(
    sampler: &mut dyn Sampler,
    model: &ToyEps,
    init: &Tensor,
    noises: impl Fn(usize) -> Option<Tensor>,
) -> Tensor {
    let mut x = init.clone();
    let ts = sampler.timesteps().to_vec();
    for (i, &t) in ts.iter().enumerate() {
        let eps = model.eps(&x, t);
        let noise = if sampler.needs_noise(i) {
            Some(noises(i).expect("noise for a stochastic step"))
        } else {
            None
        };
        x = sampler.step(&eps, i, &x, noise.as_ref()).unwrap();
    }
    x
}

fn mean_std(x: &Tensor) -> (f64, f64) {
    let v: Vec<f64> = x
        .flatten_all()
        .unwrap()
        .to_dtype(DType::F64)
        .unwrap()
        .to_vec1()
        .unwrap();
    let n = v.len() as f64;
    let m = v.iter().sum::<f64>() / n;
    let var = v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (n - 1.0);
    (m, var.sqrt())
}

fn spec(kind: SamplerKind, n: usize, spacing: TimestepSpacing, eta: f64) -> SamplerSpec {
    SamplerSpec {
        kind,
        num_inference_steps: n,
        timestep_spacing: spacing,
        eta,
    }
}

#[test]
fn betas_and_alphas_cumprod_match_diffusers() {
    let f = Fixture::load("schedulers.safetensors");
    let s = dp_schedule();
    assert_eq!(s.num_train_timesteps(), T);
    for (ours, key) in [
        (s.betas(), "ddpm.betas"),
        (s.alphas_cumprod(), "ddpm.alphas_cumprod"),
    ] {
        let want = f.vec_f64(key);
        assert_eq!(ours.len(), want.len(), "{key}");
        let err = ours
            .iter()
            .zip(&want)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f64::max);
        eprintln!("{key}: max abs error {err:e}");
        assert!(err < 1e-6, "{key}: max abs error {err:e}");
    }
    // the cosine schedule caps beta at 0.999 (the last step)
    assert!((s.betas()[T - 1] - 0.999).abs() < 1e-12);
}

#[test]
fn timestep_lists_match_diffusers() {
    let f = Fixture::load("schedulers.safetensors");
    let s = dp_schedule();
    for (spacing, name) in SPACINGS {
        for n in NS {
            let want = f.timesteps(&format!("ddim.{name}.{n}.timesteps"));
            let ddim = make_sampler(&s, &spec(SamplerKind::Ddim, n, spacing, 0.0)).unwrap();
            assert_eq!(ddim.timesteps(), want.as_slice(), "DDIM {name} N={n}");
            // diffusers' DDPMScheduler.set_timesteps is the same code as DDIM's
            let ddpm = make_sampler(&s, &spec(SamplerKind::Ddpm, n, spacing, 0.0)).unwrap();
            assert_eq!(ddpm.timesteps(), want.as_slice(), "DDPM {name} N={n}");
        }
    }
    let ddpm = make_sampler(&s, &SamplerSpec::default()).unwrap();
    assert_eq!(ddpm.timesteps(), f.timesteps("ddpm.timesteps").as_slice());
    for n in [5, 10, 20] {
        let want = f.timesteps(&format!("dpmpp2m.{n}.timesteps"));
        let dpm = make_sampler(
            &s,
            &spec(SamplerKind::Dpmpp, n, TimestepSpacing::Leading, 0.0),
        )
        .unwrap();
        assert_eq!(dpm.timesteps(), want.as_slice(), "DPM-Solver++ N={n}");
    }
}

#[test]
fn ddpm_loop_reproduces_diffusers() {
    let f = Fixture::load("schedulers.safetensors");
    let model = ToyEps::from_fixture(&f);
    let s = dp_schedule();
    let mut ddpm = make_sampler(&s, &SamplerSpec::default()).unwrap();
    assert!(
        ddpm.needs_noise(0) && !ddpm.needs_noise(T - 1),
        "no noise at t = 0 only"
    );
    let noises = f.get("ddpm.step_noises");
    let out = run(ddpm.as_mut(), &model, f.get("init_noise"), |k| {
        Some(noises.get(k).unwrap())
    });
    let err = common::max_abs(&out, f.get("ddpm.final"));
    eprintln!("DDPM 100 steps: max abs error {err:e}");
    assert!(err < 1e-5, "DDPM final: max abs error {err:e}");
}

/// Where the schedule's gaps all equal T // N (and the last timestep is below T // N),
/// stepping to the next listed timestep is diffusers' `t - T // N`: the loops must agree.
fn gaps_equal_t_div_n(ts: &[usize]) -> bool {
    let g = T / ts.len();
    ts.windows(2).all(|w| w[0] - w[1] == g) && ts[ts.len() - 1] < g
}

#[test]
fn ddim_loops_match_diffusers_where_the_steps_agree() {
    let f = Fixture::load("schedulers.safetensors");
    let model = ToyEps::from_fixture(&f);
    let s = dp_schedule();
    let mut exact = vec![];
    for (spacing, name) in SPACINGS {
        for n in NS {
            let mut ddim = make_sampler(&s, &spec(SamplerKind::Ddim, n, spacing, 0.0)).unwrap();
            if !gaps_equal_t_div_n(ddim.timesteps()) {
                continue;
            }
            assert!(
                (0..n).all(|i| !ddim.needs_noise(i)),
                "eta = 0 is deterministic"
            );
            let out = run(ddim.as_mut(), &model, f.get("init_noise"), |_| None);
            let err = common::max_abs(&out, f.get(&format!("ddim.{name}.{n}.final")));
            eprintln!("DDIM {name} N={n}: max abs error {err:e}");
            assert!(err < 1e-4, "DDIM {name} N={n}: max abs error {err:e}");
            exact.push(format!("{name}.{n}"));
        }
    }
    // leading for every N, trailing where N divides T, linspace only at N = T
    let want = [
        "leading.8",
        "leading.10",
        "leading.16",
        "leading.60",
        "leading.100",
        "trailing.10",
        "trailing.100",
        "linspace.100",
    ];
    assert_eq!(exact, want);
}

/// Loose check that a final sample looks like the toy data N(0.5, 0.2^2).
fn near_toy_distribution(x: &Tensor) -> bool {
    let (m, sd) = mean_std(x);
    (m - 0.5).abs() < 0.06 && sd > 0.11 && sd < 0.25
}

#[test]
fn ddim_ends_near_the_toy_distribution_for_every_n_and_spacing() {
    let f = Fixture::load("schedulers.safetensors");
    let model = ToyEps::from_fixture(&f);
    let s = dp_schedule();
    let init = f.get("init_noise");
    // The exact ODE map of this particular init (192 values) is mu + s * init: its mean and std
    // are what a perfect sampler ends with (about 0.517 and 0.178 here).
    let (im, isd) = mean_std(init);
    let (m_star, s_star) = (model.mu + model.s * im, model.s * isd);
    for (spacing, name) in SPACINGS {
        let mut prev_std = 0.0;
        for n in NS {
            let mut ddim = make_sampler(&s, &spec(SamplerKind::Ddim, n, spacing, 0.0)).unwrap();
            let starts_at_noise = ddim.timesteps()[0] == T - 1;
            let out = run(ddim.as_mut(), &model, init, |_| None);
            let (m, sd) = mean_std(&out);
            let theirs = f.get(&format!("ddim.{name}.{n}.final"));
            let (dm, ds) = mean_std(theirs);
            eprintln!(
                "DDIM {name:>8} N={n:>3}: mean {m:.4} std {sd:.4} (diffusers {dm:.4} {ds:.4})"
            );
            // every N and spacing: |mean - 0.5| < 0.06 and 0.11 < std < 0.25 (few steps shrink
            // the std; leading spacing with N not dividing T starts below t = 99)
            assert!(
                near_toy_distribution(&out),
                "{name} N={n}: mean {m} std {sd}"
            );
            if starts_at_noise {
                // starting from pure noise: mean within 0.01 of the exact map, std growing
                // with N and within 0.015 of the exact map from N = 60 on
                assert!(
                    (m - m_star).abs() < 0.01,
                    "{name} N={n}: mean {m} vs {m_star}"
                );
                assert!(
                    sd >= prev_std,
                    "{name} N={n}: std {sd} below N-1's {prev_std}"
                );
                if n >= 60 {
                    assert!(
                        (sd - s_star).abs() < 0.015,
                        "{name} N={n}: std {sd} vs {s_star}"
                    );
                }
                prev_std = sd;
            }
        }
    }
    // the check tells a consistent sampler from diffusers' `t - T // N` stepping
    for key in ["ddim.trailing.60.final", "ddim.linspace.60.final"] {
        assert!(!near_toy_distribution(f.get(key)), "{key}");
    }
}

#[test]
fn ddim_converges_to_the_exact_ode_map() {
    // For Gaussian data the probability-flow ODE is linear: from x_T (t = 99) it ends at
    // mu + s * (x_T - sqrt(ab) mu) / sqrt(ab s^2 + 1 - ab). More steps must get closer.
    let f = Fixture::load("schedulers.safetensors");
    let model = ToyEps::from_fixture(&f);
    let s = dp_schedule();
    let init = f.get("init_noise");
    let ab = model.ab[T - 1];
    let k = model.s / (ab * model.s * model.s + 1.0 - ab).sqrt();
    let exact = init.affine(k, model.mu - k * ab.sqrt() * model.mu).unwrap();
    let errs: Vec<f32> = [10, 25, 100]
        .iter()
        .map(|&n| {
            let mut ddim = make_sampler(
                &s,
                &spec(SamplerKind::Ddim, n, TimestepSpacing::Trailing, 0.0),
            )
            .unwrap();
            common::max_abs(&run(ddim.as_mut(), &model, init, |_| None), &exact)
        })
        .collect();
    eprintln!("DDIM trailing vs exact ODE map, N = 10, 25, 100: {errs:?}");
    assert!(errs[0] > errs[1] && errs[1] > errs[2], "{errs:?}");
    assert!(errs[2] < 0.02, "{errs:?}");
}

#[test]
fn ddim_with_eta_one_is_ddpm() {
    // Without clipping, DDIM(eta = 1) and DDPM(fixed_small) take the same stochastic step.
    let f = Fixture::load("schedulers.safetensors");
    let model = ToyEps::from_fixture(&f);
    let s = NoiseSchedule::new(&ScheduleConfig {
        clip_sample: false,
        ..Default::default()
    })
    .unwrap();
    let noises = f.get("ddpm.step_noises");
    for n in [10, 100] {
        let mut ddim = make_sampler(
            &s,
            &spec(SamplerKind::Ddim, n, TimestepSpacing::Leading, 1.0),
        )
        .unwrap();
        let mut ddpm = make_sampler(
            &s,
            &spec(SamplerKind::Ddpm, n, TimestepSpacing::Leading, 0.0),
        )
        .unwrap();
        assert!(ddim.needs_noise(0));
        let noise = |k: usize| Some(noises.get(k).unwrap());
        let a = run(ddim.as_mut(), &model, f.get("init_noise"), noise);
        let b = run(ddpm.as_mut(), &model, f.get("init_noise"), noise);
        let err = common::max_abs(&a, &b);
        assert!(
            err < 1e-4,
            "N={n}: DDIM(eta=1) vs DDPM max abs diff {err:e}"
        );
        // and the noise mattered
        let c = run(
            make_sampler(
                &s,
                &spec(SamplerKind::Ddim, n, TimestepSpacing::Leading, 0.0),
            )
            .unwrap()
            .as_mut(),
            &model,
            f.get("init_noise"),
            |_| None,
        );
        assert!(common::max_abs(&a, &c) > 0.05);
    }
    // a stochastic step without noise is an error, not a silent deterministic step
    let mut ddim = make_sampler(
        &s,
        &spec(SamplerKind::Ddim, 10, TimestepSpacing::Leading, 0.5),
    )
    .unwrap();
    let x = f.get("init_noise");
    assert!(ddim.step(&model.eps(x, 90), 0, x, None).is_err());
}

#[test]
fn dpmpp_matches_diffusers() {
    let f = Fixture::load("schedulers.safetensors");
    let model = ToyEps::from_fixture(&f);
    let s = dp_schedule();
    for n in [5, 10, 20] {
        let mut dpm = make_sampler(
            &s,
            &spec(SamplerKind::Dpmpp, n, TimestepSpacing::Linspace, 0.0),
        )
        .unwrap();
        assert!((0..n).all(|i| !dpm.needs_noise(i)));
        let out = run(dpm.as_mut(), &model, f.get("init_noise"), |_| None);
        let err = common::max_abs(&out, f.get(&format!("dpmpp2m.{n}.final")));
        eprintln!("DPM-Solver++ 2M N={n}: max abs error {err:e}");
        assert!(err < 1e-4, "DPM-Solver++ N={n}: max abs error {err:e}");
        // reset() starts a fresh trajectory with the same result
        dpm.reset();
        let again = run(dpm.as_mut(), &model, f.get("init_noise"), |_| None);
        assert_eq!(common::max_abs(&out, &again), 0.0);
    }
}

#[test]
fn dpmpp_rejects_out_of_order_steps() {
    let f = Fixture::load("schedulers.safetensors");
    let model = ToyEps::from_fixture(&f);
    let s = dp_schedule();
    let mut dpm = make_sampler(
        &s,
        &spec(SamplerKind::Dpmpp, 10, TimestepSpacing::Linspace, 0.0),
    )
    .unwrap();
    let x = f.get("init_noise");
    let t1 = dpm.timesteps()[1];
    assert!(dpm.step(&model.eps(x, t1), 1, x, None).is_err());
    dpm.step(&model.eps(x, 99), 0, x, None).unwrap();
    dpm.reset();
    assert!(dpm.step(&model.eps(x, t1), 1, x, None).is_err());
}

#[test]
fn dpmpp_survives_repeated_timesteps() {
    // linspace(0, 99, 101).round() repeats 50 at N = 100; diffusers divides by zero there.
    let f = Fixture::load("schedulers.safetensors");
    let model = ToyEps::from_fixture(&f);
    let s = dp_schedule();
    let mut dpm = make_sampler(
        &s,
        &spec(SamplerKind::Dpmpp, 100, TimestepSpacing::Linspace, 0.0),
    )
    .unwrap();
    assert!(dpm.timesteps().windows(2).any(|w| w[0] == w[1]));
    let out = run(dpm.as_mut(), &model, f.get("init_noise"), |_| None);
    let (m, sd) = mean_std(&out);
    assert!(
        (m - 0.5).abs() < 0.05 && (sd - 0.2).abs() < 0.045,
        "{m} {sd}"
    );
}

/// A slightly wrong noise prediction at t = 99 must not throw the sample out of the data range:
/// with `clip_sample` DPM-Solver++ clips its x0 prediction (diffusers does not, and its first
/// step divides by sqrt(alpha_bar(99)) ~ 0.006).
#[test]
fn dpmpp_clips_the_x0_prediction_like_ddim() {
    let s = dp_schedule();
    let mut dpm = make_sampler(
        &s,
        &spec(SamplerKind::Dpmpp, 10, TimestepSpacing::Leading, 0.0),
    )
    .unwrap();
    let dev = candle_core::Device::Cpu;
    let mut x = Tensor::full(0.3f32, (1, 16, 2), &dev).unwrap();
    let ts = dpm.timesteps().to_vec();
    for i in 0..ts.len() {
        // the noise prediction is off by 0.1 everywhere
        let eps = x.ones_like().unwrap().affine(0.1, 0.0).unwrap();
        x = dpm.step(&eps, i, &x, None).unwrap();
    }
    let max = x
        .abs()
        .unwrap()
        .max_all()
        .unwrap()
        .to_scalar::<f32>()
        .unwrap();
    assert!(
        max <= 1.0 + 1e-6,
        "DPM-Solver++ left the clip range: max |x| = {max}"
    );
}

#[test]
fn make_sampler_rejects_bad_step_counts() {
    let s = dp_schedule();
    for kind in [SamplerKind::Ddpm, SamplerKind::Ddim, SamplerKind::Dpmpp] {
        for n in [0, T + 1] {
            let err = make_sampler(&s, &spec(kind, n, TimestepSpacing::Leading, 0.0));
            assert!(err.is_err(), "{kind:?} N={n} accepted");
        }
        assert!(make_sampler(&s, &spec(kind, T, TimestepSpacing::Leading, 0.0)).is_ok());
        assert!(make_sampler(&s, &spec(kind, 1, TimestepSpacing::Leading, 0.0)).is_ok());
    }
    let bad_eta = make_sampler(
        &s,
        &spec(SamplerKind::Ddim, 10, TimestepSpacing::Leading, -1.0),
    );
    assert!(bad_eta.is_err());
}

#[test]
fn step_rejects_bad_arguments() {
    let s = dp_schedule();
    let mut ddpm = make_sampler(
        &s,
        &spec(SamplerKind::Ddpm, 10, TimestepSpacing::Leading, 0.0),
    )
    .unwrap();
    let x = Tensor::zeros((2, 4, 3), DType::F32, &Device::Cpu).unwrap();
    let y = Tensor::zeros((2, 4, 2), DType::F32, &Device::Cpu).unwrap();
    assert!(
        ddpm.step(&x, 10, &x, Some(&x)).is_err(),
        "step index out of range"
    );
    assert!(
        ddpm.step(&y, 0, &x, Some(&x)).is_err(),
        "model output shape"
    );
    assert!(ddpm.step(&x, 0, &x, Some(&y)).is_err(), "noise shape");
    assert!(ddpm.step(&x, 0, &x, None).is_err(), "missing noise");
    assert!(ddpm.step(&x, 9, &x, None).is_ok(), "t = 0 takes no noise");
}

#[test]
fn add_noise_follows_the_forward_process() {
    let s = dp_schedule();
    let dev = Device::Cpu;
    let x0 = Tensor::randn(0f32, 1.0, (3, 5, 2), &dev).unwrap();
    let noise = Tensor::randn(0f32, 1.0, (3, 5, 2), &dev).unwrap();
    let ts = [0usize, 37, 99];
    let t = Tensor::new(&[0i64, 37, 99], &dev).unwrap();
    let got = s.add_noise(&x0, &noise, &t).unwrap();
    let t_u32 = Tensor::new(&[0u32, 37, 99], &dev).unwrap();
    assert_eq!(
        common::max_abs(&got, &s.add_noise(&x0, &noise, &t_u32).unwrap()),
        0.0
    );
    for (b, &ti) in ts.iter().enumerate() {
        let ab = s.alphas_cumprod()[ti];
        let want = (x0.get(b).unwrap().affine(ab.sqrt(), 0.0).unwrap()
            + noise
                .get(b)
                .unwrap()
                .affine((1.0 - ab).sqrt(), 0.0)
                .unwrap())
        .unwrap();
        let err = common::max_abs(&got.get(b).unwrap(), &want);
        assert!(err < 1e-6, "t={ti}: {err:e}");
    }
    // t = 0 is almost clean, t = 99 almost pure noise
    assert!(common::max_abs(&got.get(0).unwrap(), &x0.get(0).unwrap()) < 0.1);
    assert!(common::max_abs(&got.get(2).unwrap(), &noise.get(2).unwrap()) < 0.05);
    // bad timesteps are errors
    let bad = Tensor::new(&[0i64, 37, 100], &dev).unwrap();
    assert!(s.add_noise(&x0, &noise, &bad).is_err());
    let float = Tensor::new(&[0f32, 1., 2.], &dev).unwrap();
    assert!(s.add_noise(&x0, &noise, &float).is_err());
    let short = Tensor::new(&[0i64, 1], &dev).unwrap();
    assert!(s.add_noise(&x0, &noise, &short).is_err());
    // the training target follows the prediction type
    assert_eq!(
        common::max_abs(&s.training_target(&x0, &noise), &noise),
        0.0
    );
    let sample = NoiseSchedule::new(&ScheduleConfig {
        prediction_type: mtdp::diffusion::PredictionType::Sample,
        ..Default::default()
    })
    .unwrap();
    assert_eq!(
        common::max_abs(&sample.training_target(&x0, &noise), &x0),
        0.0
    );
}

#[test]
fn sampler_and_spacing_names_parse_back() {
    for k in [SamplerKind::Ddpm, SamplerKind::Ddim, SamplerKind::Dpmpp] {
        assert_eq!(k.name().parse::<SamplerKind>().unwrap(), k);
    }
    for s in [
        TimestepSpacing::Leading,
        TimestepSpacing::Trailing,
        TimestepSpacing::Linspace,
    ] {
        assert_eq!(s.name().parse::<TimestepSpacing>().unwrap(), s);
    }
}
