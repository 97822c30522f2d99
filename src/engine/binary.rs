//! The binary encoding of an attack, for large batches: a safetensors file each way.
//!
//! JSON costs more than the attack on big batches (a 3000-row request is 3.65 MB of decimal
//! text each way, parsed and formatted float by float); safetensors is a JSON header and raw
//! little-endian arrays that every ML stack writes and reads (`safetensors`, or a few lines of
//! numpy), so the rows cross as bytes.
//!
//! **Request** (`Content-Type: application/x-safetensors`): one tensor `observations`, F32 or F64,
//! shape `[rows, obs_dim]`; the file's `__metadata__` holds `request`, the JSON object of every
//! other [`AttackRequest`] field (`{"attack": "dapgd", "iterations": 100, ...}`), validated as the
//! JSON body would be. No other tensor is accepted.
//!
//! **Answer** (`Accept: application/x-safetensors`): F32 `adversarial_observations`
//! `[rows, obs_dim]`; the per-observation diagnostics as F64 `diagnostics.<name>` `[rows]` (one
//! per field of [`Divergences`](super::diagnostics::Divergences) that has a value on every row,
//! `wasserstein` and `js` may be absent) and U32 `diagnostics.nan_gradients` `[rows]`; with
//! `include_actions`, F32 `actions.<clean|adversarial>.<action|mean|std|probabilities>`
//! `[rows, k]`. `__metadata__["response"]` holds the rest of the JSON answer (the batch means,
//! parameters, timings) without those arrays.

use super::diagnostics::{ActionInfo, ObservationDiagnostics};
use super::request::{parse_json, AttackRequest, AttackResponse};
use crate::error::{Error, Result};
use safetensors::tensor::TensorView;
use safetensors::{Dtype, SafeTensors};
use std::collections::HashMap;

/// The media type of both directions.
pub const MEDIA_TYPE: &str = "application/x-safetensors";
/// The metadata key of the request's parameters and of the answer's JSON part.
pub const REQUEST_KEY: &str = "request";
pub const RESPONSE_KEY: &str = "response";
pub const OBSERVATIONS: &str = "observations";

fn bad(field: &str, message: impl Into<String>) -> Error {
    Error::invalid(field, message)
}

/// Reads a binary attack request. Every error names the part of the file at fault (`body`, the
/// tensor, or the parameter inside `request` as the JSON path does).
pub fn parse_attack_request(bytes: &[u8]) -> Result<AttackRequest> {
    // deserialize checks the header, every offset and that each tensor's bytes match its shape.
    let st = SafeTensors::deserialize(bytes).map_err(|e| bad("body", format!("not a valid safetensors file ({e})")))?;
    let (_, meta) = SafeTensors::read_metadata(bytes).map_err(|e| bad("body", format!("not a valid safetensors file ({e})")))?;
    for name in st.names() {
        if name != OBSERVATIONS {
            return Err(bad(name, format!("unknown tensor; a request holds one tensor, `{OBSERVATIONS}`")));
        }
    }
    let obs = st.tensor(OBSERVATIONS).map_err(|_| bad(OBSERVATIONS, "missing tensor: the observations, [rows, obs_dim], F32 or F64"))?;
    let (rows, dim) = match obs.shape() {
        [r, d] => (*r, *d),
        other => return Err(bad(OBSERVATIONS, format!("must be 2-D [rows, obs_dim], got shape {other:?}"))),
    };
    let data = obs.data();
    let values: Vec<f64> = match obs.dtype() {
        Dtype::F32 => data.chunks_exact(4).map(|c| f32::from_le_bytes(c.try_into().unwrap()) as f64).collect(),
        Dtype::F64 => data.chunks_exact(8).map(|c| f64::from_le_bytes(c.try_into().unwrap())).collect(),
        other => return Err(bad(OBSERVATIONS, format!("dtype {other:?}; use F32 or F64"))),
    };
    let params = meta.metadata().as_ref().and_then(|m| m.get(REQUEST_KEY)).map(String::as_str).unwrap_or("{}");
    let mut object: serde_json::Map<String, serde_json::Value> = parse_json(params.as_bytes()).map_err(|e| prefixed(e, REQUEST_KEY))?;
    if object.contains_key(OBSERVATIONS) {
        return Err(bad("request.observations", "the observations go in the tensor `observations`, not in the metadata"));
    }
    object.insert(OBSERVATIONS.into(), serde_json::Value::Array(vec![]));
    let text = serde_json::to_vec(&object).map_err(|e| Error::internal(e.to_string()))?;
    let mut req: AttackRequest = parse_json(&text).map_err(|e| prefixed(e, REQUEST_KEY))?;
    req.observations = if dim == 0 { vec![vec![]; rows] } else { values.chunks_exact(dim).map(<[f64]>::to_vec).collect() };
    Ok(req)
}

/// `field` → `request.field` for errors from the metadata's JSON.
fn prefixed(e: Error, prefix: &str) -> Error {
    match e {
        Error::InvalidInput { field, message } => {
            let field = if field == "body" { prefix.to_string() } else { format!("{prefix}.{field}") };
            Error::InvalidInput { field, message }
        }
        other => other,
    }
}

/// An owned little-endian tensor to serialize.
struct Owned {
    dtype: Dtype,
    shape: Vec<usize>,
    bytes: Vec<u8>,
}

fn f32s(rows: usize, values: impl Iterator<Item = f32>) -> Option<Owned> {
    let bytes: Vec<u8> = values.flat_map(f32::to_le_bytes).collect();
    let k = (bytes.len() / 4).checked_div(rows).unwrap_or(0);
    (k * rows * 4 == bytes.len()).then_some(Owned { dtype: Dtype::F32, shape: vec![rows, k], bytes })
}

/// `[rows, k]` from one vector per row, when every row has one of the same length.
fn per_row(rows: &[&ActionInfo], pick: impl Fn(&ActionInfo) -> Option<&Vec<f32>>) -> Option<Owned> {
    let vecs: Option<Vec<&Vec<f32>>> = rows.iter().map(|r| pick(r)).collect();
    let vecs = vecs?;
    let k = vecs.first().map_or(0, |v| v.len());
    if vecs.iter().any(|v| v.len() != k) {
        return None;
    }
    f32s(rows.len(), vecs.into_iter().flatten().copied())
}

fn diagnostics_tensors(per: &[ObservationDiagnostics], out: &mut Vec<(String, Owned)>) {
    let rows = per.len();
    let f64s = |values: Option<Vec<f64>>| {
        values.map(|v| Owned { dtype: Dtype::F64, shape: vec![rows], bytes: v.iter().flat_map(|x| x.to_le_bytes()).collect() })
    };
    let fields: [(&str, Option<Vec<f64>>); 9] = [
        ("bhattacharyya", Some(per.iter().map(|d| d.bhattacharyya).collect())),
        ("kl", Some(per.iter().map(|d| d.kl).collect())),
        ("js", per.iter().map(|d| d.js).collect()),
        ("js_lower", Some(per.iter().map(|d| d.js_lower).collect())),
        ("js_upper", Some(per.iter().map(|d| d.js_upper).collect())),
        ("wasserstein", per.iter().map(|d| d.wasserstein).collect()),
        ("linf", Some(per.iter().map(|d| d.linf).collect())),
        ("l2", Some(per.iter().map(|d| d.l2).collect())),
        ("action_shift", Some(per.iter().map(|d| d.action_shift).collect())),
    ];
    for (name, values) in fields {
        if let Some(t) = f64s(values) {
            out.push((format!("diagnostics.{name}"), t));
        }
    }
    let nan = Owned { dtype: Dtype::U32, shape: vec![rows], bytes: per.iter().flat_map(|d| d.nan_gradients.to_le_bytes()).collect() };
    out.push(("diagnostics.nan_gradients".into(), nan));
}

/// Encodes an attack's answer (see the module docs).
pub fn encode_attack_response(mut resp: AttackResponse) -> Result<Vec<u8>> {
    let rows = resp.adversarial_observations.len();
    let mut tensors: Vec<(String, Owned)> = Vec::new();
    let dim = resp.adversarial_observations.first().map_or(0, Vec::len);
    let adv = Owned {
        dtype: Dtype::F32,
        shape: vec![rows, dim],
        bytes: std::mem::take(&mut resp.adversarial_observations).into_iter().flatten().flat_map(f32::to_le_bytes).collect(),
    };
    tensors.push(("adversarial_observations".into(), adv));
    diagnostics_tensors(&resp.diagnostics.per_observation, &mut tensors);
    resp.diagnostics.per_observation.clear();
    if let Some(actions) = resp.actions.take() {
        for (side, infos) in [("clean", &actions.clean), ("adversarial", &actions.adversarial)] {
            let refs: Vec<&ActionInfo> = infos.iter().collect();
            let parts: [(&str, Option<Owned>); 4] = [
                ("action", per_row(&refs, |a| Some(&a.action))),
                ("mean", per_row(&refs, |a| a.mean.as_ref())),
                ("std", per_row(&refs, |a| a.std.as_ref())),
                ("probabilities", per_row(&refs, |a| a.probabilities.as_ref())),
            ];
            for (name, t) in parts {
                if let Some(t) = t {
                    tensors.push((format!("actions.{side}.{name}"), t));
                }
            }
        }
    }
    let json = serde_json::to_string(&resp).map_err(|e| Error::internal(e.to_string()))?;
    let views: Vec<(String, TensorView<'_>)> = tensors
        .iter()
        .map(|(n, t)| TensorView::new(t.dtype, t.shape.clone(), &t.bytes).map(|v| (n.clone(), v)))
        .collect::<std::result::Result<_, _>>()
        .map_err(|e| Error::internal(format!("safetensors: {e}")))?;
    let meta: HashMap<String, String> = [(RESPONSE_KEY.to_string(), json)].into();
    safetensors::serialize(views, Some(meta)).map_err(|e| Error::internal(format!("safetensors: {e}")))
}
