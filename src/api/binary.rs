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
use super::matrix::{Batch, Matrix};
use super::request::{from_json_value, parse_json, shorten, AttackRequest, AttackResponse, MAX_ECHO_CHARS};
use crate::engine::le_bytes::{le_f32, le_f64};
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

/// Client-given names (tensor names, up to the header's size) are echoed shortened, as the JSON
/// path does.
fn bad(field: &str, message: impl Into<String>) -> Error {
    Error::invalid(shorten(field, MAX_ECHO_CHARS), message)
}

/// Reads a binary attack request. Every error names the part of the file at fault (`body`, the
/// tensor, or the parameter inside `request` as the JSON path does).
pub fn decode_attack_request(bytes: &[u8]) -> Result<AttackRequest> {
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
    // With obs_dim ≥ 1 the declared rows are backed by data bytes (the body limit bounds them);
    // a zero width would let a few bytes declare any number of empty rows.
    if dim == 0 {
        return Err(bad(OBSERVATIONS, format!("obs_dim must be ≥ 1, got shape [{rows}, 0]")));
    }
    let data = obs.data();
    let shape_error = || bad(OBSERVATIONS, format!("shape [{rows}, {dim}] does not match its data"));
    let observations = match obs.dtype() {
        Dtype::F32 => Batch::F32(Matrix::new(rows, dim, le_f32(data).collect()).ok_or_else(shape_error)?),
        Dtype::F64 => Batch::F64(Matrix::new(rows, dim, le_f64(data).collect()).ok_or_else(shape_error)?),
        other => return Err(bad(OBSERVATIONS, format!("dtype {other:?}; use F32 or F64"))),
    };
    let params = meta.metadata().as_ref().and_then(|m| m.get(REQUEST_KEY)).map(String::as_str).unwrap_or("{}");
    let mut object: serde_json::Map<String, serde_json::Value> = parse_json(params.as_bytes()).map_err(|e| prefixed(e, REQUEST_KEY))?;
    if object.contains_key(OBSERVATIONS) {
        return Err(bad("request.observations", "the observations go in the tensor `observations`, not in the metadata"));
    }
    // The parameters are read from the parsed object as they are; `observations` is required
    // of a JSON body, so an empty one stands in until the tensor takes its place.
    object.insert(OBSERVATIONS.into(), serde_json::Value::Array(vec![]));
    let mut req: AttackRequest = from_json_value(serde_json::Value::Object(object)).map_err(|e| prefixed(e, REQUEST_KEY))?;
    req.observations = observations;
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

/// `[rows, k]` from one vector per row; `None` when no row has the part. Rows of one answer come
/// from one policy, so they agree; a mix would be an engine bug, not a shape to guess at.
fn per_row(rows: &[&ActionInfo], name: &str, pick: impl Fn(&ActionInfo) -> Option<&Vec<f32>>) -> Result<Option<Owned>> {
    let vecs: Vec<Option<&Vec<f32>>> = rows.iter().map(|r| pick(r)).collect();
    if vecs.iter().all(Option::is_none) {
        return Ok(None);
    }
    let k = vecs.iter().flatten().next().map_or(0, |v| v.len());
    if vecs.iter().any(|v| v.is_none_or(|v| v.len() != k)) {
        return Err(Error::internal(format!("`{name}`: the rows' action parts differ in presence or length")));
    }
    Ok(f32s(rows.len(), vecs.into_iter().flatten().flatten().copied()))
}

fn diagnostics_tensors(per: &[ObservationDiagnostics], out: &mut Vec<(String, Owned)>) -> Result<()> {
    let rows = per.len();
    // js and wasserstein are absent on every row or on none (one policy, one js_samples).
    for (name, some) in
        [("js", per.iter().filter(|d| d.js.is_some()).count()), ("wasserstein", per.iter().filter(|d| d.wasserstein.is_some()).count())]
    {
        if some != 0 && some != rows {
            return Err(Error::internal(format!("`diagnostics.{name}`: present on {some} of {rows} rows")));
        }
    }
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
    Ok(())
}

/// Encodes an attack's answer (see the module docs).
pub fn encode_attack_response(mut resp: AttackResponse) -> Result<Vec<u8>> {
    let (rows, dim) = (resp.adversarial_observations.rows(), resp.adversarial_observations.width());
    let mut tensors: Vec<(String, Owned)> = Vec::new();
    let adv = Owned {
        dtype: Dtype::F32,
        shape: vec![rows, dim],
        bytes: std::mem::take(&mut resp.adversarial_observations).values().iter().flat_map(|v| v.to_le_bytes()).collect(),
    };
    tensors.push(("adversarial_observations".into(), adv));
    diagnostics_tensors(&resp.diagnostics.per_observation, &mut tensors)?;
    resp.diagnostics.per_observation.clear();
    if let Some(actions) = resp.actions.take() {
        for (side, infos) in [("clean", &actions.clean), ("adversarial", &actions.adversarial)] {
            let refs: Vec<&ActionInfo> = infos.iter().collect();
            let parts: [(&str, Option<Owned>); 4] = [
                ("action", per_row(&refs, "action", |a| Some(&a.action))?),
                ("mean", per_row(&refs, "mean", |a| a.mean.as_ref())?),
                ("std", per_row(&refs, "std", |a| a.std.as_ref())?),
                ("probabilities", per_row(&refs, "probabilities", |a| a.probabilities.as_ref())?),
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

/// A binary attack request (the client side of [`decode_attack_request`]): the observations as
/// F32 (what the engine computes in), every other field as the `request` metadata.
pub fn encode_attack_request(req: &AttackRequest) -> Result<Vec<u8>> {
    let (rows, dim) = (req.observations.rows(), req.observations.width());
    let bytes: Vec<u8> = match &req.observations {
        Batch::F32(m) => m.values().iter().flat_map(|v| v.to_le_bytes()).collect(),
        Batch::F64(m) => m.values().iter().flat_map(|v| (*v as f32).to_le_bytes()).collect(),
    };
    let mut params = serde_json::to_value(req).map_err(|e| Error::internal(e.to_string()))?;
    if let Some(m) = params.as_object_mut() {
        m.remove(OBSERVATIONS);
    }
    let view = TensorView::new(Dtype::F32, vec![rows, dim], &bytes).map_err(|e| Error::internal(format!("safetensors: {e}")))?;
    let meta: HashMap<String, String> = [(REQUEST_KEY.to_string(), params.to_string())].into();
    safetensors::serialize([(OBSERVATIONS, view)], Some(meta)).map_err(|e| Error::internal(format!("safetensors: {e}")))
}

fn read_f32(st: &SafeTensors<'_>, name: &str) -> Result<(Vec<usize>, Vec<f32>)> {
    let t = st.tensor(name).map_err(|_| bad(name, "missing tensor"))?;
    if t.dtype() != Dtype::F32 {
        return Err(bad(name, format!("dtype {:?}, expected F32", t.dtype())));
    }
    Ok((t.shape().to_vec(), le_f32(t.data()).collect()))
}

fn read_f64(st: &SafeTensors<'_>, name: &str, rows: usize) -> Result<Option<Vec<f64>>> {
    let Ok(t) = st.tensor(name) else { return Ok(None) };
    if t.dtype() != Dtype::F64 || t.shape() != [rows] {
        return Err(bad(name, format!("expected F64 [{rows}], got {:?} {:?}", t.dtype(), t.shape())));
    }
    Ok(Some(le_f64(t.data()).collect()))
}

/// `[rows, k]` → one vector per row.
fn split_rows(shape: &[usize], values: Vec<f32>, rows: usize, name: &str) -> Result<Vec<Vec<f32>>> {
    match shape {
        [0, _] if rows == 0 => Ok(vec![]),
        // A zero width would let a few bytes declare any number of empty rows.
        [r, k] if *r == rows && *k > 0 => Ok(values.chunks_exact(*k).map(<[f32]>::to_vec).collect()),
        other => Err(bad(name, format!("expected [{rows}, k], got {other:?}"))),
    }
}

/// Reads a binary answer back into the [`AttackResponse`] the JSON answer would have been (the
/// client side of [`encode_attack_response`]).
pub fn decode_attack_response(bytes: &[u8]) -> Result<AttackResponse> {
    let st = SafeTensors::deserialize(bytes).map_err(|e| bad("body", format!("not a valid safetensors file ({e})")))?;
    let (_, meta) = SafeTensors::read_metadata(bytes).map_err(|e| bad("body", format!("not a valid safetensors file ({e})")))?;
    let json = meta.metadata().as_ref().and_then(|m| m.get(RESPONSE_KEY)).ok_or_else(|| bad(RESPONSE_KEY, "missing metadata"))?;
    let mut resp: AttackResponse = parse_json(json.as_bytes()).map_err(|e| prefixed(e, RESPONSE_KEY))?;
    let (shape, adv) = read_f32(&st, "adversarial_observations")?;
    let rows = shape.first().copied().unwrap_or(0);
    resp.adversarial_observations = match shape[..] {
        [r, k] if k > 0 || r == 0 => Matrix::new(r, k, adv),
        _ => None,
    }
    .ok_or_else(|| bad("adversarial_observations", format!("expected [rows, obs_dim], got {shape:?}")))?;
    let col = |name: &str| -> Result<Vec<f64>> {
        let name = format!("diagnostics.{name}");
        read_f64(&st, &name, rows)?.ok_or_else(|| bad(&name, "missing tensor"))
    };
    let (bh, kl, jl, ju, linf, l2, shift) =
        (col("bhattacharyya")?, col("kl")?, col("js_lower")?, col("js_upper")?, col("linf")?, col("l2")?, col("action_shift")?);
    let js = read_f64(&st, "diagnostics.js", rows)?;
    let w2 = read_f64(&st, "diagnostics.wasserstein", rows)?;
    let nan = st.tensor("diagnostics.nan_gradients").map_err(|_| bad("diagnostics.nan_gradients", "missing tensor"))?;
    if nan.dtype() != Dtype::U32 || nan.shape() != [rows] {
        return Err(bad("diagnostics.nan_gradients", format!("expected U32 [{rows}]")));
    }
    let nan: Vec<u32> = nan.data().chunks_exact(4).map(|c| u32::from_le_bytes(c.try_into().unwrap())).collect();
    resp.diagnostics.per_observation = (0..rows)
        .map(|r| ObservationDiagnostics {
            divergences: super::diagnostics::Divergences {
                bhattacharyya: bh[r],
                kl: kl[r],
                js: js.as_ref().map(|v| v[r]),
                js_lower: jl[r],
                js_upper: ju[r],
                wasserstein: w2.as_ref().map(|v| v[r]),
                linf: linf[r],
                l2: l2[r],
                action_shift: shift[r],
            },
            nan_gradients: nan[r],
        })
        .collect();
    if st.names().iter().any(|n| n.starts_with("actions.")) {
        let side = |side: &str| -> Result<Vec<ActionInfo>> {
            let part = |p: &str| -> Result<Option<Vec<Vec<f32>>>> {
                let name = format!("actions.{side}.{p}");
                if st.tensor(&name).is_err() {
                    return Ok(None);
                }
                let (shape, v) = read_f32(&st, &name)?;
                split_rows(&shape, v, rows, &name).map(Some)
            };
            let action = part("action")?.ok_or_else(|| bad(&format!("actions.{side}.action"), "missing tensor"))?;
            let (mut mean, mut std, mut probabilities) = (part("mean")?, part("std")?, part("probabilities")?);
            Ok(action
                .into_iter()
                .enumerate()
                .map(|(r, action)| ActionInfo {
                    mean: mean.as_mut().map(|m| std::mem::take(&mut m[r])),
                    std: std.as_mut().map(|m| std::mem::take(&mut m[r])),
                    probabilities: probabilities.as_mut().map(|m| std::mem::take(&mut m[r])),
                    action,
                })
                .collect())
        };
        resp.actions = Some(super::request::ActionsPair { clean: side("clean")?, adversarial: side("adversarial")? });
    }
    Ok(resp)
}
