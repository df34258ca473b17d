//! The plane the pictures show: two chosen state coordinates and the names
//! of all coordinates, parsed from the job's optional `figures` section.

use crate::engine::model::problem::Problem;
use crate::engine::model::spec::FiguresSpec;

/// Longest coordinate name: labels go into every figure's axes and legend.
const MAX_LABEL_CHARS: usize = 24;

/// Two distinct coordinates (0-based) and one label per coordinate.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Plane {
    axes: [usize; 2],
    labels: Vec<String>,
}

impl Plane {
    /// The section checked against the state's dimension `n`; every problem
    /// carries its path under `/figures`.
    pub fn parse(spec: &FiguresSpec, n: usize) -> Result<Plane, Vec<Problem>> {
        let mut problems = Vec::new();
        let axes = match &spec.axes {
            None => Some([0, usize::from(n > 1)]),
            Some(names) => parse_axes(names, n, &mut problems),
        };
        let labels = match &spec.labels {
            None => Some((1..=n).map(|i| format!("x{i}")).collect()),
            Some(labels) => check_labels(labels, n, &mut problems).then(|| labels.clone()),
        };
        match (axes, labels) {
            (Some(axes), Some(labels)) if problems.is_empty() => Ok(Plane { axes, labels }),
            _ => Err(problems),
        }
    }

    pub fn axes(&self) -> [usize; 2] {
        self.axes
    }

    /// The name of coordinate `j` (0-based).
    pub fn label(&self, j: usize) -> &str {
        &self.labels[j]
    }
}

fn problem(path: String, message: impl Into<String>) -> Problem {
    Problem {
        path,
        message: message.into(),
    }
}

fn parse_axes(names: &[String], n: usize, problems: &mut Vec<Problem>) -> Option<[usize; 2]> {
    if n < 2 {
        problems.push(problem(
            "/figures/axes".into(),
            "a one-dimensional state has only one coordinate to draw",
        ));
        return None;
    }
    if names.len() != 2 {
        problems.push(problem(
            "/figures/axes".into(),
            format!("names two state variables, not {}", names.len()),
        ));
        return None;
    }
    let mut index = |k: usize| -> Option<usize> {
        let i = names[k]
            .strip_prefix('x')
            .and_then(|d| d.parse::<usize>().ok())
            .filter(|i| (1..=n).contains(i) && names[k] == format!("x{i}"));
        if i.is_none() {
            problems.push(problem(
                format!("/figures/axes/{k}"),
                format!("'{}' is not a state variable; expected x1 … x{n}", names[k]),
            ));
        }
        i.map(|i| i - 1)
    };
    let (a, b) = (index(0), index(1));
    let (a, b) = (a?, b?);
    if a == b {
        problems.push(problem(
            "/figures/axes/1".into(),
            "must differ from the first axis",
        ));
        return None;
    }
    Some([a, b])
}

fn check_labels(labels: &[String], n: usize, problems: &mut Vec<Problem>) -> bool {
    let before = problems.len();
    if labels.len() != n {
        problems.push(problem(
            "/figures/labels".into(),
            format!("has {} names, the state has {n} coordinates", labels.len()),
        ));
    }
    for (i, label) in labels.iter().enumerate() {
        let chars = label.chars().count();
        if label.trim().is_empty() || chars > MAX_LABEL_CHARS || label.chars().any(char::is_control)
        {
            problems.push(problem(
                format!("/figures/labels/{i}"),
                format!("must be 1 to {MAX_LABEL_CHARS} printable characters"),
            ));
        }
    }
    problems.len() == before
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spec(axes: Option<&[&str]>, labels: Option<&[&str]>) -> FiguresSpec {
        let owned = |v: &[&str]| v.iter().map(|s| s.to_string()).collect();
        FiguresSpec {
            axes: axes.map(owned),
            labels: labels.map(owned),
        }
    }

    fn paths(result: Result<Plane, Vec<Problem>>) -> Vec<String> {
        result.unwrap_err().into_iter().map(|p| p.path).collect()
    }

    #[test]
    fn defaults_are_the_first_two_coordinates() {
        let plane = Plane::parse(&FiguresSpec::default(), 4).unwrap();
        assert_eq!(plane.axes(), [0, 1]);
        assert_eq!(plane.label(3), "x4");
        assert_eq!(
            Plane::parse(&FiguresSpec::default(), 1).unwrap().axes(),
            [0, 0]
        );
    }

    #[test]
    fn chosen_axes_and_labels() {
        let plane = Plane::parse(&spec(Some(&["x3", "x1"]), Some(&["p", "q", "r"])), 3).unwrap();
        assert_eq!(plane.axes(), [2, 0]);
        assert_eq!(plane.label(2), "r");
    }

    #[test]
    fn bad_axes_are_located() {
        assert_eq!(
            paths(Plane::parse(&spec(Some(&["x0", "x5"]), None), 4)),
            ["/figures/axes/0", "/figures/axes/1"]
        );
        assert_eq!(
            paths(Plane::parse(&spec(Some(&["x01", "x2"]), None), 4)),
            ["/figures/axes/0"]
        );
        assert_eq!(
            paths(Plane::parse(&spec(Some(&["x2", "x2"]), None), 4)),
            ["/figures/axes/1"]
        );
        assert_eq!(
            paths(Plane::parse(&spec(Some(&["x1"]), None), 4)),
            ["/figures/axes"]
        );
        assert_eq!(
            paths(Plane::parse(&spec(Some(&["x1", "x2"]), None), 1)),
            ["/figures/axes"]
        );
    }

    #[test]
    fn bad_labels_are_located() {
        let long = "y".repeat(MAX_LABEL_CHARS + 1);
        assert_eq!(
            paths(Plane::parse(&spec(None, Some(&["a", " ", &long])), 3)),
            ["/figures/labels/1", "/figures/labels/2"]
        );
        assert_eq!(
            paths(Plane::parse(&spec(None, Some(&["a"])), 3)),
            ["/figures/labels"]
        );
    }
}
