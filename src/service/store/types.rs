//! Values the database stores that are more than strings: the job status
//! (a `sqlx::Type`, an enum type in Postgres and checked text in SQLite) and
//! a deployment name, which is valid by construction.

use std::fmt;
use std::str::FromStr;

use sqlx::encode::IsNull;
use sqlx::error::BoxDynError;
use sqlx::{Decode, Encode, Type};

use crate::engine::verify::certificate::Verdict;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, sqlx::Type)]
#[sqlx(type_name = "job_status", rename_all = "snake_case")]
pub enum JobStatus {
    Queued,
    Running,
    Certified,
    CertifiedUnderAssumptions,
    NotCertified,
    Failed,
    Cancelled,
}

impl JobStatus {
    pub const ALL: [JobStatus; 7] = [
        JobStatus::Queued,
        JobStatus::Running,
        JobStatus::Certified,
        JobStatus::CertifiedUnderAssumptions,
        JobStatus::NotCertified,
        JobStatus::Failed,
        JobStatus::Cancelled,
    ];

    /// The name in the API and in the database (the `sqlx` derive spells
    /// the same snake case; a test holds the two together).
    pub fn as_str(self) -> &'static str {
        match self {
            JobStatus::Queued => "queued",
            JobStatus::Running => "running",
            JobStatus::Failed => "failed",
            JobStatus::Cancelled => "cancelled",
            JobStatus::Certified => Verdict::Certified.as_str(),
            JobStatus::CertifiedUnderAssumptions => Verdict::CertifiedUnderAssumptions.as_str(),
            JobStatus::NotCertified => Verdict::NotCertified.as_str(),
        }
    }

    pub fn is_terminal(self) -> bool {
        !matches!(self, JobStatus::Queued | JobStatus::Running)
    }
}

impl serde::Serialize for JobStatus {
    fn serialize<S: serde::Serializer>(&self, serializer: S) -> Result<S::Ok, S::Error> {
        serializer.serialize_str(self.as_str())
    }
}

/// Parses a status a client names (the `status` filter of `GET /v1/jobs`).
impl FromStr for JobStatus {
    type Err = String;

    fn from_str(text: &str) -> Result<JobStatus, String> {
        JobStatus::ALL
            .into_iter()
            .find(|s| s.as_str() == text)
            .ok_or_else(|| format!("unknown status {text:?}"))
    }
}

/// A job that produced a controller ends with the status of its verdict.
impl From<Verdict> for JobStatus {
    fn from(verdict: Verdict) -> JobStatus {
        match verdict {
            Verdict::Certified => JobStatus::Certified,
            Verdict::CertifiedUnderAssumptions => JobStatus::CertifiedUnderAssumptions,
            Verdict::NotCertified => JobStatus::NotCertified,
        }
    }
}

/// The name behind `/v1/deployments/{name}`: 1–64 characters of
/// `A–Z a–z 0–9 - _ .`. Built only by [`DeploymentName::parse`], also when
/// read back from the database, so every value in hand is valid.
#[derive(Debug, Clone, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct DeploymentName(String);

#[derive(Debug, thiserror::Error)]
#[error("deployment name {0:?} must be 1–64 characters of A–Z a–z 0–9 - _ .")]
pub struct InvalidDeploymentName(pub String);

impl DeploymentName {
    pub const MAX_LEN: usize = 64;

    pub fn parse(text: impl Into<String>) -> Result<DeploymentName, InvalidDeploymentName> {
        let text = text.into();
        let valid = !text.is_empty()
            && text.len() <= Self::MAX_LEN
            && text
                .chars()
                .all(|c| c.is_ascii_alphanumeric() || matches!(c, '-' | '_' | '.'));
        if valid {
            Ok(DeploymentName(text))
        } else {
            Err(InvalidDeploymentName(text))
        }
    }

    pub fn as_str(&self) -> &str {
        &self.0
    }
}

impl fmt::Display for DeploymentName {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.0)
    }
}

impl<DB: sqlx::Database> Type<DB> for DeploymentName
where
    String: Type<DB>,
{
    fn type_info() -> DB::TypeInfo {
        <String as Type<DB>>::type_info()
    }

    fn compatible(ty: &DB::TypeInfo) -> bool {
        <String as Type<DB>>::compatible(ty)
    }
}

impl<'q, DB: sqlx::Database> Encode<'q, DB> for DeploymentName
where
    String: Encode<'q, DB>,
{
    fn encode_by_ref(
        &self,
        buf: &mut <DB as sqlx::Database>::ArgumentBuffer,
    ) -> Result<IsNull, BoxDynError> {
        self.0.encode_by_ref(buf)
    }
}

impl<'r, DB: sqlx::Database> Decode<'r, DB> for DeploymentName
where
    String: Decode<'r, DB>,
{
    fn decode(value: <DB as sqlx::Database>::ValueRef<'r>) -> Result<Self, BoxDynError> {
        Ok(DeploymentName::parse(String::decode(value)?)?)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn status_names_round_trip() {
        for status in JobStatus::ALL {
            assert_eq!(status.as_str().parse::<JobStatus>(), Ok(status));
        }
        assert!("Queued".parse::<JobStatus>().is_err());
    }

    #[test]
    fn deployment_names_parse_on_construction() {
        for good in ["a", "robot-7.v2_final", &"x".repeat(64)] {
            assert_eq!(DeploymentName::parse(good).unwrap().as_str(), good);
        }
        for bad in ["", "has space", "slash/y", "ümlaut", &"x".repeat(65)] {
            let error = DeploymentName::parse(bad).unwrap_err();
            assert!(error.to_string().contains("1–64 characters"), "{error}");
        }
    }
}
