//! The self-describing checkpoint: one safetensors file holding
//!
//! - the weights, named as the reference PyTorch `state_dict`s: `model.*` (the noise network),
//!   `obs_encoder.*` (the image encoder, when there is one), and
//!   `normalizer.params_dict.<key>.{scale,offset}` (the normalizer statistics);
//! - in its metadata, `mtdp.format` (= [`FORMAT`]) and `mtdp.config`, the full
//!   [`PolicyConfig`] as JSON (model family and variant, sampler, horizon / To / Ta, observation
//!   spec, action dim), plus free-form `mtdp.*` entries (training step, source file...).
//!
//! Loading checks every weight's name and shape against the network the config describes and
//! reports *all* mismatches at once.

use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::path::Path;
use std::sync::Mutex;

use candle_core::{DType, Device, Shape, Tensor};
use candle_nn::var_builder::SimpleBackend;
use candle_nn::VarBuilder;

use crate::config::PolicyConfig;
use crate::{Error, Result};

/// The value of the `mtdp.format` metadata entry.
pub const FORMAT: &str = "mtdp-policy-v1";

/// Reference buffers that are not parameters (they are recomputed), accepted and ignored.
const IGNORED_SUFFIXES: &[&str] = &["model.mask", "model.memory_mask", "model._dummy_variable"];

/// Limits on what a checkpoint's config may declare. Real policies stay far below them; beyond
/// them the config is corrupt (or hostile), and the noise schedule, the network and its buffers
/// it describes would take unbounded memory and time to build.
pub mod limits {
    /// Any integer of the config (layer counts, widths, ...).
    pub const MAX_INT: u64 = 1 << 24;
    /// `schedule.num_train_timesteps` and `sampler.num_inference_steps`.
    pub const MAX_TIMESTEPS: usize = 100_000;
    /// `horizon`, `n_obs_steps`, `n_action_steps`, `action_start`.
    pub const MAX_STEPS: usize = 4096;
    /// `action_dim`, each low-dim size, and their sum.
    pub const MAX_DIM: usize = 1 << 16;
    /// Cameras of one observation.
    pub const MAX_CAMERAS: usize = 64;
    /// Camera height / width (and crop sizes).
    pub const MAX_IMAGE_SIDE: usize = 8192;
}

/// Refuses any integer larger than [`limits::MAX_INT`] (or negative) in the config JSON, before
/// it is typed: sizes derived from such values overflow.
fn check_json_ints(v: &serde_json::Value, at: &str) -> std::result::Result<(), String> {
    use serde_json::Value as J;
    match v {
        J::Number(n) if n.is_u64() || n.is_i64() => match n.as_u64() {
            Some(u) if u <= limits::MAX_INT => Ok(()),
            _ => Err(format!(
                "`{at}` = {n} is out of range (integers must lie in 0..={})",
                limits::MAX_INT
            )),
        },
        J::Array(a) => a
            .iter()
            .enumerate()
            .try_for_each(|(i, x)| check_json_ints(x, &format!("{at}[{i}]"))),
        J::Object(m) => m
            .iter()
            .try_for_each(|(k, x)| check_json_ints(x, &format!("{at}.{k}"))),
        _ => Ok(()),
    }
}

/// Checks the sizes the config declares against [`limits`], and the divisors the network
/// build relies on (the config's own consistency is [`PolicyConfig::validate`]'s job). Used on
/// every config read from a file: checkpoints and imported diffusion_policy cfgs.
pub(crate) fn check_declared_sizes(c: &PolicyConfig) -> std::result::Result<(), String> {
    use crate::model::ModelConfig;
    use limits::*;
    // `ConditionalUnet1D::with_second_blocks` computes `channels % n_groups`
    let unet = match &c.model {
        ModelConfig::DpUnet(u) => Some(u),
        ModelConfig::Mudp(m) => Some(&m.unet),
        _ => None,
    };
    if let Some(u) = unet {
        if u.n_groups == 0 {
            return Err("model.n_groups must be at least 1".into());
        }
    }
    let over = |what: &str, v: usize, max: usize| -> std::result::Result<(), String> {
        if v > max {
            Err(format!("{what} = {v} is implausibly large (at most {max})"))
        } else {
            Ok(())
        }
    };
    over(
        "schedule.num_train_timesteps",
        c.schedule.num_train_timesteps,
        MAX_TIMESTEPS,
    )?;
    over(
        "sampler.num_inference_steps",
        c.sampler.num_inference_steps,
        MAX_TIMESTEPS,
    )?;
    over("horizon", c.horizon, MAX_STEPS)?;
    over("n_obs_steps", c.n_obs_steps, MAX_STEPS)?;
    over("n_action_steps", c.n_action_steps, MAX_STEPS)?;
    over("action_start", c.action_start.unwrap_or(0), MAX_STEPS)?;
    over("action_dim", c.action_dim, MAX_DIM)?;
    over("number of low-dim inputs", c.obs.low_dim.len(), MAX_DIM)?;
    for l in &c.obs.low_dim {
        over(&format!("obs.low_dim `{}`", l.name), l.dim, MAX_DIM)?;
    }
    over("sum of the low-dim sizes", c.obs.low_dim_total(), MAX_DIM)?;
    over("number of cameras", c.obs.cameras.len(), MAX_CAMERAS)?;
    for cam in &c.obs.cameras {
        let (ch, cw) = cam.crop.unwrap_or((0, 0));
        for (what, v) in [
            ("height", cam.height),
            ("width", cam.width),
            ("crop height", ch),
            ("crop width", cw),
        ] {
            over(&format!("camera `{}` {what}", cam.name), v, MAX_IMAGE_SIDE)?;
        }
    }
    Ok(())
}

/// A checkpoint in memory: the tensors and the metadata.
pub struct Checkpoint {
    pub config: PolicyConfig,
    pub tensors: HashMap<String, Tensor>,
    pub metadata: BTreeMap<String, String>,
}

impl Checkpoint {
    /// Reads and parses a checkpoint file (weights stay on `device`).
    pub fn load(path: &Path, device: &Device) -> Result<Self> {
        let bytes = std::fs::read(path).map_err(|e| Error::Io {
            path: path.into(),
            source: e,
        })?;
        Self::from_bytes(&bytes, path, device)
    }

    /// Parses a checkpoint already in memory (`path` only names it in errors).
    pub fn from_bytes(bytes: &[u8], path: &Path, device: &Device) -> Result<Self> {
        let ckerr = |m: String| Error::checkpoint(path, m);
        let (_, meta) = safetensors::SafeTensors::read_metadata(bytes)
            .map_err(|e| ckerr(format!("not a safetensors file ({e}); is it truncated or a PyTorch .ckpt? (convert .ckpt files with `mtdp import-dp`)")))?;
        let metadata: BTreeMap<String, String> = meta
            .metadata()
            .clone()
            .unwrap_or_default()
            .into_iter()
            .collect();
        match metadata.get("mtdp.format") {
            Some(f) if f == FORMAT => {}
            Some(f) => return Err(ckerr(format!("unsupported checkpoint format `{f}` (this build reads `{FORMAT}`)"))),
            None => return Err(ckerr("no `mtdp.format` metadata: not an mtdp checkpoint (convert diffusion_policy .ckpt files with `mtdp import-dp`)".into())),
        }
        let cfg_json = metadata
            .get("mtdp.config")
            .ok_or_else(|| ckerr("metadata has no `mtdp.config`".into()))?;
        let cfg_value: serde_json::Value = serde_json::from_str(cfg_json)
            .map_err(|e| ckerr(format!("invalid `mtdp.config`: {e}")))?;
        check_json_ints(&cfg_value, "config").map_err(|e| ckerr(format!("`mtdp.config`: {e}")))?;
        let config: PolicyConfig = serde_json::from_value(cfg_value)
            .map_err(|e| ckerr(format!("invalid `mtdp.config`: {e}")))?;
        check_declared_sizes(&config).map_err(|e| ckerr(format!("`mtdp.config`: {e}")))?;
        config.validate().map_err(|e| ckerr(e.to_string()))?;
        let tensors = candle_core::safetensors::load_buffer(bytes, device)
            .map_err(|e| ckerr(format!("cannot read the tensors: {e}")))?;
        Ok(Self {
            config,
            tensors,
            metadata,
        })
    }

    /// Writes `tensors` and `config` (plus `extra` metadata, keys prefixed `mtdp.`).
    pub fn save(
        path: &Path,
        config: &PolicyConfig,
        tensors: &BTreeMap<String, Tensor>,
        extra: &BTreeMap<String, String>,
    ) -> Result<()> {
        let mut meta: HashMap<String, String> = extra
            .iter()
            .map(|(k, v)| (format!("mtdp.{k}"), v.clone()))
            .collect();
        meta.insert("mtdp.format".into(), FORMAT.into());
        meta.insert(
            "mtdp.config".into(),
            serde_json::to_string(config)
                .map_err(|e| Error::config(format!("cannot serialise config: {e}")))?,
        );
        let data: Vec<(String, Tensor)> = tensors
            .iter()
            .map(|(k, t)| Ok((k.clone(), t.to_dtype(DType::F32)?.contiguous()?)))
            .collect::<Result<_>>()?;
        if let Some(dir) = path.parent() {
            if !dir.as_os_str().is_empty() {
                std::fs::create_dir_all(dir).map_err(|e| Error::Io {
                    path: dir.into(),
                    source: e,
                })?;
            }
        }
        // write to a temporary file then rename, so a crash never leaves a half-written checkpoint
        let tmp = path.with_extension("safetensors.tmp");
        safetensors::tensor::serialize_to_file(
            data.iter().map(|(k, t)| (k.as_str(), t)),
            Some(meta),
            &tmp,
        )
        .map_err(|e| Error::checkpoint(path, format!("cannot write: {e}")))?;
        std::fs::rename(&tmp, path).map_err(|e| Error::Io {
            path: path.into(),
            source: e,
        })?;
        Ok(())
    }
}

/// Mismatches collected before the network build is stopped: a config that disagrees with its
/// weights this much (e.g. a corrupt `n_layer`) is not worth building to the end.
const MAX_PROBLEMS: usize = 1000;

/// Placeholders (zeros for missing or mis-shaped weights, so that the build goes on and every
/// mismatch is reported) larger than this many elements and than every weight of the file are
/// refused, and so are placeholders beyond twice the file's weights (or 16 times this) in all:
/// the shapes then come from a config that does not describe these weights, and creating them
/// could take any amount of memory.
const MAX_PLACEHOLDER_ELEMS: usize = 1 << 20;

/// A VarBuilder backend over a tensor map that records every name and shape the network asks
/// for, so that all mismatches can be reported together (see [`StrictWeights::finish`]).
pub struct StrictWeights {
    tensors: HashMap<String, Tensor>,
    /// Element count of the largest tensor in `tensors`.
    largest: usize,
    /// Elements that placeholders may still take, in all (see [`MAX_PLACEHOLDER_ELEMS`]).
    placeholder_budget: Mutex<usize>,
    problems: Mutex<Vec<String>>,
    used: Mutex<BTreeSet<String>>,
}

impl StrictWeights {
    pub fn new(tensors: HashMap<String, Tensor>) -> std::sync::Arc<Self> {
        let largest = tensors.values().map(Tensor::elem_count).max().unwrap_or(0);
        let total: usize = tensors.values().map(Tensor::elem_count).sum();
        std::sync::Arc::new(Self {
            tensors,
            largest,
            placeholder_budget: Mutex::new(total.saturating_mul(2).max(16 * MAX_PLACEHOLDER_ELEMS)),
            problems: Mutex::new(vec![]),
            used: Mutex::new(BTreeSet::new()),
        })
    }

    /// Records `problem`, then returns zeros of shape `s` in place of the weight, or fails when
    /// there are too many problems or the shape is implausibly large (see
    /// [`MAX_PLACEHOLDER_ELEMS`]).
    fn placeholder(
        &self,
        problem: String,
        s: Shape,
        dtype: DType,
        dev: &Device,
    ) -> candle_core::Result<Tensor> {
        let n_problems = match self.problems.lock() {
            Ok(mut p) => {
                p.push(problem.clone());
                p.len()
            }
            Err(_) => 0,
        };
        let elems = s.dims().iter().try_fold(1usize, |n, &d| n.checked_mul(d));
        let limit = self.largest.max(MAX_PLACEHOLDER_ELEMS);
        let within_budget = |n: usize| match self.placeholder_budget.lock() {
            Ok(mut left) => match left.checked_sub(n) {
                Some(l) => {
                    *left = l;
                    true
                }
                None => false,
            },
            Err(_) => false,
        };
        match elems {
            Some(n) if n <= limit && within_budget(n) => {}
            _ => candle_core::bail!(
                "{problem}, and the checkpoint holds no weights that large: its config does not \
                 describe its weights (corrupt, or edited by hand?)"
            ),
        }
        if n_problems > MAX_PROBLEMS {
            let first = self
                .problems
                .lock()
                .map(|p| p.iter().take(5).cloned().collect::<Vec<_>>().join("; "))
                .unwrap_or_default();
            candle_core::bail!(
                "more than {MAX_PROBLEMS} weight mismatches, the network build was stopped: the \
                 config does not describe the weights (first: {first}; ...)"
            );
        }
        Tensor::zeros(s, dtype, dev)
    }

    /// After the network is built: fails listing missing weights, shape mismatches and weights
    /// in the file that nothing uses (under the given `prefixes`).
    pub fn finish(&self, prefixes: &[&str]) -> std::result::Result<(), String> {
        let mut problems = self.problems.lock().map(|p| p.clone()).unwrap_or_default();
        let used = self.used.lock().map(|u| u.clone()).unwrap_or_default();
        let mut unexpected: Vec<&String> = self
            .tensors
            .keys()
            .filter(|k| prefixes.iter().any(|p| k.starts_with(p)))
            .filter(|k| !used.contains(*k) && !IGNORED_SUFFIXES.iter().any(|s| k.ends_with(s)))
            .collect();
        unexpected.sort();
        for k in unexpected {
            problems.push(format!(
                "unexpected weight `{k}` {:?} (not used by this model config)",
                self.tensors[k].dims()
            ));
        }
        if problems.is_empty() {
            Ok(())
        } else {
            let n = problems.len();
            let shown: Vec<String> = problems.into_iter().take(20).collect();
            let more = if n > 20 {
                format!("; ... and {} more", n - 20)
            } else {
                String::new()
            };
            Err(format!(
                "{n} weight mismatch(es): {}{more}",
                shown.join("; ")
            ))
        }
    }
}

struct Shared(std::sync::Arc<StrictWeights>);

impl SimpleBackend for Shared {
    fn get(
        &self,
        s: Shape,
        name: &str,
        _h: candle_nn::Init,
        dtype: DType,
        dev: &Device,
    ) -> candle_core::Result<Tensor> {
        let w = &self.0;
        if let Ok(mut u) = w.used.lock() {
            u.insert(name.to_string());
        }
        match w.tensors.get(name) {
            Some(t) if t.shape() == &s => t.to_dtype(dtype)?.to_device(dev),
            Some(t) => {
                let problem = format!(
                    "`{name}` has shape {:?}, the model expects {:?}",
                    t.dims(),
                    s.dims()
                );
                w.placeholder(problem, s, dtype, dev)
            }
            None => {
                let problem = format!("missing weight `{name}` {:?}", s.dims());
                w.placeholder(problem, s, dtype, dev)
            }
        }
    }

    fn get_unchecked(&self, name: &str, dtype: DType, dev: &Device) -> candle_core::Result<Tensor> {
        match self.0.tensors.get(name) {
            Some(t) => t.to_dtype(dtype)?.to_device(dev),
            None => candle_core::bail!("missing weight `{name}`"),
        }
    }

    fn contains_tensor(&self, name: &str) -> bool {
        self.0.tensors.contains_key(name)
    }
}

/// A VarBuilder that reads from `weights` and records mismatches instead of failing early.
pub fn strict_var_builder(
    weights: &std::sync::Arc<StrictWeights>,
    device: &Device,
) -> VarBuilder<'static> {
    VarBuilder::from_backend(
        Box::new(Shared(weights.clone())),
        DType::F32,
        device.clone(),
    )
}

/// A VarBuilder backend that creates fresh variables in a [`VarMap`](candle_nn::VarMap) with
/// a seeded RNG, so that initialisation (and with it training) is reproducible.
struct SeededInit {
    varmap: candle_nn::VarMap,
    rng: Mutex<rand::rngs::StdRng>,
}

fn init_values(init: candle_nn::Init, shape: &Shape, rng: &mut rand::rngs::StdRng) -> Vec<f32> {
    use candle_nn::init::{FanInOut, NormalOrUniform};
    use rand::Rng;
    use rand_distr::StandardNormal;
    let n = shape.elem_count();
    let normal = |rng: &mut rand::rngs::StdRng, mean: f64, std: f64| -> Vec<f32> {
        (0..n)
            .map(|_| (mean + std * rng.sample::<f64, _>(StandardNormal)) as f32)
            .collect()
    };
    let uniform = |rng: &mut rand::rngs::StdRng, lo: f64, up: f64| -> Vec<f32> {
        (0..n).map(|_| rng.gen_range(lo..=up) as f32).collect()
    };
    match init {
        candle_nn::Init::Const(v) => vec![v as f32; n],
        candle_nn::Init::Randn { mean, stdev } => normal(rng, mean, stdev),
        candle_nn::Init::Uniform { lo, up } => uniform(rng, lo, up),
        candle_nn::Init::Kaiming {
            dist,
            fan,
            non_linearity,
        } => {
            let fan = match fan {
                FanInOut::FanIn => FanInOut::FanIn.for_shape(shape),
                FanInOut::FanOut => FanInOut::FanOut.for_shape(shape),
            };
            let std = non_linearity.gain() / (fan.max(1) as f64).sqrt();
            match dist {
                NormalOrUniform::Uniform => {
                    let b = 3f64.sqrt() * std;
                    uniform(rng, -b, b)
                }
                NormalOrUniform::Normal => normal(rng, 0.0, std),
            }
        }
    }
}

impl SimpleBackend for SeededInit {
    fn get(
        &self,
        s: Shape,
        name: &str,
        h: candle_nn::Init,
        dtype: DType,
        dev: &Device,
    ) -> candle_core::Result<Tensor> {
        let mut data = self
            .varmap
            .data()
            .lock()
            .map_err(|_| candle_core::Error::Msg("VarMap lock poisoned".into()))?;
        if let Some(v) = data.get(name) {
            if v.shape() != &s {
                candle_core::bail!(
                    "variable `{name}` requested with shape {:?}, exists with {:?}",
                    s.dims(),
                    v.dims()
                );
            }
            return Ok(v.as_tensor().clone());
        }
        let values = {
            let mut rng = self
                .rng
                .lock()
                .map_err(|_| candle_core::Error::Msg("rng lock poisoned".into()))?;
            init_values(h, &s, &mut rng)
        };
        let t = Tensor::from_vec(values, s, dev)?.to_dtype(dtype)?;
        let var = candle_core::Var::from_tensor(&t)?;
        data.insert(name.to_string(), var.clone());
        Ok(var.as_tensor().clone())
    }

    fn get_unchecked(
        &self,
        name: &str,
        _dtype: DType,
        _dev: &Device,
    ) -> candle_core::Result<Tensor> {
        let data = self
            .varmap
            .data()
            .lock()
            .map_err(|_| candle_core::Error::Msg("VarMap lock poisoned".into()))?;
        match data.get(name) {
            Some(v) => Ok(v.as_tensor().clone()),
            None => candle_core::bail!("variable `{name}` does not exist"),
        }
    }

    fn contains_tensor(&self, name: &str) -> bool {
        self.varmap
            .data()
            .lock()
            .map(|d| d.contains_key(name))
            .unwrap_or(false)
    }
}

/// A VarBuilder that creates trainable variables in `varmap`, initialised from `seed`.
/// Variables that already exist in `varmap` are reused (shapes must agree).
pub fn seeded_var_builder(
    varmap: &candle_nn::VarMap,
    seed: u64,
    device: &Device,
) -> VarBuilder<'static> {
    use rand::SeedableRng;
    let backend = SeededInit {
        varmap: varmap.clone(),
        rng: Mutex::new(rand::rngs::StdRng::seed_from_u64(seed)),
    };
    VarBuilder::from_backend(Box::new(backend), DType::F32, device.clone())
}

/// The variables of `varmap` by name (handles to the same storage: setting one sets the map's).
pub fn varmap_vars(varmap: &candle_nn::VarMap) -> Result<BTreeMap<String, candle_core::Var>> {
    let data = varmap
        .data()
        .lock()
        .map_err(|_| Error::config("VarMap lock poisoned"))?;
    Ok(data.iter().map(|(k, v)| (k.clone(), v.clone())).collect())
}

/// Plain (non-variable) copies of every tensor of `varmap`, sorted by name.
pub fn varmap_tensors(varmap: &candle_nn::VarMap) -> Result<BTreeMap<String, Tensor>> {
    let data = varmap
        .data()
        .lock()
        .map_err(|_| Error::config("VarMap lock poisoned"))?;
    data.iter()
        .map(|(k, v)| Ok((k.clone(), v.as_tensor().detach().copy()?)))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::ModelConfig;

    /// A checkpoint file with `config` and no tensors.
    fn file_with(config: &serde_json::Value) -> Vec<u8> {
        let meta = HashMap::from([
            ("mtdp.format".to_string(), FORMAT.to_string()),
            ("mtdp.config".to_string(), config.to_string()),
        ]);
        let none: Vec<(&str, Tensor)> = vec![];
        safetensors::tensor::serialize(none, Some(meta)).unwrap()
    }

    fn load(config: &serde_json::Value) -> Result<Checkpoint> {
        Checkpoint::from_bytes(&file_with(config), Path::new("t.safetensors"), &Device::Cpu)
    }

    fn tiny(model: &str) -> serde_json::Value {
        serde_json::to_value(crate::presets::policy_config("tiny", model).unwrap()).unwrap()
    }

    #[test]
    fn declared_sizes_beyond_the_limits_are_refused() {
        // what the fuzzer found (each hung, overflowed or divided by zero before)
        let mut c = tiny("dp_unet");
        c["schedule"]["num_train_timesteps"] = 1_073_741_824u64.into();
        let e = load(&c).err().unwrap().to_string();
        assert!(e.contains("num_train_timesteps"), "{e}");
        let mut c = tiny("dp_unet");
        c["model"]["n_groups"] = 0.into();
        let e = load(&c).err().unwrap().to_string();
        assert!(e.contains("n_groups"), "{e}");
        let mut c = tiny("mtdp");
        c["action_start"] = u64::MAX.into();
        let e = load(&c).err().unwrap().to_string();
        assert!(e.contains("out of range"), "{e}");
        let mut c = tiny("mtdp");
        c["obs"]["low_dim"][0]["dim"] = (1u64 << 24).into();
        let e = load(&c).err().unwrap().to_string();
        assert!(e.contains("implausibly large"), "{e}");
        assert!(load(&tiny("mtdp")).is_ok());
    }

    #[test]
    fn a_config_far_larger_than_its_weights_stops_the_build() {
        let mut c = tiny("mtdp");
        c["model"]["n_layer"] = 2_000_000.into();
        let ck = load(&c).unwrap();
        assert!(matches!(&ck.config.model, ModelConfig::Mtdp(m) if m.dims.n_layer == 2_000_000));
        let t = std::time::Instant::now();
        let e = crate::policy::Policy::from_checkpoint(ck, Path::new("t.safetensors"))
            .err()
            .unwrap()
            .to_string();
        assert!(e.contains("build was stopped"), "{e}");
        assert!(t.elapsed() < std::time::Duration::from_secs(10));
        // a weight far larger than any in the file is not created as zeros
        let mut c = tiny("mtdp");
        c["model"]["n_emb"] = 1_048_576.into();
        c["model"]["n_head"] = 4.into();
        let ck = load(&c).unwrap();
        let e = crate::policy::Policy::from_checkpoint(ck, Path::new("t.safetensors"))
            .err()
            .unwrap()
            .to_string();
        assert!(e.contains("holds no weights that large"), "{e}");
    }
}
