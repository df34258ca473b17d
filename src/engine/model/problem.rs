//! A problem found in a job document, located by a JSON pointer.

/// One thing wrong with a job document, located by a JSON pointer.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct Problem {
    pub path: String,
    pub message: String,
}

impl std::fmt::Display for Problem {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let path = if self.path.is_empty() {
            "/"
        } else {
            &self.path
        };
        write!(f, "{path}: {}", self.message)
    }
}

/// `"3 problems: /eps: …; /barrier/P: …"`.
pub fn summarize(problems: &[Problem]) -> String {
    let list: Vec<String> = problems.iter().map(|p| p.to_string()).collect();
    format!(
        "{} problem{}: {}",
        problems.len(),
        if problems.len() == 1 { "" } else { "s" },
        list.join("; ")
    )
}
