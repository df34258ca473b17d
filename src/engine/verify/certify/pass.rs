//! The local pass as a whole: the top-level blocks, the shards of its plan
//! (here or through a `ShardRunner`), and a pass over sampled cells.

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};

use rayon::prelude::*;

use crate::engine::nn::mlp::Mlp;
use crate::engine::verify::shard::{Shard, ShardRunner, ShardedPass, merge_shards, plan};

use super::Certifier;
use super::decision::Task;
use super::result::LocalResult;
use super::tasks::Pass;

/// How the grid is cut into top-level blocks of `side` cells per dimension.
struct TopBlocks {
    per_dim: Vec<u64>,
    side: u64,
    total: u64,
}

// Bisections below cell size one local pass may make (the cost model counts
// the leaves tightening keeps from a third of it).
use crate::engine::model::job::SPLIT_BUDGET;
/// The weight count of a 2×64 network on a 4-D state with 2 inputs.
const REFERENCE_WEIGHTS: u64 = 4 * 64 + 64 * 64 + 64 * 2;

impl<'a> Certifier<'a> {
    /// The top-level blocks: aligned blocks of up to `2^k` cells per
    /// dimension, with `k` chosen so that there are enough blocks to keep the
    /// cores busy. They are numbered, never listed: [`Self::top_block`]
    /// builds one from its number.
    fn top_block_layout(&self) -> TopBlocks {
        let min_count = *self.grid.counts.iter().min().unwrap_or(&1);
        let mut k = 0u32;
        // A simulated target starts at cells: the centre pass has simulated
        // every relevant cell centre already (verify::target reuses those
        // answers), while a block's centre would be one more state each.
        let simulated = self.target.known().is_none();
        while !simulated && k < 5 && (min_count >> (k + 1)) >= 8 {
            k += 1;
        }
        let side = 1u64 << k;
        let per_dim: Vec<u64> = self.grid.counts.iter().map(|c| c.div_ceil(side)).collect();
        TopBlocks {
            total: per_dim.iter().product(),
            side,
            per_dim,
        }
    }

    fn top_block(&self, layout: &TopBlocks, mut number: u64) -> Task {
        let n = self.job.n();
        let (mut lo, mut hi) = (vec![0u64; n], vec![0u64; n]);
        for j in 0..n {
            let i = number % layout.per_dim[j];
            number /= layout.per_dim[j];
            lo[j] = i * layout.side;
            hi[j] = ((i + 1) * layout.side).min(self.grid.counts[j]) - 1;
        }
        Task {
            lo_idx: lo,
            hi_idx: hi,
            sub: None,
        }
    }

    /// The splits a local pass of `khat` may make (see [`SPLIT_BUDGET`]).
    pub fn split_budget(khat: &Mlp) -> u64 {
        let weights: u64 = khat.layers().iter().map(|l| (l.rows * l.cols) as u64).sum();
        (SPLIT_BUDGET * REFERENCE_WEIGHTS / weights.max(1)).clamp(1000, SPLIT_BUDGET)
    }

    /// The full local pass over `R`; `progress` receives the fraction of
    /// top-level blocks done. It runs as the shards of `shard_plan`, each
    /// with its own share of the split budget, here or (through
    /// [`Self::shards`]) wherever a runner sends them: the merged result is
    /// the same either way (see `verify::shard`).
    pub fn local_pass(
        &self,
        khat: &Mlp,
        stop_at_failure: bool,
        cancel: &AtomicBool,
        progress: &(dyn Fn(f64) + Sync),
    ) -> LocalResult {
        self.run_plan(khat, stop_at_failure, cancel, progress)
    }

    /// The local pass over the top-level blocks of one shard, with the
    /// shard's split budget; `done` receives each chunk's block count.
    fn local_blocks(
        &self,
        khat: &Mlp,
        shard: &Shard,
        stop: Option<&AtomicBool>,
        cancel: &AtomicBool,
        done: &(dyn Fn(u64) + Sync),
    ) -> LocalResult {
        let splits = AtomicU64::new(0);
        let pass = Pass {
            stop,
            cancel,
            splits: &splits,
            budget: shard.budget,
            map: true,
            results: Default::default(),
        };
        // Tasks start with many blocks so that batches of boxes stay full;
        // a chunk's blocks are built when it starts, so the blocks of the
        // whole grid never exist at once.
        let layout = self.top_block_layout();
        let chunk = 4 * self.batch as u64;
        let blocks = shard.blocks.clone();
        (0..(blocks.end - blocks.start).div_ceil(chunk))
            .into_par_iter()
            .for_each(|c| {
                let first = blocks.start + c * chunk;
                let numbers = first..(first + chunk).min(blocks.end);
                let count = numbers.end - numbers.start;
                let tasks = numbers.map(|k| self.top_block(&layout, k)).collect();
                rayon::scope(|scope| self.run_tasks(khat, tasks, &pass, scope));
                done(count);
            });
        let mut result = pass.result();
        result.prune_leaves();
        result
    }

    /// The local bound on a sample of cells (indices of the ε grid).
    /// Stops at the first failed leaf (the answer is then "does not pass").
    pub fn local_on_cells(&self, khat: &Mlp, cells: &[u64], cancel: &AtomicBool) -> LocalResult {
        let n = self.job.n();
        let stop = AtomicBool::new(false);
        let splits = AtomicU64::new(0);
        let pass = Pass {
            stop: Some(&stop),
            cancel,
            splits: &splits,
            budget: Self::split_budget(khat),
            map: false,
            results: Default::default(),
        };
        cells.par_chunks(self.batch).for_each(|chunk| {
            let tasks = chunk
                .iter()
                .map(|c| {
                    let mut idx = vec![0; n];
                    self.grid.index(*c, &mut idx);
                    Task {
                        lo_idx: idx.clone(),
                        hi_idx: idx,
                        sub: None,
                    }
                })
                .collect();
            rayon::scope(|scope| self.run_tasks(khat, tasks, &pass, scope));
        });
        pass.result()
    }

    /// The shards of this certifier's local pass of `khat`.
    pub fn shard_plan(&self, khat: &Mlp) -> Vec<Shard> {
        plan(self.top_block_layout().total, Certifier::split_budget(khat))
    }

    /// The full local pass as the shards of its plan, here or (through
    /// the certifier's runner) wherever the runner sends them.
    fn run_plan(
        &self,
        khat: &Mlp,
        stop_at_failure: bool,
        cancel: &AtomicBool,
        progress: &(dyn Fn(f64) + Sync),
    ) -> LocalResult {
        let plan = self.shard_plan(khat);
        let stop = AtomicBool::new(false);
        let done = AtomicU64::new(0);
        let total = plan.last().map_or(0, |s| s.blocks.end);
        let local = |shard: &Shard| {
            let stop = stop_at_failure.then_some(&stop);
            self.local_blocks(khat, shard, stop, cancel, &|count| {
                let finished = done.fetch_add(count, Ordering::Relaxed) + count;
                progress(finished as f64 / total.max(1) as f64);
            })
        };
        let pass = ShardedPass {
            khat,
            plan: &plan,
            stop_at_failure,
        };
        let sharded = self
            .shards
            .filter(|_| self.target.known().is_some())
            .and_then(|runner| runner.run(&pass, &local));
        let results =
            sharded.unwrap_or_else(|| plan.par_iter().map(|s| (s.clone(), local(s))).collect());
        let mut merged = merge_shards(&plan, results);
        merged.check_cover(self.grid.total());
        merged
    }

    /// The local pass over one shard, as another process asks for it.
    pub fn certify_shard(
        &self,
        khat: &Mlp,
        shard: &Shard,
        stop_at_failure: bool,
        cancel: &AtomicBool,
    ) -> LocalResult {
        let stop = AtomicBool::new(false);
        let stop = stop_at_failure.then_some(&stop);
        self.local_blocks(khat, shard, stop, cancel, &|_| {})
    }

    /// This certifier with its full local passes run through `runner`.
    pub fn with_shards(mut self, runner: Option<&'a dyn ShardRunner>) -> Certifier<'a> {
        self.shards = runner;
        self
    }
}
