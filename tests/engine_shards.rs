//! A local pass certified in shards equals the one-node pass: the three case
//! studies, each transferred once as usual and once with every shard run
//! separately, its result encoded and decoded as it would cross processes,
//! and merged in reverse order. And a runner whose results do not match its
//! plan (a shard twice, one missing) can never certify.
//!
//! Cost: seven transfers of the case studies (about 20 s of CPU in release).

mod common;

use std::sync::Mutex;

use cbc_transfer::engine::LocalResult;
use cbc_transfer::engine::{Certificate, Verdict};
use cbc_transfer::engine::{Job, Limits};
use cbc_transfer::engine::{Shard, ShardRunner, ShardedPass, decode_shard, encode_shard};

fn job(path: &str) -> Job {
    job_with(path, |_| {})
}

fn job_with(path: &str, edit: impl FnOnce(&mut serde_json::Value)) -> Job {
    let text = std::fs::read_to_string(format!("{}/{path}", env!("CARGO_MANIFEST_DIR"))).unwrap();
    let mut doc: serde_json::Value = serde_json::from_str(&text).unwrap();
    edit(&mut doc);
    Job::from_json(&doc, &Limits::default()).unwrap_or_else(|p| panic!("{path}: {p:?}"))
}

fn certificate(job: &Job, shards: Option<&dyn ShardRunner>) -> Certificate {
    common::try_transfer(job, shards).expect("transfer runs").1
}

/// Runs every shard on its own, as separate processes would, and counts the
/// passes it was given.
#[derive(Default)]
struct OneByOne {
    passes: Mutex<u64>,
}

impl ShardRunner for OneByOne {
    fn run(
        &self,
        pass: &ShardedPass,
        local: &(dyn Fn(&Shard) -> LocalResult + Sync),
    ) -> Option<Vec<(Shard, LocalResult)>> {
        *self.passes.lock().unwrap() += 1;
        let results = pass.plan.iter().rev().map(|s| {
            let bytes = encode_shard(&local(s));
            (
                s.clone(),
                decode_shard(&bytes).expect("a shard result decodes"),
            )
        });
        Some(results.collect())
    }
}

/// Certifies the first shard twice and leaves out the last.
struct Doubling;

impl ShardRunner for Doubling {
    fn run(
        &self,
        pass: &ShardedPass,
        local: &(dyn Fn(&Shard) -> LocalResult + Sync),
    ) -> Option<Vec<(Shard, LocalResult)>> {
        let mut shards: Vec<Shard> = pass.plan.to_vec();
        shards.pop();
        shards.push(pass.plan[0].clone());
        Some(shards.iter().map(|s| (s.clone(), local(s))).collect())
    }
}

/// Certifies each shard but the last without its last top-level block, and
/// hands the results in under the plan's shards: what a node whose grid or
/// block layout differed from ours would send.
struct SkippingBlocks;

impl ShardRunner for SkippingBlocks {
    fn run(
        &self,
        pass: &ShardedPass,
        local: &(dyn Fn(&Shard) -> LocalResult + Sync),
    ) -> Option<Vec<(Shard, LocalResult)>> {
        let (last, rest) = pass.plan.split_last()?;
        let mut results: Vec<(Shard, LocalResult)> = rest
            .iter()
            .map(|s| {
                let mut short = s.clone();
                short.blocks.end -= 1;
                (s.clone(), local(&short))
            })
            .collect();
        results.push((last.clone(), local(last)));
        Some(results)
    }
}

fn assert_same(one: &Certificate, sharded: &Certificate, case: &str) {
    assert_eq!(one.verdict, sharded.verdict, "{case}: verdict");
    assert_eq!(
        one.bound.to_bits(),
        sharded.bound.to_bits(),
        "{case}: bound"
    );
    assert_eq!(one.bounds, sharded.bounds, "{case}: bounds");
    assert_eq!(one.cells, sharded.cells, "{case}: cell counts");
    assert_eq!(one.map, sharded.map, "{case}: certification map");
}

#[test]
fn a_sharded_certificate_equals_the_one_node_certificate_on_the_case_studies() {
    for case in ["dc-motor", "pendulum", "drone"] {
        let job = job(&format!("examples/{case}.json"));
        let one = certificate(&job, None);
        let runner = OneByOne::default();
        let sharded = certificate(&job, Some(&runner));
        assert!(
            *runner.passes.lock().unwrap() > 0,
            "{case}: no pass was sharded"
        );
        assert_eq!(one.verdict, Verdict::Certified, "{case}");
        assert_same(&one, &sharded, case);
    }
}

#[test]
fn a_pass_with_a_shard_twice_and_one_missing_is_never_certified() {
    // No check can certify, so training runs to its end: keep it short.
    let job = job_with("examples/dc-motor.json", |doc| {
        doc["training"] = serde_json::json!({ "check_every": 500, "max_iterations": 1000 });
    });
    let certificate = certificate(&job, Some(&Doubling));
    assert_eq!(certificate.verdict, Verdict::NotCertified);
}

#[test]
fn a_pass_whose_shards_leave_out_blocks_is_never_certified() {
    let job = job_with("examples/dc-motor.json", |doc| {
        doc["training"] = serde_json::json!({ "check_every": 500, "max_iterations": 1000 });
    });
    // The same job certifies when every block is there (see above).
    let certificate = certificate(&job, Some(&SkippingBlocks));
    assert_eq!(certificate.verdict, Verdict::NotCertified);
    let reason = certificate.reason.unwrap_or_default();
    assert!(reason.contains("did not partition the grid"), "{reason}");
}
