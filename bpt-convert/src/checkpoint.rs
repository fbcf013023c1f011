//! Reading a PyTorch PCT state dict from safetensors: names (a `module.`
//! prefix stripped), shapes, and f32/f16/bf16/f64 data widened to f32.

use anyhow::{anyhow, bail, Context, Result};
use safetensors::{Dtype, SafeTensors};
use std::collections::BTreeMap;

/// One tensor of the checkpoint, widened to f32.
#[derive(Clone, Debug)]
pub struct Tensor {
    /// Shape as stored.
    pub shape: Vec<usize>,
    /// Row-major values.
    pub data: Vec<f32>,
}

/// A checkpoint: tensors by name (prefix stripped), and which names were used.
#[derive(Debug, Default)]
pub struct Checkpoint {
    tensors: BTreeMap<String, Tensor>,
    used: std::cell::RefCell<std::collections::BTreeSet<String>>,
}

fn widen(name: &str, dtype: Dtype, data: &[u8]) -> Result<Vec<f32>> {
    let chunks = |n: usize| -> Result<std::slice::ChunksExact<'_, u8>> {
        if !data.len().is_multiple_of(n) {
            bail!(
                "tensor `{name}`: data length {} is not a multiple of {n}",
                data.len()
            );
        }
        Ok(data.chunks_exact(n))
    };
    Ok(match dtype {
        Dtype::F32 => chunks(4)?
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect(),
        Dtype::F64 => chunks(8)?
            .map(|c| f64::from_le_bytes([c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7]]) as f32)
            .collect(),
        Dtype::F16 => chunks(2)?
            .map(|c| half::f16::from_le_bytes([c[0], c[1]]).to_f32())
            .collect(),
        Dtype::BF16 => chunks(2)?
            .map(|c| half::bf16::from_le_bytes([c[0], c[1]]).to_f32())
            .collect(),
        other => bail!("tensor `{name}`: unsupported dtype {other:?} (need f32, f16, bf16 or f64)"),
    })
}

impl Checkpoint {
    /// Parses safetensors bytes. Only integer tensors (such as BatchNorm's
    /// `num_batches_tracked`) may have a non-float dtype; they are kept out.
    pub fn parse(bytes: &[u8]) -> Result<Checkpoint> {
        let st = SafeTensors::deserialize(bytes)
            .map_err(|e| anyhow!("not a valid safetensors file: {e}"))?;
        let mut tensors = BTreeMap::new();
        for (name, view) in st.tensors() {
            let key = name.strip_prefix("module.").unwrap_or(&name).to_string();
            if key.ends_with("num_batches_tracked") {
                continue;
            }
            let data = match view.dtype() {
                Dtype::F32 | Dtype::F64 | Dtype::F16 | Dtype::BF16 => {
                    widen(&name, view.dtype(), view.data())?
                }
                // Tensors the model does not name are only warned about; keep them with no data.
                _ => Vec::new(),
            };
            let t = Tensor {
                shape: view.shape().to_vec(),
                data,
            };
            if tensors.insert(key.clone(), t).is_some() {
                bail!("tensor `{key}` appears twice (with and without `module.`)");
            }
        }
        Ok(Checkpoint {
            tensors,
            used: Default::default(),
        })
    }

    /// Reads and parses a file.
    pub fn load(path: &std::path::Path) -> Result<Checkpoint> {
        let bytes =
            std::fs::read(path).with_context(|| format!("cannot read {}", path.display()))?;
        Self::parse(&bytes).with_context(|| format!("reading checkpoint {}", path.display()))
    }

    /// Whether a tensor exists.
    pub fn has(&self, name: &str) -> bool {
        self.tensors.contains_key(name)
    }

    /// The shape of a tensor, if present.
    pub fn shape(&self, name: &str) -> Option<&[usize]> {
        self.tensors.get(name).map(|t| t.shape.as_slice())
    }

    /// A tensor that must exist with `shape` (conv weights `[o, i, 1]` are
    /// accepted for `[o, i]`), its values checked finite; marks it used.
    pub fn get(&self, name: &str, shape: &[usize]) -> Result<&[f32]> {
        let t = self
            .tensors
            .get(name)
            .ok_or_else(|| anyhow!("missing tensor `{name}` (expected shape {shape:?})"))?;
        let ok = t.shape == shape
            || (shape.len() == 2
                && t.shape.len() == 3
                && t.shape[..2] == *shape
                && t.shape[2] == 1);
        if !ok {
            bail!(
                "tensor `{name}` has shape {:?}, expected {shape:?}",
                t.shape
            );
        }
        let n: usize = shape.iter().product();
        if t.data.len() != n {
            bail!(
                "tensor `{name}` has an unsupported dtype or {} values for shape {shape:?}",
                t.data.len()
            );
        }
        if let Some(i) = t.data.iter().position(|v| !v.is_finite()) {
            bail!("tensor `{name}` holds a non-finite value at flat index {i}");
        }
        self.used.borrow_mut().insert(name.to_string());
        Ok(&t.data)
    }

    /// Marks a tensor as consumed without reading it (e.g. a duplicate `k_conv`).
    pub fn mark_used(&self, name: &str) {
        self.used.borrow_mut().insert(name.to_string());
    }

    /// Tensors never read.
    pub fn unused(&self) -> Vec<String> {
        let used = self.used.borrow();
        self.tensors
            .keys()
            .filter(|k| !used.contains(*k))
            .cloned()
            .collect()
    }
}
