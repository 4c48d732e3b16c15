//! The policy as an ONNX model (`D/model.onnx`, `D/best.onnx`, `orchestrator export`): what a
//! robot's computer runs with onnxruntime, with the observation normalization inside the graph.
//!
//! The contract (docs/USAGE.md, "Deploying a policy"):
//! - input `obs`: float32 `[batch, obs_dim]`, raw observations as the task emits them;
//! - output `action`: float32 `[batch, act_dim]`, the action mean (clip it to the task's action
//!   bounds before stepping, as `orchestrator eval` does);
//! - with the stochastic head, output `log_std`: float32 `[act_dim]`, the state-independent log
//!   standard deviation;
//! - nodes, opset [`OPSET`]: `Sub`, `Mul`, `Clip` (the normalization, when the model normalizes:
//!   `clip((obs − mean) · inv_std, −10, 10)` with the very f32 statistics the actors apply), then
//!   per layer `Gemm` (transB, weights `[out, in]` as in model.safetensors) and `Tanh` | `Relu`
//!   on hidden layers;
//! - metadata_props ([`METADATA_KEYS`]): format, task, task_hash (when known), obs_dim, act_dim,
//!   activation, policy_hidden, normalize_obs, policy_version, global_step, stochastic_head; and
//!   a scored policy's (best.onnx) eval_return_mean, eval_return_std, eval_length_mean,
//!   eval_episodes.
//!
//! Written with prost: the message types below are the subset of onnx.proto (ONNX 1.x, field
//! numbers as published) that such a graph needs.

use std::path::Path;

use prost::Message;

use crate::export::{ModelError, ModelInfo, described, torch_layers, write_atomic};
use crate::mlp::Activation;
use crate::normalizer::OBS_CLIP;
use crate::snapshot::PolicySnapshot;

/// The operator set the graph is written against (every op in it is unchanged since opset 13).
pub const OPSET: i64 = 17;
/// ONNX IR version 8 (ONNX 1.10–1.12), the one that goes with opset 17.
pub const IR_VERSION: i64 = 8;
/// `format` in the metadata.
pub const FORMAT: &str = "ppo-iox-onnx/1";
pub const INPUT: &str = "obs";
pub const ACTION: &str = "action";
pub const LOG_STD: &str = "log_std";
/// The metadata keys every exported file has (`task_hash` only when the model records it).
pub const METADATA_KEYS: [&str; 11] = [
    "format",
    "task",
    "task_hash",
    "obs_dim",
    "act_dim",
    "activation",
    "policy_hidden",
    "normalize_obs",
    "policy_version",
    "global_step",
    "stochastic_head",
];

/// onnx.proto's messages, as far as this graph uses them.
pub mod proto {
    #[derive(Clone, PartialEq, prost::Message)]
    pub struct ModelProto {
        #[prost(int64, tag = "1")]
        pub ir_version: i64,
        #[prost(message, repeated, tag = "8")]
        pub opset_import: Vec<OperatorSetIdProto>,
        #[prost(string, tag = "2")]
        pub producer_name: String,
        #[prost(string, tag = "3")]
        pub producer_version: String,
        #[prost(string, tag = "6")]
        pub doc_string: String,
        #[prost(message, optional, tag = "7")]
        pub graph: Option<GraphProto>,
        #[prost(message, repeated, tag = "14")]
        pub metadata_props: Vec<StringStringEntryProto>,
    }

    #[derive(Clone, PartialEq, prost::Message)]
    pub struct OperatorSetIdProto {
        #[prost(string, tag = "1")]
        pub domain: String,
        #[prost(int64, tag = "2")]
        pub version: i64,
    }

    #[derive(Clone, PartialEq, prost::Message)]
    pub struct StringStringEntryProto {
        #[prost(string, tag = "1")]
        pub key: String,
        #[prost(string, tag = "2")]
        pub value: String,
    }

    #[derive(Clone, PartialEq, prost::Message)]
    pub struct GraphProto {
        #[prost(message, repeated, tag = "1")]
        pub node: Vec<NodeProto>,
        #[prost(string, tag = "2")]
        pub name: String,
        #[prost(message, repeated, tag = "5")]
        pub initializer: Vec<TensorProto>,
        #[prost(message, repeated, tag = "11")]
        pub input: Vec<ValueInfoProto>,
        #[prost(message, repeated, tag = "12")]
        pub output: Vec<ValueInfoProto>,
    }

    #[derive(Clone, PartialEq, prost::Message)]
    pub struct NodeProto {
        #[prost(string, repeated, tag = "1")]
        pub input: Vec<String>,
        #[prost(string, repeated, tag = "2")]
        pub output: Vec<String>,
        #[prost(string, tag = "3")]
        pub name: String,
        #[prost(string, tag = "4")]
        pub op_type: String,
        #[prost(message, repeated, tag = "5")]
        pub attribute: Vec<AttributeProto>,
    }

    /// AttributeProto.AttributeType INT.
    pub const ATTRIBUTE_INT: i32 = 2;

    #[derive(Clone, PartialEq, prost::Message)]
    pub struct AttributeProto {
        #[prost(string, tag = "1")]
        pub name: String,
        #[prost(int32, tag = "20")]
        pub r#type: i32,
        #[prost(int64, tag = "3")]
        pub i: i64,
    }

    /// TensorProto.DataType FLOAT.
    pub const FLOAT: i32 = 1;

    #[derive(Clone, PartialEq, prost::Message)]
    pub struct TensorProto {
        #[prost(int64, repeated, tag = "1")]
        pub dims: Vec<i64>,
        #[prost(int32, tag = "2")]
        pub data_type: i32,
        #[prost(string, tag = "8")]
        pub name: String,
        /// Little-endian f32s.
        #[prost(bytes = "vec", tag = "9")]
        pub raw_data: Vec<u8>,
    }

    #[derive(Clone, PartialEq, prost::Message)]
    pub struct ValueInfoProto {
        #[prost(string, tag = "1")]
        pub name: String,
        #[prost(message, optional, tag = "2")]
        pub r#type: Option<TypeProto>,
    }

    #[derive(Clone, PartialEq, prost::Message)]
    pub struct TypeProto {
        /// The `tensor_type` member of TypeProto's `value` oneof.
        #[prost(message, optional, tag = "1")]
        pub tensor_type: Option<TensorTypeProto>,
    }

    /// TypeProto.Tensor.
    #[derive(Clone, PartialEq, prost::Message)]
    pub struct TensorTypeProto {
        #[prost(int32, tag = "1")]
        pub elem_type: i32,
        #[prost(message, optional, tag = "2")]
        pub shape: Option<TensorShapeProto>,
    }

    #[derive(Clone, PartialEq, prost::Message)]
    pub struct TensorShapeProto {
        #[prost(message, repeated, tag = "1")]
        pub dim: Vec<Dimension>,
    }

    /// TensorShapeProto.Dimension: a size (`dim_value`) or a name (`dim_param`).
    #[derive(Clone, PartialEq, prost::Message)]
    pub struct Dimension {
        #[prost(oneof = "DimensionValue", tags = "1, 2")]
        pub value: Option<DimensionValue>,
    }

    #[derive(Clone, PartialEq, prost::Oneof)]
    pub enum DimensionValue {
        #[prost(int64, tag = "1")]
        DimValue(i64),
        #[prost(string, tag = "2")]
        DimParam(String),
    }
}

use proto::*;

fn tensor(name: &str, dims: &[usize], values: &[f32]) -> TensorProto {
    TensorProto {
        dims: dims.iter().map(|&d| d as i64).collect(),
        data_type: FLOAT,
        name: name.to_string(),
        raw_data: values.iter().flat_map(|v| v.to_le_bytes()).collect(),
    }
}

fn node(op: &str, name: &str, inputs: &[&str], output: &str) -> NodeProto {
    NodeProto {
        input: inputs.iter().map(|s| s.to_string()).collect(),
        output: vec![output.to_string()],
        name: name.to_string(),
        op_type: op.to_string(),
        attribute: Vec::new(),
    }
}

/// A float32 value of the given dimensions (`None`: the batch, named "batch").
fn value_info(name: &str, dims: &[Option<usize>]) -> ValueInfoProto {
    let dim = dims
        .iter()
        .map(|d| Dimension {
            value: Some(match d {
                Some(n) => DimensionValue::DimValue(*n as i64),
                None => DimensionValue::DimParam("batch".into()),
            }),
        })
        .collect();
    ValueInfoProto {
        name: name.to_string(),
        r#type: Some(TypeProto {
            tensor_type: Some(TensorTypeProto {
                elem_type: FLOAT,
                shape: Some(TensorShapeProto { dim }),
            }),
        }),
    }
}

/// The graph's nodes and initializers: normalization, then the policy MLP.
fn policy_graph(snapshot: &PolicySnapshot, stochastic_head: bool) -> GraphProto {
    let layout = &snapshot.layout;
    let (mut nodes, mut init) = (Vec::new(), Vec::new());
    let mut x = INPUT.to_string();
    if snapshot.obs.enabled {
        let d = [layout.obs_dim];
        init.push(tensor("obs_norm.mean", &d, &snapshot.obs.mean));
        init.push(tensor("obs_norm.inv_std", &d, &snapshot.obs.inv_std));
        init.push(tensor("obs_norm.clip_min", &[], &[-OBS_CLIP]));
        init.push(tensor("obs_norm.clip_max", &[], &[OBS_CLIP]));
        nodes.push(node(
            "Sub",
            "center",
            &[INPUT, "obs_norm.mean"],
            "obs_centered",
        ));
        nodes.push(node(
            "Mul",
            "scale",
            &["obs_centered", "obs_norm.inv_std"],
            "obs_scaled",
        ));
        nodes.push(node(
            "Clip",
            "clip",
            &["obs_scaled", "obs_norm.clip_min", "obs_norm.clip_max"],
            "obs_normalized",
        ));
        x = "obs_normalized".into();
    }
    let layers = torch_layers(
        &layout.policy_shape(),
        &snapshot.params[layout.policy_range()],
    );
    let last = layers.len() - 1;
    for (k, (w, b, out, inp)) in layers.into_iter().enumerate() {
        let (wn, bn) = (
            format!("policy.{}.weight", 2 * k),
            format!("policy.{}.bias", 2 * k),
        );
        init.push(tensor(&wn, &[out, inp], &w));
        init.push(tensor(&bn, &[out], &b));
        let y = if k == last {
            ACTION.to_string()
        } else {
            format!("linear_{k}")
        };
        let mut gemm = node("Gemm", &format!("policy.{}", 2 * k), &[&x, &wn, &bn], &y);
        gemm.attribute.push(AttributeProto {
            name: "transB".into(),
            r#type: ATTRIBUTE_INT,
            i: 1,
        });
        nodes.push(gemm);
        if k < last {
            let (op, a) = match layout.activation {
                Activation::Tanh => ("Tanh", format!("tanh_{k}")),
                Activation::Relu => ("Relu", format!("relu_{k}")),
            };
            nodes.push(node(op, &format!("policy.{}", 2 * k + 1), &[&y], &a));
            x = a;
        }
    }
    let mut output = vec![value_info(ACTION, &[None, Some(layout.act_dim)])];
    if stochastic_head {
        init.push(tensor(
            "log_std.value",
            &[layout.act_dim],
            snapshot.log_std(),
        ));
        nodes.push(node("Identity", "log_std", &["log_std.value"], LOG_STD));
        output.push(value_info(LOG_STD, &[Some(layout.act_dim)]));
    }
    GraphProto {
        node: nodes,
        name: "policy".into(),
        initializer: init,
        input: vec![value_info(INPUT, &[None, Some(layout.obs_dim)])],
        output,
    }
}

/// The ONNX model of `snapshot`'s policy, as bytes.
pub fn to_onnx(snapshot: &PolicySnapshot, info: &ModelInfo, stochastic_head: bool) -> Vec<u8> {
    let layout = &snapshot.layout;
    let metadata = [
        ("format", FORMAT.to_string()),
        ("stochastic_head", stochastic_head.to_string()),
    ]
    .into_iter()
    .chain(described(snapshot, info))
    .map(|(k, v)| StringStringEntryProto {
        key: k.to_string(),
        value: v,
    })
    .collect();
    ModelProto {
        ir_version: IR_VERSION,
        opset_import: vec![OperatorSetIdProto {
            domain: String::new(),
            version: OPSET,
        }],
        producer_name: "ppo-iox".into(),
        producer_version: env!("CARGO_PKG_VERSION").into(),
        doc_string: format!(
            "PPO policy for {}: obs [batch, {}] (raw) -> action [batch, {}] (mean)",
            info.task, layout.obs_dim, layout.act_dim
        ),
        graph: Some(policy_graph(snapshot, stochastic_head)),
        metadata_props: metadata,
    }
    .encode_to_vec()
}

/// Writes the ONNX model of `snapshot` to `path`, atomically (a temporary file renamed).
pub fn save_onnx(
    path: &Path,
    snapshot: &PolicySnapshot,
    info: &ModelInfo,
    stochastic_head: bool,
) -> Result<(), ModelError> {
    write_atomic(path, &to_onnx(snapshot, info, stochastic_head))
}

/// Reads an exported file back (its messages, for checks and `export`'s summary line).
pub fn read_onnx(path: &Path) -> Result<ModelProto, ModelError> {
    let p = path.display().to_string();
    let bytes = std::fs::read(path).map_err(|source| ModelError::Read {
        path: p.clone(),
        source,
    })?;
    ModelProto::decode(bytes.as_slice()).map_err(|e| ModelError::Invalid {
        path: p,
        why: format!("not an ONNX model: {e}"),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::layout::{PolicyLayout, Widths};
    use crate::normalizer::RunningMeanStd;
    use rand::SeedableRng;

    fn snapshot(normalize: bool, hidden: &[usize]) -> PolicySnapshot {
        let mut layout = PolicyLayout::new(5, 2, Activation::Relu);
        layout.policy_hidden = Widths::new(hidden).unwrap();
        let mut rng = rand_pcg::Pcg64::seed_from_u64(3);
        PolicySnapshot {
            version: 7,
            params: layout.init(0.5, &mut rng),
            obs: RunningMeanStd::new(5).obs_stats(normalize),
            layout,
        }
    }

    fn info() -> ModelInfo {
        ModelInfo {
            task: "Hopper".into(),
            policy_version: 7,
            global_step: 14336,
            config_hash: 1,
            task_hash: Some("ab12".into()),
            evaluation: None,
        }
    }

    #[test]
    fn the_graph_has_the_documented_names_shapes_and_metadata() {
        let bytes = to_onnx(&snapshot(true, &[8, 16, 4]), &info(), true);
        let m = ModelProto::decode(bytes.as_slice()).unwrap();
        assert_eq!(
            (m.ir_version, m.opset_import[0].version),
            (IR_VERSION, OPSET)
        );
        let g = m.graph.unwrap();
        let ops: Vec<&str> = g.node.iter().map(|n| n.op_type.as_str()).collect();
        assert_eq!(
            ops,
            [
                "Sub", "Mul", "Clip", "Gemm", "Relu", "Gemm", "Relu", "Gemm", "Relu", "Gemm",
                "Identity"
            ]
        );
        assert_eq!(g.input[0].name, INPUT);
        let names: Vec<&str> = g.output.iter().map(|o| o.name.as_str()).collect();
        assert_eq!(names, [ACTION, LOG_STD]);
        let keys: Vec<&str> = m.metadata_props.iter().map(|e| e.key.as_str()).collect();
        for k in METADATA_KEYS {
            assert!(keys.contains(&k), "metadata {k} missing from {keys:?}");
        }
        let w = g
            .initializer
            .iter()
            .find(|t| t.name == "policy.2.weight")
            .unwrap();
        assert_eq!(w.dims, [16, 8]);
        assert_eq!(w.raw_data.len(), 16 * 8 * 4);
    }

    #[test]
    fn without_normalization_the_input_feeds_the_first_layer() {
        let bytes = to_onnx(&snapshot(false, &[4]), &info(), false);
        let g = ModelProto::decode(bytes.as_slice()).unwrap().graph.unwrap();
        assert_eq!(g.node[0].op_type, "Gemm");
        assert_eq!(g.node[0].input[0], INPUT);
        assert_eq!(g.output.len(), 1);
    }
}
