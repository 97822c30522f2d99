//! The tensors a policy file is read into, the limits checked on them, and the layers built from
//! them: what every file reader (`loader`, `sb3`) shares.

use super::model::{Dense, Head, LogStd, PolicyModel};
use crate::error::{Error, Result};
use std::collections::HashMap;

/// Named f32 tensors: name → (shape, values).
pub type TensorMap = HashMap<String, (Vec<usize>, Vec<f32>)>;

/// What one policy file may hold, checked on the declared shapes before any tensor is copied.
///
/// The defaults fit every MLP policy of the RL libraries we read (a few layers of ≤ 1024 units)
/// with a wide margin; the service's `--max-layers`, `--max-policy-params` and
/// `--max-policy-memory` set them.
#[derive(Clone, Debug, PartialEq)]
pub struct LoadLimits {
    /// Linear layers in the mean network. candle's backward pass recurses once per graph node,
    /// so depth is bounded for the stack's sake (see [`MAX_LAYERS_CEILING`]).
    pub max_layers: usize,
    /// Parameters (elements of all tensors) in one file.
    pub max_params: usize,
    /// Estimated resident bytes of the loaded policy (both backends, padding included).
    pub max_memory_bytes: u64,
}

/// The largest `max_layers` the service accepts: at this depth candle's recursive backward pass
/// stays well inside the workers' stacks ([`super::attack::WORKER_STACK_BYTES`]).
pub const MAX_LAYERS_CEILING: usize = 1024;

impl Default for LoadLimits {
    fn default() -> Self {
        LoadLimits { max_layers: 64, max_params: 8 << 20, max_memory_bytes: 1 << 30 }
    }
}

fn limit_error(field: &str, message: String) -> Error {
    Error::LimitExceeded { field: field.into(), message }
}

impl LoadLimits {
    /// Checks declared tensor shapes (name, shape) before anything is allocated for them.
    pub fn check_declared<'s>(&self, shapes: impl IntoIterator<Item = (&'s str, &'s [usize])>) -> Result<()> {
        let mut params: u128 = 0;
        let mut matrices = 0usize;
        let mut memory: u128 = 0;
        for (name, shape) in shapes {
            // An empty dimension would make every product below 0 and pass the limits, while the
            // other dimension could still be huge.
            if shape.contains(&0) {
                return Err(Error::policy_format(format!("tensor `{name}` has shape {shape:?}: a dimension of 0")));
            }
            let n = shape.iter().fold(1u128, |a, &d| a.saturating_mul(d as u128));
            params = params.saturating_add(n);
            if shape.len() == 2 && !name.contains("normalizer") {
                matrices += 1;
                memory = memory.saturating_add(matrix_resident_bytes(shape[0], shape[1]) as u128);
            } else {
                memory = memory.saturating_add(n.saturating_mul(8));
            }
        }
        if params > self.max_params as u128 {
            return Err(limit_error(
                "max_policy_params",
                format!("the policy file declares {params} parameters; this server loads at most {} (--max-policy-params)", self.max_params),
            ));
        }
        // Mean layers plus a possible log-std head and value/critic matrices beside them.
        if matrices > 2 * self.max_layers + 2 {
            return Err(limit_error(
                "max_layers",
                format!("the policy file declares {matrices} weight matrices; this server loads at most {} layers (--max-layers)", self.max_layers),
            ));
        }
        if memory > self.max_memory_bytes as u128 {
            return Err(limit_error(
                "max_policy_memory",
                format!(
                    "the policy would take about {memory} bytes in memory (weights padded to 16 lanes, both backends); \
                     the limit is {} (--max-policy-memory)",
                    self.max_memory_bytes
                ),
            ));
        }
        Ok(())
    }

    /// Checks a built model's depth and estimated memory.
    pub fn check_model(&self, model: &PolicyModel) -> Result<()> {
        if model.layers.len() > self.max_layers {
            return Err(limit_error(
                "max_layers",
                format!("the policy has {} Linear layers; this server loads at most {} (--max-layers)", model.layers.len(), self.max_layers),
            ));
        }
        let bytes = resident_bytes(model);
        if bytes > self.max_memory_bytes {
            return Err(limit_error(
                "max_policy_memory",
                format!("the policy would take about {bytes} bytes in memory; the limit is {} (--max-policy-memory)", self.max_memory_bytes),
            ));
        }
        Ok(())
    }
}

/// Bytes a `[out, in]` layer costs once loaded: four plain copies and the fused path's two
/// transposed copies padded to 16 lanes.
fn matrix_resident_bytes(out_dim: usize, in_dim: usize) -> u64 {
    let pad = |n: usize| n.div_ceil(16) as u64 * 16;
    let plain = (out_dim as u64 * in_dim as u64 + out_dim as u64) * 4;
    let fused = (2 * pad(out_dim) * pad(in_dim) + pad(out_dim)) * 4;
    // The loaded policy's model, the fused and the candle backends' own copies of it, and
    // candle's tensors: four plain copies, plus the fused path's padded pair.
    4 * plain + fused
}

/// Estimated resident bytes of a loaded policy (see `matrix_resident_bytes`).
pub fn resident_bytes(model: &PolicyModel) -> u64 {
    let mut n: u64 = model.layers.iter().map(|l| matrix_resident_bytes(l.out_dim, l.in_dim)).sum();
    if let Head::Gaussian { log_std: LogStd::StateDependent { head: d, .. }, .. } = &model.head {
        n += matrix_resident_bytes(d.out_dim, d.in_dim);
    }
    n + model.normalizer.as_ref().map_or(0, |norm| norm.mean.len() as u64 * 16)
}

/// The tensor `name`, or an error naming it.
pub fn get<'a>(t: &'a TensorMap, name: &str) -> Result<&'a (Vec<usize>, Vec<f32>)> {
    t.get(name).ok_or_else(|| Error::policy_format(format!("missing tensor `{name}`")))
}

pub fn expect_shape(name: &str, got: &[usize], want: &[usize]) -> Result<()> {
    if got != want {
        return Err(Error::policy_format(format!("tensor `{name}` has shape {got:?}, expected {want:?}")));
    }
    Ok(())
}

/// A Linear layer `prefix{weight,bias}`; `in_dim` is what the previous layer produces.
pub fn linear(t: &TensorMap, prefix: &str, in_dim: Option<usize>) -> Result<Dense> {
    let wn = format!("{prefix}weight");
    let bn = format!("{prefix}bias");
    let (ws, wv) = get(t, &wn)?;
    if ws.len() != 2 {
        return Err(Error::policy_format(format!("tensor `{wn}` has shape {ws:?}, expected a 2-D [out, in] weight")));
    }
    if let Some(i) = in_dim {
        if ws[1] != i {
            return Err(Error::policy_format(format!(
                "tensor `{wn}` has shape {ws:?}, expected [{}, {i}] (its input must match the previous layer's {i} outputs)",
                ws[0]
            )));
        }
    }
    let (bs, bv) = get(t, &bn)?;
    expect_shape(&bn, bs, &[ws[0]])?;
    Dense::new(ws[1], ws[0], wv.clone(), bv.clone())
}

/// The Linear layers `prefix<i>.{weight,bias}` in index order, each fed by the one before
/// (`allow_empty`: none is fine, as for an SB3 policy with `net_arch=[]`).
pub fn linear_chain(t: &TensorMap, prefix: &str, allow_empty: bool) -> Result<Vec<Dense>> {
    if allow_empty && !t.keys().any(|k| k.starts_with(prefix)) {
        return Ok(Vec::new());
    }
    let mut layers: Vec<Dense> = Vec::new();
    for i in layer_indices(t, prefix)? {
        let l = linear(t, &format!("{prefix}{i}."), layers.last().map(|l| l.out_dim))?;
        layers.push(l);
    }
    Ok(layers)
}

fn layer_indices(t: &TensorMap, prefix: &str) -> Result<Vec<usize>> {
    let mut idx: Vec<usize> = Vec::new();
    for k in t.keys() {
        if let Some(rest) = k.strip_prefix(prefix) {
            let n = rest.split('.').next().unwrap_or("");
            match n.parse::<usize>() {
                Ok(i) => idx.push(i),
                Err(_) => return Err(Error::policy_format(format!("unexpected tensor `{k}` (expected `{prefix}<index>.weight`)"))),
            }
        }
    }
    idx.sort_unstable();
    idx.dedup();
    if idx.is_empty() {
        return Err(Error::policy_format(format!("missing tensor `{prefix}0.weight` (no mean-network layers found)")));
    }
    Ok(idx)
}
