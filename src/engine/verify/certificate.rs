//! The certificate document (docs/design.md §2): what was proven, how, and with which
//! constants. It pins the job and the controller by SHA-256 so that
//! `cbc-transfer verify` can recompute it from scratch.

use serde::{Deserialize, Serialize};

use crate::engine::num::bound::Bound;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Verdict {
    Certified,
    /// Certified only if every listed assumption (a declared constant used
    /// where nothing could be derived) holds: never to be read as `certified`.
    CertifiedUnderAssumptions,
    NotCertified,
}

impl Verdict {
    pub const ALL: [Verdict; 3] = [
        Verdict::Certified,
        Verdict::CertifiedUnderAssumptions,
        Verdict::NotCertified,
    ];

    /// The serialised name (what the certificate says, and what the service
    /// stores and answers).
    pub fn as_str(self) -> &'static str {
        match self {
            Verdict::Certified => "certified",
            Verdict::CertifiedUnderAssumptions => "certified_under_assumptions",
            Verdict::NotCertified => "not_certified",
        }
    }

    pub fn parse(text: &str) -> Option<Verdict> {
        Verdict::ALL.into_iter().find(|v| v.as_str() == text)
    }
}

/// A declared constant the verdict rests on, with what sampling saw of it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Assumption {
    /// Its name in `lipschitz`, e.g. `L_u_hat`.
    pub constant: String,
    /// Where the job declares it.
    pub path: String,
    pub value: f64,
    pub evidence: Evidence,
}

/// Sampled difference quotients of a declared constant. Sampling can refute
/// a constant, never prove it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Evidence {
    pub pairs: u64,
    pub max_quotient: f64,
    /// The pair of points where the largest quotient was seen.
    pub witness: [Vec<f64>; 2],
}

/// How a constant was obtained (docs/design.md §1.5).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Provenance {
    /// Closed form (quadratic barrier, linear map, product of norms).
    Exact,
    /// A sound upper bound by interval arithmetic with subdivision.
    Derived,
    /// Given by the user, not refuted by sampled difference quotients.
    Declared,
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Constant {
    /// A sound upper bound (an undefined one is +∞).
    pub value: Bound,
    pub provenance: Provenance,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Bounds {
    pub paper: f64,
    pub mismatch: f64,
    /// `None` when the local pass was not run (method `paper` or `mismatch`
    /// already certified, or an earlier stage stopped).
    pub local: Option<f64>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Cells {
    /// Cells of the ε grid over the state set.
    pub total: u64,
    /// Cells that may meet the region `R`.
    pub relevant: u64,
    /// Boxes split below cell size by the local pass.
    pub refined: u64,
    /// Boxes the local pass evaluated (blocks, cells and sub-cells).
    pub boxes_evaluated: u64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct WorstCell {
    pub lower: Vec<f64>,
    pub upper: Vec<f64>,
    /// The box's bound on `‖d‖`.
    pub delta: f64,
    /// The box's bound on `B(f̂) − B(f)` (see `Certificate::bound_form`).
    pub bound: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct NextStates {
    pub inside_state_set: bool,
    pub method: String,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Certificate {
    pub verdict: Verdict,
    pub method: String,
    pub condition: serde_json::Value,
    pub eta: f64,
    /// The deciding method's bound on `B(f̂(x,k̂(x))) − B(f(x,k(x)))` over
    /// `R`: `L_B · (…)` for `paper` and `mismatch`, the largest box bound
    /// (`bound_form`) for `local`.
    pub bound: f64,
    /// `η − bound`; certified only if positive.
    pub margin: f64,
    pub bounds: Bounds,
    #[serde(rename = "E")]
    pub e: f64,
    pub eps: f64,
    pub cells: Cells,
    /// How the `local` pass bounds one box (the directional form applies to
    /// `"invariance"` with a quadratic barrier).
    pub bound_form: String,
    pub lipschitz: serde_json::Map<String, serde_json::Value>,
    pub source_check: serde_json::Value,
    pub next_states: NextStates,
    pub worst_cell: Option<WorstCell>,
    /// Relative widening applied to f64 results to cover rounding.
    pub rounding: String,
    pub reason: Option<String>,
    /// Declared constants the verdict rests on (then the verdict is
    /// `certified_under_assumptions`); empty for a plain certificate.
    #[serde(default)]
    pub assumptions: Vec<Assumption>,
    /// Declared constants that were checked but not used, in words.
    #[serde(default)]
    pub warnings: Vec<String>,
    /// The refinement of the worst leaves after the verdict, which brings
    /// the reported bound near what the network does (absent when the local
    /// pass did not certify).
    #[serde(default)]
    pub tightening: Option<Tightening>,
    /// For a simulated target: the calls, states and waiting the whole
    /// transfer asked of the simulator.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub simulator: Option<crate::engine::model::simulator::SimulatorStats>,
    /// For a simulated target: where the simulated states went.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub simulation: Option<SimulationEffort>,
    pub training: serde_json::Value,
    /// Loss, `E` and the bound at each certificate check of training
    /// (empty in certificates of 0.3.0 and for `verify`'s recomputation).
    #[serde(default)]
    pub history: Vec<crate::engine::verify::history::HistoryPoint>,
    /// Where the final local pass accepted and failed, over two
    /// coordinates (absent in certificates of 0.3.0).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub map: Option<crate::engine::verify::map::CertificationMap>,
    pub controller_sha256: String,
    pub job_sha256: String,
    pub version: String,
}

/// What tightening did (`verify::certify::Certifier::tighten`).
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize, serde::Deserialize)]
pub struct Tightening {
    /// The local bound before and after.
    pub before: f64,
    pub after: f64,
    /// Leaves bisected and boxes evaluated.
    pub bisections: u64,
    pub boxes: u64,
    pub seconds: f64,
    /// Why it stopped.
    pub stopped: TighteningStop,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TighteningStop {
    /// Bisecting the worst leaves no longer lowered their bounds.
    #[default]
    StoppedFalling,
    /// The leaves not kept for tightening already reach the maximum.
    UnkeptLeaves,
    Budget,
    Cancelled,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn verdict_names_are_the_serialised_ones() {
        for verdict in Verdict::ALL {
            assert_eq!(
                serde_json::to_value(verdict).unwrap(),
                serde_json::Value::from(verdict.as_str())
            );
            assert_eq!(Verdict::parse(verdict.as_str()), Some(verdict));
        }
        assert_eq!(Verdict::parse("certified_maybe"), None);
    }
}

/// Where a simulated target's states went (docs/design.md §6): how many
/// relevant cells each simulated state decided over the whole transfer, and
/// what refining a cell below cell size cost in the final local pass.
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq)]
pub struct SimulationEffort {
    /// Relevant cells ÷ states simulated (training, checks and the final
    /// certificate together; states answered from earlier ones not counted).
    pub cells_per_state: f64,
    /// Cells of the final local pass bisected below cell size.
    pub cells_refined: u64,
    /// Boxes below cell size ÷ cells refined: the simulated states one
    /// refined cell cost.
    pub states_per_refined_cell: f64,
}
