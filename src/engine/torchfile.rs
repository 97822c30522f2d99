//! PyTorch checkpoints (`torch.save`'s zip: `<prefix>/data.pkl` plus one `<prefix>/data/<key>`
//! entry per storage), read with the bounded [`super::pickle`] reader and [`super::zipread`].
//!
//! The pickle's tensors are *declarations* (storage key, dtype, offset, shape, stride) until
//! [`TensorDecl::values`] copies one out. Each declaration is checked against the storage bytes
//! that are really in the archive when it is read, so a tensor that claims `[100000, 100000]`
//! over an 8-byte storage is an error, not a 40 GB allocation; and the caller can refuse a
//! checkpoint on its declared sizes (element counts, layer counts) before any tensor is copied.

use super::pickle::{self, Node, Pickle, Walk, V};
use super::zipread::Archive;
use crate::error::{Error, Result};

/// Element types a storage may hold; all are read into f32.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Dtype {
    F32,
    F64,
    F16,
    BF16,
    I64,
    I32,
    I16,
    I8,
    U8,
    Bool,
}

impl Dtype {
    fn of_storage(name: &str) -> Option<Dtype> {
        Some(match name {
            "FloatStorage" => Dtype::F32,
            "DoubleStorage" => Dtype::F64,
            "HalfStorage" => Dtype::F16,
            "BFloat16Storage" => Dtype::BF16,
            "LongStorage" => Dtype::I64,
            "IntStorage" => Dtype::I32,
            "ShortStorage" => Dtype::I16,
            "CharStorage" => Dtype::I8,
            "ByteStorage" => Dtype::U8,
            "BoolStorage" => Dtype::Bool,
            _ => return None,
        })
    }
    pub fn size(self) -> usize {
        match self {
            Dtype::F64 | Dtype::I64 => 8,
            Dtype::F32 | Dtype::I32 => 4,
            Dtype::F16 | Dtype::BF16 | Dtype::I16 => 2,
            Dtype::I8 | Dtype::U8 | Dtype::Bool => 1,
        }
    }
    /// Element `i` of little-endian `data` as f32 (the caller has checked the bounds).
    fn read(self, data: &[u8], i: usize) -> f32 {
        let s = &data[i * self.size()..(i + 1) * self.size()];
        match self {
            Dtype::F32 => f32::from_le_bytes(s.try_into().unwrap()),
            Dtype::F64 => f64::from_le_bytes(s.try_into().unwrap()) as f32,
            Dtype::F16 => f16_to_f32(u16::from_le_bytes([s[0], s[1]])),
            Dtype::BF16 => f32::from_bits((u16::from_le_bytes([s[0], s[1]]) as u32) << 16),
            Dtype::I64 => i64::from_le_bytes(s.try_into().unwrap()) as f32,
            Dtype::I32 => i32::from_le_bytes(s.try_into().unwrap()) as f32,
            Dtype::I16 => i16::from_le_bytes([s[0], s[1]]) as f32,
            Dtype::I8 => s[0] as i8 as f32,
            Dtype::U8 | Dtype::Bool => s[0] as f32,
        }
    }
}

/// IEEE half to single precision.
fn f16_to_f32(h: u16) -> f32 {
    let sign = ((h >> 15) as u32) << 31;
    let exp = ((h >> 10) & 0x1f) as u32;
    let frac = (h & 0x3ff) as u32;
    let bits = match (exp, frac) {
        (0, 0) => sign,
        (0, f) => {
            // Subnormal: normalise.
            let mut e = 127 - 15 + 1;
            let mut f = f;
            while f & 0x400 == 0 {
                f <<= 1;
                e -= 1;
            }
            sign | ((e as u32) << 23) | ((f & 0x3ff) << 13)
        }
        (0x1f, f) => sign | 0x7f80_0000 | (f << 13),
        (e, f) => sign | ((e + 127 - 15) << 23) | (f << 13),
    };
    f32::from_bits(bits)
}

/// A tensor as the pickle declares it, over its storage's bytes in the archive.
#[derive(Clone, Debug)]
pub struct TensorDecl<'a> {
    pub dtype: Dtype,
    pub shape: Vec<usize>,
    stride: Vec<usize>,
    offset: usize,
    /// The storage entry's bytes (a slice of the upload).
    storage: &'a [u8],
    storage_key: String,
}

impl TensorDecl<'_> {
    /// Elements the shape declares (checked: overflow is an error).
    pub fn numel(&self) -> Result<usize> {
        self.shape.iter().try_fold(1usize, |acc, &d| acc.checked_mul(d)).ok_or_else(|| Error::policy_format("a tensor's shape overflows"))
    }

    /// Checks the declaration against the storage, then copies the elements out (row-major).
    pub fn values(&self, name: &str) -> Result<Vec<f32>> {
        let numel = self.numel()?;
        let elements = self.storage.len() / self.dtype.size();
        let bad = |why: String| Error::policy_format(format!("tensor `{name}` {why}"));
        if numel > 0 {
            let mut last = self.offset;
            for (&n, &s) in self.shape.iter().zip(&self.stride) {
                last = (n - 1).checked_mul(s).and_then(|v| v.checked_add(last)).ok_or_else(|| bad("has a stride that overflows".into()))?;
            }
            if last >= elements {
                return Err(bad(format!(
                    "declares shape {:?} (offset {}, stride {:?}) but its storage `{}` holds only {elements} elements",
                    self.shape, self.offset, self.stride, self.storage_key
                )));
            }
        }
        let mut out = Vec::with_capacity(numel);
        let mut index = vec![0usize; self.shape.len()];
        for _ in 0..numel {
            let at = self.offset + index.iter().zip(&self.stride).map(|(i, s)| i * s).sum::<usize>();
            out.push(self.dtype.read(self.storage, at));
            for k in (0..index.len()).rev() {
                index[k] += 1;
                if index[k] < self.shape[k] {
                    break;
                }
                index[k] = 0;
            }
        }
        Ok(out)
    }
}

/// Tensors a checkpoint may hold (a policy has a few dozen; optimizer states and critics a few
/// hundred more), dimensions per tensor, and characters per dotted path: each tensor found costs
/// its path and shape, so these bound what a walk over shared nodes can build.
pub const MAX_TENSORS: usize = 16_384;
pub const MAX_DIMS: usize = 16;
pub const MAX_PATH: usize = 1024;

/// A read checkpoint: every tensor by its dotted path (`pi.mean.0.weight`), in pickle order.
pub struct Checkpoint<'a> {
    pub tensors: Vec<(String, TensorDecl<'a>)>,
}

fn fmt_err(what: impl std::fmt::Display) -> Error {
    Error::policy_format(format!("cannot read the PyTorch checkpoint ({what})"))
}

/// The `<prefix>/` under which `data.pkl` lies.
fn data_prefix(archive: &Archive<'_>) -> Result<String> {
    let mut found: Vec<&str> = archive.names().into_iter().filter(|n| *n == "data.pkl" || n.ends_with("/data.pkl")).collect();
    found.sort_by_key(|n| n.len());
    let first = found.first().ok_or_else(|| {
        let mut names = archive.names();
        names.truncate(20);
        fmt_err(format!("no data.pkl in the archive; members: {}", names.join(", ")))
    })?;
    Ok(first[..first.len() - "data.pkl".len()].to_string())
}

/// Reads a `torch.save` zip held in memory.
pub fn read_checkpoint(bytes: &[u8]) -> Result<Checkpoint<'_>> {
    let archive = Archive::parse(bytes)?;
    let prefix = data_prefix(&archive)?;
    if let Some(order) = archive.get(&format!("{prefix}byteorder")) {
        if order.trim_ascii() != b"little" {
            return Err(fmt_err("the storages are big-endian"));
        }
    }
    let pkl = archive.get(&format!("{prefix}data.pkl")).expect("found above");
    let pickle = pickle::read(pkl)?;
    let mut tensors = Vec::new();
    let mut walk = Walk::new();
    collect(&pickle, &archive, &prefix, pickle.root, String::new(), 0, &mut walk, &mut tensors)?;
    Ok(Checkpoint { tensors })
}

/// Walks dicts from `v`, recording every tensor under its dotted path.
#[allow(clippy::too_many_arguments)]
fn collect<'a>(
    pk: &Pickle,
    archive: &Archive<'a>,
    prefix: &str,
    v: V,
    path: String,
    depth: usize,
    walk: &mut Walk,
    out: &mut Vec<(String, TensorDecl<'a>)>,
) -> Result<()> {
    walk.visit(depth)?;
    if let Some(items) = pk.dict(v) {
        for (k, child) in items {
            // Non-string keys (integers in optimizer states) are not module parameters.
            let Some(key) = pk.str(*k) else { continue };
            if path.len() + key.len() + 1 > MAX_PATH {
                return Err(fmt_err(format!("a tensor path longer than {MAX_PATH} characters")));
            }
            let child_path = if path.is_empty() { key.to_string() } else { format!("{path}.{key}") };
            collect(pk, archive, prefix, *child, child_path, depth + 1, walk, out)?;
        }
        return Ok(());
    }
    if let Some(decl) = tensor_of(pk, archive, prefix, v, &path, depth, walk)? {
        if out.len() >= MAX_TENSORS {
            return Err(Error::LimitExceeded {
                field: "checkpoint_tensors".into(),
                message: format!("the checkpoint holds more than {MAX_TENSORS} tensors"),
            });
        }
        out.push((path, decl));
    }
    Ok(())
}

/// A `_rebuild_tensor_v2` / `_rebuild_parameter` call record as a declaration; None for any
/// other value.
fn tensor_of<'a>(
    pk: &Pickle,
    archive: &Archive<'a>,
    prefix: &str,
    v: V,
    path: &str,
    depth: usize,
    walk: &mut Walk,
) -> Result<Option<TensorDecl<'a>>> {
    let Some(Node::Call { func, args, .. }) = pk.node(v) else { return Ok(None) };
    let args = pk.seq(*args).unwrap_or(&[]);
    let bad = |why: &str| fmt_err(format!("tensor `{path}`: {why}"));
    match pk.global(*func) {
        Some(("torch._utils", "_rebuild_parameter" | "_rebuild_parameter_with_state")) => match args.first() {
            // A parameter wraps a tensor; a cycle or a deep chain of wrappers hits the walk's bounds.
            Some(inner) => {
                walk.visit(depth + 1)?;
                tensor_of(pk, archive, prefix, *inner, path, depth + 1, walk)
            }
            None => Err(bad("a parameter without its tensor")),
        },
        Some(("torch._utils", "_rebuild_tensor_v2" | "_rebuild_tensor")) => {
            if args.len() < 4 {
                return Err(bad("a tensor rebuild with too few arguments"));
            }
            let (key, dtype) = storage_of(pk, args[0]).ok_or_else(|| bad("its storage is not a torch storage record"))?;
            let offset = pk.int(args[1]).and_then(|o| usize::try_from(o).ok()).ok_or_else(|| bad("a bad storage offset"))?;
            let dims = |v: V, what: &str| -> Result<Vec<usize>> {
                let items = pk.seq(v).ok_or_else(|| bad(&format!("its {what} is not a tuple")))?;
                if items.len() > MAX_DIMS {
                    return Err(bad(&format!("its {what} has {} dimensions; at most {MAX_DIMS} are read", items.len())));
                }
                items
                    .iter()
                    .map(|d| pk.int(*d).and_then(|d| usize::try_from(d).ok()).ok_or_else(|| bad(&format!("a negative or non-integer {what}"))))
                    .collect()
            };
            let shape = dims(args[2], "size")?;
            let stride = dims(args[3], "stride")?;
            if shape.len() != stride.len() {
                return Err(bad("size and stride have different lengths"));
            }
            // A stride of 0 is a broadcast view: one stored element standing for many.
            if shape.iter().zip(&stride).any(|(&n, &s)| n > 1 && s == 0) {
                return Err(bad("a stride of 0 (a broadcast view); save a contiguous tensor"));
            }
            let entry = format!("{prefix}data/{key}");
            let storage = archive.get(&entry).ok_or_else(|| bad(&format!("its storage `{entry}` is not in the archive")))?;
            Ok(Some(TensorDecl { dtype, shape, stride, offset, storage, storage_key: key }))
        }
        _ => Ok(None),
    }
}

/// `("storage", torch.XStorage, key, location, numel)` → (key, dtype).
fn storage_of(pk: &Pickle, v: V) -> Option<(String, Dtype)> {
    let Some(Node::PersistentId(pid)) = pk.node(v) else { return None };
    let t = pk.seq(*pid)?;
    if t.len() < 3 || pk.str(t[0]) != Some("storage") {
        return None;
    }
    let (module, name) = pk.global(t[1])?;
    if module != "torch" {
        return None;
    }
    Some((pk.str(t[2])?.to_string(), Dtype::of_storage(name)?))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn half_precision_converts_exactly() {
        for (h, f) in [(0x3c00u16, 1.0f32), (0xc000, -2.0), (0x3555, 0.333_251_95), (0x0001, 5.960_464_5e-8), (0x7bff, 65504.0), (0, 0.0)] {
            assert_eq!(f16_to_f32(h), f, "{h:#06x}");
        }
        assert!(f16_to_f32(0x7c00).is_infinite() && f16_to_f32(0x7e00).is_nan());
    }
}
