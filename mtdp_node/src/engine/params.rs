//! One flat `f32` buffer for every parameter of a network, and the name -> range table the
//! networks resolve their weights through (names as in the checkpoint: `model.input_emb.weight`).

use std::collections::BTreeMap;
use std::ops::Range;

use crate::{Error, Result};

/// Where one named tensor lives in the flat buffer.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Slot {
    pub name: String,
    pub shape: Vec<usize>,
    pub range: Range<usize>,
}

/// The table of a flat parameter buffer: tensors in name order, packed back to back.
#[derive(Clone, Debug, Default)]
pub struct Layout {
    slots: Vec<Slot>,
    index: BTreeMap<String, usize>,
    len: usize,
}

impl Layout {
    /// Packs `shapes` (name -> shape) in name order.
    pub fn new<'a>(shapes: impl IntoIterator<Item = (&'a str, &'a [usize])>) -> Self {
        let mut sorted: Vec<(&str, &[usize])> = shapes.into_iter().collect();
        sorted.sort_by(|a, b| a.0.cmp(b.0));
        let mut l = Layout::default();
        for (name, shape) in sorted {
            let n: usize = shape.iter().product();
            l.index.insert(name.to_string(), l.slots.len());
            l.slots.push(Slot {
                name: name.to_string(),
                shape: shape.to_vec(),
                range: l.len..l.len + n,
            });
            l.len += n;
        }
        l
    }

    /// Total number of values.
    pub fn len(&self) -> usize {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    pub fn slots(&self) -> &[Slot] {
        &self.slots
    }

    /// The range of tensor `name`, which must have `shape`.
    pub fn range(&self, name: &str, shape: &[usize]) -> Result<Range<usize>> {
        let s = self
            .index
            .get(name)
            .map(|&i| &self.slots[i])
            .ok_or_else(|| Error::config(format!("fast engine: no parameter `{name}`")))?;
        if s.shape.iter().product::<usize>() != shape.iter().product::<usize>() {
            return Err(Error::config(format!(
                "fast engine: parameter `{name}` has shape {:?}, the network needs {shape:?}",
                s.shape
            )));
        }
        Ok(s.range.clone())
    }

    /// Whether the layout holds `name`.
    pub fn contains(&self, name: &str) -> bool {
        self.index.contains_key(name)
    }
}
