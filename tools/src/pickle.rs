//! A minimal, non-executing pickle reader for `torch.save` archives.
//!
//! # Why not a library
//!
//! The brief preferred candle-core's `pickle` module. It was tried on
//! `fixtures/case-a/model.ckpt` (candle-core 0.11.1, `read_all_with_key(path, Some("state_dict"))`):
//!
//! * it returned 824 of the 826 state-dict entries and printed
//!   `skipping: unsupported storage type IntStorage` (with a backtrace) to stderr for
//!   `upsampler.upsample_offsets` and `upsampler.upsample_mul`: its `rebuild_args` knows only
//!   Float/Double/Half/BFloat16/Byte/Long storages, so the derived int32 buffers cannot be checked
//!   and the "every entry accounted for" rule cannot be met;
//! * its API exposes only tensors, not `hyper_parameters` (where `attn_heads` lives);
//! * a cold `cargo build --release` of a one-file crate depending on it took 4 min 20 s on this
//!   2-core machine (it pulls in gemm, rayon, rand, memmap2, ... for a file parser);
//! * its `LONG1` decoder shifts by `8·i` for up to 255 bytes, which overflows (a panic in debug
//!   builds) on hostile input.
//!
//! serde-pickle has no persistent-id (`BINPERSID`) support, which every torch tensor needs.
//! So this module implements the ~45 opcodes of protocols 2–5 that pickles of plain data use.
//!
//! # Model
//!
//! Nothing is ever called or imported: `GLOBAL` just records the (module, name) pair, `REDUCE` /
//! `NEWOBJ` / `BUILD` record a [`Value::Object`], persistent ids become [`Value::PersistentId`].
//! Unknown classes (optimizer state, `AttributeDict`, callbacks) therefore load as inert objects.
//! Values live in an arena and the stack, memo and containers hold [`Id`]s, so `BINGET` shares
//! (like Python) rather than copies: no quadratic blow-up, and mutations after `BINPUT`
//! (`SETITEMS` on a memoised dict) are visible through every reference. Every length is checked
//! against the remaining input before anything is allocated.

use std::collections::HashMap;

/// Index of a value in a [`Pickle`]'s arena.
pub type Id = usize;

/// One unpickled value.
#[derive(Clone, Debug, PartialEq)]
pub enum Value {
    None,
    Bool(bool),
    Int(i64),
    /// An integer wider than 64 bits (kept only as its byte length).
    BigInt(usize),
    Float(f64),
    Str(String),
    Bytes(Vec<u8>),
    Tuple(Vec<Id>),
    List(Vec<Id>),
    Dict(Vec<(Id, Id)>),
    Set(Vec<Id>),
    /// A `GLOBAL` / `STACK_GLOBAL` reference (never resolved).
    Global {
        module: String,
        name: String,
    },
    /// The result of calling `callable(*args)` (`REDUCE`, `NEWOBJ`), with any items and state
    /// the pickle added to it afterwards.
    Object {
        callable: Id,
        args: Id,
        items: Vec<(Id, Id)>,
        list: Vec<Id>,
        state: Option<Id>,
    },
    /// The argument of a `BINPERSID` / `PERSID` (torch: the storage tuple).
    PersistentId(Id),
}

/// Why a pickle could not be read.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("at byte {offset}: {reason}")]
pub struct PickleError {
    /// Offset of the offending opcode.
    pub offset: usize,
    /// What was wrong.
    pub reason: String,
}

/// A parsed pickle: the value arena and the root value.
#[derive(Debug, Clone)]
pub struct Pickle {
    values: Vec<Value>,
    root: Id,
}

enum Slot {
    Mark,
    Val(Id),
}

struct Machine<'a> {
    input: &'a [u8],
    pos: usize,
    op_pos: usize,
    values: Vec<Value>,
    stack: Vec<Slot>,
    memo: HashMap<u64, Id>,
}

impl Pickle {
    /// Parses `input`, which must end with `STOP` (trailing bytes are ignored).
    pub fn parse(input: &[u8]) -> Result<Self, PickleError> {
        let mut m = Machine {
            input,
            pos: 0,
            op_pos: 0,
            values: Vec::new(),
            stack: Vec::new(),
            memo: HashMap::new(),
        };
        let root = m.run()?;
        Ok(Pickle {
            values: m.values,
            root,
        })
    }

    /// The top-level value.
    pub fn root(&self) -> Id {
        self.root
    }

    /// The value `id` (a `None` for an id not from this pickle).
    pub fn value(&self, id: Id) -> &Value {
        self.values.get(id).unwrap_or(&Value::None)
    }

    /// Key/value pairs of a dict, or of an object that received `SETITEMS` (an `OrderedDict`,
    /// a Lightning `AttributeDict`, ...).
    pub fn items(&self, id: Id) -> Option<&[(Id, Id)]> {
        match self.value(id) {
            Value::Dict(items) => Some(items),
            Value::Object { items, .. } if !items.is_empty() => Some(items),
            _ => None,
        }
    }

    /// The value under string key `key` of a dict-like value (the last one wins, as in Python).
    pub fn get(&self, id: Id, key: &str) -> Option<Id> {
        self.items(id)?
            .iter()
            .rev()
            .find(|(k, _)| self.str(*k) == Some(key))
            .map(|(_, v)| *v)
    }

    /// A string value.
    pub fn str(&self, id: Id) -> Option<&str> {
        match self.value(id) {
            Value::Str(s) => Some(s),
            _ => None,
        }
    }

    /// An integer value (bools count, as in Python).
    pub fn int(&self, id: Id) -> Option<i64> {
        match self.value(id) {
            Value::Int(v) => Some(*v),
            Value::Bool(b) => Some(i64::from(*b)),
            _ => None,
        }
    }

    /// The elements of a tuple or list.
    pub fn seq(&self, id: Id) -> Option<&[Id]> {
        match self.value(id) {
            Value::Tuple(v) | Value::List(v) => Some(v),
            _ => None,
        }
    }

    /// The (module, name) of a global.
    pub fn global(&self, id: Id) -> Option<(&str, &str)> {
        match self.value(id) {
            Value::Global { module, name } => Some((module, name)),
            _ => None,
        }
    }
}

impl Machine<'_> {
    fn err<T>(&self, reason: impl Into<String>) -> Result<T, PickleError> {
        Err(PickleError {
            offset: self.op_pos,
            reason: reason.into(),
        })
    }

    fn take(&mut self, n: usize) -> Result<&[u8], PickleError> {
        let end = self.pos.checked_add(n).filter(|&e| e <= self.input.len());
        match end {
            Some(end) => {
                let s = &self.input[self.pos..end];
                self.pos = end;
                Ok(s)
            }
            None => self.err(format!(
                "truncated: needs {n} more bytes, {} left",
                self.input.len() - self.pos
            )),
        }
    }

    fn array<const N: usize>(&mut self) -> Result<[u8; N], PickleError> {
        let mut out = [0u8; N];
        out.copy_from_slice(self.take(N)?);
        Ok(out)
    }

    fn u8(&mut self) -> Result<u8, PickleError> {
        Ok(self.array::<1>()?[0])
    }

    fn u32(&mut self) -> Result<u32, PickleError> {
        Ok(u32::from_le_bytes(self.array()?))
    }

    fn u64(&mut self) -> Result<u64, PickleError> {
        Ok(u64::from_le_bytes(self.array()?))
    }

    /// A length read from the input, checked against what is left.
    fn len(&mut self, n: u64) -> Result<usize, PickleError> {
        match usize::try_from(n) {
            Ok(n) if n <= self.input.len() - self.pos => Ok(n),
            _ => self.err(format!("length {n} runs past the end of the pickle")),
        }
    }

    fn line(&mut self) -> Result<String, PickleError> {
        let rest = &self.input[self.pos..];
        match rest.iter().position(|&b| b == b'\n') {
            Some(n) => {
                let s = String::from_utf8_lossy(&rest[..n]).into_owned();
                self.pos += n + 1;
                Ok(s)
            }
            None => self.err("unterminated text line"),
        }
    }

    fn utf8(&mut self, n: usize) -> Result<Value, PickleError> {
        let bytes = self.take(n)?;
        match std::str::from_utf8(bytes) {
            Ok(s) => Ok(Value::Str(s.to_owned())),
            Err(e) => self.err(format!("invalid UTF-8 in string: {e}")),
        }
    }

    fn alloc(&mut self, v: Value) -> Id {
        self.values.push(v);
        self.values.len() - 1
    }

    fn push(&mut self, v: Value) {
        let id = self.alloc(v);
        self.stack.push(Slot::Val(id));
    }

    fn pop(&mut self) -> Result<Id, PickleError> {
        match self.stack.pop() {
            Some(Slot::Val(id)) => Ok(id),
            Some(Slot::Mark) => self.err("unexpected MARK on the stack"),
            None => self.err("stack underflow"),
        }
    }

    fn top(&self) -> Result<Id, PickleError> {
        match self.stack.last() {
            Some(Slot::Val(id)) => Ok(*id),
            Some(Slot::Mark) => self.err("unexpected MARK on the stack"),
            None => self.err("stack underflow"),
        }
    }

    /// Pops everything above the topmost MARK (and the MARK).
    fn pop_mark(&mut self) -> Result<Vec<Id>, PickleError> {
        let Some(mark) = self.stack.iter().rposition(|s| matches!(s, Slot::Mark)) else {
            return self.err("no MARK on the stack");
        };
        let items = self
            .stack
            .drain(mark..)
            .filter_map(|s| match s {
                Slot::Val(id) => Some(id),
                Slot::Mark => None,
            })
            .collect();
        Ok(items)
    }

    fn pairs(&self, flat: Vec<Id>) -> Result<Vec<(Id, Id)>, PickleError> {
        if flat.len() % 2 != 0 {
            return self.err("odd number of items for a dict");
        }
        Ok(flat.chunks_exact(2).map(|p| (p[0], p[1])).collect())
    }

    fn memo_get(&mut self, key: u64) -> Result<(), PickleError> {
        match self.memo.get(&key) {
            Some(&id) => {
                self.stack.push(Slot::Val(id));
                Ok(())
            }
            None => self.err(format!("memo key {key} was never stored")),
        }
    }

    fn memo_put(&mut self, key: u64) -> Result<(), PickleError> {
        let id = self.top()?;
        self.memo.insert(key, id);
        Ok(())
    }

    fn set_items(&mut self, target: Id, pairs: Vec<(Id, Id)>) -> Result<(), PickleError> {
        match self.values.get_mut(target) {
            Some(Value::Dict(items)) | Some(Value::Object { items, .. }) => {
                items.extend(pairs);
                Ok(())
            }
            _ => self.err("SETITEM(S) on a value that is not a dict"),
        }
    }

    fn append(&mut self, target: Id, elems: Vec<Id>) -> Result<(), PickleError> {
        match self.values.get_mut(target) {
            Some(Value::List(items))
            | Some(Value::Set(items))
            | Some(Value::Object { list: items, .. }) => {
                items.extend(elems);
                Ok(())
            }
            _ => self.err("APPEND(S) on a value that is not a list"),
        }
    }

    fn call(&mut self, callable: Id, args: Id) -> Value {
        // `collections.OrderedDict()` is the one call with a plain-data result that matters:
        // every torch state dict is one.
        if let Some(Value::Global { module, name }) = self.values.get(callable) {
            if module == "collections" && name == "OrderedDict" {
                return Value::Dict(Vec::new());
            }
        }
        Value::Object {
            callable,
            args,
            items: Vec::new(),
            list: Vec::new(),
            state: None,
        }
    }

    /// The error for an opcode this reader does not implement.
    fn unsupported<T>(&self, op: u8) -> Result<T, PickleError> {
        self.err(format!("unsupported opcode 0x{op:02x}"))
    }

    /// The interpreter loop: reads one opcode at a time and hands it to the helper of its
    /// family, until `STOP` returns the root.
    fn run(&mut self) -> Result<Id, PickleError> {
        loop {
            self.op_pos = self.pos;
            let op = self.u8()?;
            match op {
                0x80 => {
                    let proto = self.u8()?;
                    if proto > 5 {
                        return self.err(format!("unsupported pickle protocol {proto}"));
                    }
                }
                0x95 => {
                    self.u64()?; // FRAME: a length hint only
                }
                b'.' => return self.pop(),
                b')' | b']' | b'}' | 0x8f | b't' | 0x85..=0x87 | b'l' | b'd' | 0x91 => {
                    self.build_container(op)?
                }
                b'a' | b'e' | 0x90 | b's' | b'u' => self.extend_container(op)?,
                b'N' | 0x88 | 0x89 | b'K' | b'M' | b'J' | 0x8a | 0x8b | b'G' => {
                    self.push_scalar(op)?
                }
                b'X' | 0x8c | 0x8d | b'T' | b'U' | b'B' | b'C' | 0x8e | 0x96 => {
                    self.push_text(op)?
                }
                b'c' | 0x93 | b'R' | 0x81 | 0x92 | b'b' | b'Q' | b'P' => self.object_op(op)?,
                b'q' | b'r' | 0x94 | b'p' | b'g' | b'h' | b'j' => self.memo_op(op)?,
                b'(' | b'0' | b'1' | b'2' => self.stack_op(op)?,
                other => return self.unsupported(other),
            }
        }
    }

    /// `EMPTY_TUPLE`, `EMPTY_LIST`, `EMPTY_DICT`, `EMPTY_SET`, `TUPLE`, `TUPLE1`–`TUPLE3`,
    /// `LIST`, `DICT`, `FROZENSET`: pushes a new container.
    fn build_container(&mut self, op: u8) -> Result<(), PickleError> {
        match op {
            b')' => self.push(Value::Tuple(Vec::new())),
            b']' => self.push(Value::List(Vec::new())),
            b'}' => self.push(Value::Dict(Vec::new())),
            0x8f => self.push(Value::Set(Vec::new())),
            b't' => {
                let items = self.pop_mark()?;
                self.push(Value::Tuple(items));
            }
            0x85..=0x87 => {
                let n = usize::from(op - 0x84);
                let mut items = (0..n).map(|_| self.pop()).collect::<Result<Vec<_>, _>>()?;
                items.reverse();
                self.push(Value::Tuple(items));
            }
            b'l' => {
                let items = self.pop_mark()?;
                self.push(Value::List(items));
            }
            b'd' => {
                let flat = self.pop_mark()?;
                let pairs = self.pairs(flat)?;
                self.push(Value::Dict(pairs));
            }
            0x91 => {
                let items = self.pop_mark()?;
                self.push(Value::Set(items));
            }
            other => return self.unsupported(other),
        }
        Ok(())
    }

    /// `APPEND`, `APPENDS`, `ADDITEMS`, `SETITEM`, `SETITEMS`: adds to the container below the
    /// operands.
    fn extend_container(&mut self, op: u8) -> Result<(), PickleError> {
        match op {
            b'a' => {
                let v = self.pop()?;
                let list = self.top()?;
                self.append(list, vec![v])?;
            }
            b'e' | 0x90 => {
                let items = self.pop_mark()?;
                let list = self.top()?;
                self.append(list, items)?;
            }
            b's' => {
                let v = self.pop()?;
                let k = self.pop()?;
                let dict = self.top()?;
                self.set_items(dict, vec![(k, v)])?;
            }
            b'u' => {
                let flat = self.pop_mark()?;
                let pairs = self.pairs(flat)?;
                let dict = self.top()?;
                self.set_items(dict, pairs)?;
            }
            other => return self.unsupported(other),
        }
        Ok(())
    }

    /// `NONE`, `NEWTRUE`, `NEWFALSE`, `BININT1`, `BININT2`, `BININT`, `LONG1`, `LONG4`,
    /// `BINFLOAT`: pushes a scalar.
    fn push_scalar(&mut self, op: u8) -> Result<(), PickleError> {
        match op {
            b'N' => self.push(Value::None),
            0x88 => self.push(Value::Bool(true)),
            0x89 => self.push(Value::Bool(false)),
            b'K' => {
                let v = self.u8()?;
                self.push(Value::Int(i64::from(v)));
            }
            b'M' => {
                let v = u16::from_le_bytes(self.array()?);
                self.push(Value::Int(i64::from(v)));
            }
            b'J' => {
                let v = i32::from_le_bytes(self.array()?);
                self.push(Value::Int(i64::from(v)));
            }
            0x8a | 0x8b => {
                let n = if op == 0x8a {
                    u64::from(self.u8()?)
                } else {
                    u64::from(self.u32()?)
                };
                let n = self.len(n)?;
                let bytes = self.take(n)?;
                let v = match bytes.len() {
                    0 => Value::Int(0),
                    1..=8 => {
                        // Little-endian two's complement, sign-extended.
                        let fill = if bytes[bytes.len() - 1] & 0x80 != 0 {
                            0xff
                        } else {
                            0
                        };
                        let mut full = [fill; 8];
                        full[..bytes.len()].copy_from_slice(bytes);
                        Value::Int(i64::from_le_bytes(full))
                    }
                    n => Value::BigInt(n),
                };
                self.push(v);
            }
            b'G' => {
                let v = f64::from_be_bytes(self.array()?);
                self.push(Value::Float(v));
            }
            other => return self.unsupported(other),
        }
        Ok(())
    }

    /// `BINUNICODE`, `SHORT_BINUNICODE`, `BINUNICODE8`, `BINSTRING`, `SHORT_BINSTRING`,
    /// `BINBYTES`, `SHORT_BINBYTES`, `BINBYTES8`, `BYTEARRAY8`: pushes a string or bytes.
    fn push_text(&mut self, op: u8) -> Result<(), PickleError> {
        match op {
            b'X' => {
                let n = u64::from(self.u32()?);
                let n = self.len(n)?;
                let v = self.utf8(n)?;
                self.push(v);
            }
            0x8c => {
                let n = usize::from(self.u8()?);
                let v = self.utf8(n)?;
                self.push(v);
            }
            0x8d => {
                let n = self.u64()?;
                let n = self.len(n)?;
                let v = self.utf8(n)?;
                self.push(v);
            }
            b'T' | b'U' => {
                // Python 2 byte strings: decoded leniently.
                let n = if op == b'T' {
                    u64::from(self.u32()?)
                } else {
                    u64::from(self.u8()?)
                };
                let n = self.len(n)?;
                let s = String::from_utf8_lossy(self.take(n)?).into_owned();
                self.push(Value::Str(s));
            }
            b'B' | b'C' | 0x8e | 0x96 => {
                let n = match op {
                    b'B' => u64::from(self.u32()?),
                    b'C' => u64::from(self.u8()?),
                    _ => self.u64()?,
                };
                let n = self.len(n)?;
                let bytes = self.take(n)?.to_vec();
                self.push(Value::Bytes(bytes));
            }
            other => return self.unsupported(other),
        }
        Ok(())
    }

    /// `GLOBAL`, `STACK_GLOBAL`, `REDUCE`, `NEWOBJ`, `NEWOBJ_EX`, `BUILD`, `BINPERSID`,
    /// `PERSID`: records globals, objects and persistent ids (never calling anything).
    fn object_op(&mut self, op: u8) -> Result<(), PickleError> {
        match op {
            b'c' => {
                let module = self.line()?;
                let name = self.line()?;
                self.push(Value::Global { module, name });
            }
            0x93 => {
                let name = self.pop()?;
                let module = self.pop()?;
                let (Some(Value::Str(module)), Some(Value::Str(name))) =
                    (self.values.get(module), self.values.get(name))
                else {
                    return self.err("STACK_GLOBAL needs two strings");
                };
                let v = Value::Global {
                    module: module.clone(),
                    name: name.clone(),
                };
                self.push(v);
            }
            b'R' | 0x81 => {
                let args = self.pop()?;
                let callable = self.pop()?;
                let v = self.call(callable, args);
                self.push(v);
            }
            0x92 => {
                let _kwargs = self.pop()?;
                let args = self.pop()?;
                let callable = self.pop()?;
                let v = self.call(callable, args);
                self.push(v);
            }
            b'b' => {
                let state = self.pop()?;
                let target = self.top()?;
                if let Some(Value::Object { state: slot, .. }) = self.values.get_mut(target) {
                    *slot = Some(state);
                }
                // BUILD on anything else (an OrderedDict's `_metadata`) is ignored.
            }
            b'Q' => {
                let pid = self.pop()?;
                self.push(Value::PersistentId(pid));
            }
            b'P' => {
                let s = self.line()?;
                let pid = self.alloc(Value::Str(s));
                self.push(Value::PersistentId(pid));
            }
            other => return self.unsupported(other),
        }
        Ok(())
    }

    /// `BINPUT`, `LONG_BINPUT`, `MEMOIZE`, `PUT`, `GET`, `BINGET`, `LONG_BINGET`: stores the top
    /// of the stack in the memo or pushes a memoised value.
    fn memo_op(&mut self, op: u8) -> Result<(), PickleError> {
        match op {
            b'q' => {
                let k = self.u8()?;
                self.memo_put(u64::from(k))?;
            }
            b'r' => {
                let k = self.u32()?;
                self.memo_put(u64::from(k))?;
            }
            0x94 => {
                let k = self.memo.len() as u64;
                self.memo_put(k)?;
            }
            b'p' | b'g' => {
                let line = self.line()?;
                let Ok(k) = line.trim().parse::<u64>() else {
                    return self.err(format!("bad memo key {line:?}"));
                };
                if op == b'p' {
                    self.memo_put(k)?;
                } else {
                    self.memo_get(k)?;
                }
            }
            b'h' => {
                let k = self.u8()?;
                self.memo_get(u64::from(k))?;
            }
            b'j' => {
                let k = self.u32()?;
                self.memo_get(u64::from(k))?;
            }
            other => return self.unsupported(other),
        }
        Ok(())
    }

    /// `MARK`, `POP`, `POP_MARK`, `DUP`: stack manipulation.
    fn stack_op(&mut self, op: u8) -> Result<(), PickleError> {
        match op {
            b'(' => self.stack.push(Slot::Mark),
            b'0' => {
                self.stack.pop();
            }
            b'1' => {
                self.pop_mark()?;
            }
            b'2' => {
                let id = self.top()?;
                self.stack.push(Slot::Val(id));
            }
            other => return self.unsupported(other),
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_dict_with_memo_and_ints() {
        // {'a': [1, -2, 300], 'b': 'a'} with memo sharing, protocol 2
        let p = b"\x80\x02}q\x00(X\x01\x00\x00\x00aq\x01]q\x02(K\x01J\xfe\xff\xff\xffM,\x01eX\x01\x00\x00\x00bh\x01u.";
        let pk = Pickle::parse(p).map_err(|e| e.to_string());
        let pk = match pk {
            Ok(pk) => pk,
            Err(e) => panic!("{e}"),
        };
        let a = pk
            .get(pk.root(), "a")
            .map(|id| pk.seq(id).map(<[Id]>::to_vec));
        let ints: Vec<i64> = a
            .flatten()
            .unwrap_or_default()
            .iter()
            .filter_map(|&i| pk.int(i))
            .collect();
        assert_eq!(ints, vec![1, -2, 300]);
        assert_eq!(pk.get(pk.root(), "b").and_then(|i| pk.str(i)), Some("a"));
    }

    #[test]
    fn long1_sign_extends_and_tolerates_wide_values() {
        let p = b"\x80\x02\x8a\x02\xff\xff.";
        assert_eq!(Pickle::parse(p).map(|pk| pk.int(pk.root())), Ok(Some(-1)));
        let mut wide = b"\x80\x02\x8a\xff".to_vec();
        wide.extend([0x11; 255]);
        wide.push(b'.');
        assert!(matches!(
            Pickle::parse(&wide).map(|pk| pk.value(pk.root()).clone()),
            Ok(Value::BigInt(255))
        ));
    }

    #[test]
    fn hostile_lengths_are_errors() {
        for p in [
            &b"\x80\x02X\xff\xff\xff\x7f"[..],
            b"\x80\x02\x8d\xff\xff\xff\xff\xff\xff\xff\xff",
            b"\x80\x02h\x05.",
            b"\x80\x02u.",
            b"\x80\x02",
            b"",
            b"\x80\x02\xff",
        ] {
            assert!(Pickle::parse(p).is_err(), "{p:?}");
        }
    }
}
