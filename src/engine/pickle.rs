//! A bounded pickle reader: it reads the data a checkpoint holds and executes nothing.
//!
//! Python's pickle is a small stack machine whose `GLOBAL`/`REDUCE` opcodes would import and call
//! arbitrary functions. Here they only build inert records ([`Node::Global`], [`Node::Call`]) that
//! the caller interprets (a torch tensor rebuild, an `OrderedDict`, a numpy array) or ignores.
//!
//! Every resource is bounded before it is spent:
//! - **Values.** Each value pushed counts against [`MAX_VALUES`]; containers hold 16-byte
//!   [`V`] handles into one arena, so `BINGET` of a large object copies a handle, never the object
//!   (a "billion laughs" memo chain costs one handle per opcode, not 2^n).
//! - **Bytes.** Strings and byte strings are copies of the input, so they never exceed its size.
//! - **Walks.** A structure whose nodes are shared can be exponentially larger to walk than to
//!   hold; [`Walk`] counts visits against [`MAX_VISITS`].
//! - **No recursion** while reading; walks recurse only as deep as [`MAX_DEPTH`].
//!
//! The arena owns every node, so reference cycles (a list appended to itself) free with it.

use crate::error::{Error, Result};
use std::collections::HashMap;

/// Values a pickle may push in total (about one per opcode). A torch state dict needs ~20 per
/// tensor; a million is generous and bounds the reader's memory to tens of MB.
pub const MAX_VALUES: usize = 1_000_000;
/// Node visits a walk over the result may make.
pub const MAX_VISITS: usize = 1_000_000;
/// Nesting depth a walk follows.
pub const MAX_DEPTH: usize = 64;

/// A value: small ones inline, everything else a handle into [`Pickle::nodes`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum V {
    None,
    Bool(bool),
    Int(i64),
    Float(f64),
    Node(u32),
}

#[derive(Clone, Debug, PartialEq)]
pub enum Node {
    Str(String),
    Bytes(Vec<u8>),
    Tuple(Vec<V>),
    List(Vec<V>),
    Dict(Vec<(V, V)>),
    /// `module.name`, never imported.
    Global(String, String),
    /// `func(*args)` (REDUCE / NEWOBJ), never called; `state` from a later BUILD.
    Call {
        func: V,
        args: V,
        state: Option<V>,
    },
    /// A persistent id (torch: the storage record).
    PersistentId(V),
    /// An integer too large for i64 (kept only as a marker).
    BigInt,
}

/// A read pickle: the arena and the root value.
pub struct Pickle {
    pub nodes: Vec<Node>,
    pub root: V,
}

fn bad(what: impl std::fmt::Display) -> Error {
    Error::policy_format(format!("the pickle cannot be read ({what})"))
}

fn over(what: &str, limit: usize) -> Error {
    Error::LimitExceeded {
        field: format!("pickle_{}", what.split_whitespace().next().unwrap_or("values")),
        message: format!("the pickle needs more than {limit} {what}; refused before allocating it"),
    }
}

/// Longest module or name a global may have (Python identifiers and dotted module paths are far
/// shorter): STACK_GLOBAL copies them, and a memoised long string could otherwise be copied on
/// every opcode.
pub const MAX_GLOBAL_NAME: usize = 256;

struct Reader<'a> {
    b: &'a [u8],
    at: usize,
}

impl<'a> Reader<'a> {
    fn take(&mut self, n: usize) -> Result<&'a [u8]> {
        let end = self.at.checked_add(n).filter(|&e| e <= self.b.len()).ok_or_else(|| bad("truncated"))?;
        let s = &self.b[self.at..end];
        self.at = end;
        Ok(s)
    }
    fn u8(&mut self) -> Result<u8> {
        Ok(self.take(1)?[0])
    }
    fn u16(&mut self) -> Result<u16> {
        let s = self.take(2)?;
        Ok(u16::from_le_bytes([s[0], s[1]]))
    }
    fn u32(&mut self) -> Result<u32> {
        Ok(u32::from_le_bytes(self.take(4)?.try_into().unwrap()))
    }
    fn u64(&mut self) -> Result<u64> {
        Ok(u64::from_le_bytes(self.take(8)?.try_into().unwrap()))
    }
    fn len_u64(&mut self) -> Result<usize> {
        usize::try_from(self.u64()?).map_err(|_| bad("length out of range"))
    }
    fn line(&mut self) -> Result<&'a [u8]> {
        let rest = &self.b[self.at..];
        let n = rest.iter().position(|&c| c == b'\n').ok_or_else(|| bad("unterminated text argument"))?;
        let s = &rest[..n];
        self.at += n + 1;
        Ok(s)
    }
}

struct Machine {
    nodes: Vec<Node>,
    stack: Vec<V>,
    marks: Vec<usize>,
    memo: HashMap<u32, V>,
    pushed: usize,
}

impl Machine {
    fn push(&mut self, v: V) -> Result<()> {
        self.pushed += 1;
        if self.pushed > MAX_VALUES {
            return Err(over("values", MAX_VALUES));
        }
        self.stack.push(v);
        Ok(())
    }
    fn node(&mut self, n: Node) -> Result<V> {
        if self.nodes.len() >= MAX_VALUES {
            return Err(over("values", MAX_VALUES));
        }
        self.nodes.push(n);
        Ok(V::Node((self.nodes.len() - 1) as u32))
    }
    fn push_node(&mut self, n: Node) -> Result<()> {
        let v = self.node(n)?;
        self.push(v)
    }
    fn pop(&mut self) -> Result<V> {
        if self.marks.last().is_some_and(|&m| m >= self.stack.len()) {
            return Err(bad("pop across a mark"));
        }
        self.stack.pop().ok_or_else(|| bad("stack underflow"))
    }
    fn top(&self) -> Result<V> {
        self.stack.last().copied().ok_or_else(|| bad("stack underflow"))
    }
    /// The items above the last mark, removing the mark.
    fn pop_mark(&mut self) -> Result<Vec<V>> {
        let m = self.marks.pop().ok_or_else(|| bad("no mark"))?;
        if m > self.stack.len() {
            return Err(bad("mark above the stack"));
        }
        Ok(self.stack.split_off(m))
    }
    fn node_mut(&mut self, v: V) -> Result<&mut Node> {
        match v {
            V::Node(i) => self.nodes.get_mut(i as usize).ok_or_else(|| bad("dangling reference")),
            _ => Err(bad("expected a container")),
        }
    }
    fn set_items(&mut self, target: V, items: Vec<V>) -> Result<()> {
        if !items.len().is_multiple_of(2) {
            return Err(bad("odd number of dict items"));
        }
        match self.node_mut(target)? {
            Node::Dict(d) => {
                d.extend(items.chunks_exact(2).map(|c| (c[0], c[1])));
                Ok(())
            }
            // An object restored from key/value pairs (e.g. a subclass of dict): keep the pairs.
            Node::Call { .. } => Ok(()),
            _ => Err(bad("SETITEMS on something that is not a dict")),
        }
    }
    fn append(&mut self, target: V, items: Vec<V>) -> Result<()> {
        match self.node_mut(target)? {
            Node::List(l) => {
                l.extend(items);
                Ok(())
            }
            Node::Call { .. } => Ok(()),
            _ => Err(bad("APPENDS on something that is not a list")),
        }
    }
    fn memo_put(&mut self, key: u32) -> Result<()> {
        let v = self.top()?;
        if self.memo.len() >= MAX_VALUES && !self.memo.contains_key(&key) {
            return Err(over("memo entries", MAX_VALUES));
        }
        self.memo.insert(key, v);
        Ok(())
    }
    fn memo_get(&mut self, key: u32) -> Result<()> {
        let v = *self.memo.get(&key).ok_or_else(|| bad(format!("memo key {key} was never stored")))?;
        self.push(v)
    }
    /// REDUCE/NEWOBJ: a call record, except `collections.OrderedDict()`, which is plain data and
    /// becomes a dict so that the SETITEMS that follow fill it.
    fn call(&mut self, func: V, args: V) -> Result<()> {
        let ordered_dict = match func {
            V::Node(i) => matches!(self.nodes.get(i as usize), Some(Node::Global(m, n)) if m == "collections" && n == "OrderedDict"),
            _ => false,
        };
        if ordered_dict {
            return self.push_node(Node::Dict(Vec::new()));
        }
        self.push_node(Node::Call { func, args, state: None })
    }

    fn tuple(&mut self, n: usize) -> Result<()> {
        if self.stack.len() < n || self.marks.last().is_some_and(|&m| m > self.stack.len() - n) {
            return Err(bad("stack underflow"));
        }
        let items = self.stack.split_off(self.stack.len() - n);
        self.push_node(Node::Tuple(items))
    }
}

fn text(b: &[u8]) -> Result<String> {
    String::from_utf8(b.to_vec()).map_err(|_| bad("a string is not UTF-8"))
}

fn long(m: &mut Machine, b: &[u8]) -> Result<()> {
    if b.len() <= 8 {
        let mut buf = if b.last().is_some_and(|&x| x & 0x80 != 0) { [0xFFu8; 8] } else { [0u8; 8] };
        buf[..b.len()].copy_from_slice(b);
        m.push(V::Int(i64::from_le_bytes(buf)))
    } else {
        // Too large for i64: no tensor field needs one, keep a marker.
        m.push_node(Node::BigInt)
    }
}

/// The opcodes this reader understands, by their names in CPython's `pickletools`.
mod op {
    pub const PROTO: u8 = 0x80;
    pub const FRAME: u8 = 0x95;
    pub const STOP: u8 = b'.';
    pub const MARK: u8 = b'(';
    pub const NONE: u8 = b'N';
    pub const NEWTRUE: u8 = 0x88;
    pub const NEWFALSE: u8 = 0x89;
    pub const BININT: u8 = b'J';
    pub const BININT1: u8 = b'K';
    pub const BININT2: u8 = b'M';
    pub const LONG1: u8 = 0x8a;
    pub const LONG4: u8 = 0x8b;
    pub const INT: u8 = b'I';
    pub const LONG: u8 = b'L';
    pub const BINFLOAT: u8 = b'G';
    pub const FLOAT: u8 = b'F';
    pub const BINUNICODE: u8 = b'X';
    pub const SHORT_BINUNICODE: u8 = 0x8c;
    pub const BINUNICODE8: u8 = 0x8d;
    pub const BINSTRING: u8 = b'T';
    pub const SHORT_BINSTRING: u8 = b'U';
    pub const BINBYTES: u8 = b'B';
    pub const SHORT_BINBYTES: u8 = b'C';
    pub const BINBYTES8: u8 = 0x8e;
    pub const BYTEARRAY8: u8 = 0x96;
    pub const EMPTY_DICT: u8 = b'}';
    pub const EMPTY_LIST: u8 = b']';
    pub const EMPTY_TUPLE: u8 = b')';
    pub const EMPTY_SET: u8 = 0x8f;
    pub const TUPLE: u8 = b't';
    pub const TUPLE1: u8 = 0x85;
    pub const TUPLE2: u8 = 0x86;
    pub const TUPLE3: u8 = 0x87;
    pub const LIST: u8 = b'l';
    pub const DICT: u8 = b'd';
    pub const FROZENSET: u8 = 0x91;
    pub const SETITEM: u8 = b's';
    pub const SETITEMS: u8 = b'u';
    pub const APPEND: u8 = b'a';
    pub const APPENDS: u8 = b'e';
    pub const ADDITEMS: u8 = 0x90;
    pub const GLOBAL: u8 = b'c';
    pub const STACK_GLOBAL: u8 = 0x93;
    pub const REDUCE: u8 = b'R';
    pub const NEWOBJ: u8 = 0x81;
    pub const NEWOBJ_EX: u8 = 0x92;
    pub const BUILD: u8 = b'b';
    pub const BINPERSID: u8 = b'Q';
    pub const PERSID: u8 = b'P';
    pub const BINPUT: u8 = b'q';
    pub const LONG_BINPUT: u8 = b'r';
    pub const PUT: u8 = b'p';
    pub const MEMOIZE: u8 = 0x94;
    pub const BINGET: u8 = b'h';
    pub const LONG_BINGET: u8 = b'j';
    pub const GET: u8 = b'g';
    pub const POP: u8 = b'0';
    pub const POP_MARK: u8 = b'1';
    pub const DUP: u8 = b'2';
}

/// Reads a pickle. Fails with a message (never a panic) on anything malformed or over a bound.
pub fn read(bytes: &[u8]) -> Result<Pickle> {
    let mut r = Reader { b: bytes, at: 0 };
    let mut m = Machine { nodes: Vec::new(), stack: Vec::new(), marks: Vec::new(), memo: HashMap::new(), pushed: 0 };
    loop {
        let code = r.u8()?;
        match code {
            op::PROTO => {
                r.u8()?;
            }
            op::FRAME => {
                r.u64()?;
            } // a length hint only
            op::STOP => {
                let root = m.pop()?;
                return Ok(Pickle { nodes: m.nodes, root });
            }
            op::MARK => {
                if m.marks.len() >= MAX_DEPTH * 16 {
                    return Err(over("nested marks", MAX_DEPTH * 16));
                }
                m.marks.push(m.stack.len());
            }
            op::NONE => m.push(V::None)?,
            op::NEWTRUE => m.push(V::Bool(true))?,
            op::NEWFALSE => m.push(V::Bool(false))?,
            op::BININT => {
                let v = r.u32()? as i32;
                m.push(V::Int(v as i64))?
            }
            op::BININT1 => {
                let v = r.u8()?;
                m.push(V::Int(v as i64))?
            }
            op::BININT2 => {
                let v = r.u16()?;
                m.push(V::Int(v as i64))?
            }
            op::LONG1 => {
                let n = r.u8()? as usize;
                let b = r.take(n)?;
                long(&mut m, b)?
            }
            op::LONG4 => {
                let n = r.u32()? as usize;
                let b = r.take(n)?;
                long(&mut m, b)?
            }
            op::INT | op::LONG => {
                let line = text(r.line()?)?;
                let line = line.trim_end_matches('L');
                let v = match line {
                    "00" => V::Bool(false),
                    "01" => V::Bool(true),
                    s => V::Int(s.parse().map_err(|_| bad("INT argument"))?),
                };
                m.push(v)?
            }
            op::BINFLOAT => {
                let v = f64::from_be_bytes(r.take(8)?.try_into().unwrap());
                m.push(V::Float(v))?
            }
            op::FLOAT => {
                let v = text(r.line()?)?.parse().map_err(|_| bad("FLOAT argument"))?;
                m.push(V::Float(v))?
            }
            op::BINUNICODE => {
                let n = r.u32()? as usize;
                let s = text(r.take(n)?)?;
                m.push_node(Node::Str(s))?
            }
            op::SHORT_BINUNICODE => {
                let n = r.u8()? as usize;
                let s = text(r.take(n)?)?;
                m.push_node(Node::Str(s))?
            }
            op::BINUNICODE8 => {
                let n = r.len_u64()?;
                let s = text(r.take(n)?)?;
                m.push_node(Node::Str(s))?
            }
            op::BINSTRING => {
                let n = r.u32()? as usize;
                let s = String::from_utf8_lossy(r.take(n)?).into_owned();
                m.push_node(Node::Str(s))?
            }
            op::SHORT_BINSTRING => {
                let n = r.u8()? as usize;
                let s = String::from_utf8_lossy(r.take(n)?).into_owned();
                m.push_node(Node::Str(s))?
            }
            op::BINBYTES => {
                let n = r.u32()? as usize;
                let b = r.take(n)?.to_vec();
                m.push_node(Node::Bytes(b))?
            }
            op::SHORT_BINBYTES => {
                let n = r.u8()? as usize;
                let b = r.take(n)?.to_vec();
                m.push_node(Node::Bytes(b))?
            }
            op::BINBYTES8 | op::BYTEARRAY8 => {
                let n = r.len_u64()?;
                let b = r.take(n)?.to_vec();
                m.push_node(Node::Bytes(b))?
            }
            op::EMPTY_DICT => m.push_node(Node::Dict(Vec::new()))?,
            op::EMPTY_LIST => m.push_node(Node::List(Vec::new()))?,
            op::EMPTY_TUPLE => m.push_node(Node::Tuple(Vec::new()))?,
            op::EMPTY_SET => m.push_node(Node::List(Vec::new()))?, // held as a list
            op::TUPLE => {
                let items = m.pop_mark()?;
                m.push_node(Node::Tuple(items))?
            }
            op::TUPLE1 => m.tuple(1)?,
            op::TUPLE2 => m.tuple(2)?,
            op::TUPLE3 => m.tuple(3)?,
            op::LIST => {
                let items = m.pop_mark()?;
                m.push_node(Node::List(items))?
            }
            op::DICT => {
                let items = m.pop_mark()?;
                let d = m.node(Node::Dict(Vec::new()))?;
                m.set_items(d, items)?;
                m.push(d)?
            }
            op::FROZENSET => {
                let items = m.pop_mark()?;
                m.push_node(Node::List(items))?
            }
            op::SETITEM => {
                let v = m.pop()?;
                let k = m.pop()?;
                let d = m.top()?;
                m.set_items(d, vec![k, v])?
            }
            op::SETITEMS => {
                let items = m.pop_mark()?;
                let d = m.top()?;
                m.set_items(d, items)?
            }
            op::APPEND => {
                let v = m.pop()?;
                let l = m.top()?;
                m.append(l, vec![v])?
            }
            op::APPENDS | op::ADDITEMS => {
                let items = m.pop_mark()?;
                let l = m.top()?;
                m.append(l, items)?
            }
            op::GLOBAL => {
                let module = text(r.line()?)?;
                let name = text(r.line()?)?;
                m.push_node(Node::Global(module, name))?
            }
            op::STACK_GLOBAL => {
                let name = m.pop()?;
                let module = m.pop()?;
                let (module, name) = (str_of(&m.nodes, module)?, str_of(&m.nodes, name)?);
                m.push_node(Node::Global(module, name))?
            }
            op::REDUCE | op::NEWOBJ => {
                let args = m.pop()?;
                let func = m.pop()?;
                m.call(func, args)?
            }
            op::NEWOBJ_EX => {
                let _kwargs = m.pop()?;
                let args = m.pop()?;
                let func = m.pop()?;
                m.call(func, args)?
            }
            op::BUILD => {
                let state = m.pop()?;
                let obj = m.top()?;
                match m.node_mut(obj) {
                    Ok(Node::Call { state: s, .. }) => *s = Some(state),
                    // BUILD on a dict sets attributes (torch's `_metadata`): not data.
                    Ok(_) => {}
                    Err(_) => return Err(bad("BUILD on a plain value")),
                }
            }
            op::BINPERSID => {
                let pid = m.pop()?;
                m.push_node(Node::PersistentId(pid))?
            }
            op::PERSID => {
                let s = text(r.line()?)?;
                let v = m.node(Node::Str(s))?;
                m.push_node(Node::PersistentId(v))?
            }
            op::BINPUT => {
                let k = r.u8()? as u32;
                m.memo_put(k)?
            }
            op::LONG_BINPUT => {
                let k = r.u32()?;
                m.memo_put(k)?
            }
            op::PUT => {
                let k = text(r.line()?)?.parse().map_err(|_| bad("PUT argument"))?;
                m.memo_put(k)?
            }
            op::MEMOIZE => {
                let k = m.memo.len() as u32;
                m.memo_put(k)?
            }
            op::BINGET => {
                let k = r.u8()? as u32;
                m.memo_get(k)?
            }
            op::LONG_BINGET => {
                let k = r.u32()?;
                m.memo_get(k)?
            }
            op::GET => {
                let k = text(r.line()?)?.parse().map_err(|_| bad("GET argument"))?;
                m.memo_get(k)?
            }
            op::POP => {
                m.pop()?;
            }
            op::POP_MARK => {
                m.pop_mark()?;
            }
            op::DUP => {
                let v = m.top()?;
                m.push(v)?
            }
            other => return Err(bad(format!("unsupported opcode 0x{other:02x} at byte {}", r.at - 1))),
        }
    }
}

fn str_of(nodes: &[Node], v: V) -> Result<String> {
    match v {
        V::Node(i) => match nodes.get(i as usize) {
            Some(Node::Str(s)) if s.len() <= MAX_GLOBAL_NAME => Ok(s.clone()),
            Some(Node::Str(_)) => Err(bad(format!("a global's name is longer than {MAX_GLOBAL_NAME} bytes"))),
            _ => Err(bad("expected a string")),
        },
        _ => Err(bad("expected a string")),
    }
}

impl Pickle {
    pub fn node(&self, v: V) -> Option<&Node> {
        match v {
            V::Node(i) => self.nodes.get(i as usize),
            _ => None,
        }
    }
    pub fn str(&self, v: V) -> Option<&str> {
        match self.node(v) {
            Some(Node::Str(s)) => Some(s),
            _ => None,
        }
    }
    /// The items of a tuple or list.
    pub fn seq(&self, v: V) -> Option<&[V]> {
        match self.node(v) {
            Some(Node::Tuple(t)) | Some(Node::List(t)) => Some(t),
            _ => None,
        }
    }
    /// `module.name` of a global, or of the function a call record calls.
    pub fn global(&self, v: V) -> Option<(&str, &str)> {
        match self.node(v) {
            Some(Node::Global(m, n)) => Some((m, n)),
            _ => None,
        }
    }
    /// The entries of a dict, or of an `OrderedDict()` call with its items.
    pub fn dict(&self, v: V) -> Option<&[(V, V)]> {
        match self.node(v) {
            Some(Node::Dict(d)) => Some(d),
            _ => None,
        }
    }
    /// A dict entry by string key.
    pub fn get(&self, dict: V, key: &str) -> Option<V> {
        self.dict(dict)?.iter().find(|(k, _)| self.str(*k) == Some(key)).map(|(_, v)| *v)
    }
    pub fn int(&self, v: V) -> Option<i64> {
        match v {
            V::Int(i) => Some(i),
            V::Bool(b) => Some(b as i64),
            _ => None,
        }
    }
}

/// A visit counter for walks over a [`Pickle`]: shared nodes are visited once per path, so the
/// walk is bounded by count, not by the arena's size.
pub struct Walk {
    visits: usize,
}

impl Default for Walk {
    fn default() -> Self {
        Self::new()
    }
}

impl Walk {
    pub fn new() -> Self {
        Walk { visits: 0 }
    }
    /// Counts one visit at `depth`; fails past [`MAX_VISITS`] or [`MAX_DEPTH`].
    pub fn visit(&mut self, depth: usize) -> Result<()> {
        self.visits += 1;
        if self.visits > MAX_VISITS {
            return Err(over("node visits to walk (shared nodes)", MAX_VISITS));
        }
        if depth > MAX_DEPTH {
            return Err(over("levels of nesting", MAX_DEPTH));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reads_nested_containers_and_memo() {
        // {"a": [1, 2.5, "x"], "b": <memo of the list>}
        let mut p = vec![0x80, 2, b'}', b'q', 0, b'(', 0x8c, 1, b'a', b']', b'q', 1, b'(', b'K', 1, b'G'];
        p.extend_from_slice(&2.5f64.to_be_bytes());
        p.extend_from_slice(&[0x8c, 1, b'x', b'e', 0x8c, 1, b'b', b'h', 1, b'u', b'.']);
        let pk = read(&p).unwrap();
        let a = pk.get(pk.root, "a").unwrap();
        assert_eq!(pk.get(pk.root, "b"), Some(a), "a memo get is the same node, not a copy");
        let items = pk.seq(a).unwrap();
        assert_eq!(items[0], V::Int(1));
        assert_eq!(items[1], V::Float(2.5));
        assert_eq!(pk.str(items[2]), Some("x"));
    }

    #[test]
    fn malformed_pickles_are_errors_not_panics() {
        for p in [&b""[..], b"(", b"t", b"h\x05.", b"u.", b"\x80\x02}(K\x01u.", b"a", b"\xff", b"X\xff\xff\xff\xff"] {
            assert!(read(p).is_err(), "{p:?}");
        }
    }
}
