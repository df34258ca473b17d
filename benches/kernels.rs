//! Criterion benches of the engine's kernels: the batched expression
//! evaluator, the f32 training step's matrix products (matrixmultiply
//! against a plain loop, and the gemm crate against matrixmultiply on the
//! products of a 2×64 and a 4×200 step: the measurements behind choosing
//! the crates), and the
//! sound batched interval enclosure of a 2×64 network.
//! `cargo bench --bench kernels`.

use std::collections::BTreeMap;

use cbc_transfer::engine::expr::{Program, Scratch};
use cbc_transfer::engine::nn::mlp::{EncloseWs, Layer, Mlp};
use cbc_transfer::engine::num::gemm::sgemm;
use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use rand::{Rng, SeedableRng};

fn pendulum_program() -> Program {
    let params: BTreeMap<String, f64> = [("tau", 0.01), ("g", 9.8), ("l", 1.5), ("m", 1.5)]
        .into_iter()
        .map(|(k, v)| (k.to_string(), v))
        .collect();
    Program::compile(
        &[
            "x1 + tau*x2".into(),
            "x2 + g*tau/l*sin(x1 + u1/(m*l^2))".into(),
        ],
        &["x1".into(), "x2".into(), "u1".into()],
        &params,
    )
    .expect("compiles")
}

fn expressions(c: &mut Criterion) {
    let program = pendulum_program();
    let n = 4096;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
    let cols: Vec<Vec<f64>> = (0..3)
        .map(|_| (0..n).map(|_| rng.random_range(-0.7..0.7)).collect())
        .collect();
    let xs: Vec<&[f64]> = cols.iter().map(|c| c.as_slice()).collect();
    let mut out = vec![vec![0.0; n]; 2];
    let mut jac = vec![vec![0.0; n]; 2];
    let mut scratch = Scratch::new();
    let mut g = c.benchmark_group("expressions");
    g.throughput(Throughput::Elements(n as u64));
    g.bench_function("pendulum eval_batch f64", |b| {
        b.iter(|| {
            let mut o: Vec<&mut [f64]> = out.iter_mut().map(|c| c.as_mut_slice()).collect();
            program.eval_batch(&xs, &mut o, &mut scratch);
        })
    });
    g.bench_function("pendulum jacobian_batch d/du f64", |b| {
        b.iter(|| {
            let mut o: Vec<&mut [f64]> = out.iter_mut().map(|c| c.as_mut_slice()).collect();
            let mut j: Vec<&mut [f64]> = jac.iter_mut().map(|c| c.as_mut_slice()).collect();
            program.jacobian_batch(&xs, &[2], &mut o, &mut j, &mut scratch);
        })
    });
    g.finish();
}

fn naive_sgemm(m: usize, k: usize, n: usize, a: &[f32], b: &[f32], c: &mut [f32]) {
    for i in 0..m {
        for j in 0..n {
            let mut s = 0.0;
            for p in 0..k {
                s += a[i * k + p] * b[p * n + j];
            }
            c[i * n + j] = s;
        }
    }
}

/// matrixmultiply's sgemm with the strides of `num::gemm::sgemm`.
#[allow(clippy::too_many_arguments)]
fn matrixmultiply_sgemm(
    (m, k, n): (usize, usize, usize),
    a: &[f32],
    sa: (isize, isize),
    b: &[f32],
    sb: (isize, isize),
    c: &mut [f32],
) {
    assert!(a.len() >= m * k && b.len() >= k * n && c.len() >= m * n);
    // SAFETY: dense m × k, k × n and m × n matrices in the slices, whatever
    // the order of their strides.
    unsafe {
        matrixmultiply::sgemm(
            m,
            k,
            n,
            1.0,
            a.as_ptr(),
            sa.0,
            sa.1,
            b.as_ptr(),
            sb.0,
            sb.1,
            0.0,
            c.as_mut_ptr(),
            n as isize,
            1,
        )
    }
}

fn matmul(c: &mut Criterion) {
    // The hidden layer of a 2×64 network on a batch of 1024, plain loops
    // against a kernel.
    let (m, k, n) = (64, 64, 1024);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(2);
    let a: Vec<f32> = (0..m * k).map(|_| rng.random_range(-1.0..1.0)).collect();
    let b: Vec<f32> = (0..k * n).map(|_| rng.random_range(-1.0..1.0)).collect();
    let mut out = vec![0.0f32; m * n];
    let mut g = c.benchmark_group("sgemm 64x64x1024");
    g.throughput(Throughput::Elements((2 * m * k * n) as u64));
    g.bench_function("matrixmultiply", |bench| {
        bench.iter(|| {
            matrixmultiply_sgemm(
                (m, k, n),
                &a,
                (k as isize, 1),
                &b,
                (n as isize, 1),
                &mut out,
            )
        })
    });
    g.bench_function("plain loops", |bench| {
        bench.iter(|| naive_sgemm(m, k, n, &a, &b, &mut out))
    });
    g.finish();
    // The three products of a training step on one core's half of a batch
    // of 1024, as `nn::network` lays them out (sample-major): the measurement
    // behind training on the gemm crate.
    for width in [64usize, 200] {
        let batch = 512;
        let w: Vec<f32> = (0..width * width)
            .map(|_| rng.random_range(-1.0..1.0))
            .collect();
        let act: Vec<f32> = (0..batch * width)
            .map(|_| rng.random_range(-1.0..1.0))
            .collect();
        let dz: Vec<f32> = (0..batch * width)
            .map(|_| rng.random_range(-1.0..1.0))
            .collect();
        let mut out = vec![0.0f32; batch * width];
        let wi = width as isize;
        type Product<'a> = (
            &'a str,
            (usize, usize, usize),
            &'a [f32],
            (isize, isize),
            &'a [f32],
            (isize, isize),
        );
        let products: [Product; 3] = [
            (
                "forward Z = A·Wᵀ",
                (batch, width, width),
                &act,
                (wi, 1),
                &w,
                (1, wi),
            ),
            (
                "weights dW = dZᵀ·A",
                (width, batch, width),
                &dz,
                (1, wi),
                &act,
                (wi, 1),
            ),
            (
                "inputs dA = dZ·W",
                (batch, width, width),
                &dz,
                (wi, 1),
                &w,
                (wi, 1),
            ),
        ];
        let mut g = c.benchmark_group(format!("training products, width {width}, 512 samples"));
        g.throughput(Throughput::Elements((2 * width * width * batch) as u64));
        for (name, (m, k, n), a, sa, b, sb) in products {
            g.bench_function(format!("{name}, gemm"), |bench| {
                bench.iter(|| sgemm(m, k, n, a, sa, b, sb, 0.0, &mut out))
            });
            g.bench_function(format!("{name}, matrixmultiply"), |bench| {
                bench.iter(|| matrixmultiply_sgemm((m, k, n), a, sa, b, sb, &mut out))
            });
        }
        g.finish();
    }
}

fn enclosure(c: &mut Criterion) {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
    let dims = [2usize, 64, 64, 1];
    let layers = dims
        .windows(2)
        .map(|w| {
            Layer::new(
                w[1],
                w[0],
                (0..w[0] * w[1])
                    .map(|_| rng.random_range(-0.5..0.5))
                    .collect(),
                (0..w[1]).map(|_| rng.random_range(-0.1..0.1)).collect(),
            )
        })
        .collect();
    let mlp = Mlp::new(layers, vec![-10.0], vec![10.0]).expect("a consistent network");
    let batch = 64;
    let centres: Vec<f64> = (0..2 * batch)
        .map(|_| rng.random_range(-0.7..0.7))
        .collect();
    let radii = vec![4.5e-4; 2 * batch];
    let mut ws = EncloseWs::default();
    let mut g = c.benchmark_group("network enclosure");
    g.throughput(Throughput::Elements(batch as u64));
    g.bench_function("2x64 interval forward + Jacobian, 64 boxes", |b| {
        b.iter(|| mlp.enclose_batch(&centres, &radii, batch, &mut ws))
    });
    let (mut a, mut z, mut out) = (Vec::new(), Vec::new(), vec![0.0; batch]);
    g.bench_function("2x64 f64 forward, 64 points", |b| {
        b.iter(|| mlp.eval_batch(&centres, batch, &mut a, &mut z, &mut out))
    });
    g.finish();
}

criterion_group!(benches, expressions, matmul, enclosure);
criterion_main!(benches);
