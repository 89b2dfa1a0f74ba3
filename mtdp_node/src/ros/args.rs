//! The ROS 2 command-line grammar and parameter files, which ros2-client does not handle.
//!
//! Understood after `--ros-args` (until `--`, several `--ros-args` blocks allowed):
//! `--params-file FILE`, `-p` / `--param NAME:=VALUE` (VALUE is YAML), `-r` / `--remap
//! [NODE:]FROM:=TO` (including `__ns`, `__node` / `__name`), and, accepted and ignored,
//! `--log-level`, `-e` / `--enclave`, `--enable-rosout-logs`, `--disable-rosout-logs`,
//! `--enable-stdout-logs`, `--disable-stdout-logs`, `--disable-external-lib-logs`. Arguments
//! outside `--ros-args` are returned untouched.
//!
//! Parameter files follow rcl's layout: `<node pattern>: {ros__parameters: {...}}`, the pattern
//! possibly split over nested keys (`/robot1: {mtdp_node: {ros__parameters: ...}}`), `*`
//! matching one name token and `**` any number of them (`/**` matches every node). Nested maps
//! inside `ros__parameters` give dotted names (`a: {b: 1}` is `a.b`). Later sources override
//! earlier ones, in command-line order.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// A parameter value as written in a file or on the command line (before typing).
#[derive(Clone, Debug, PartialEq)]
pub enum RawValue {
    Bool(bool),
    Int(i64),
    Double(f64),
    String(String),
    /// YAML sequence (elements of one scalar type, or empty).
    Array(Vec<RawValue>),
}

/// Errors of the command line or of a parameter file; each names the argument, key or file.
#[derive(Debug, thiserror::Error)]
pub enum ArgError {
    #[error("argument `{0}` needs a value")]
    MissingValue(String),
    #[error("argument `{arg}`: expected NAME:=VALUE, got `{got}`")]
    BadAssignment { arg: String, got: String },
    #[error("unknown ROS argument `{0}`")]
    Unknown(String),
    #[error("parameter file {path}: {msg}")]
    File { path: PathBuf, msg: String },
    #[error("parameter `{name}`: {msg}")]
    Value { name: String, msg: String },
    #[error("remap `{0}`: {1}")]
    Remap(String, String),
}

/// What the command line asks for.
#[derive(Clone, Debug, Default)]
pub struct RosArgs {
    /// Parameter sources in command-line order.
    pub sources: Vec<ParamSource>,
    /// Topic / service remappings `(node filter, from, to)`.
    pub remaps: Vec<(Option<String>, String, String)>,
    /// `-r __ns:=...`
    pub namespace: Option<String>,
    /// `-r __node:=...`
    pub node_name: Option<String>,
    /// Arguments outside `--ros-args`.
    pub other: Vec<String>,
}

/// One parameter source.
#[derive(Clone, Debug)]
pub enum ParamSource {
    File(PathBuf),
    Override(String, RawValue),
}

/// Parses the process arguments (without the program name).
pub fn parse_args<I: IntoIterator<Item = String>>(args: I) -> Result<RosArgs, ArgError> {
    let mut out = RosArgs::default();
    let mut it = args.into_iter();
    let mut in_ros = false;
    while let Some(a) = it.next() {
        if a == "--ros-args" {
            in_ros = true;
            continue;
        }
        if !in_ros {
            out.other.push(a);
            continue;
        }
        let mut value = |name: &str| it.next().ok_or_else(|| ArgError::MissingValue(name.into()));
        match a.as_str() {
            "--" => in_ros = false,
            "--params-file" => out.sources.push(ParamSource::File(value(&a)?.into())),
            "-p" | "--param" => {
                let v = value(&a)?;
                let (k, val) = split_assign(&a, &v)?;
                let raw = parse_yaml_value(val).map_err(|msg| ArgError::Value {
                    name: k.into(),
                    msg,
                })?;
                out.sources.push(ParamSource::Override(k.into(), raw));
            }
            "-r" | "--remap" => {
                let v = value(&a)?;
                let (from, to) = split_assign(&a, &v)?;
                let (node, from) = match from.split_once(':') {
                    Some((n, f)) => (Some(n.to_string()), f),
                    None => (None, from),
                };
                match from {
                    "__ns" => {
                        if !to.starts_with('/') {
                            return Err(ArgError::Remap(v, "namespace must start with `/`".into()));
                        }
                        out.namespace = Some(to.trim_end_matches('/').to_string());
                    }
                    "__node" | "__name" => out.node_name = Some(to.to_string()),
                    _ => out.remaps.push((node, from.to_string(), to.to_string())),
                }
            }
            "--log-level" | "-e" | "--enclave" => {
                value(&a)?;
            }
            "--enable-rosout-logs"
            | "--disable-rosout-logs"
            | "--enable-stdout-logs"
            | "--disable-stdout-logs"
            | "--disable-external-lib-logs" => {}
            _ => return Err(ArgError::Unknown(a)),
        }
    }
    Ok(out)
}

fn split_assign<'a>(arg: &str, v: &'a str) -> Result<(&'a str, &'a str), ArgError> {
    match v.split_once(":=") {
        Some((k, val)) if !k.is_empty() => Ok((k, val)),
        _ => Err(ArgError::BadAssignment {
            arg: arg.into(),
            got: v.into(),
        }),
    }
}

/// Parses a `-p` value as YAML (`1` int, `1.0` double, `true`, `[a, b]`, anything else a string).
fn parse_yaml_value(s: &str) -> Result<RawValue, String> {
    let y: serde_yaml::Value =
        serde_yaml::from_str(s).unwrap_or(serde_yaml::Value::String(s.into()));
    from_yaml(&y)
}

fn from_yaml(y: &serde_yaml::Value) -> Result<RawValue, String> {
    use serde_yaml::Value as Y;
    Ok(match y {
        Y::Bool(b) => RawValue::Bool(*b),
        Y::Number(n) => match n.as_i64() {
            Some(i) => RawValue::Int(i),
            None => RawValue::Double(n.as_f64().ok_or("number out of range")?),
        },
        Y::String(s) => RawValue::String(s.clone()),
        Y::Sequence(seq) => {
            let items = seq.iter().map(from_yaml).collect::<Result<Vec<_>, _>>()?;
            if items.iter().any(|i| matches!(i, RawValue::Array(_))) {
                return Err("nested arrays are not parameter values".into());
            }
            RawValue::Array(items)
        }
        Y::Null => return Err("empty value".into()),
        Y::Mapping(_) => return Err("a map is not a parameter value".into()),
        Y::Tagged(t) => from_yaml(&t.value)?,
    })
}

/// Whether a node pattern of a parameter file (`/**`, `/robot1/mtdp_node`, `mtdp_node`, `/*/x`)
/// matches the fully qualified node name `fqn` (`/robot1/mtdp_node`).
pub fn node_pattern_matches(pattern: &str, fqn: &str) -> bool {
    let name: Vec<&str> = fqn.split('/').filter(|s| !s.is_empty()).collect();
    // reach[j]: the pattern tokens so far can match the first j name tokens. One pass per
    // pattern token (time |pattern| x |name|: a key full of `**` does not backtrack).
    let mut reach = vec![false; name.len() + 1];
    reach[0] = true;
    for tok in pattern.split('/').filter(|s| !s.is_empty()) {
        let mut next = vec![false; name.len() + 1];
        if tok == "**" {
            let mut any = false;
            for (n, r) in next.iter_mut().zip(&reach) {
                any |= *r;
                *n = any;
            }
        } else {
            for (j, part) in name.iter().enumerate() {
                next[j + 1] = reach[j] && (tok == "*" || tok == *part);
            }
        }
        reach = next;
    }
    reach[name.len()]
}

/// Reads the parameters that apply to node `fqn` from a parameter file.
pub fn read_params_file(path: &Path, fqn: &str) -> Result<BTreeMap<String, RawValue>, ArgError> {
    let ferr = |msg: String| ArgError::File {
        path: path.to_path_buf(),
        msg,
    };
    let text = std::fs::read_to_string(path).map_err(|e| ferr(e.to_string()))?;
    parse_params_yaml(&text, path, fqn)
}

/// [`read_params_file`] of a file's text already in memory (`path` only names it in errors).
pub fn parse_params_yaml(
    text: &str,
    path: &Path,
    fqn: &str,
) -> Result<BTreeMap<String, RawValue>, ArgError> {
    let ferr = |msg: String| ArgError::File {
        path: path.to_path_buf(),
        msg,
    };
    let y: serde_yaml::Value =
        serde_yaml::from_str(text).map_err(|e| ferr(format!("not valid YAML: {e}")))?;
    let top = y
        .as_mapping()
        .ok_or_else(|| ferr("expected a map of node names at the top level".into()))?;
    let mut out = BTreeMap::new();
    let mut found = false;
    walk_nodes(top, "", fqn, &mut out, &mut found).map_err(ferr)?;
    if !found {
        return Err(ferr(format!(
            "no `ros__parameters` section (for node {fqn} or `/**`)"
        )));
    }
    Ok(out)
}

fn walk_nodes(
    map: &serde_yaml::Mapping,
    prefix: &str,
    fqn: &str,
    out: &mut BTreeMap<String, RawValue>,
    found: &mut bool,
) -> Result<(), String> {
    for (k, v) in map {
        let key = k
            .as_str()
            .ok_or_else(|| format!("key {k:?} is not a string"))?;
        if key == "ros__parameters" {
            *found = true;
            let pattern = if prefix.is_empty() { "/" } else { prefix };
            if node_pattern_matches(pattern, fqn) {
                let params = v
                    .as_mapping()
                    .ok_or_else(|| format!("`{pattern}: ros__parameters` is not a map"))?;
                flatten(params, "", out)?;
            }
            continue;
        }
        let child = v.as_mapping().ok_or_else(|| {
            format!(
                "`{prefix}/{}` has no `ros__parameters` map",
                key.trim_matches('/')
            )
        })?;
        let p = format!("{prefix}/{}", key.trim_matches('/'));
        walk_nodes(child, &p, fqn, out, found)?;
    }
    Ok(())
}

fn flatten(
    map: &serde_yaml::Mapping,
    prefix: &str,
    out: &mut BTreeMap<String, RawValue>,
) -> Result<(), String> {
    for (k, v) in map {
        let key = k
            .as_str()
            .ok_or_else(|| format!("parameter name {k:?} is not a string"))?;
        let name = if prefix.is_empty() {
            key.to_string()
        } else {
            format!("{prefix}.{key}")
        };
        if let Some(m) = v.as_mapping() {
            flatten(m, &name, out)?;
        } else {
            let raw = from_yaml(v).map_err(|e| format!("parameter `{name}`: {e}"))?;
            out.insert(name, raw);
        }
    }
    Ok(())
}

/// Resolves a ROS name against the node's namespace and name (`~/x`, `/abs`, `rel`).
pub fn resolve_name(name: &str, namespace: &str, node: &str) -> String {
    let ns = namespace.trim_end_matches('/');
    if name == "~" {
        format!("{ns}/{node}")
    } else if let Some(rest) = name.strip_prefix("~/") {
        format!("{ns}/{node}/{rest}")
    } else if name.starts_with('/') {
        name.to_string()
    } else {
        format!("{ns}/{name}")
    }
}

impl RosArgs {
    /// The node's effective name and namespace (defaults when not remapped).
    pub fn node_identity(&self, default_name: &str) -> (String, String) {
        (
            self.node_name
                .clone()
                .unwrap_or_else(|| default_name.to_string()),
            self.namespace
                .clone()
                .filter(|n| !n.is_empty())
                .unwrap_or_else(|| "/".into()),
        )
    }

    /// All parameter values for node `fqn`, files and `-p` applied in order.
    pub fn parameters(&self, fqn: &str) -> Result<BTreeMap<String, RawValue>, ArgError> {
        let mut out = BTreeMap::new();
        for s in &self.sources {
            match s {
                ParamSource::File(p) => out.extend(read_params_file(p, fqn)?),
                ParamSource::Override(k, v) => {
                    out.insert(k.clone(), v.clone());
                }
            }
        }
        Ok(out)
    }

    /// Applies the remappings to a fully resolved topic or service name.
    pub fn remap(&self, resolved: &str, namespace: &str, node: &str) -> String {
        for (filter, from, to) in &self.remaps {
            if filter.as_deref().is_some_and(|f| f != node) {
                continue;
            }
            if resolve_name(from, namespace, node) == resolved {
                return resolve_name(to, namespace, node);
            }
        }
        resolved.to_string()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn s(v: &[&str]) -> Vec<String> {
        v.iter().map(|x| x.to_string()).collect()
    }

    #[test]
    fn grammar() {
        let a = parse_args(s(&[
            "extra",
            "--ros-args",
            "--params-file",
            "f.yaml",
            "-p",
            "seed:=3",
            "-p",
            "x:=[a, b]",
            "-r",
            "__ns:=/robot1",
            "-r",
            "__node:=pol",
            "-r",
            "/joint_states:=/js",
            "--log-level",
            "info",
            "--",
            "tail",
        ]))
        .unwrap();
        assert_eq!(a.other, s(&["extra", "tail"]));
        assert_eq!(
            a.node_identity("mtdp_node"),
            ("pol".to_string(), "/robot1".to_string())
        );
        assert!(matches!(&a.sources[0], ParamSource::File(p) if p == Path::new("f.yaml")));
        assert!(matches!(&a.sources[1], ParamSource::Override(k, RawValue::Int(3)) if k == "seed"));
        assert!(
            matches!(&a.sources[2], ParamSource::Override(_, RawValue::Array(v)) if v.len() == 2)
        );
        assert_eq!(a.remap("/joint_states", "/robot1", "pol"), "/js");
        assert_eq!(a.remap("/robot1/other", "/robot1", "pol"), "/robot1/other");
        assert!(matches!(
            parse_args(s(&["--ros-args", "-p", "novalue"])),
            Err(ArgError::BadAssignment { .. })
        ));
        assert!(matches!(
            parse_args(s(&["--ros-args", "--params-file"])),
            Err(ArgError::MissingValue(_))
        ));
        assert!(matches!(
            parse_args(s(&["--ros-args", "--bogus"])),
            Err(ArgError::Unknown(_))
        ));
    }

    #[test]
    fn names() {
        assert_eq!(resolve_name("~/action_chunk", "/", "n"), "/n/action_chunk");
        assert_eq!(resolve_name("~/reset", "/r1", "n"), "/r1/n/reset");
        assert_eq!(resolve_name("cam", "/r1", "n"), "/r1/cam");
        assert_eq!(resolve_name("/cam", "/r1", "n"), "/cam");
        assert!(node_pattern_matches("/**", "/a/b"));
        assert!(node_pattern_matches("/**/b", "/a/b"));
        assert!(node_pattern_matches("b", "/b"));
        assert!(!node_pattern_matches("b", "/a/b"));
        assert!(node_pattern_matches("/*/b", "/a/b"));
        assert!(!node_pattern_matches("/a/c", "/a/b"));
        assert!(node_pattern_matches("/**/**", "/"));
        assert!(node_pattern_matches("/", "/"));
        assert!(!node_pattern_matches("/*", "/"));
        assert!(node_pattern_matches("/a/**/b/**", "/a/x/y/b"));
        assert!(!node_pattern_matches("/a/**/c", "/a/x/y/b"));
        // a key full of `**` against a deep name: linear, not exponential
        let key = format!("/{}/x", vec!["**"; 200].join("/"));
        let deep = "/a/b/c/d/e/f/g/h/i/j/k/l/m/n/o/p";
        let t = std::time::Instant::now();
        assert!(!node_pattern_matches(&key, deep));
        assert!(node_pattern_matches(&key, &format!("{deep}/x")));
        assert!(t.elapsed() < std::time::Duration::from_secs(1));
    }

    #[test]
    fn params_file() {
        let dir = std::env::temp_dir().join(format!("mtdp_args_{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let f = dir.join("p.yaml");
        std::fs::write(
            &f,
            "/**:\n  ros__parameters:\n    a: 1\n    b: {c: 2.5}\n/r1:\n  n:\n    ros__parameters:\n      a: 7\n      names: [x, y]\nother:\n  ros__parameters:\n    a: 9\n",
        )
        .unwrap();
        let p = read_params_file(&f, "/r1/n").unwrap();
        assert_eq!(p["a"], RawValue::Int(7));
        assert_eq!(p["b.c"], RawValue::Double(2.5));
        assert_eq!(
            p["names"],
            RawValue::Array(vec![
                RawValue::String("x".into()),
                RawValue::String("y".into())
            ])
        );
        let p = read_params_file(&f, "/n").unwrap();
        assert_eq!(p["a"], RawValue::Int(1));
        std::fs::write(&f, "n:\n  a: [1\n").unwrap();
        let e = read_params_file(&f, "/n").unwrap_err().to_string();
        assert!(e.contains("p.yaml") && e.contains("YAML"), "{e}");
        std::fs::write(&f, "n:\n  params: 1\n").unwrap();
        assert!(read_params_file(&f, "/n").is_err());
        assert!(read_params_file(&dir.join("missing.yaml"), "/n")
            .unwrap_err()
            .to_string()
            .contains("missing.yaml"));
        std::fs::remove_dir_all(&dir).ok();
    }
}
