//! Controllers in formats other than the project's JSON: a C99 source that
//! computes the served function bit for bit ([`c`]) and an ONNX model in
//! double precision for inference runtimes ([`onnx`]). Pure: no HTTP, no
//! files; the CLI and the service pass the weights and the certificate in.

pub mod c;
pub mod onnx;

use serde_json::Value;

use crate::engine::{Mlp, MlpWeights};

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Format {
    C,
    Onnx,
}

impl Format {
    pub fn parse(name: &str) -> Option<Format> {
        match name {
            "c" => Some(Format::C),
            "onnx" => Some(Format::Onnx),
            _ => None,
        }
    }

    pub fn extension(self) -> &'static str {
        match self {
            Format::C => "c",
            Format::Onnx => "onnx",
        }
    }

    pub fn content_type(self) -> &'static str {
        match self {
            Format::C => "text/x-c; charset=utf-8",
            Format::Onnx => "application/octet-stream",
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
}

/// What the certificate says about the controller, carried into the export
/// so that a file on a device can be traced back to its proof.
#[derive(Debug, Clone)]
pub struct Origin {
    pub controller_sha256: String,
    pub job_sha256: String,
    pub verdict: String,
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
        Ok(Origin {
            controller_sha256: field("controller_sha256")?,
            job_sha256: field("job_sha256")?,
            verdict: field("verdict")?,
            version: field("version")?,
        })
    }

    /// The exported function's (and graph's) name: `cbc_` and the first 16
    /// hex digits of the controller's sha256 (64 bits: no accidental clash
    /// among the controllers one system links).
    pub fn symbol(&self) -> String {
        let prefix: String = self.controller_sha256.chars().take(16).collect();
        format!("cbc_{prefix}")
    }
}

/// An exported controller: the bytes and the file name to save them under.
#[derive(Debug, Clone)]
pub struct Export {
    pub bytes: Vec<u8>,
    pub file_name: String,
}

/// Export `weights` as certified by `certificate`. The network is built as
/// the service builds it for `/control`, so the export computes what
/// `/control` answers; weights that are not the certified ones are refused.
pub fn export(
    weights: &MlpWeights,
    certificate: &Value,
    format: Format,
) -> Result<Export, ExportError> {
    let origin = Origin::from_certificate(certificate)?;
    let actual = weights.sha256();
    if actual != origin.controller_sha256 {
        return Err(ExportError::Mismatch {
            pinned: origin.controller_sha256,
            actual,
        });
    }
    let mlp = Mlp::from_weights(weights, None).map_err(|problems| {
        let list: Vec<String> = problems
            .iter()
            .map(|p| format!("{}: {}", p.path, p.message))
            .collect();
        ExportError::InvalidWeights(list.join("; "))
    })?;
    let bytes = match format {
        Format::C => c::source(&mlp, &origin).into_bytes(),
        Format::Onnx => onnx::model(&mlp, &origin),
    };
    Ok(Export {
        bytes,
        file_name: format!("{}.{}", origin.symbol(), format.extension()),
    })
}
