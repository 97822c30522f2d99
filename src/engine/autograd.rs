//! The generic path: the same MLP in candle tensors, input gradients by candle's autograd.
//!
//! Slower on small matrices (per-op graph and allocation costs), but written from the model with
//! no hand-derived backward pass, so it is the reference the fused path is checked against, and
//! the path any architecture without a fused kernel would take.

use super::model::{Activation, DifferentiablePolicy, DistBatch, Head, LogStd, Normalizer, PolicyModel};
use crate::error::{Error, Result};
use candle_core::{DType, Device, Tensor, Var};

pub struct CandleMlp {
    model: PolicyModel,
    device: Device,
    layers: Vec<(Tensor, Tensor)>,
    std_head: Option<(Tensor, Tensor)>,
    normalizer: Option<(Tensor, Tensor, Option<f32>)>,
}

/// candle errors can carry a multi-line backtrace; keep the first line only.
fn cerr(e: candle_core::Error) -> Error {
    let text = e.to_string();
    Error::internal(format!("candle: {}", text.lines().next().unwrap_or("error")))
}

fn dense(d: &super::model::Dense, dev: &Device) -> Result<(Tensor, Tensor)> {
    let w = Tensor::from_slice(&d.weight, (d.out_dim, d.in_dim), dev).map_err(cerr)?;
    let b = Tensor::from_slice(&d.bias, d.out_dim, dev).map_err(cerr)?;
    Ok((w, b))
}

/// The normalizer as `(mean, std, clip)` tensors; `None` when absent.
fn normalizer_tensors(model: &PolicyModel, dev: &Device) -> Result<Option<(Tensor, Tensor, Option<f32>)>> {
    let Some(n) = &model.normalizer else { return Ok(None) };
    Ok(Some((Tensor::from_slice(&n.mean, n.mean.len(), dev).map_err(cerr)?, Tensor::from_slice(&n.std, n.std.len(), dev).map_err(cerr)?, n.clip)))
}

impl CandleMlp {
    pub fn new(model: PolicyModel) -> Result<Self> {
        model.validate()?;
        let device = Device::Cpu;
        let layers = model.layers.iter().map(|d| dense(d, &device)).collect::<Result<Vec<_>>>()?;
        let std_head = match &model.head {
            Head::Gaussian { log_std: LogStd::StateDependent { head: d, .. }, .. } => Some(dense(d, &device)?),
            _ => None,
        };
        let normalizer = normalizer_tensors(&model, &device)?;
        Ok(CandleMlp { model, device, layers, std_head, normalizer })
    }

    /// Swaps the observation normalizer (the caller validates it).
    pub(crate) fn set_normalizer(&mut self, normalizer: Option<Normalizer>) -> Result<()> {
        self.model.normalizer = normalizer;
        self.normalizer = normalizer_tensors(&self.model, &self.device)?;
        Ok(())
    }

    /// Returns (mean or logits, state-dependent log-std if any).
    fn graph(&self, x: &Tensor) -> candle_core::Result<(Tensor, Option<Tensor>)> {
        let mut h = x.clone();
        if let Some((mean, std, clip)) = &self.normalizer {
            h = h.broadcast_sub(mean)?.broadcast_div(std)?;
            if let Some(c) = clip {
                h = h.clamp(-c, *c)?;
            }
        }
        let n = self.layers.len();
        let mut hidden_last = h.clone();
        for (i, (w, b)) in self.layers.iter().enumerate() {
            if i == n - 1 {
                hidden_last = h.clone();
            }
            h = h.matmul(&w.t()?)?.broadcast_add(b)?;
            if i + 1 < n {
                h = match self.model.activation {
                    Activation::Tanh => h.tanh()?,
                    Activation::Relu => h.relu()?,
                };
            }
        }
        let ls = match &self.std_head {
            Some((w, b)) => {
                let raw = hidden_last.matmul(&w.t()?)?.broadcast_add(b)?;
                Some(match self.model.log_std_clamp() {
                    Some(c) => raw.clamp(c.min, c.max)?,
                    None => raw,
                })
            }
            None => None,
        };
        Ok((h, ls))
    }

    fn to_dist(&self, rows: usize, out: &Tensor, ls: &Option<Tensor>) -> Result<DistBatch> {
        let act = self.model.act_dim();
        let primary = out.flatten_all().and_then(|t| t.to_vec1::<f32>()).map_err(cerr)?;
        let log_std = match (&self.model.head, ls) {
            (Head::Categorical, _) => vec![],
            (_, Some(t)) => t.flatten_all().and_then(|t| t.to_vec1::<f32>()).map_err(cerr)?,
            (Head::Gaussian { log_std: LogStd::StateIndependent(v), .. }, None) => v.repeat(rows),
            _ => return Err(Error::internal("candle: missing log-std head")),
        };
        Ok(DistBatch { rows, act_dim: act, primary, log_std })
    }
}

impl DifferentiablePolicy for CandleMlp {
    fn model(&self) -> &PolicyModel {
        &self.model
    }

    fn forward(&self, obs: &[f32], rows: usize) -> Result<DistBatch> {
        let x = Tensor::from_slice(obs, (rows, self.model.obs_dim()), &self.device).map_err(cerr)?;
        let (out, ls) = self.graph(&x).map_err(cerr)?;
        self.to_dist(rows, &out, &ls)
    }

    fn forward_vjp(&self, obs: &[f32], rows: usize, upstream: &mut dyn FnMut(&DistBatch, &mut DistBatch), grad_obs: &mut [f32]) -> Result<DistBatch> {
        let act = self.model.act_dim();
        let x = Var::from_tensor(&Tensor::from_slice(obs, (rows, self.model.obs_dim()), &self.device).map_err(cerr)?).map_err(cerr)?;
        let (out, ls) = self.graph(x.as_tensor()).map_err(cerr)?;
        let dist = self.to_dist(rows, &out, &ls)?;
        let mut g = DistBatch::zeros_like(&dist);
        upstream(&dist, &mut g);
        // The VJP is the gradient of <outputs, upstream>.
        let gp = Tensor::from_slice(&g.primary, (rows, act), &self.device).map_err(cerr)?;
        let mut loss = (out * gp).and_then(|t| t.sum_all()).map_err(cerr)?;
        if let Some(ls) = &ls {
            let gl = Tensor::from_slice(&g.log_std, (rows, act), &self.device).map_err(cerr)?;
            let extra = (ls * gl).and_then(|t| t.sum_all()).map_err(cerr)?;
            loss = (loss + extra).map_err(cerr)?;
        }
        let grads = loss.backward().map_err(cerr)?;
        match grads.get(&x) {
            Some(t) => {
                let v = t.flatten_all().and_then(|t| t.to_dtype(DType::F32)).and_then(|t| t.to_vec1::<f32>()).map_err(cerr)?;
                grad_obs.copy_from_slice(&v);
            }
            None => grad_obs.fill(0.0),
        }
        Ok(dist)
    }
}
