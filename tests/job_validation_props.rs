//! Job validation never panics, whatever JSON it is given, and refuses with
//! located problems: arbitrary values, and valid examples with one value
//! anywhere in them replaced by an arbitrary one.

use std::path::Path;

use cbc_transfer::engine::SECTIONS;
use cbc_transfer::engine::{Job, Limits};
use proptest::prelude::*;
use serde_json::Value;

fn example(name: &str) -> Value {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join(format!("examples/{name}.json"));
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

/// Keys the validator knows, so that objects often look like job sections:
/// the document's sections (from the validator itself) and the fields within.
fn keys() -> Vec<&'static str> {
    const FIELDS: &[&str] = &[
        "lower",
        "upper",
        "boxes",
        "outside",
        "dynamics",
        "expressions",
        "params",
        "linear",
        "A",
        "B",
        "input_set",
        "controller",
        "gain",
        "quadratic",
        "P",
        "r",
        "eta",
        "hidden",
        "batch_size",
        "max_iterations",
        "time_limit_s",
        "method",
        "mlp",
        "layers",
    ];
    SECTIONS.iter().chain(FIELDS).copied().collect()
}

fn json_value() -> impl Strategy<Value = Value> {
    let leaf = prop_oneof![
        Just(Value::Null),
        any::<bool>().prop_map(Value::from),
        any::<i64>().prop_map(Value::from),
        any::<u64>().prop_map(Value::from),
        any::<f64>().prop_filter_map("JSON numbers are finite", |f| {
            serde_json::Number::from_f64(f).map(Value::Number)
        }),
        prop_oneof![
            Just(0.0),
            Just(1e-300),
            Just(1e300),
            Just(-1.0),
            Just(4096.0)
        ]
        .prop_map(Value::from),
        "[a-z0-9_+*/()^ .-]{0,12}".prop_map(Value::from),
    ];
    leaf.prop_recursive(4, 48, 6, |inner| {
        let key = prop_oneof![
            prop::sample::select(keys()).prop_map(str::to_string),
            "[a-z_]{1,6}",
        ];
        prop_oneof![
            prop::collection::vec(inner.clone(), 0..6).prop_map(Value::Array),
            prop::collection::btree_map(key, inner, 0..6)
                .prop_map(|m| Value::Object(m.into_iter().collect())),
        ]
    })
}

/// Every JSON pointer in `value`, the root included.
fn pointers(value: &Value, at: String, out: &mut Vec<String>) {
    match value {
        Value::Object(map) => {
            for (key, child) in map {
                pointers(child, format!("{at}/{key}"), out);
            }
        }
        Value::Array(items) => {
            for (i, child) in items.iter().enumerate() {
                pointers(child, format!("{at}/{i}"), out);
            }
        }
        _ => {}
    }
    out.push(at);
}

fn assert_refused_properly(doc: &Value) -> Result<(), TestCaseError> {
    if let Err(problems) = Job::from_json(doc, &Limits::default()) {
        prop_assert!(!problems.is_empty(), "refused without a problem: {doc}");
        for problem in &problems {
            prop_assert!(
                problem.path.is_empty() || problem.path.starts_with('/'),
                "{problem:?}"
            );
            prop_assert!(!problem.message.is_empty(), "{problem:?}");
        }
    }
    Ok(())
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(256))]

    #[test]
    fn arbitrary_json_is_refused_with_problems(doc in json_value()) {
        prop_assert!(Job::from_json(&doc, &Limits::default()).is_err());
        assert_refused_properly(&doc)?;
    }

    #[test]
    fn one_arbitrary_value_in_a_valid_job_never_panics(
        example_name in prop::sample::select(&["dc-motor", "pendulum", "drone"][..]),
        at in any::<prop::sample::Index>(),
        value in json_value(),
    ) {
        let mut doc = example(example_name);
        let mut all = Vec::new();
        pointers(&doc, String::new(), &mut all);
        let pointer = at.get(&all).clone();
        match doc.pointer_mut(&pointer) {
            Some(slot) => *slot = value,
            None => unreachable!("{pointer} was listed from the document"),
        }
        assert_refused_properly(&doc)?;
    }
}

/// The expressions' evaluation scratch counts against the memory limit.
/// Registers are reused once dead, so a long sum needs few; what needs many
/// is values that stay live: 3 000 terms computed for the first output and
/// used again, in reverse order, by the second. That target is refused where
/// the same job with the paper's two-term dynamics fits, and the problem
/// points at the expressions.
#[test]
fn expressions_that_keep_many_values_live_count_against_the_memory_limit() {
    let limits = Limits {
        max_job_memory_bytes: 100 << 20,
        ..Limits::default()
    };
    let small = example("pendulum");
    assert!(Job::from_json(&small, &limits).is_ok());
    let mut large = small.clone();
    let terms: Vec<String> = (1..=3000)
        .map(|i| format!("sin(x1*{})", 1.0 + i as f64 * 1e-4))
        .collect();
    let forward = terms.join(" + ");
    let backward: Vec<&str> = terms.iter().rev().map(String::as_str).collect();
    large["target"]["dynamics"]["expressions"] =
        serde_json::json!([forward, format!("x2 + 1e-9*({})", backward.join(" + "))]);
    let problems = Job::from_json(&large, &limits).expect_err("the scratch does not fit");
    assert_eq!(problems.len(), 1, "{problems:?}");
    assert_eq!(problems[0].path, "/target/dynamics", "{problems:?}");
    assert!(
        problems[0].message.contains("max_job_memory"),
        "{problems:?}"
    );
    assert!(Job::from_json(&large, &Limits::default()).is_ok());
}

/// The passes' kept leaves (`model::job::pass_bytes`, ~250 MiB for four
/// states) have a limit of their own: a job over it is refused up front at
/// `/state_set`, saying how much and which limit, while the same job fits
/// the default (1 GiB), and the 100 MiB job-memory limit above is untouched.
#[test]
fn a_job_whose_passes_would_not_fit_is_refused_up_front() {
    let limits = Limits {
        max_pass_memory_bytes: 100 << 20,
        ..Limits::default()
    };
    let cartpole = example("cartpole");
    let problems = Job::from_json(&cartpole, &limits).expect_err("the passes do not fit");
    assert_eq!(problems.len(), 1, "{problems:?}");
    assert_eq!(problems[0].path, "/state_set", "{problems:?}");
    let message = &problems[0].message;
    assert!(
        message.contains("4-state") && message.contains("MiB of leaves"),
        "{message}"
    );
    assert!(
        message.contains("the limit max_pass_memory of 100 MiB"),
        "{message}"
    );
    assert!(Job::from_json(&cartpole, &Limits::default()).is_ok());
}
