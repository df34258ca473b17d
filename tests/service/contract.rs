//! `openapi.yaml` read as a client generator or a fuzzer reads it: every
//! example it gives is valid against the schema it is given for (a
//! fuzzer's positive data starts from them), and every job example the
//! validator accepts. No server: the validator is the engine's own.

use crate::support::*;
use serde_json::{Value, json};

/// Every `(where, schema, example)` the document gives: a JSON media
/// type's `example` and each of its `examples`' `value`, and a schema's (or
/// a property's) own `example`.
fn examples(node: &Value, at: &str, found: &mut Vec<(String, Value, Value)>) {
    match node {
        Value::Object(map) => {
            // A text body (the event stream) is not the JSON its schema
            // describes an event as.
            let text_body = at.contains("/content/") && !at.ends_with("json");
            if let Some(schema) = map.get("schema").filter(|s| s.is_object()) {
                if text_body {
                    return;
                }
                if let Some(example) = map.get("example") {
                    found.push((format!("{at}/example"), schema.clone(), example.clone()));
                }
                for (name, example) in map
                    .get("examples")
                    .and_then(Value::as_object)
                    .into_iter()
                    .flatten()
                {
                    if let Some(value) = resolved(example).get("value") {
                        found.push((
                            format!("{at}/examples/{name}"),
                            schema.clone(),
                            value.clone(),
                        ));
                    }
                }
            } else if let Some(example) = map.get("example")
                && (map.contains_key("type") || map.contains_key("$ref"))
            {
                let mut schema = node.clone();
                schema.as_object_mut().unwrap().remove("example");
                found.push((format!("{at}/example"), schema, example.clone()));
            }
            for (key, child) in map {
                examples(child, &format!("{at}/{key}"), found);
            }
        }
        Value::Array(items) => {
            for (i, child) in items.iter().enumerate() {
                examples(child, &format!("{at}/{i}"), found);
            }
        }
        _ => {}
    }
}

/// An example object, or the one its `$ref` names.
fn resolved(example: &Value) -> &Value {
    match example["$ref"].as_str() {
        Some(reference) => {
            let pointer = reference.strip_prefix('#').expect("a local reference");
            openapi()
                .pointer(pointer)
                .unwrap_or_else(|| panic!("{reference} is not in the contract"))
        }
        None => example,
    }
}

fn all_examples() -> Vec<(String, Value, Value)> {
    let mut found = Vec::new();
    examples(openapi(), "", &mut found);
    found
}

#[test]
fn every_example_in_the_contract_matches_its_schema() {
    let found = all_examples();
    assert!(found.len() > 30, "only {} examples found", found.len());
    let mut wrong = Vec::new();
    for (at, schema, example) in &found {
        let root = json!({
            "$schema": "https://json-schema.org/draft/2020-12/schema",
            "allOf": [schema],
            "components": openapi()["components"],
        });
        let validator = jsonschema::validator_for(&root)
            .unwrap_or_else(|e| panic!("the schema at {at} does not compile: {e}"));
        for error in validator.iter_errors(example) {
            wrong.push(format!("{at}: {error} at {}", error.instance_path));
        }
    }
    assert!(wrong.is_empty(), "{}", wrong.join("\n"));
}

/// A job document the contract shows is one the service takes.
#[test]
fn every_job_example_is_a_valid_job() {
    let limits = cbc_transfer::engine::Limits::default();
    let mut checked = 0;
    for (at, schema, example) in all_examples() {
        if schema["$ref"] != "#/components/schemas/JobDocument" {
            continue;
        }
        checked += 1;
        if let Err(problems) = cbc_transfer::engine::Job::from_json(&example, &limits) {
            panic!("the job example at {at} is refused: {problems:?}");
        }
    }
    assert!(checked > 0, "no job example found");
}
