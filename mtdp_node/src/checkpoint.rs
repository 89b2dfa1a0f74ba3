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
        let ckerr = |m: String| Error::checkpoint(path, m);
        let (_, meta) = safetensors::SafeTensors::read_metadata(&bytes)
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
        let config: PolicyConfig = serde_json::from_str(cfg_json)
            .map_err(|e| ckerr(format!("invalid `mtdp.config`: {e}")))?;
        config.validate().map_err(|e| ckerr(e.to_string()))?;
        let tensors = candle_core::safetensors::load_buffer(&bytes, device)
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

/// A VarBuilder backend over a tensor map that records every name and shape the network asks
/// for, so that all mismatches can be reported together (see [`StrictWeights::finish`]).
pub struct StrictWeights {
    tensors: HashMap<String, Tensor>,
    problems: Mutex<Vec<String>>,
    used: Mutex<BTreeSet<String>>,
}

impl StrictWeights {
    pub fn new(tensors: HashMap<String, Tensor>) -> std::sync::Arc<Self> {
        std::sync::Arc::new(Self {
            tensors,
            problems: Mutex::new(vec![]),
            used: Mutex::new(BTreeSet::new()),
        })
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
                if let Ok(mut p) = w.problems.lock() {
                    p.push(format!(
                        "`{name}` has shape {:?}, the model expects {:?}",
                        t.dims(),
                        s.dims()
                    ));
                }
                Tensor::zeros(s, dtype, dev)
            }
            None => {
                if let Ok(mut p) = w.problems.lock() {
                    p.push(format!("missing weight `{name}` {:?}", s.dims()));
                }
                Tensor::zeros(s, dtype, dev)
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
