//! The plant a job's controller is made for: what a deployment name is bound
//! to, so that a controller made for one system is not served under a name
//! that drives another.
//!
//! A job that declares `system` names its plant itself; otherwise the plant
//! is the fingerprint of what the certificate is about on the plant's side —
//! the target section (dynamics, input set, declared constants) and the state
//! set `X` — so two jobs with the same target and `X` share a plant, and a
//! change to either makes another one.

use std::fmt;

use serde::Serialize;
use sha2::{Digest, Sha256};

use crate::engine::model::spec::{BoxSpec, JobSpec, TargetSpec};

/// The longest `system` name a job may declare.
pub const MAX_SYSTEM_CHARS: usize = 100;

#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Plant {
    /// `system:<name>` for a declared system, `sha256:<64 hex>` for a
    /// fingerprint: what two plants are compared by.
    pub id: String,
    /// For people: the declared name, or the name of the job whose target
    /// the fingerprint is of.
    pub label: String,
}

/// The sections a fingerprint covers, in a fixed order.
#[derive(Serialize)]
struct Fingerprinted<'a> {
    state_set: &'a BoxSpec,
    target: &'a TargetSpec,
}

impl Plant {
    pub fn of(spec: &JobSpec) -> Plant {
        if let Some(system) = &spec.system {
            return Plant {
                id: format!("system:{system}"),
                label: system.clone(),
            };
        }
        // The serde types fix the order of every field and `params` is a
        // sorted map, so equal sections give equal bytes.
        let sections = Fingerprinted {
            state_set: &spec.state_set,
            target: &spec.target,
        };
        let canonical = serde_json::to_vec(&sections).expect("the spec serialises");
        Plant {
            id: format!("sha256:{}", hex::encode(Sha256::digest(&canonical))),
            label: spec.name.clone(),
        }
    }

    /// The plant of a stored, normalised job document.
    pub fn of_document(text: &str) -> Result<Plant, serde_json::Error> {
        serde_json::from_str::<JobSpec>(text).map(|spec| Plant::of(&spec))
    }
}

impl fmt::Display for Plant {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self.id.strip_prefix("sha256:") {
            Some(hash) => write!(
                f,
                "the target of job \"{}\" (sha256:{}…)",
                self.label,
                &hash[..hash.len().min(12)]
            ),
            None => write!(f, "system \"{}\"", self.label),
        }
    }
}

/// Why a declared `system` name is refused, if it is.
pub fn system_problem(name: &str) -> Option<String> {
    let allowed = |c: char| c.is_ascii_alphanumeric() || "._:/-".contains(c);
    if name.is_empty() || name.chars().count() > MAX_SYSTEM_CHARS {
        return Some(format!("must be 1 to {MAX_SYSTEM_CHARS} characters"));
    }
    if !name.starts_with(|c: char| c.is_ascii_alphanumeric()) {
        return Some("must start with a letter or a digit".into());
    }
    name.chars()
        .find(|c| !allowed(*c))
        .map(|bad| format!("may hold only letters, digits and . _ : / -, not {bad:?}"))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn motor() -> JobSpec {
        let path = concat!(env!("CARGO_MANIFEST_DIR"), "/examples/dc-motor.json");
        let text = std::fs::read_to_string(path).expect("the example is readable");
        serde_json::from_str(&text).expect("the example parses")
    }

    #[test]
    fn the_fingerprint_covers_the_target_and_the_state_set_only() {
        let spec = motor();
        let plant = Plant::of(&spec);
        assert!(plant.id.starts_with("sha256:") && plant.id.len() == 7 + 64);
        assert_eq!(plant.label, spec.name);

        let mut renamed = spec.clone();
        renamed.name = "another name".into();
        renamed.eps *= 2.0;
        renamed.training.seed += 1;
        assert_eq!(Plant::of(&renamed).id, plant.id, "not the plant's side");

        let mut wider = spec.clone();
        wider.state_set.upper[0] *= 1.5;
        assert_ne!(Plant::of(&wider).id, plant.id, "X is");
        let mut stronger = spec.clone();
        stronger.target.input_set.upper[0] *= 2.0;
        assert_ne!(Plant::of(&stronger).id, plant.id, "Û is");
    }

    #[test]
    fn a_declared_system_is_the_plant_and_a_stored_document_gives_the_same() {
        let mut spec = motor();
        let text = serde_json::to_string(&spec).unwrap();
        assert_eq!(Plant::of_document(&text).unwrap(), Plant::of(&spec));
        spec.system = Some("lab/motor-7".into());
        let plant = Plant::of(&spec);
        assert_eq!(plant.id, "system:lab/motor-7");
        assert_eq!(plant.to_string(), "system \"lab/motor-7\"");
        spec.target.input_set.upper[0] *= 2.0;
        assert_eq!(Plant::of(&spec), plant);
    }

    #[test]
    fn system_names_are_checked() {
        assert_eq!(system_problem("dc-motor.v2:lab/1"), None);
        for bad in ["", "-motor", "motor 1", "motor\n", &"m".repeat(101)] {
            assert!(system_problem(bad).is_some(), "{bad:?}");
        }
    }
}
