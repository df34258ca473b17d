//! Controllers in formats other than the project's JSON, for firmware and
//! inference runtimes: a C99 source that computes the served function bit
//! for bit behind a header ([`c`]), and an ONNX model in double precision
//! ([`onnx`]). Each carries what the certificate holds on: the state set
//! `X` and the input set `Û` as constants, the sha256s of the job and the
//! weights, the verdict and its assumptions; the C entry point refuses a
//! state outside `X`. Pure: no HTTP, no files; the CLI and the service pass
//! the weights, the certificate and the job's `X` in.

pub mod c;
pub mod onnx;

use serde_json::Value;

use crate::engine::model::spec::BoxSpec;
use crate::engine::{Mlp, MlpWeights};

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Format {
    /// The C99 source (`<symbol>.c`).
    C,
    /// Its header (`<symbol>.h`): the entry point, the dimensions, `X`,
    /// `Û` and the return codes, for the calling code to include.
    Header,
    Onnx,
}

impl Format {
    pub const NAMES: [&'static str; 3] = ["c", "h", "onnx"];

    pub fn parse(name: &str) -> Option<Format> {
        match name {
            "c" => Some(Format::C),
            "h" => Some(Format::Header),
            "onnx" => Some(Format::Onnx),
            _ => None,
        }
    }

    pub fn extension(self) -> &'static str {
        match self {
            Format::C => "c",
            Format::Header => "h",
            Format::Onnx => "onnx",
        }
    }

    pub fn content_type(self) -> &'static str {
        match self {
            Format::C | Format::Header => "text/x-c; charset=utf-8",
            Format::Onnx => "application/octet-stream",
        }
    }
}

/// The entry point's name when none is asked for: the same at every
/// redeploy, so that the calling code never changes.
pub const DEFAULT_SYMBOL: &str = "cbc_control";

/// What the caller may choose.
#[derive(Debug, Clone)]
pub struct Options {
    /// The C function's (and the ONNX graph's) name; it also prefixes the
    /// constants (`<symbol>_x_lower`, `<SYMBOL>_X_DIM`, …).
    pub symbol: String,
    /// Export a controller whose verdict is not `certified` (the file says
    /// so in its first line).
    pub allow_uncertified: bool,
}

impl Default for Options {
    fn default() -> Options {
        Options {
            symbol: DEFAULT_SYMBOL.into(),
            allow_uncertified: false,
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum ExportError {
    #[error("the weights are invalid: {0}")]
    InvalidWeights(String),
    #[error("the certificate has no string field `{0}`")]
    Certificate(&'static str),
    #[error(
        "the certificate pins controller sha256 {pinned}, but these weights have sha256 {actual}"
    )]
    Mismatch { pinned: String, actual: String },
    #[error(
        "the controller's verdict is {verdict}, not certified; export it anyway only if you \
         mean to (--allow-uncertified, ?allow_uncertified=true), and the file will say so"
    )]
    Uncertified { verdict: String },
    #[error(
        "symbol {0:?} is not a C identifier of 1 to 40 letters, digits and _ (not a keyword, not starting with _ or a digit)"
    )]
    Symbol(String),
    #[error("the state set has {got} coordinates, the controller's state {expected}")]
    StateSet { got: usize, expected: usize },
}

/// What the certificate says about the controller, carried into the export
/// so that a file on a device can be traced back to its proof.
#[derive(Debug, Clone)]
pub struct Origin {
    pub controller_sha256: String,
    pub job_sha256: String,
    pub verdict: String,
    /// The declared constants a `certified_under_assumptions` verdict rests on.
    pub assumptions: Vec<String>,
    /// The cbc-transfer version that wrote the certificate.
    pub version: String,
}

impl Origin {
    /// The fields an export needs, read leniently: a certificate written by
    /// another version of cbc-transfer still names its controller.
    pub fn from_certificate(certificate: &Value) -> Result<Origin, ExportError> {
        let field = |name: &'static str| {
            certificate[name]
                .as_str()
                .map(str::to_owned)
                .ok_or(ExportError::Certificate(name))
        };
        let assumptions = certificate["assumptions"]
            .as_array()
            .into_iter()
            .flatten()
            .filter_map(|a| a["constant"].as_str().map(str::to_owned))
            .collect();
        Ok(Origin {
            controller_sha256: field("controller_sha256")?,
            job_sha256: field("job_sha256")?,
            verdict: field("verdict")?,
            assumptions,
            version: field("version")?,
        })
    }

    /// The warning an export of a controller that is not `certified` opens
    /// with; `None` for a certified one.
    pub fn warning(&self) -> Option<String> {
        match self.verdict.as_str() {
            "certified" => None,
            "certified_under_assumptions" => Some(format!(
                "CERTIFIED ONLY UNDER ASSUMPTIONS ({}): the certificate holds only if these \
                 declared constants do",
                self.assumptions.join(", ")
            )),
            other => Some(format!(
                "NOT CERTIFIED (verdict {other}): no certificate holds for this controller"
            )),
        }
    }
}

/// Everything an export is made of, checked: the network as `/control`
/// evaluates it, `X`, and where it comes from.
pub struct Subject {
    pub mlp: Mlp,
    pub state_set: BoxSpec,
    pub origin: Origin,
    pub symbol: String,
}

impl Subject {
    /// The network is built as the service builds it for `/control`, so the
    /// export computes what `/control` answers; weights the certificate does
    /// not pin, a state set of another dimension, a symbol C cannot name and
    /// (unless allowed) a verdict other than `certified` are refused.
    pub fn new(
        weights: &MlpWeights,
        certificate: &Value,
        state_set: &BoxSpec,
        options: &Options,
    ) -> Result<Subject, ExportError> {
        let origin = Origin::from_certificate(certificate)?;
        let actual = weights.sha256();
        if actual != origin.controller_sha256 {
            return Err(ExportError::Mismatch {
                pinned: origin.controller_sha256,
                actual,
            });
        }
        if origin.verdict != "certified" && !options.allow_uncertified {
            return Err(ExportError::Uncertified {
                verdict: origin.verdict,
            });
        }
        if !is_c_identifier(&options.symbol) {
            return Err(ExportError::Symbol(options.symbol.clone()));
        }
        let mlp = Mlp::from_weights(weights, None).map_err(|problems| {
            let list: Vec<String> = problems
                .iter()
                .map(|p| format!("{}: {}", p.path, p.message))
                .collect();
            ExportError::InvalidWeights(list.join("; "))
        })?;
        for side in [&state_set.lower, &state_set.upper] {
            if side.len() != mlp.input_dim() {
                return Err(ExportError::StateSet {
                    got: side.len(),
                    expected: mlp.input_dim(),
                });
            }
        }
        Ok(Subject {
            mlp,
            state_set: state_set.clone(),
            origin,
            symbol: options.symbol.clone(),
        })
    }

    /// The file in `format` and the name to save it under.
    pub fn export(&self, format: Format) -> Export {
        let bytes = match format {
            Format::C => c::source(self).into_bytes(),
            Format::Header => c::header(self).into_bytes(),
            Format::Onnx => onnx::model(self),
        };
        Export {
            bytes,
            file_name: format!("{}.{}", self.symbol, format.extension()),
        }
    }
}

/// A name C99 accepts for an external function, reserved ones excluded.
pub fn is_c_identifier(name: &str) -> bool {
    const KEYWORDS: [&str; 37] = [
        "auto",
        "break",
        "case",
        "char",
        "const",
        "continue",
        "default",
        "do",
        "double",
        "else",
        "enum",
        "extern",
        "float",
        "for",
        "goto",
        "if",
        "inline",
        "int",
        "long",
        "register",
        "restrict",
        "return",
        "short",
        "signed",
        "sizeof",
        "static",
        "struct",
        "switch",
        "typedef",
        "union",
        "unsigned",
        "void",
        "volatile",
        "while",
        "_Bool",
        "_Complex",
        "_Imaginary",
    ];
    let mut chars = name.chars();
    chars.next().is_some_and(|c| c.is_ascii_alphabetic())
        && chars.all(|c| c.is_ascii_alphanumeric() || c == '_')
        && name.len() <= 40
        && !KEYWORDS.contains(&name)
}

/// An exported controller: the bytes and the file name to save them under.
#[derive(Debug, Clone)]
pub struct Export {
    pub bytes: Vec<u8>,
    pub file_name: String,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn symbols_are_c_identifiers() {
        for good in ["cbc_control", "motor1", "Pendulum_Ctl"] {
            assert!(is_c_identifier(good), "{good}");
        }
        for bad in [
            "",
            "1motor",
            "_cbc",
            "motor-1",
            "int",
            "a b",
            &"x".repeat(41),
        ] {
            assert!(!is_c_identifier(bad), "{bad}");
        }
    }
}
