//! The local pass in shards (docs/design.md §8): the top-level blocks of a
//! pass are cut into a fixed plan of consecutive ranges, each with its own
//! share of the split budget, so that a shard certified on any process gives
//! the same result as on this one, and the merge of all shards is the pass.
//!
//! The plan depends only on the job and the network (the block count and
//! the split budget), never on how many processes share the work: the
//! one-node pass runs the same shards with the same budgets, so sharded and
//! unsharded certificates are equal by construction. A shard's result is
//! the [`LocalResult`] of its blocks, encoded exactly ([`encode`]).

use crate::engine::nn::mlp::Mlp;
use crate::engine::verify::certify::result::LocalResult;

/// One shard of a local pass: a range of top-level block numbers and the
/// bisections below cell size it may make.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct Shard {
    pub number: u64,
    pub blocks: std::ops::Range<u64>,
    pub budget: u64,
}

/// A full local pass to be certified in shards.
pub struct ShardedPass<'p> {
    pub khat: &'p Mlp,
    pub plan: &'p [Shard],
    /// Whether a shard stops at its first failed leaf (a training check).
    pub stop_at_failure: bool,
}

/// Certifies the shards of a pass, possibly handing some to other
/// processes. Called from the engine's threads.
pub trait ShardRunner: Sync {
    /// Every shard of `pass` with its result, running `local` for the shards
    /// this process takes; `None` leaves the whole pass to the caller. A
    /// result missing, doubled or not of the plan makes the pass incomplete
    /// (`verify::shard::merge_shards`), never certified.
    fn run(
        &self,
        pass: &ShardedPass,
        local: &(dyn Fn(&Shard) -> LocalResult + Sync),
    ) -> Option<Vec<(Shard, LocalResult)>>;
}

/// The number of shards a pass is cut into (fewer when it has fewer
/// top-level blocks): enough for a few nodes to share, few enough that a
/// share of the split budget still refines a hard region.
pub const SHARDS: u64 = 16;

/// The shards of `total` blocks sharing `budget` splits: consecutive equal
/// ranges, each with the share of the budget its blocks are of the whole
/// (rounded down, so the shares never add up to more than the budget).
pub fn plan(total: u64, budget: u64) -> Vec<Shard> {
    let count = SHARDS.min(total).max(1);
    let edge = |i: u64| (u128::from(total) * u128::from(i) / u128::from(count)) as u64;
    (0..count)
        .map(|i| {
            let blocks = edge(i)..edge(i + 1);
            let len = blocks.end - blocks.start;
            let share = u128::from(budget) * u128::from(len) / u128::from(total.max(1));
            Shard {
                number: i,
                blocks,
                budget: share as u64,
            }
        })
        .collect()
}

/// The pass from its shards' results: exactly one result per shard of the
/// plan, or an incomplete (`aborted`) pass.
pub fn merge_shards(plan: &[Shard], mut results: Vec<(Shard, LocalResult)>) -> LocalResult {
    results.sort_by_key(|(s, _)| s.number);
    let matches = results.len() == plan.len() && results.iter().zip(plan).all(|((s, _), p)| s == p);
    if !matches {
        let mut incomplete = LocalResult::default();
        incomplete.aborted = true;
        return incomplete;
    }
    let mut merged = results
        .into_iter()
        .fold(LocalResult::default(), |all, (_, part)| all.merge(part));
    merged.prune_leaves();
    merged
}

/// A shard's result could not be read back.
#[derive(Debug, thiserror::Error)]
#[error("unreadable shard result: {0}")]
pub struct ShardDecodeError(String);

/// A shard's result as bytes (CBOR: unlike JSON it carries the infinite
/// bounds of failed leaves, and every number exactly).
pub fn encode(result: &LocalResult) -> Vec<u8> {
    let mut out = Vec::new();
    ciborium::into_writer(result, &mut out).expect("writing to memory cannot fail");
    out
}

pub fn decode(bytes: &[u8]) -> Result<LocalResult, ShardDecodeError> {
    ciborium::from_reader(bytes).map_err(|e| ShardDecodeError(e.to_string()))
}

#[cfg(test)]
mod tests {
    use super::plan;

    #[test]
    fn a_plan_covers_every_block_once_within_the_budget() {
        for (total, budget) in [
            (1, 10),
            (7, 1000),
            (64, 4_000_000),
            (4097, 3),
            (100_000, 999),
        ] {
            let shards = plan(total, budget);
            assert_eq!(shards.first().unwrap().blocks.start, 0);
            assert_eq!(shards.last().unwrap().blocks.end, total);
            assert!(
                shards
                    .windows(2)
                    .all(|w| w[0].blocks.end == w[1].blocks.start)
            );
            assert!(shards.iter().map(|s| s.budget).sum::<u64>() <= budget);
        }
    }
}
