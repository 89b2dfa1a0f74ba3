//! Recovers a plain JSON tree from a pickled OmegaConf `DictConfig` / `ListConfig`.
//!
//! OmegaConf containers pickle their `__dict__` (`_content`, `_metadata`, `_parent`, ...);
//! `_content` maps keys to value nodes (`AnyNode`, `IntegerNode`, ...) whose value is `_val`, or
//! to nested containers. The walk is generic: any object with `_content` is a container, any
//! object with `_val` is a leaf, plain dicts / lists / scalars map to themselves. `_parent`
//! back-references are never followed. Afterwards `${a.b}` / `${..x}` interpolations are
//! resolved against the tree; custom resolvers (`${eval:...}`, `${now:...}`) are left as text.

use std::collections::HashSet;

use serde_json::{Map, Value as Json};

use super::pickle::{Node, Pickle, Value};

/// Deeper nesting than this is treated as corrupt.
const MAX_DEPTH: usize = 256;
/// More visited values than this (shared sub-trees are visited once per reference) is corrupt.
const MAX_VISITS: usize = 10_000_000;

/// Walk state: the references on the current path (cycle detection) and a visit count.
struct Walk {
    on_path: HashSet<usize>,
    visits: usize,
}

/// Converts the pickled value `v` (an OmegaConf container or plain data) to JSON.
pub fn to_json(pk: &Pickle, v: &Value) -> Result<Json, String> {
    let mut active = Walk {
        on_path: HashSet::new(),
        visits: 0,
    };
    let raw = walk(pk, v, 0, &mut active)?;
    let mut out = raw.clone();
    resolve_all(&raw, &mut out, &mut vec![])?;
    Ok(out)
}

fn walk(pk: &Pickle, v: &Value, depth: usize, active: &mut Walk) -> Result<Json, String> {
    if depth > MAX_DEPTH {
        return Err("config nested too deeply".into());
    }
    active.visits += 1;
    if active.visits > MAX_VISITS {
        return Err("config too large (shared sub-trees referenced too often)".into());
    }
    Ok(match v {
        Value::None => Json::Null,
        Value::Bool(b) => Json::Bool(*b),
        Value::Int(i) => Json::from(*i),
        Value::BigInt(_) => Json::String("<big integer>".into()),
        Value::Float(f) => serde_json::Number::from_f64(*f)
            .map(Json::Number)
            .unwrap_or_else(|| Json::String(f.to_string())),
        Value::Str(s) => Json::String(s.clone()),
        Value::Bytes(b) => Json::String(String::from_utf8_lossy(b).into_owned()),
        Value::Global { module, name } => Json::String(format!("{module}.{name}")),
        Value::Ref(id) => {
            if !active.on_path.insert(*id) {
                return Ok(Json::Null); // a cycle (e.g. `_parent`): not data
            }
            let r = walk_node(pk, v, depth, active);
            active.on_path.remove(id);
            r?
        }
    })
}

fn walk_node(pk: &Pickle, v: &Value, depth: usize, active: &mut Walk) -> Result<Json, String> {
    let Some(node) = pk.node(v) else {
        return Err("dangling reference".into());
    };
    Ok(match node {
        Node::Tuple(xs) | Node::List(xs) | Node::Set(xs) => Json::Array(
            xs.iter()
                .map(|x| walk(pk, x, depth + 1, active))
                .collect::<Result<_, _>>()?,
        ),
        Node::Dict { items, .. } => dict_json(pk, items, depth, active)?,
        Node::Persistent(_) => Json::String("<storage>".into()),
        Node::Object {
            callable,
            args,
            state,
            ..
        } => {
            let st = state.as_ref();
            let field = |k: &str| st.and_then(|s| pk.get(s, k));
            if let Some(content) = field("_content") {
                // an OmegaConf container; `_content` None = null, "???" = missing
                match content {
                    Value::Str(s) if s == "???" => Json::Null,
                    c => walk(pk, c, depth + 1, active)?,
                }
            } else if let Some(val) = field("_val") {
                match val {
                    Value::Str(s) if s == "???" => Json::Null,
                    c => walk(pk, c, depth + 1, active)?,
                }
            } else {
                // some other object (an enum, a path...): keep its name and arguments
                let mut m = Map::new();
                m.insert("_object_".into(), walk(pk, callable, depth + 1, active)?);
                m.insert("args".into(), walk(pk, args, depth + 1, active)?);
                Json::Object(m)
            }
        }
    })
}

fn dict_json(
    pk: &Pickle,
    items: &[(Value, Value)],
    depth: usize,
    active: &mut Walk,
) -> Result<Json, String> {
    let mut m = Map::new();
    for (k, val) in items {
        let key = match k {
            Value::Str(s) => s.clone(),
            Value::Int(i) => i.to_string(),
            Value::Bool(b) => if *b { "True" } else { "False" }.to_string(),
            Value::None => "None".to_string(),
            Value::Float(f) => f.to_string(),
            other => match walk(pk, other, depth + 1, active)? {
                Json::String(s) => s,
                j => j.to_string(),
            },
        };
        m.insert(key, walk(pk, val, depth + 1, active)?);
    }
    Ok(Json::Object(m))
}

/// Replaces interpolation strings in `out` (a copy of `root`) by the values they point to.
fn resolve_all(root: &Json, out: &mut Json, path: &mut Vec<String>) -> Result<(), String> {
    match out {
        Json::Object(m) => {
            for (k, v) in m.iter_mut() {
                path.push(k.clone());
                resolve_all(root, v, path)?;
                path.pop();
            }
        }
        Json::Array(a) => {
            for (i, v) in a.iter_mut().enumerate() {
                path.push(i.to_string());
                resolve_all(root, v, path)?;
                path.pop();
            }
        }
        Json::String(s) if s.contains("${") => {
            if let Some(v) = interpolate(root, s, path, 0)? {
                *out = v;
            }
        }
        _ => {}
    }
    Ok(())
}

/// `s` at `path` -> its value, or `None` when it holds a custom resolver we cannot evaluate.
fn interpolate(
    root: &Json,
    s: &str,
    path: &[String],
    depth: usize,
) -> Result<Option<Json>, String> {
    if depth > 32 {
        return Err(format!("interpolation `{s}` is circular"));
    }
    // whole-string reference keeps the target's type
    if let Some(inner) = s.strip_prefix("${").and_then(|r| r.strip_suffix('}')) {
        if !inner.contains("${") && !inner.contains('}') {
            return lookup(root, inner, path, depth);
        }
    }
    // string with embedded references: concatenate
    let mut out = String::new();
    let mut rest = s;
    while let Some(start) = rest.find("${") {
        out.push_str(&rest[..start]);
        let after = &rest[start + 2..];
        let Some(end) = after.find('}') else {
            return Ok(None);
        };
        match lookup(root, &after[..end], path, depth)? {
            Some(Json::String(t)) => out.push_str(&t),
            Some(j) => out.push_str(&j.to_string()),
            None => return Ok(None),
        }
        rest = &after[end + 1..];
    }
    out.push_str(rest);
    Ok(Some(Json::String(out)))
}

fn lookup(root: &Json, key: &str, path: &[String], depth: usize) -> Result<Option<Json>, String> {
    if key.contains(':') {
        return Ok(None); // a custom resolver
    }
    // relative keys: `.x` is a sibling, each further dot goes one level up
    let (base, rel): (Vec<String>, &str) = if let Some(stripped) = key.strip_prefix('.') {
        let ups = stripped.chars().take_while(|c| *c == '.').count();
        let parent_len = path.len().saturating_sub(1 + ups);
        (path[..parent_len].to_vec(), &stripped[ups..])
    } else {
        (vec![], key)
    };
    let mut cur = root;
    let mut full = base.clone();
    for b in &base {
        cur = step(cur, b).ok_or_else(|| format!("interpolation `${{{key}}}`: no `{b}`"))?;
    }
    for part in rel.split('.').filter(|p| !p.is_empty()) {
        full.push(part.to_string());
        cur = step(cur, part).ok_or_else(|| {
            format!(
                "interpolation `${{{key}}}` at `{}` points to nothing",
                path.join(".")
            )
        })?;
    }
    match cur {
        Json::String(s) if s.contains("${") => interpolate(root, s, &full, depth + 1),
        other => Ok(Some(other.clone())),
    }
}

fn step<'a>(cur: &'a Json, key: &str) -> Option<&'a Json> {
    match cur {
        Json::Object(m) => m.get(key),
        Json::Array(a) => key.parse::<usize>().ok().and_then(|i| a.get(i)),
        _ => None,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    #[test]
    fn interpolations_resolve_absolute_relative_and_embedded() {
        let raw = json!({
            "horizon": 16,
            "name": "run",
            "policy": {"horizon": "${horizon}", "tag": "${name}_${horizon}", "h2": "${.horizon}",
                       "model": {"up": "${..horizon}", "e": "${eval:'1+1'}"}}
        });
        let mut out = raw.clone();
        resolve_all(&raw, &mut out, &mut vec![]).unwrap();
        assert_eq!(out["policy"]["horizon"], json!(16));
        assert_eq!(out["policy"]["tag"], json!("run_16"));
        assert_eq!(out["policy"]["h2"], json!(16));
        assert_eq!(out["policy"]["model"]["up"], json!(16));
        assert_eq!(out["policy"]["model"]["e"], json!("${eval:'1+1'}"));
    }

    #[test]
    fn dangling_interpolation_is_an_error() {
        let raw = json!({"a": "${nope.x}"});
        let mut out = raw.clone();
        assert!(resolve_all(&raw, &mut out, &mut vec![]).is_err());
    }
}
