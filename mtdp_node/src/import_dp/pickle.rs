//! A pickle reader that builds an object graph and never executes anything.
//!
//! Globals (`module.name` references) stay names; `REDUCE` / `NEWOBJ` / `BUILD` record the
//! callable, its arguments and the state instead of calling anything. Containers live in an
//! arena ([`Pickle::node`]) and the stack holds handles, so mutation after memoisation
//! (`EMPTY_DICT`, `BINPUT`, ..., `SETITEMS`) and shared or cyclic references behave as in Python.
//!
//! Supported: the binary opcodes of protocols 2 to 5 (what `torch.save` and dill write), plus the
//! text `INT` / `PUT` / `GET` forms. Out-of-band buffers and the extension registry are refused.

use std::collections::HashMap;

/// A value on the stack or inside a container. Containers and objects are [`Value::Ref`]s into
/// the arena.
#[derive(Clone, Debug, PartialEq)]
pub enum Value {
    None,
    Bool(bool),
    Int(i64),
    /// An integer that does not fit in an i64 (little-endian two's complement bytes).
    BigInt(Vec<u8>),
    Float(f64),
    Str(String),
    Bytes(Vec<u8>),
    /// A reference to `module.name` (a class or a function); never resolved.
    Global {
        module: String,
        name: String,
    },
    /// A container or object in the arena.
    Ref(usize),
}

/// A container or a (not constructed) object.
#[derive(Clone, Debug, PartialEq)]
pub enum Node {
    Tuple(Vec<Value>),
    List(Vec<Value>),
    /// A dict (also `OrderedDict` / `defaultdict`); `state` holds what `BUILD` set on it
    /// (e.g. a state_dict's `_metadata`).
    Dict {
        items: Vec<(Value, Value)>,
        state: Option<Value>,
    },
    Set(Vec<Value>),
    /// `callable(*args)` followed by `BUILD state` (`__setstate__`), as recorded, not run.
    Object {
        callable: Value,
        args: Value,
        state: Option<Value>,
        list_items: Vec<Value>,
        dict_items: Vec<(Value, Value)>,
    },
    /// A `persistent_load(pid)` reference (torch storages).
    Persistent(Value),
}

/// The decoded object graph.
#[derive(Debug)]
pub struct Pickle {
    nodes: Vec<Node>,
    /// The object `STOP` returned.
    pub root: Value,
}

/// A malformed or unsupported pickle.
#[derive(Debug, thiserror::Error)]
#[error("pickle byte {pos}: {msg}")]
pub struct PickleError {
    pub pos: usize,
    pub msg: String,
}

/// A pickle that creates more objects than this is refused as corrupt. The pickle of a real
/// checkpoint holds a few objects per tensor (tens of thousands for the largest models); the
/// cap keeps the arena (about 200 bytes an object) well under 1 GiB.
const MAX_NODES: usize = 2_000_000;

/// Deepest stack (values pushed and not yet consumed) and most memo entries accepted, for the
/// same reason: one byte of input can push a value or memoise one.
const MAX_STACK: usize = 2_000_000;
const MAX_MEMO: usize = 2_000_000;

impl Pickle {
    /// Decodes a whole pickle stream (up to its `STOP`).
    pub fn parse(data: &[u8]) -> Result<Self, PickleError> {
        Machine::new(data).run()
    }

    /// The arena node `Value::Ref(i)` points to.
    pub fn node(&self, v: &Value) -> Option<&Node> {
        match v {
            Value::Ref(i) => self.nodes.get(*i),
            _ => None,
        }
    }

    /// The items of a dict value (`None` when `v` is not a dict).
    pub fn dict(&self, v: &Value) -> Option<&[(Value, Value)]> {
        match self.node(v)? {
            Node::Dict { items, .. } => Some(items),
            _ => None,
        }
    }

    /// `v[key]` for a dict with string keys (the last one wins, as in Python).
    pub fn get<'a>(&'a self, v: &Value, key: &str) -> Option<&'a Value> {
        self.dict(v)?
            .iter()
            .rev()
            .find(|(k, _)| matches!(k, Value::Str(s) if s == key))
            .map(|(_, v)| v)
    }

    /// The elements of a tuple or list value.
    pub fn seq(&self, v: &Value) -> Option<&[Value]> {
        match self.node(v)? {
            Node::Tuple(x) | Node::List(x) | Node::Set(x) => Some(x),
            _ => None,
        }
    }

    /// `(module, name)` of an object's callable, when it is a global.
    pub fn class_of(&self, v: &Value) -> Option<(&str, &str)> {
        match self.node(v)? {
            Node::Object {
                callable: Value::Global { module, name },
                ..
            } => Some((module, name)),
            _ => None,
        }
    }
}

struct Machine<'a> {
    data: &'a [u8],
    pos: usize,
    stack: Vec<Value>,
    marks: Vec<usize>,
    memo: HashMap<u64, Value>,
    nodes: Vec<Node>,
    /// Bytes that copies (memo gets, DUP, set()) may still make: a bound on how far a hostile
    /// stream can amplify itself.
    copy_budget: usize,
}

impl<'a> Machine<'a> {
    fn new(data: &'a [u8]) -> Self {
        Self {
            data,
            pos: 0,
            stack: Vec::with_capacity(256),
            marks: vec![],
            memo: HashMap::new(),
            nodes: vec![],
            copy_budget: data.len().saturating_mul(64).saturating_add(1 << 26),
        }
    }

    fn err<T>(&self, msg: impl Into<String>) -> Result<T, PickleError> {
        Err(PickleError {
            pos: self.pos,
            msg: msg.into(),
        })
    }

    fn take(&mut self, n: usize) -> Result<&'a [u8], PickleError> {
        if n > self.data.len() - self.pos {
            return self.err(format!(
                "truncated: wanted {n} bytes, {} left",
                self.data.len() - self.pos
            ));
        }
        let s = &self.data[self.pos..self.pos + n];
        self.pos += n;
        Ok(s)
    }

    fn u8(&mut self) -> Result<u8, PickleError> {
        Ok(self.take(1)?[0])
    }
    fn u16(&mut self) -> Result<u16, PickleError> {
        let b = self.take(2)?;
        Ok(u16::from_le_bytes([b[0], b[1]]))
    }
    fn u32(&mut self) -> Result<u32, PickleError> {
        let b = self.take(4)?;
        Ok(u32::from_le_bytes([b[0], b[1], b[2], b[3]]))
    }
    fn u64(&mut self) -> Result<u64, PickleError> {
        let b = self.take(8)?;
        let mut a = [0u8; 8];
        a.copy_from_slice(b);
        Ok(u64::from_le_bytes(a))
    }
    fn len64(&mut self) -> Result<usize, PickleError> {
        let n = self.u64()?;
        usize::try_from(n).or_else(|_| self.err("length does not fit in memory"))
    }
    fn line(&mut self) -> Result<&'a str, PickleError> {
        let rest = &self.data[self.pos..];
        let Some(end) = rest.iter().position(|&b| b == b'\n') else {
            return self.err("truncated: unterminated line");
        };
        self.pos += end + 1;
        std::str::from_utf8(&rest[..end]).or_else(|_| self.err("line is not UTF-8"))
    }
    fn utf8(&mut self, n: usize) -> Result<Value, PickleError> {
        let b = self.take(n)?;
        match std::str::from_utf8(b) {
            Ok(s) => Ok(Value::Str(s.to_string())),
            Err(_) => self.err("string is not UTF-8"),
        }
    }

    fn charge(&mut self, v: &Value) -> Result<(), PickleError> {
        let cost = match v {
            Value::Str(s) => s.len(),
            Value::Bytes(b) | Value::BigInt(b) => b.len(),
            _ => 1,
        };
        self.charge_n(cost)
    }

    fn charge_n(&mut self, cost: usize) -> Result<(), PickleError> {
        match self.copy_budget.checked_sub(cost) {
            Some(left) => {
                self.copy_budget = left;
                Ok(())
            }
            None => self.err("the stream copies far more data than it holds (corrupt or hostile)"),
        }
    }

    fn alloc(&mut self, n: Node) -> Result<Value, PickleError> {
        if self.nodes.len() >= MAX_NODES {
            return self.err("too many objects");
        }
        self.nodes.push(n);
        Ok(Value::Ref(self.nodes.len() - 1))
    }

    fn pop(&mut self) -> Result<Value, PickleError> {
        let floor = self.marks.last().copied().unwrap_or(0);
        if self.stack.len() <= floor {
            return self.err("stack underflow");
        }
        match self.stack.pop() {
            Some(v) => Ok(v),
            None => self.err("stack underflow"),
        }
    }

    fn pop_mark(&mut self) -> Result<Vec<Value>, PickleError> {
        let Some(m) = self.marks.pop() else {
            return self.err("no MARK on the stack");
        };
        if m > self.stack.len() {
            return self.err("MARK above the stack top");
        }
        Ok(self.stack.split_off(m))
    }

    fn top(&self) -> Result<Value, PickleError> {
        let floor = self.marks.last().copied().unwrap_or(0);
        match self.stack.last() {
            Some(v) if self.stack.len() > floor => Ok(v.clone()),
            _ => self.err("stack underflow"),
        }
    }

    fn memo_put(&mut self, key: u64) -> Result<(), PickleError> {
        let v = self.top()?;
        if self.memo.len() >= MAX_MEMO && !self.memo.contains_key(&key) {
            return self.err("too many memo entries");
        }
        self.memo.insert(key, v);
        Ok(())
    }

    fn memo_get(&mut self, key: u64) -> Result<(), PickleError> {
        match self.memo.get(&key) {
            Some(v) => {
                let v = v.clone();
                self.charge(&v)?;
                self.stack.push(v);
                Ok(())
            }
            None => self.err(format!("memo key {key} is missing")),
        }
    }

    fn node_mut(&mut self, v: &Value) -> Result<&mut Node, PickleError> {
        let pos = self.pos;
        match v {
            Value::Ref(i) if *i < self.nodes.len() => Ok(&mut self.nodes[*i]),
            other => Err(PickleError {
                pos,
                msg: format!("expected a container, found {other:?}"),
            }),
        }
    }

    fn append(&mut self, target: &Value, items: Vec<Value>) -> Result<(), PickleError> {
        match self.node_mut(target)? {
            Node::List(l) | Node::Set(l) => l.extend(items),
            Node::Object { list_items, .. } => list_items.extend(items),
            _ => return self.err("APPEND to something that is not a list"),
        }
        Ok(())
    }

    fn set_items(&mut self, target: &Value, flat: Vec<Value>) -> Result<(), PickleError> {
        if !flat.len().is_multiple_of(2) {
            return self.err("SETITEMS with an odd number of values");
        }
        let mut it = flat.into_iter();
        let mut pairs = vec![];
        while let (Some(k), Some(v)) = (it.next(), it.next()) {
            pairs.push((k, v));
        }
        match self.node_mut(target)? {
            Node::Dict { items, .. } => items.extend(pairs),
            Node::Object { dict_items, .. } => dict_items.extend(pairs),
            _ => return self.err("SETITEM on something that is not a dict"),
        }
        Ok(())
    }

    /// `callable(*args)`, recorded. A few builtins whose result later opcodes mutate or that
    /// hold plain data are turned into their value (this only interprets data, runs nothing).
    fn reduce(&mut self, callable: Value, args: Value) -> Result<Value, PickleError> {
        if let Value::Global { module, name } = &callable {
            let argv: Vec<Value> = match &args {
                Value::Ref(i) => match self.nodes.get(*i) {
                    Some(Node::Tuple(t)) => t.iter().take(2).cloned().collect(),
                    _ => vec![],
                },
                _ => vec![],
            };
            match (module.as_str(), name.as_str()) {
                ("collections", "OrderedDict")
                | ("collections", "defaultdict")
                | ("builtins", "dict")
                | ("__builtin__", "dict") => {
                    return self.alloc(Node::Dict {
                        items: vec![],
                        state: None,
                    })
                }
                ("_codecs", "encode") => {
                    if let Some(Value::Str(s)) = argv.first() {
                        // protocol-2 bytes: encode(str_of_latin1_chars, "latin1")
                        let bytes: Option<Vec<u8>> =
                            s.chars().map(|c| u8::try_from(c as u32).ok()).collect();
                        if let Some(b) = bytes {
                            return Ok(Value::Bytes(b));
                        }
                    }
                }
                ("builtins", "set") | ("builtins", "frozenset") => {
                    let items = match argv.first() {
                        Some(v @ Value::Ref(_)) => match self.node_mut(v)? {
                            Node::List(l) | Node::Tuple(l) | Node::Set(l) => l.clone(),
                            _ => vec![],
                        },
                        _ => vec![],
                    };
                    self.charge_n(items.len())?;
                    return self.alloc(Node::Set(items));
                }
                _ => {}
            }
        }
        self.alloc(Node::Object {
            callable,
            args,
            state: None,
            list_items: vec![],
            dict_items: vec![],
        })
    }

    fn build(&mut self, target: &Value, new_state: Value) -> Result<(), PickleError> {
        match self.node_mut(target)? {
            Node::Object { state, .. } | Node::Dict { state, .. } => *state = Some(new_state),
            _ => return self.err("BUILD on something that is not an object"),
        }
        Ok(())
    }

    fn tuple_of(&mut self, items: Vec<Value>) -> Result<(), PickleError> {
        let v = self.alloc(Node::Tuple(items))?;
        self.stack.push(v);
        Ok(())
    }

    fn run(mut self) -> Result<Pickle, PickleError> {
        loop {
            if self.stack.len() >= MAX_STACK {
                return self.err("the stack is too deep (corrupt or hostile)");
            }
            let op = self.u8()?;
            match op {
                0x80 => {
                    let p = self.u8()?;
                    if p > 5 {
                        return self.err(format!("unsupported pickle protocol {p}"));
                    }
                }
                0x95 => {
                    self.u64()?; // FRAME: only a read-ahead hint
                }
                b'.' => {
                    let root = self.pop()?;
                    return Ok(Pickle {
                        nodes: self.nodes,
                        root,
                    });
                }
                b'(' => self.marks.push(self.stack.len()),
                b'0' => {
                    self.pop()?;
                }
                b'1' => {
                    self.pop_mark()?;
                }
                b'2' => {
                    let v = self.top()?;
                    self.charge(&v)?;
                    self.stack.push(v);
                }
                b'N' => self.stack.push(Value::None),
                0x88 => self.stack.push(Value::Bool(true)),
                0x89 => self.stack.push(Value::Bool(false)),
                b'J' => {
                    let v = self.u32()? as i32;
                    self.stack.push(Value::Int(v as i64))
                }
                b'K' => {
                    let v = self.u8()?;
                    self.stack.push(Value::Int(v as i64))
                }
                b'M' => {
                    let v = self.u16()?;
                    self.stack.push(Value::Int(v as i64))
                }
                0x8a | 0x8b => {
                    let n = if op == 0x8a {
                        self.u8()? as usize
                    } else {
                        self.u32()? as usize
                    };
                    let b = self.take(n)?;
                    let v = if n == 0 {
                        Value::Int(0)
                    } else if n <= 8 {
                        let neg = b[n - 1] & 0x80 != 0;
                        let mut a = if neg { [0xffu8; 8] } else { [0u8; 8] };
                        a[..n].copy_from_slice(b);
                        Value::Int(i64::from_le_bytes(a))
                    } else {
                        Value::BigInt(b.to_vec())
                    };
                    self.stack.push(v)
                }
                b'I' | b'L' => {
                    let l = self.line()?.trim_end_matches('L');
                    let v = match l {
                        "00" => Value::Bool(false),
                        "01" => Value::Bool(true),
                        s => match s.parse::<i64>() {
                            Ok(i) => Value::Int(i),
                            Err(_) => return self.err(format!("bad INT `{s}`")),
                        },
                    };
                    self.stack.push(v)
                }
                b'G' => {
                    let b = self.take(8)?;
                    let mut a = [0u8; 8];
                    a.copy_from_slice(b);
                    self.stack.push(Value::Float(f64::from_be_bytes(a)))
                }
                b'F' => {
                    let l = self.line()?;
                    match l.trim().parse::<f64>() {
                        Ok(f) => self.stack.push(Value::Float(f)),
                        Err(_) => return self.err(format!("bad FLOAT `{l}`")),
                    }
                }
                b'X' => {
                    let n = self.u32()? as usize;
                    let v = self.utf8(n)?;
                    self.stack.push(v)
                }
                0x8c => {
                    let n = self.u8()? as usize;
                    let v = self.utf8(n)?;
                    self.stack.push(v)
                }
                0x8d => {
                    let n = self.len64()?;
                    let v = self.utf8(n)?;
                    self.stack.push(v)
                }
                b'B' | b'C' | 0x8e | 0x96 | b'T' | b'U' => {
                    let n = match op {
                        b'C' | b'U' => self.u8()? as usize,
                        b'B' | b'T' => self.u32()? as usize,
                        _ => self.len64()?,
                    };
                    let b = self.take(n)?.to_vec();
                    self.stack.push(Value::Bytes(b))
                }
                b')' => self.tuple_of(vec![])?,
                b't' => {
                    let items = self.pop_mark()?;
                    self.tuple_of(items)?
                }
                0x85..=0x87 => {
                    let n = (op - 0x84) as usize;
                    let mut items = Vec::with_capacity(n);
                    for _ in 0..n {
                        items.push(self.pop()?);
                    }
                    items.reverse();
                    self.tuple_of(items)?
                }
                b']' => {
                    let v = self.alloc(Node::List(vec![]))?;
                    self.stack.push(v)
                }
                b'l' => {
                    let items = self.pop_mark()?;
                    let v = self.alloc(Node::List(items))?;
                    self.stack.push(v)
                }
                b'a' => {
                    let item = self.pop()?;
                    let target = self.top()?;
                    self.append(&target, vec![item])?
                }
                b'e' => {
                    let items = self.pop_mark()?;
                    let target = self.top()?;
                    self.append(&target, items)?
                }
                b'}' => {
                    let v = self.alloc(Node::Dict {
                        items: vec![],
                        state: None,
                    })?;
                    self.stack.push(v)
                }
                b'd' => {
                    let flat = self.pop_mark()?;
                    let v = self.alloc(Node::Dict {
                        items: vec![],
                        state: None,
                    })?;
                    self.set_items(&v, flat)?;
                    self.stack.push(v)
                }
                b's' => {
                    let val = self.pop()?;
                    let key = self.pop()?;
                    let target = self.top()?;
                    self.set_items(&target, vec![key, val])?
                }
                b'u' => {
                    let flat = self.pop_mark()?;
                    let target = self.top()?;
                    self.set_items(&target, flat)?
                }
                0x8f => {
                    let v = self.alloc(Node::Set(vec![]))?;
                    self.stack.push(v)
                }
                0x90 => {
                    let items = self.pop_mark()?;
                    let target = self.top()?;
                    self.append(&target, items)?
                }
                0x91 => {
                    let items = self.pop_mark()?;
                    let v = self.alloc(Node::Set(items))?;
                    self.stack.push(v)
                }
                b'c' => {
                    let module = self.line()?.to_string();
                    let name = self.line()?.to_string();
                    self.stack.push(Value::Global { module, name })
                }
                0x93 => {
                    let name = self.pop()?;
                    let module = self.pop()?;
                    match (module, name) {
                        (Value::Str(module), Value::Str(name)) => {
                            self.stack.push(Value::Global { module, name })
                        }
                        _ => return self.err("STACK_GLOBAL needs two strings"),
                    }
                }
                b'R' | 0x81 => {
                    let args = self.pop()?;
                    let callable = self.pop()?;
                    let v = self.reduce(callable, args)?;
                    self.stack.push(v)
                }
                0x92 => {
                    let _kwargs = self.pop()?;
                    let args = self.pop()?;
                    let callable = self.pop()?;
                    let v = self.reduce(callable, args)?;
                    self.stack.push(v)
                }
                b'b' => {
                    let state = self.pop()?;
                    let target = self.top()?;
                    self.build(&target, state)?
                }
                b'Q' => {
                    let pid = self.pop()?;
                    let v = self.alloc(Node::Persistent(pid))?;
                    self.stack.push(v)
                }
                b'P' => {
                    let pid = Value::Str(self.line()?.to_string());
                    let v = self.alloc(Node::Persistent(pid))?;
                    self.stack.push(v)
                }
                b'q' => {
                    let k = self.u8()? as u64;
                    self.memo_put(k)?
                }
                b'r' => {
                    let k = self.u32()? as u64;
                    self.memo_put(k)?
                }
                0x94 => {
                    let k = self.memo.len() as u64;
                    self.memo_put(k)?
                }
                b'p' => {
                    let l = self.line()?;
                    match l.parse::<u64>() {
                        Ok(k) => self.memo_put(k)?,
                        Err(_) => return self.err(format!("bad PUT `{l}`")),
                    }
                }
                b'h' => {
                    let k = self.u8()? as u64;
                    self.memo_get(k)?
                }
                b'j' => {
                    let k = self.u32()? as u64;
                    self.memo_get(k)?
                }
                b'g' => {
                    let l = self.line()?;
                    match l.parse::<u64>() {
                        Ok(k) => self.memo_get(k)?,
                        Err(_) => return self.err(format!("bad GET `{l}`")),
                    }
                }
                other => {
                    self.pos -= 1;
                    return self.err(format!(
                        "unsupported opcode 0x{other:02x} ({:?})",
                        other as char
                    ));
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn memoised_dict_mutated_later_is_shared() {
        // {'a': [1, 2], 'b': <same list>} written as protocol 2
        let p: &[u8] = b"\x80\x02}q\x00(X\x01\x00\x00\x00aq\x01]q\x02(K\x01K\x02eX\x01\x00\x00\x00bq\x03h\x02u.";
        let pk = Pickle::parse(p).unwrap();
        let a = pk.get(&pk.root, "a").unwrap();
        let b = pk.get(&pk.root, "b").unwrap();
        assert_eq!(pk.seq(a).unwrap(), &[Value::Int(1), Value::Int(2)]);
        assert_eq!(a, b);
    }

    #[test]
    fn reduce_is_recorded_not_run() {
        // os.system('x') as protocol 2: cos\nsystem\n X'x' \x85 R .
        let p: &[u8] = b"\x80\x02cos\nsystem\nX\x01\x00\x00\x00x\x85R.";
        let pk = Pickle::parse(p).unwrap();
        assert_eq!(pk.class_of(&pk.root), Some(("os", "system")));
    }

    #[test]
    fn truncated_and_garbage_fail_cleanly() {
        let p: &[u8] = b"\x80\x02}q\x00(X\x09\x00\x00\x00ab";
        assert!(Pickle::parse(p).unwrap_err().msg.contains("truncated"));
        assert!(Pickle::parse(b"\xff\xfe").is_err());
        assert!(Pickle::parse(b"").is_err());
        assert!(Pickle::parse(b"u.").is_err());
    }

    #[test]
    fn long1_and_floats() {
        // LONG1 of -2 (one byte 0xfe), BINFLOAT 1.5, TUPLE2
        let p: &[u8] = b"\x80\x02\x8a\x01\xfeG\x3f\xf8\x00\x00\x00\x00\x00\x00\x86.";
        let pk = Pickle::parse(p).unwrap();
        assert_eq!(
            pk.seq(&pk.root).unwrap(),
            &[Value::Int(-2), Value::Float(1.5)]
        );
    }
}

#[cfg(test)]
mod amplification_tests {
    use super::*;

    #[test]
    fn one_byte_objects_and_pushes_are_capped() {
        // EMPTY_TUPLE then POP, many times: an object per two bytes
        let mut p = b"\x80\x02".to_vec();
        for _ in 0..MAX_NODES + 1 {
            p.extend_from_slice(b")0");
        }
        p.extend_from_slice(b"N.");
        let e = Pickle::parse(&p).unwrap_err();
        assert!(e.msg.contains("too many objects"), "{e}");
        // NONE pushed without end
        let mut p = b"\x80\x02".to_vec();
        p.extend(std::iter::repeat_n(b'N', MAX_STACK + 1));
        p.push(b'.');
        let e = Pickle::parse(&p).unwrap_err();
        assert!(e.msg.contains("stack"), "{e}");
        // NONE, MEMOIZE, POP: a memo entry per three bytes
        let mut p = b"\x80\x04".to_vec();
        for _ in 0..MAX_MEMO + 1 {
            p.extend_from_slice(b"N\x940");
        }
        p.extend_from_slice(b"N.");
        let e = Pickle::parse(&p).unwrap_err();
        assert!(e.msg.contains("memo"), "{e}");
    }

    #[test]
    fn a_stream_that_copies_itself_endlessly_is_refused() {
        // a 1 MB string memoised once, then fetched 10 000 times
        let mut p = b"\x80\x02(X".to_vec();
        p.extend_from_slice(&(1u32 << 20).to_le_bytes());
        p.extend(std::iter::repeat_n(b'a', 1 << 20));
        p.extend_from_slice(b"q\x00");
        for _ in 0..10_000 {
            p.extend_from_slice(b"h\x00");
        }
        p.extend_from_slice(b"l.");
        let e = Pickle::parse(&p).unwrap_err();
        assert!(e.msg.contains("copies"), "{e}");
    }
}
