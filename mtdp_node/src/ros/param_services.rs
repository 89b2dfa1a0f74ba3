//! The rcl_interfaces parameter services in rmw_cyclonedds' request layout (a 16-byte request
//! header in the payload). ros2-client serves them in rmw_fastrtps' layout only; these serve
//! the same store on the same topics, so `ros2 param get/set/list/describe` works from either
//! RMW. Values and changes go through the node's own store (its validator and set action:
//! [`super::params::Live::set`]), so both layouts see one set of values and changes are
//! announced on `/parameter_events` either way. `describe_parameters` answers from the
//! descriptors of [`super::params::PARAMS`] (doc, allowed values, read-only).

use std::sync::{Arc, OnceLock};

use parking_lot::Mutex;
use ros2_client::parameters::raw;
use ros2_client::rcl_interfaces::{
    DescribeParametersRequest, DescribeParametersResponse, GetParameterTypesRequest,
    GetParameterTypesResponse, GetParametersRequest, GetParametersResponse, ListParametersRequest,
    ListParametersResponse, ListParametersResult, SetParametersAtomicallyResponse,
    SetParametersRequest, SetParametersResponse,
};
use ros2_client::{Node, ParameterValue, ServiceMapping};

use super::params::{doc, Kind};

/// The node, once it is built (the servers are created before it is shared).
pub type NodeCell = Arc<OnceLock<Arc<Mutex<Node>>>>;

fn with_node<R>(cell: &NodeCell, f: impl FnOnce(&Node) -> R, or: R) -> R {
    match cell.get() {
        Some(n) => f(&n.lock()),
        None => or,
    }
}

fn kind_code(k: Kind) -> u8 {
    use raw::ParameterType as T;
    match k {
        Kind::Bool => T::BOOL,
        Kind::Int => T::INTEGER,
        Kind::Double => T::DOUBLE,
        Kind::String => T::STRING,
        Kind::StringArray => T::STRING_ARRAY,
        Kind::DoubleArray => T::DOUBLE_ARRAY,
    }
}

/// The descriptor of `name` as rcl_interfaces has it.
pub fn descriptor(name: &str) -> raw::ParameterDescriptor {
    let d = doc(name);
    raw::ParameterDescriptor {
        name: name.to_string(),
        r#type: d.map_or(raw::ParameterType::NOT_SET, |d| kind_code(d.kind)),
        description: d.map_or_else(String::new, |d| d.doc.to_string()),
        additional_constraints: d.map_or_else(String::new, |d| {
            format!("{}; default {}", d.range, d.default)
        }),
        read_only: d.is_some_and(|d| !d.dynamic),
        dynamic_typing: false,
        floating_point_range: vec![],
        integer_range: vec![],
    }
}

/// Serves get / get_types / set / set_atomically / list / describe under `node_fqn` in the
/// Cyclone layout; `cell` gets the node once it is built.
pub fn serve(node: &mut Node, node_fqn: &str, cell: &NodeCell) -> anyhow::Result<()> {
    let m = [ServiceMapping::Cyclone];
    let name = |s: &str| format!("{node_fqn}/{s}");
    let ty = |t: &'static str| ("rcl_interfaces", t);
    let c = cell.clone();
    super::node::serve::<GetParametersRequest, GetParametersResponse, _>(
        node,
        &name("get_parameters"),
        ty("GetParameters"),
        &m,
        move |r| GetParametersResponse {
            values: r
                .names
                .iter()
                .map(|n| {
                    let v = with_node(&c, |node| node.get_parameter(n), None);
                    v.unwrap_or(ParameterValue::NotSet).into()
                })
                .collect(),
        },
    )?;
    let c = cell.clone();
    super::node::serve::<GetParameterTypesRequest, GetParameterTypesResponse, _>(
        node,
        &name("get_parameter_types"),
        ty("GetParameterTypes"),
        &m,
        move |r| GetParameterTypesResponse {
            values: r
                .names
                .iter()
                .map(|n| {
                    let v = with_node(&c, |node| node.get_parameter(n), None);
                    ParameterValue::to_parameter_type_raw(&v.unwrap_or(ParameterValue::NotSet))
                })
                .collect(),
        },
    )?;
    let c = cell.clone();
    super::node::serve::<SetParametersRequest, SetParametersResponse, _>(
        node,
        &name("set_parameters"),
        ty("SetParameters"),
        &m,
        move |r| SetParametersResponse {
            results: r
                .parameter
                .into_iter()
                .map(|p| {
                    let res = with_node(
                        &c,
                        |node| node.set_parameter(&p.name, p.value.into()),
                        Err("the node is starting".into()),
                    );
                    raw::SetParametersResult {
                        successful: res.is_ok(),
                        reason: res.err().unwrap_or_default(),
                    }
                })
                .collect(),
        },
    )?;
    let c = cell.clone();
    super::node::serve::<SetParametersRequest, SetParametersAtomicallyResponse, _>(
        node,
        &name("set_parameters_atomically"),
        ty("SetParametersAtomically"),
        &m,
        move |r| {
            // all or nothing: every value checked (applied to a copy in order) before any is set
            let params: Vec<(String, ParameterValue)> = r
                .parameter
                .into_iter()
                .map(|p| (p.name, p.value.into()))
                .collect();
            let res = with_node(
                &c,
                |node| {
                    let before: Vec<Option<ParameterValue>> =
                        params.iter().map(|(n, _)| node.get_parameter(n)).collect();
                    for (i, (n, v)) in params.iter().enumerate() {
                        if let Err(e) = node.set_parameter(n, v.clone()) {
                            // undo the ones already set
                            for ((n, _), old) in params.iter().zip(&before).take(i) {
                                if let Some(old) = old {
                                    let _ = node.set_parameter(n, old.clone());
                                }
                            }
                            return Err(format!("`{n}`: {e}"));
                        }
                    }
                    Ok(())
                },
                Err("the node is starting".into()),
            );
            SetParametersAtomicallyResponse {
                result: raw::SetParametersResult {
                    successful: res.is_ok(),
                    reason: res.err().unwrap_or_default(),
                },
            }
        },
    )?;
    let c = cell.clone();
    super::node::serve::<ListParametersRequest, ListParametersResponse, _>(
        node,
        &name("list_parameters"),
        ty("ListParameters"),
        &m,
        move |r| {
            let names = with_node(&c, |node| node.list_parameters(), vec![]);
            let names = names
                .into_iter()
                .filter(|n| {
                    r.prefixes.is_empty()
                        || r.prefixes
                            .iter()
                            .any(|p| n == p || n.starts_with(&format!("{p}.")))
                })
                .collect();
            ListParametersResponse {
                result: ListParametersResult {
                    names,
                    prefixes: vec![],
                },
            }
        },
    )?;
    super::node::serve::<DescribeParametersRequest, DescribeParametersResponse, _>(
        node,
        &name("describe_parameters"),
        ty("DescribeParameters"),
        &m,
        |r| DescribeParametersResponse {
            values: r.names.iter().map(|n| descriptor(n)).collect(),
        },
    )?;
    Ok(())
}
