//! Which dataset arrays become which policy inputs.
//!
//! A [`View`] is a list of [`Field`]s: each output key is one dataset array, or the concatenation
//! of column ranges of several (per step, on the flattened row). Layouts:
//!
//! - `keys`: every camera and low-dim name of the [`ObsSpec`] is a dataset key, used as is.
//! - `pusht_lowdim`: diffusion_policy's PushTLowdimDataset, `obs` = `keypoint` (9 x 2, flattened)
//!   then `state[:, :2]` (agent_pos): 20 values.
//! - `pusht_image`: diffusion_policy's PushTImageDataset, `image` = `img`, `agent_pos` =
//!   `state[:, :2]`.
//! - `fields`: an explicit list.
//!
//! Every layout also has the field `action` (the action array).

use std::collections::BTreeMap;
use std::ops::Range;
use std::sync::Arc;

use serde::{Deserialize, Serialize};

use super::{Array, ReplayBuffer};
use crate::config::ObsSpec;
use crate::{Error, Result};

/// The key of the action in every view.
pub const ACTION: &str = "action";

/// One source of a field: a dataset array, optionally only columns `cols` of its flattened row.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Part {
    pub key: String,
    /// `[start, end)` of the flattened row; the whole row when absent.
    #[serde(default)]
    pub cols: Option<(usize, usize)>,
}

/// One output key of a view.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Field {
    pub name: String,
    pub parts: Vec<Part>,
}

impl Field {
    /// `name` is the dataset array `key`, unchanged.
    pub fn copy(name: &str, key: &str) -> Self {
        Self {
            name: name.into(),
            parts: vec![Part {
                key: key.into(),
                cols: None,
            }],
        }
    }
}

/// How a dataset's arrays map to the policy's inputs. In YAML: `keys`, `pusht_lowdim`,
/// `pusht_image`, or `{fields: [{name, parts: [{key, cols}]}]}`.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq, Default)]
#[serde(try_from = "LayoutRepr", into = "LayoutRepr")]
pub enum Layout {
    #[default]
    Keys,
    PushtLowdim,
    PushtImage,
    Fields(Vec<Field>),
}

/// The config-file form of [`Layout`]: a name, or a map with `fields`.
#[derive(Serialize, Deserialize, Clone)]
#[serde(untagged)]
enum LayoutRepr {
    Name(String),
    Fields { fields: Vec<Field> },
}

impl TryFrom<LayoutRepr> for Layout {
    type Error = String;
    fn try_from(r: LayoutRepr) -> std::result::Result<Self, String> {
        match r {
            LayoutRepr::Name(n) => match n.as_str() {
                "keys" => Ok(Layout::Keys),
                "pusht_lowdim" => Ok(Layout::PushtLowdim),
                "pusht_image" => Ok(Layout::PushtImage),
                _ => Err(format!(
                    "unknown dataset layout `{n}` (expected keys, pusht_lowdim, pusht_image or \
                     {{fields: [...]}})"
                )),
            },
            LayoutRepr::Fields { fields } => Ok(Layout::Fields(fields)),
        }
    }
}

impl From<Layout> for LayoutRepr {
    fn from(l: Layout) -> Self {
        match l {
            Layout::Keys => LayoutRepr::Name("keys".into()),
            Layout::PushtLowdim => LayoutRepr::Name("pusht_lowdim".into()),
            Layout::PushtImage => LayoutRepr::Name("pusht_image".into()),
            Layout::Fields(fields) => LayoutRepr::Fields { fields },
        }
    }
}

/// The fields of one layout, resolved.
#[derive(Clone, Debug, PartialEq)]
pub struct View {
    fields: Vec<Field>,
}

impl View {
    /// Resolves `layout` for `obs`. `action_key` is the action array in the file (default `action`).
    pub fn new(layout: &Layout, obs: &ObsSpec, action_key: Option<&str>) -> Result<Self> {
        let action = Field::copy(ACTION, action_key.unwrap_or(ACTION));
        let state_xy = Part {
            key: "state".into(),
            cols: Some((0, 2)),
        };
        let mut fields = match layout {
            Layout::Keys => obs
                .cameras
                .iter()
                .map(|c| Field::copy(&c.name, &c.name))
                .chain(obs.low_dim.iter().map(|l| Field::copy(&l.name, &l.name)))
                .collect(),
            Layout::PushtLowdim => vec![Field {
                name: "obs".into(),
                parts: vec![
                    Part {
                        key: "keypoint".into(),
                        cols: None,
                    },
                    state_xy,
                ],
            }],
            Layout::PushtImage => vec![
                Field::copy("image", "img"),
                Field {
                    name: "agent_pos".into(),
                    parts: vec![state_xy],
                },
            ],
            Layout::Fields(f) => f.clone(),
        };
        if !fields.iter().any(|f| f.name == ACTION) {
            fields.push(action);
        }
        for (i, f) in fields.iter().enumerate() {
            if f.parts.is_empty() {
                return Err(Error::config(format!(
                    "dataset field `{}` has no parts",
                    f.name
                )));
            }
            if fields[..i].iter().any(|g| g.name == f.name) {
                return Err(Error::config(format!(
                    "dataset field `{}` is given twice",
                    f.name
                )));
            }
        }
        Ok(Self { fields })
    }

    pub fn fields(&self) -> &[Field] {
        &self.fields
    }

    /// The dataset arrays that become the cameras of `obs` (a camera's field is one whole array),
    /// in the spec's camera order: the readers load these as camera streams.
    pub fn camera_source_keys(&self, obs: &ObsSpec) -> Vec<&str> {
        let mut out: Vec<&str> = Vec::new();
        for c in &obs.cameras {
            let Some(f) = self.fields.iter().find(|f| f.name == c.name) else {
                continue;
            };
            if let [Part { key, cols: None }] = f.parts.as_slice() {
                if !out.contains(&key.as_str()) {
                    out.push(key);
                }
            }
        }
        out
    }

    /// The dataset arrays the view reads (each once, in first-use order).
    pub fn source_keys(&self) -> Vec<&str> {
        let mut out: Vec<&str> = Vec::new();
        for p in self.fields.iter().flat_map(|f| &f.parts) {
            if !out.contains(&p.key.as_str()) {
                out.push(&p.key);
            }
        }
        out
    }

    /// Builds the view's buffer from the raw one. A field that is one whole array shares it (no
    /// copy); others are concatenated per step into `f32`.
    pub fn apply(&self, raw: &ReplayBuffer) -> Result<ReplayBuffer> {
        let fail = |m: String| Error::dataset(raw.source(), m);
        let mut arrays = BTreeMap::new();
        for f in &self.fields {
            let out = if let [Part { key, cols: None }] = f.parts.as_slice() {
                raw.get_arc(key)?.clone()
            } else {
                let mut srcs: Vec<(&Array, Range<usize>)> = Vec::new();
                for p in &f.parts {
                    let a = raw.get(&p.key)?;
                    if a.is_image() {
                        return Err(fail(format!(
                            "field `{}`: `{}` is a camera stream; it cannot be sliced or \
                             concatenated",
                            f.name, p.key
                        )));
                    }
                    let r = match p.cols {
                        None => 0..a.row_len(),
                        Some((s, e)) if s < e && e <= a.row_len() => s..e,
                        Some((s, e)) => {
                            return Err(fail(format!(
                                "field `{}`: columns [{s}, {e}) of `{}` are out of its {} \
                                 values per step",
                                f.name,
                                p.key,
                                a.row_len()
                            )))
                        }
                    };
                    srcs.push((a, r));
                }
                let n = raw.n_steps();
                let width: usize = srcs.iter().map(|(_, r)| r.len()).sum();
                let mut data = Vec::with_capacity(n * width);
                let mut row = Vec::new();
                for t in 0..n {
                    for (a, r) in &srcs {
                        row.clear();
                        a.row_f32(t, &mut row);
                        data.extend_from_slice(&row[r.clone()]);
                    }
                }
                Arc::new(Array::from_f32(vec![n, width], data)?)
            };
            arrays.insert(f.name.clone(), out);
        }
        ReplayBuffer::new(raw.source(), arrays, raw.episode_ends().to_vec())
    }

    /// Checks the view's buffer against the observation spec: every camera is a `uint8`
    /// `(T, H, W, 3)` stream of the spec's size (the readers convert float frames), every low-dim
    /// key has the spec's width, and the action exists. Errors name the file and the key.
    pub fn check_against(&self, buf: &ReplayBuffer, obs: &ObsSpec) -> Result<()> {
        let fail = |m: String| Err(Error::dataset(buf.source(), m));
        let have = || buf.keys().collect::<Vec<_>>().join(", ");
        for c in &obs.cameras {
            let Ok(a) = buf.get(&c.name) else {
                return fail(format!(
                    "the observation spec names camera `{}`, which this dataset layout does not \
                     provide (it has: {})",
                    c.name,
                    have()
                ));
            };
            let s = a.shape();
            if !a.is_image() || s[3] != 3 {
                return fail(format!(
                    "camera `{}` must be frames (T, H, W, 3) of one whole dataset array (uint8, \
                     or float 0..255), found shape {s:?}{}",
                    c.name,
                    if a.as_f32().is_some() {
                        " of floats (a camera cannot be sliced or concatenated)"
                    } else {
                        ""
                    }
                ));
            }
            if (s[1], s[2]) != (c.height, c.width) {
                return fail(format!(
                    "camera `{}` frames are {}x{} (HxW) but the observation spec says {}x{}",
                    c.name, s[1], s[2], c.height, c.width
                ));
            }
        }
        for l in &obs.low_dim {
            let Ok(a) = buf.get(&l.name) else {
                return fail(format!(
                    "the observation spec names low-dim key `{}`, which this dataset layout does \
                     not provide (it has: {})",
                    l.name,
                    have()
                ));
            };
            if a.is_image() || a.row_len() != l.dim {
                return fail(format!(
                    "low-dim key `{}` has {} values per step (shape {:?}) but the observation \
                     spec says {}",
                    l.name,
                    a.row_len(),
                    a.shape(),
                    l.dim
                ));
            }
        }
        buf.get(ACTION).map(|_| ())
    }
}
