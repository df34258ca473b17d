//! Job documents made from `openapi.yaml`'s JobDocument schema alone, as a
//! fuzzer's positive data is: each must be valid against the schema (or the
//! generator is wrong), and the validator must take it or refuse it only
//! for a rule the schema's descriptions name and JSON Schema cannot say
//! (lengths that must agree, `lower ≤ upper`, expressions that parse, a
//! set inside another, the server's limits). Any other refusal is a rule
//! the schema could state and does not. No server: the validator is the
//! engine's own.

use crate::support::*;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde_json::{Map, Value, json};
use std::collections::BTreeMap;

/// Strings for the patterns the schema uses; a new pattern needs its own
/// entries here (the schema check below proves they match it).
fn pattern_samples(pattern: &str) -> &'static [&'static str] {
    match pattern {
        "^x[1-9][0-9]*$" => &["x1", "x2", "x3", "x10"],
        "\\S" => &["dc motor", "m", " é "],
        p if p.starts_with("^[^\\x00-") => &["px", "θ (rad)", "v"],
        "^[A-Za-z0-9][A-Za-z0-9._:/-]{0,99}$" => &["lab/dc-motor-7", "m", "Plant:2.b"],
        p if p.starts_with("^[Hh][Tt][Tt][Pp][Ss]?://") => &[
            "http://127.0.0.1:9/step",
            "https://sim.example/x",
            "HTTP://[::1]:80",
        ],
        other => panic!("the generator knows no strings for the pattern {other}"),
    }
}

struct Generator {
    rng: ChaCha8Rng,
    /// The length most arrays of numbers get in this document, so that
    /// boxes, rows and vectors often agree and the validator's later
    /// checks are reached.
    dim: usize,
}

impl Generator {
    fn resolve<'s>(&self, schema: &'s Value) -> &'s Value {
        match schema["$ref"].as_str() {
            Some(r) => resolve_ref(r),
            None => schema,
        }
    }

    fn value(&mut self, schema: &Value, depth: usize) -> Value {
        let schema = self.resolve(schema);
        if let Some(one) = schema["allOf"].as_array() {
            assert_eq!(one.len(), 1, "allOf of one schema only: {schema}");
            return self.value(&one[0], depth);
        }
        if let Some(choices) = schema["enum"].as_array() {
            return choices[self.rng.random_range(0..choices.len())].clone();
        }
        if let Some(constant) = schema.get("const") {
            return constant.clone();
        }
        if let Some(branches) = schema["oneOf"].as_array() {
            let pick = self.rng.random_range(0..branches.len());
            let branch = self.resolve(&branches[pick]);
            if branch.get("type").is_some() || branch.get("oneOf").is_some() {
                return self.value(branch, depth);
            }
            return self.object(schema, Some((branches, pick)), depth);
        }
        match schema["type"].as_str() {
            Some("object") => self.object(schema, None, depth),
            Some("array") => self.array(schema, depth),
            Some("number") => json!(self.number(schema)),
            Some("integer") => self.integer(schema),
            Some("string") => json!(self.string(schema)),
            Some("boolean") => json!(self.rng.random_bool(0.5)),
            _ => panic!("the generator cannot read the schema {schema}"),
        }
    }

    /// An object; with `branch`, the `oneOf` overlay chosen: its required
    /// keys are given, the other overlays' left out, and a key it caps at no
    /// properties omitted.
    fn object(
        &mut self,
        schema: &Value,
        branch: Option<(&Vec<Value>, usize)>,
        depth: usize,
    ) -> Value {
        let mut required: Vec<&str> = names(&schema["required"]);
        let mut excluded = Vec::new();
        if let Some((branches, pick)) = branch {
            required.extend(names(&branches[pick]["required"]));
            for (i, other) in branches.iter().enumerate() {
                if i != pick {
                    excluded.extend(names(&other["required"]));
                }
            }
            if let Some(caps) = branches[pick]["properties"].as_object() {
                excluded.extend(caps.keys().map(String::as_str));
            }
        }
        let mut out = Map::new();
        for (key, property) in schema["properties"].as_object().into_iter().flatten() {
            let wanted = required.contains(&key.as_str())
                || (depth < 6 && !excluded.contains(&key.as_str()) && self.rng.random_bool(0.4));
            if wanted {
                out.insert(key.clone(), self.value(property, depth + 1));
            }
        }
        if let Some(values) = schema["additionalProperties"].as_object() {
            for _ in 0..self.rng.random_range(0..3) {
                let key = ["tau", "R", "k_2", "a", "Gain"][self.rng.random_range(0..5)];
                out.insert(
                    key.to_string(),
                    self.value(&Value::Object(values.clone()), depth + 1),
                );
            }
        }
        Value::Object(out)
    }

    fn array(&mut self, schema: &Value, depth: usize) -> Value {
        let min = schema["minItems"].as_u64().unwrap_or(0) as usize;
        let max = schema["maxItems"].as_u64().map_or(min + 3, |m| m as usize);
        let numbers = self.resolve(&schema["items"])["type"] == "number";
        let len = if numbers && (min..=max).contains(&self.dim) && self.rng.random_bool(0.9) {
            self.dim
        } else {
            self.rng.random_range(min..=max.min(min + 3))
        };
        // Drawn again until distinct where the schema asks for it.
        for _ in 0..50 {
            let items: Vec<Value> = (0..len)
                .map(|_| self.value(&schema["items"], depth + 1))
                .collect();
            let distinct = (1..items.len()).all(|i| !items[..i].contains(&items[i]));
            if distinct || schema["uniqueItems"] != true {
                return Value::Array(items);
            }
        }
        panic!("no {len} distinct items for {schema}")
    }

    fn number(&mut self, schema: &Value) -> f64 {
        let low = schema["minimum"]
            .as_f64()
            .or(schema["exclusiveMinimum"].as_f64());
        let high = schema["maximum"].as_f64();
        let (low, high) = match (low, high) {
            (Some(l), Some(h)) => (l, h),
            (Some(l), None) => (l, l + 10.0),
            (None, Some(h)) => (h - 10.0, h),
            (None, None) => (-10.0, 10.0),
        };
        loop {
            let v = match self.rng.random_range(0..4) {
                0 => low,
                1 => high,
                _ => self.rng.random_range(low..=high),
            };
            let open_low = schema["exclusiveMinimum"].as_f64().is_some_and(|m| v <= m);
            if !open_low {
                return v;
            }
        }
    }

    /// An integer in range, written as a float (`7.0`) one time in four:
    /// JSON Schema's integer is any number without a fraction.
    fn integer(&mut self, schema: &Value) -> Value {
        let low = schema["minimum"].as_i64().unwrap_or(-100);
        let high = schema["maximum"]
            .as_i64()
            .unwrap_or(low + 100)
            .min(low + 5000);
        let v = match self.rng.random_range(0..4) {
            0 => low,
            1 => high,
            _ => self.rng.random_range(low..=high),
        };
        if self.rng.random_bool(0.25) {
            json!(v as f64)
        } else {
            json!(v)
        }
    }

    fn string(&mut self, schema: &Value) -> String {
        if let Some(pattern) = schema["pattern"].as_str() {
            let samples = pattern_samples(pattern);
            return samples[self.rng.random_range(0..samples.len())].to_string();
        }
        let min = schema["minLength"].as_u64().unwrap_or(0) as usize;
        let max = schema["maxLength"].as_u64().unwrap_or(12) as usize;
        let len = self.rng.random_range(min..=max.min(min + 12));
        let words = ["x1", "u1", "+", "*", "sin(", ")", "2", "tau", " ", "é"];
        (0..len)
            .map(|_| words[self.rng.random_range(0..words.len())])
            .collect::<String>()
            .chars()
            .take(max.max(min))
            .collect()
    }
}

fn names(list: &Value) -> Vec<&str> {
    list.as_array()
        .into_iter()
        .flatten()
        .filter_map(Value::as_str)
        .collect()
}

fn resolve_ref(reference: &str) -> &'static Value {
    let pointer = reference.strip_prefix('#').expect("a local reference");
    openapi()
        .pointer(pointer)
        .unwrap_or_else(|| panic!("{reference} is not in the contract"))
}

/// The refusals the schema's descriptions announce as beyond JSON Schema:
/// each is a relation between fields, never a shape, a type, a range or a
/// choice of forms on its own.
const CROSS_FIELD: &[&str] = &[
    // Box: lower and upper of one length, lower ≤ upper, of the state's
    // (the inputs') dimension.
    "entries, upper has",
    "is greater than upper",
    "lower must be <= upper",
    "has dimension ",
    // Matrices, networks, expressions, centres and labels sized by the
    // state's and the inputs' dimensions.
    "rows, expected ",
    "entries, expected ",
    ", the layer input has ",
    "bounds must have ",
    "maps R^",
    "biases for ",
    "the last layer has ",
    "the input has dimension ",
    "finite numbers",
    "names, the state has",
    "is not a state variable",
    "a one-dimensional state has only one coordinate",
    // A simulated system: its constants declared; a simulated target: the
    // local method only, nothing to scale.
    "a simulated target is certified by the local",
    "a simulated target has no parameters to scale",
    "is required for a simulated ",
    // One set against another; an interval's ends.
    "meets the unsafe set",
    "must lie inside",
    "is empty",
    // A property of a matrix's entries together.
    "must be positive definite",
    "the barrier depends only on their mean",
    // The server's limits against the grid and the network.
    "more than the limit",
];

/// An expression that does not parse, or names what is not declared (the
/// grammar the descriptions give), is refused at its own path.
fn is_expression_problem(path: &str) -> bool {
    let last = path.rsplit('/').find(|s| s.parse::<usize>().is_err());
    matches!(last, Some("expressions" | "expression"))
}

#[test]
fn documents_made_from_the_schema_are_taken_or_refused_for_a_documented_relation() {
    let schema = &openapi()["components"]["schemas"]["JobDocument"];
    let root = json!({
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "allOf": [schema],
        "components": openapi()["components"],
    });
    let validator = jsonschema::validator_for(&root).expect("the schema compiles");
    let limits = cbc_transfer::engine::Limits::default();
    let mut generator = Generator {
        rng: ChaCha8Rng::seed_from_u64(25),
        dim: 1,
    };
    let (mut taken, mut undocumented) = (0, BTreeMap::new());
    for _ in 0..300 {
        generator.dim = generator.rng.random_range(1..=3);
        let doc = generator.value(schema, 0);
        if let Some(error) = validator.iter_errors(&doc).next() {
            let at = &error.instance_path;
            panic!("the generator made a document its schema refuses ({error} at {at}): {doc}");
        }
        match cbc_transfer::engine::Job::from_json(&doc, &limits) {
            Ok(_) => taken += 1,
            Err(problems) => {
                for p in problems {
                    let documented = is_expression_problem(&p.path)
                        || CROSS_FIELD.iter().any(|kind| p.message.contains(kind));
                    if !documented {
                        undocumented
                            .entry(p.to_string())
                            .or_insert_with(|| doc.to_string());
                    }
                }
            }
        }
    }
    eprintln!("{taken} of 300 generated documents taken");
    let report: Vec<String> = undocumented
        .iter()
        .map(|(problem, doc)| format!("{problem}\n  in {doc}"))
        .collect();
    assert!(
        undocumented.is_empty(),
        "{} refusals for a rule the schema does not say:\n{}",
        undocumented.len(),
        report.join("\n")
    );
}
