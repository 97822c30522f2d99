//! The last check before an answer leaves the engine: every number in it is finite.
//!
//! serde_json writes a non-finite float as `null`, which a client would read as "no value". The
//! requests that could produce one are refused with a 422 before any answer is built (the
//! policy's outputs in [`crate::engine::model::DistBatch::check_representable`], the budget's
//! reach in f32); this walk over the serialized form of the answer is the net under them, so a
//! case they miss is an internal error naming the field, never a `null` sent as a number.

use crate::error::{Error, Result};
use serde::ser::{self, Serialize};

/// Walks `value` as serde would serialize it; an error names the first non-finite number's path.
pub fn check<T: Serialize>(value: &T) -> Result<()> {
    let mut walker = Walker { path: Vec::new() };
    value.serialize(&mut walker).map_err(|e| Error::internal(format!("the answer holds a non-finite number at `{}`", e.0)))
}

#[derive(Debug)]
pub struct NonFinite(String);

impl std::fmt::Display for NonFinite {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.0)
    }
}

impl std::error::Error for NonFinite {}

impl ser::Error for NonFinite {
    fn custom<M: std::fmt::Display>(msg: M) -> Self {
        NonFinite(msg.to_string())
    }
}

/// A path segment: a field name, a map key, or an index.
enum Seg {
    Field(&'static str),
    Key(String),
    Index(usize),
}

struct Walker {
    path: Vec<Seg>,
}

impl Walker {
    fn here(&self) -> String {
        let mut s = String::new();
        for seg in &self.path {
            match seg {
                Seg::Field(f) if s.is_empty() => s.push_str(f),
                Seg::Key(f) if s.is_empty() => s.push_str(f),
                Seg::Field(f) => {
                    s.push('.');
                    s.push_str(f);
                }
                Seg::Key(f) => {
                    s.push('.');
                    s.push_str(f);
                }
                Seg::Index(i) => s.push_str(&format!("[{i}]")),
            }
        }
        s
    }

    fn float(&self, v: f64) -> std::result::Result<(), NonFinite> {
        if v.is_finite() {
            Ok(())
        } else {
            Err(NonFinite(self.here()))
        }
    }
}

type R = std::result::Result<(), NonFinite>;

/// Sequences, tuples, maps and structs: each element walked under its index or field name.
pub struct Compound<'a> {
    walker: &'a mut Walker,
    index: usize,
    /// The key of the map entry whose value comes next.
    key: Option<String>,
}

impl Compound<'_> {
    fn element<T: Serialize + ?Sized>(&mut self, seg: Seg, value: &T) -> R {
        self.walker.path.push(seg);
        let r = value.serialize(&mut *self.walker);
        self.walker.path.pop();
        r
    }
    fn next_index<T: Serialize + ?Sized>(&mut self, value: &T) -> R {
        self.index += 1;
        self.element(Seg::Index(self.index - 1), value)
    }
}

macro_rules! ignore {
    ($($name:ident: $t:ty),*) => {
        $(fn $name(self, _v: $t) -> R { Ok(()) })*
    };
}

impl<'a> ser::Serializer for &'a mut Walker {
    type Ok = ();
    type Error = NonFinite;
    type SerializeSeq = Compound<'a>;
    type SerializeTuple = Compound<'a>;
    type SerializeTupleStruct = Compound<'a>;
    type SerializeTupleVariant = Compound<'a>;
    type SerializeMap = Compound<'a>;
    type SerializeStruct = Compound<'a>;
    type SerializeStructVariant = Compound<'a>;

    ignore!(serialize_bool: bool, serialize_i8: i8, serialize_i16: i16, serialize_i32: i32, serialize_i64: i64,
        serialize_u8: u8, serialize_u16: u16, serialize_u32: u32, serialize_u64: u64, serialize_char: char,
        serialize_str: &str, serialize_bytes: &[u8]);

    fn serialize_f32(self, v: f32) -> R {
        self.float(v as f64)
    }
    fn serialize_f64(self, v: f64) -> R {
        self.float(v)
    }
    fn serialize_none(self) -> R {
        Ok(())
    }
    fn serialize_some<T: Serialize + ?Sized>(self, value: &T) -> R {
        value.serialize(self)
    }
    fn serialize_unit(self) -> R {
        Ok(())
    }
    fn serialize_unit_struct(self, _: &'static str) -> R {
        Ok(())
    }
    fn serialize_unit_variant(self, _: &'static str, _: u32, _: &'static str) -> R {
        Ok(())
    }
    fn serialize_newtype_struct<T: Serialize + ?Sized>(self, _: &'static str, value: &T) -> R {
        value.serialize(self)
    }
    fn serialize_newtype_variant<T: Serialize + ?Sized>(self, _: &'static str, _: u32, _: &'static str, value: &T) -> R {
        value.serialize(self)
    }
    fn serialize_seq(self, _: Option<usize>) -> std::result::Result<Compound<'a>, NonFinite> {
        Ok(Compound { walker: self, index: 0, key: None })
    }
    fn serialize_tuple(self, _: usize) -> std::result::Result<Compound<'a>, NonFinite> {
        Ok(Compound { walker: self, index: 0, key: None })
    }
    fn serialize_tuple_struct(self, _: &'static str, _: usize) -> std::result::Result<Compound<'a>, NonFinite> {
        Ok(Compound { walker: self, index: 0, key: None })
    }
    fn serialize_tuple_variant(self, _: &'static str, _: u32, _: &'static str, _: usize) -> std::result::Result<Compound<'a>, NonFinite> {
        Ok(Compound { walker: self, index: 0, key: None })
    }
    fn serialize_map(self, _: Option<usize>) -> std::result::Result<Compound<'a>, NonFinite> {
        Ok(Compound { walker: self, index: 0, key: None })
    }
    fn serialize_struct(self, _: &'static str, _: usize) -> std::result::Result<Compound<'a>, NonFinite> {
        Ok(Compound { walker: self, index: 0, key: None })
    }
    fn serialize_struct_variant(self, _: &'static str, _: u32, _: &'static str, _: usize) -> std::result::Result<Compound<'a>, NonFinite> {
        Ok(Compound { walker: self, index: 0, key: None })
    }
}

/// The element-wise compounds walk each element under its index.
macro_rules! indexed {
    ($($trait:ident :: $method:ident),*) => {
        $(impl ser::$trait for Compound<'_> {
            type Ok = ();
            type Error = NonFinite;
            fn $method<T: Serialize + ?Sized>(&mut self, value: &T) -> R {
                self.next_index(value)
            }
            fn end(self) -> R {
                Ok(())
            }
        })*
    };
}

indexed!(
    SerializeSeq::serialize_element,
    SerializeTuple::serialize_element,
    SerializeTupleStruct::serialize_field,
    SerializeTupleVariant::serialize_field
);

impl ser::SerializeMap for Compound<'_> {
    type Ok = ();
    type Error = NonFinite;
    fn serialize_key<T: Serialize + ?Sized>(&mut self, key: &T) -> R {
        // Keys are short names; as JSON text, without the quotes of a string key.
        self.key = serde_json::to_string(key).ok().map(|k| k.trim_matches('"').to_string());
        Ok(())
    }
    fn serialize_value<T: Serialize + ?Sized>(&mut self, value: &T) -> R {
        match self.key.take() {
            Some(k) => self.element(Seg::Key(k), value),
            None => self.next_index(value),
        }
    }
    fn end(self) -> R {
        Ok(())
    }
}

/// The struct compounds walk each field under its name.
macro_rules! named {
    ($($trait:ident),*) => {
        $(impl ser::$trait for Compound<'_> {
            type Ok = ();
            type Error = NonFinite;
            fn serialize_field<T: Serialize + ?Sized>(&mut self, key: &'static str, value: &T) -> R {
                self.element(Seg::Field(key), value)
            }
            fn end(self) -> R {
                Ok(())
            }
        })*
    };
}

named!(SerializeStruct, SerializeStructVariant);

#[cfg(test)]
mod tests {
    #[derive(serde::Serialize)]
    struct Row {
        kl: f64,
        js: Option<f64>,
        action: Vec<f32>,
    }

    #[derive(serde::Serialize)]
    struct Answer {
        rows: Vec<Row>,
        #[serde(flatten)]
        extra: std::collections::BTreeMap<String, f64>,
    }

    #[test]
    fn names_the_first_non_finite_number_and_passes_finite_answers() {
        let row = |kl: f64, js: Option<f64>, a: f32| Row { kl, js, action: vec![0.5, a] };
        let ok = Answer { rows: vec![row(1.0, None, 1.0), row(f64::MAX, Some(0.0), f32::MAX)], extra: [("m".to_string(), 1.0)].into() };
        assert!(super::check(&ok).is_ok());
        let bad = Answer { rows: vec![row(1.0, None, 1.0), row(1.0, Some(0.0), f32::INFINITY)], extra: Default::default() };
        let e = super::check(&bad).unwrap_err().to_string();
        assert!(e.contains("`rows[1].action[1]`"), "{e}");
        let bad = Answer { rows: vec![row(1.0, Some(f64::NAN), 1.0)], extra: Default::default() };
        assert!(super::check(&bad).unwrap_err().to_string().contains("`rows[0].js`"));
        let bad = Answer { rows: vec![], extra: [("m".to_string(), f64::NEG_INFINITY)].into() };
        assert!(super::check(&bad).is_err());
    }
}
