//! The controller as an ONNX model in double precision: `Gemm` and `Relu`
//! per layer, then the clamp (`Clip` when every output has the same bounds,
//! else `Max` and `Min` against per-output bound vectors). Opset 17. The
//! metadata carries the sha256s, the verdict, its assumptions, the state
//! set `X` and the input set `Û` (as JSON), and a `warning` for a
//! controller that is not `certified`; a graph cannot refuse a state, so
//! the caller checks `X` with those bounds.
//!
//! This approximates the certified function rather than reproducing it: a
//! runtime may sum the products of a `Gemm` in any order and fuse them, so
//! results can differ from `/control` in the last bits (the C export is the
//! bit-exact one). The messages are the subset of `onnx.proto` (proto2) that
//! the model uses, with its field numbers, encoded by prost; a reader meets
//! only fields it knows.

use prost::Message;

use crate::export::Subject;

const IR_VERSION: i64 = 8;
const OPSET: i64 = 17;
/// `TensorProto.DataType.DOUBLE`.
const DOUBLE: i32 = 11;
/// `AttributeProto.AttributeType.INT`.
const ATTRIBUTE_INT: i32 = 2;

#[derive(Clone, PartialEq, Message)]
struct ModelProto {
    #[prost(int64, tag = "1")]
    ir_version: i64,
    #[prost(string, tag = "2")]
    producer_name: String,
    #[prost(string, tag = "3")]
    producer_version: String,
    #[prost(string, tag = "6")]
    doc_string: String,
    #[prost(message, optional, tag = "7")]
    graph: Option<GraphProto>,
    #[prost(message, repeated, tag = "8")]
    opset_import: Vec<OperatorSetIdProto>,
    #[prost(message, repeated, tag = "14")]
    metadata_props: Vec<StringStringEntryProto>,
}

#[derive(Clone, PartialEq, Message)]
struct OperatorSetIdProto {
    #[prost(string, tag = "1")]
    domain: String,
    #[prost(int64, tag = "2")]
    version: i64,
}

#[derive(Clone, PartialEq, Message)]
struct StringStringEntryProto {
    #[prost(string, tag = "1")]
    key: String,
    #[prost(string, tag = "2")]
    value: String,
}

#[derive(Clone, PartialEq, Message)]
struct GraphProto {
    #[prost(message, repeated, tag = "1")]
    node: Vec<NodeProto>,
    #[prost(string, tag = "2")]
    name: String,
    #[prost(message, repeated, tag = "5")]
    initializer: Vec<TensorProto>,
    #[prost(string, tag = "10")]
    doc_string: String,
    #[prost(message, repeated, tag = "11")]
    input: Vec<ValueInfoProto>,
    #[prost(message, repeated, tag = "12")]
    output: Vec<ValueInfoProto>,
}

#[derive(Clone, PartialEq, Message)]
struct NodeProto {
    #[prost(string, repeated, tag = "1")]
    input: Vec<String>,
    #[prost(string, repeated, tag = "2")]
    output: Vec<String>,
    #[prost(string, tag = "3")]
    name: String,
    #[prost(string, tag = "4")]
    op_type: String,
    #[prost(message, repeated, tag = "5")]
    attribute: Vec<AttributeProto>,
}

#[derive(Clone, PartialEq, Message)]
struct AttributeProto {
    #[prost(string, tag = "1")]
    name: String,
    #[prost(int64, tag = "3")]
    i: i64,
    #[prost(int32, tag = "20")]
    r#type: i32,
}

#[derive(Clone, PartialEq, Message)]
struct TensorProto {
    #[prost(int64, repeated, tag = "1")]
    dims: Vec<i64>,
    #[prost(int32, tag = "2")]
    data_type: i32,
    #[prost(string, tag = "8")]
    name: String,
    #[prost(double, repeated, tag = "10")]
    double_data: Vec<f64>,
}

#[derive(Clone, PartialEq, Message)]
struct ValueInfoProto {
    #[prost(string, tag = "1")]
    name: String,
    #[prost(message, optional, tag = "2")]
    r#type: Option<TypeProto>,
}

/// `TypeProto` with its `oneof value` reduced to the tensor case (the same
/// bytes on the wire).
#[derive(Clone, PartialEq, Message)]
struct TypeProto {
    #[prost(message, optional, tag = "1")]
    tensor_type: Option<TensorType>,
}

#[derive(Clone, PartialEq, Message)]
struct TensorType {
    #[prost(int32, tag = "1")]
    elem_type: i32,
    #[prost(message, optional, tag = "2")]
    shape: Option<TensorShapeProto>,
}

#[derive(Clone, PartialEq, Message)]
struct TensorShapeProto {
    #[prost(message, repeated, tag = "1")]
    dim: Vec<Dimension>,
}

/// A dimension is a number or a name (`oneof value`, tags 1 and 2).
#[derive(Clone, PartialEq, Message)]
struct Dimension {
    #[prost(int64, optional, tag = "1")]
    dim_value: Option<i64>,
    #[prost(string, optional, tag = "2")]
    dim_param: Option<String>,
}

fn tensor(name: &str, dims: Vec<usize>, data: Vec<f64>) -> TensorProto {
    TensorProto {
        dims: dims.into_iter().map(|d| d as i64).collect(),
        data_type: DOUBLE,
        name: name.into(),
        double_data: data,
    }
}

fn node(op: &str, inputs: &[&str], output: &str) -> NodeProto {
    NodeProto {
        input: inputs.iter().map(|s| s.to_string()).collect(),
        output: vec![output.into()],
        name: format!("{op}_{output}"),
        op_type: op.into(),
        attribute: Vec::new(),
    }
}

/// A double matrix with a named batch dimension and `width` columns.
fn batch_of(name: &str, width: usize) -> ValueInfoProto {
    ValueInfoProto {
        name: name.into(),
        r#type: Some(TypeProto {
            tensor_type: Some(TensorType {
                elem_type: DOUBLE,
                shape: Some(TensorShapeProto {
                    dim: vec![
                        Dimension {
                            dim_value: None,
                            dim_param: Some("batch".into()),
                        },
                        Dimension {
                            dim_value: Some(width as i64),
                            dim_param: None,
                        },
                    ],
                }),
            }),
        }),
    }
}

/// The serialised model: input `x` (`batch × n`), output `u` (`batch × m`).
pub fn model(subject: &Subject) -> Vec<u8> {
    let (mlp, origin) = (&subject.mlp, &subject.origin);
    let (n, m) = (mlp.input_dim(), mlp.output_dim());
    let layers = mlp.layers().len();
    let mut nodes = Vec::new();
    let mut initializers = Vec::new();
    let mut current = "x".to_string();
    for (l, layer) in mlp.layers().iter().enumerate() {
        let k = l + 1;
        let (w, b) = (format!("W{k}"), format!("b{k}"));
        initializers.push(tensor(&w, vec![layer.rows, layer.cols], layer.w.clone()));
        initializers.push(tensor(&b, vec![layer.rows], layer.b.clone()));
        let z = format!("z{k}");
        let mut gemm = node("Gemm", &[&current, &w, &b], &z);
        gemm.attribute.push(AttributeProto {
            name: "transB".into(),
            i: 1,
            r#type: ATTRIBUTE_INT,
        });
        nodes.push(gemm);
        current = if k < layers {
            let a = format!("a{k}");
            nodes.push(node("Relu", &[&z], &a));
            a
        } else {
            z
        };
    }
    let uniform = |v: &[f64]| v.iter().all(|&b| b == v[0]);
    if uniform(mlp.lower()) && uniform(mlp.upper()) {
        // Scalar bounds; an absent bound is an empty input name.
        let mut inputs = vec![current.clone()];
        for (name, value) in [("lower", mlp.lower()[0]), ("upper", mlp.upper()[0])] {
            if value.is_finite() {
                initializers.push(tensor(name, vec![], vec![value]));
                inputs.push(name.into());
            } else {
                inputs.push(String::new());
            }
        }
        let inputs: Vec<&str> = inputs.iter().map(String::as_str).collect();
        nodes.push(node("Clip", &inputs, "u"));
    } else {
        // The served clamp raises to the lower bound first, then cuts at the upper.
        initializers.push(tensor("lower", vec![m], mlp.lower().to_vec()));
        initializers.push(tensor("upper", vec![m], mlp.upper().to_vec()));
        nodes.push(node("Max", &[&current, "lower"], "raised"));
        nodes.push(node("Min", &["raised", "upper"], "u"));
    }

    let set = |lower: &[f64], upper: &[f64]| {
        // JSON has no infinity: an absent bound is null.
        let side = |v: &[f64]| -> Vec<Option<f64>> {
            v.iter().map(|b| b.is_finite().then_some(*b)).collect()
        };
        serde_json::json!({ "lower": side(lower), "upper": side(upper) }).to_string()
    };
    let state_set = set(&subject.state_set.lower, &subject.state_set.upper);
    let input_set = set(mlp.lower(), mlp.upper());
    let warning = origin.warning();
    let doc = format!(
        "{}u = clamp(network(x), lower, upper) for a batch of states x; controller sha256 {}, \
         job sha256 {}, verdict {}. An approximation of the certified function: a runtime \
         may sum in another order than /control; the C export of the same controller is \
         bit-exact. The certificate holds only for states in the state set X = {state_set} \
         (metadata `state_set`): check each state against it before use.",
        warning
            .as_ref()
            .map(|w| format!("{w}. "))
            .unwrap_or_default(),
        origin.controller_sha256,
        origin.job_sha256,
        origin.verdict
    );
    let entry = |key: &str, value: &str| StringStringEntryProto {
        key: key.into(),
        value: value.into(),
    };
    let mut metadata = vec![
        entry("controller_sha256", &origin.controller_sha256),
        entry("job_sha256", &origin.job_sha256),
        entry("verdict", &origin.verdict),
        entry("assumptions", &origin.assumptions.join(",")),
        entry("state_set", &state_set),
        entry("input_set", &input_set),
        entry("certificate_version", &origin.version),
    ];
    if let Some(warning) = &warning {
        metadata.insert(0, entry("warning", warning));
    }
    ModelProto {
        ir_version: IR_VERSION,
        producer_name: "cbc-transfer".into(),
        producer_version: env!("CARGO_PKG_VERSION").into(),
        doc_string: doc.clone(),
        graph: Some(GraphProto {
            node: nodes,
            name: subject.symbol.clone(),
            initializer: initializers,
            doc_string: doc,
            input: vec![batch_of("x", n)],
            output: vec![batch_of("u", m)],
        }),
        opset_import: vec![OperatorSetIdProto {
            domain: String::new(),
            version: OPSET,
        }],
        metadata_props: metadata,
    }
    .encode_to_vec()
}
