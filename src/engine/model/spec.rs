//! The job document of docs/design.md §2 as serde types: exactly what a user writes.
//!
//! These types only describe shape; [`crate::engine::model::job::Job::from_json`]
//! turns a document into a validated [`crate::engine::model::job::Job`], reporting
//! every problem with its JSON path.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use crate::engine::nn::mlp::MlpWeights;
pub use crate::engine::num::sets::BoxSpec;

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct BoxUnionSpec {
    pub boxes: Vec<BoxSpec>,
}

/// `{boxes: [...]}` or `{outside: box}` (the state set minus the box's interior).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct UnsafeSpec {
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub boxes: Option<Vec<BoxSpec>>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub outside: Option<BoxSpec>,
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct LinearDynamicsSpec {
    #[serde(rename = "A")]
    pub a: Vec<Vec<ParamValue>>,
    #[serde(rename = "B")]
    pub b: Vec<Vec<ParamValue>>,
}

/// A parameter or a linear entry: a number, or (in the target only) an
/// interval written `[lower, upper]`, which makes the target a family of
/// plants (docs/design.md §9). A number serialises as it always did, so a
/// job without intervals keeps its hash.
#[derive(Debug, Clone, PartialEq)]
pub enum ParamValue {
    Point(f64),
    /// As written; validation requires two finite numbers, lower ≤ upper.
    Interval(Vec<f64>),
}

impl ParamValue {
    /// The number, when it is one.
    pub fn point(&self) -> Option<f64> {
        match self {
            ParamValue::Point(v) => Some(*v),
            ParamValue::Interval(_) => None,
        }
    }
}

impl From<f64> for ParamValue {
    fn from(v: f64) -> Self {
        ParamValue::Point(v)
    }
}

impl Serialize for ParamValue {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        match self {
            ParamValue::Point(v) => s.serialize_f64(*v),
            ParamValue::Interval(v) => v.serialize(s),
        }
    }
}

impl<'de> Deserialize<'de> for ParamValue {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        struct Visit;
        impl<'de> serde::de::Visitor<'de> for Visit {
            type Value = ParamValue;
            fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
                f.write_str("a number or an interval [lower, upper]")
            }
            fn visit_f64<E>(self, v: f64) -> Result<ParamValue, E> {
                Ok(ParamValue::Point(v))
            }
            fn visit_i64<E>(self, v: i64) -> Result<ParamValue, E> {
                Ok(ParamValue::Point(v as f64))
            }
            fn visit_u64<E>(self, v: u64) -> Result<ParamValue, E> {
                Ok(ParamValue::Point(v as f64))
            }
            fn visit_seq<A: serde::de::SeqAccess<'de>>(
                self,
                mut seq: A,
            ) -> Result<ParamValue, A::Error> {
                let mut v = Vec::new();
                while let Some(x) = seq.next_element::<f64>()? {
                    v.push(x);
                }
                Ok(ParamValue::Interval(v))
            }
        }
        d.deserialize_any(Visit)
    }
}

/// Exactly one of `expressions` (with `params`), `linear`, or `simulator`.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct DynamicsSpec {
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub expressions: Option<Vec<String>>,
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub params: BTreeMap<String, ParamValue>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub linear: Option<LinearDynamicsSpec>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub simulator: Option<SimulatorSpec>,
}

/// A system known only through a simulator (docs/design.md §6): `POST url`
/// with `{"x": [[…]], "u": [[…]]}`, at most `max_batch` rows a call, at most
/// `concurrency` calls at a time, each given `timeout_s`.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct SimulatorSpec {
    pub url: String,
    #[serde(default = "SimulatorSpec::default_max_batch")]
    pub max_batch: usize,
    #[serde(default = "SimulatorSpec::default_timeout_s")]
    pub timeout_s: f64,
    #[serde(default = "SimulatorSpec::default_concurrency")]
    pub concurrency: usize,
}

impl SimulatorSpec {
    fn default_max_batch() -> usize {
        4096
    }
    fn default_timeout_s() -> f64 {
        30.0
    }
    fn default_concurrency() -> usize {
        4
    }

    /// `scheme://host:port` of the url (the port explicit, 80 or 443 by
    /// default), or `None` when the url is not an absolute http(s) url.
    pub fn origin(&self) -> Option<String> {
        origin_of(&self.url)
    }
}

/// `scheme://host:port` of an absolute http or https url.
pub fn origin_of(url: &str) -> Option<String> {
    let (scheme, rest) = url.split_once("://")?;
    let default_port = match scheme.to_ascii_lowercase().as_str() {
        "http" => 80,
        "https" => 443,
        _ => return None,
    };
    let authority = rest.split(['/', '?', '#']).next()?;
    if authority.is_empty() || authority.contains('@') {
        return None;
    }
    let (host, port) = if let Some(v6) = authority.strip_prefix('[') {
        let (h, after) = v6.split_once(']')?;
        let port = match after.strip_prefix(':') {
            Some(p) => p.parse::<u16>().ok()?,
            None if after.is_empty() => default_port,
            None => return None,
        };
        (format!("[{h}]"), port)
    } else {
        match authority.split_once(':') {
            Some((h, p)) => (h.to_string(), p.parse::<u16>().ok()?),
            None => (authority.to_string(), default_port),
        }
    };
    if host.is_empty() {
        return None;
    }
    Some(format!(
        "{}://{}:{port}",
        scheme.to_ascii_lowercase(),
        host.to_ascii_lowercase()
    ))
}

/// Declared Lipschitz constants of a system (inf-norm), checked by sampling.
#[derive(Debug, Clone, Default, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct SystemLipschitzSpec {
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub x: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub u: Option<f64>,
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct LinearControllerSpec {
    pub gain: Vec<Vec<f64>>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub offset: Option<Vec<f64>>,
}

/// Exactly one of `linear`, `expression` (one expression per input, in
/// `x1..xn` and `params`), `mlp`. Outputs are saturated to the input set.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct ControllerSpec {
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub linear: Option<LinearControllerSpec>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub expression: Option<Vec<String>>,
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub params: BTreeMap<String, f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub mlp: Option<MlpWeights>,
    /// Declared Lipschitz constant of the controller.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub lipschitz: Option<f64>,
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct SourceSpec {
    pub dynamics: DynamicsSpec,
    pub input_set: BoxSpec,
    pub controller: ControllerSpec,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub lipschitz: Option<SystemLipschitzSpec>,
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct TargetSpec {
    pub dynamics: DynamicsSpec,
    pub input_set: BoxSpec,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub lipschitz: Option<SystemLipschitzSpec>,
    /// A box `W` added to every next state (docs/design.md §9).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub disturbance: Option<BoxSpec>,
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct QuadraticSpec {
    #[serde(rename = "P")]
    pub p: Vec<Vec<f64>>,
    pub r: f64,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub center: Option<Vec<f64>>,
}

#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum RegionSpec {
    Sublevel,
    StateSet,
}

#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct ContractionSpec {
    pub gamma: f64,
    pub region: RegionSpec,
}

/// `"decrease"`, `"invariance"` or `{"contraction": {gamma, region}}` (docs/design.md §1.1).
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq)]
#[serde(rename_all = "snake_case")]
#[derive(Default)]
pub enum ConditionSpec {
    Decrease,
    #[default]
    Invariance,
    Contraction(ContractionSpec),
}

/// Exactly one of `quadratic`, `expression` (in `x1..xn` and `params`), `mlp`.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct BarrierSpec {
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub quadratic: Option<QuadraticSpec>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub expression: Option<String>,
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub params: BTreeMap<String, f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub mlp: Option<MlpWeights>,
    pub eta: f64,
    #[serde(default)]
    pub condition: ConditionSpec,
    /// Declared Lipschitz constant of the barrier.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub lipschitz: Option<f64>,
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct SourceCheckSpec {
    pub eps: f64,
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct NetworkSpec {
    #[serde(default = "NetworkSpec::default_hidden")]
    pub hidden: Vec<usize>,
}

impl NetworkSpec {
    fn default_hidden() -> Vec<usize> {
        vec![64, 64]
    }
}

impl Default for NetworkSpec {
    fn default() -> Self {
        NetworkSpec {
            hidden: Self::default_hidden(),
        }
    }
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct TrainingSpec {
    pub max_iterations: u64,
    pub learning_rate: f64,
    pub batch_size: usize,
    pub seed: u64,
    pub check_every: u64,
    pub time_limit_s: f64,
    /// Left out of the normalised document at its default, so jobs written
    /// before it existed keep their hash.
    #[serde(skip_serializing_if = "WarmStart::is_default")]
    pub warm_start: WarmStart,
    /// How a family's members enter the loss (docs/design.md §9.2); left
    /// out at its default like `warm_start`.
    #[serde(skip_serializing_if = "FamilyLoss::is_default")]
    pub family_loss: FamilyLoss,
}

/// The loss over a family's members: the mean over draws, or each state's worst member.
#[derive(Debug, Clone, Copy, Default, Serialize, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum FamilyLoss {
    #[default]
    Mean,
    Worst,
}

impl FamilyLoss {
    fn is_default(&self) -> bool {
        *self == FamilyLoss::default()
    }
}

/// What the network starts from (docs/design.md §1.7).
#[derive(Debug, Clone, Copy, Default, Serialize, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum WarmStart {
    /// The least-squares affine controller, carried by always-active units.
    #[default]
    Affine,
    /// The seeded random initialisation alone.
    None,
}

impl WarmStart {
    fn is_default(&self) -> bool {
        *self == WarmStart::default()
    }
}

impl Default for TrainingSpec {
    fn default() -> Self {
        TrainingSpec {
            max_iterations: 20_000,
            learning_rate: 1e-3,
            batch_size: 1024,
            seed: 0,
            check_every: 500,
            time_limit_s: 600.0,
            warm_start: WarmStart::default(),
            family_loss: FamilyLoss::default(),
        }
    }
}

#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum MethodSpec {
    Paper,
    Mismatch,
    Local,
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct CertificationSpec {
    pub method: MethodSpec,
    pub max_depth: u32,
    /// Search the largest scale of the family's tolerances that still
    /// certifies (docs/design.md §9.4); left out when false.
    #[serde(skip_serializing_if = "std::ops::Not::not")]
    pub robustness: bool,
}

impl Default for CertificationSpec {
    fn default() -> Self {
        CertificationSpec {
            method: MethodSpec::Local,
            max_depth: 4,
            robustness: false,
        }
    }
}

/// How the pictures show the state: which two coordinates the certification
/// map and the figures are drawn over, and what the coordinates are called.
#[derive(Debug, Clone, Default, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct FiguresSpec {
    /// Two distinct state variables by name (`x1` … `xn`); `x1, x2` when absent.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub axes: Option<Vec<String>>,
    /// One name per state coordinate for axis labels; `x1` … `xn` when absent.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub labels: Option<Vec<String>>,
}

impl FiguresSpec {
    /// Absent from the normalised document when nothing is chosen, so the
    /// jobs written before the section existed keep their hash.
    pub fn is_default(&self) -> bool {
        *self == FiguresSpec::default()
    }
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct JobSpec {
    pub name: String,
    /// The name of the target system (the plant) the controller is made
    /// for; a deployment name is bound to it (`model::plant`). Absent from
    /// the normalised document when not declared, so older jobs keep their hash.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub system: Option<String>,
    pub state_set: BoxSpec,
    pub initial_set: BoxUnionSpec,
    pub unsafe_set: UnsafeSpec,
    pub source: SourceSpec,
    pub target: TargetSpec,
    pub barrier: BarrierSpec,
    pub eps: f64,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub source_check: Option<SourceCheckSpec>,
    #[serde(default)]
    pub network: NetworkSpec,
    #[serde(default)]
    pub training: TrainingSpec,
    #[serde(default)]
    pub certification: CertificationSpec,
    #[serde(default, skip_serializing_if = "FiguresSpec::is_default")]
    pub figures: FiguresSpec,
}
