//! One training step of the score decoder at the released size (embed_dim
//! 1024, pool 8, box_hidden 512, hidden 1024), batch 32, f32, CPU: forward,
//! cross-entropy, backward and Adam.
//!
//! - `from_embeddings`: from raw `[32, 1024, 16, 16]` current and goal
//!   embeddings (normalise, pool, score matrix inside the step): the same work
//!   as the reference's step, to compare with `tools/bench_train.py` on the
//!   same machine;
//! - `from_tokens`: from pooled tokens (the embedding side computed once per dataset
//!   step), the score matrices inside the step;
//! - `from_scores`: what `lastmeter train` runs per step on flex (the score matrices are
//!   computed once per sample before the first epoch: they depend on no weight); `_late`, the
//!   same past Adam's step 16,600, where its bias correction no longer divides;
//! - `from_embeddings_burn`: `from_embeddings` with burn's ops and autodiff
//!   (the path of every other device, and the CPU's before the hand-written
//!   step of `src/train/step.rs`), for the speed-up in the same run.
//!
//! On flex the first two run the CPU fast path (`LASTMETER_CPU_KERNELS=0`
//! switches it off, as for the models).
//!
//! The `machine` group measures what the step is held against: the FMA peak (independent
//! 8-lane fused multiply-adds on every thread of the pool; throughput in flops) and the memory
//! bandwidth of Adam's traffic (three arrays of the released decoder's 13.6 M parameters read
//! and written, as Adam's parameter and moments are each step; throughput in bytes).

use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use rayon::prelude::*;
use lastmeter::checkpoint::{random_file, to_device, to_host};
use lastmeter::models::decoder::DecoderConfig;
use lastmeter::train::adam::Adam;
use lastmeter::train::model::{self, Params};
use lastmeter::nn::cpu::View;
use lastmeter::train::step::HostStep;
use lastmeter::train::trainer::{train_step_burn, train_step_on};
use burn::tensor::Tensor;

const B: usize = 32;

fn bench(c: &mut Criterion) {
    let device = lastmeter::device::parse("cpu").unwrap();
    let config = DecoderConfig::released();
    let mut params = Params::init(config, 0, &device).unwrap();
    let mut adam = Adam::new(&params, 1e-4);
    let shape = [B, 1024, 16, 16];
    let mut f = random_file(&[("c".into(), shape.to_vec()), ("g".into(), shape.to_vec())], 1, 1.0);
    let cur = to_device(f.take_f32("c", &shape).unwrap(), shape, &device);
    let goal = to_device(f.take_f32("g", &shape).unwrap(), shape, &device);
    let boxes: Vec<f32> = (0..B * 8).map(|i| (100 + (i * 37) % 700) as f32).collect();
    let boxes = to_device(boxes, [B, 8], &device);
    let labels: Vec<[u8; 3]> = (0..B).map(|i| [(i % 3) as u8, ((i / 3) % 3) as u8, ((i / 9) % 3) as u8]).collect();
    let p = config.pool_size;
    // On AVX2 + FMA, what `lastmeter train` holds for a whole run: the parameters and moments
    // tiled once (elsewhere the row-major step).
    let mut host = HostStep::new(&params, &adam).ok();
    let mut step = |params: &mut Params, adam: &mut Adam, scores: Tensor<2>| match &mut host {
        Some(h) => {
            let (b, s) = (View::of(boxes.clone()), View::of(scores));
            h.step(adam, b.data(), s.data(), &labels).unwrap()
        }
        None => train_step_on(params, adam, boxes.clone(), scores, &labels).unwrap(),
    };
    let mut g = c.benchmark_group("train_step");
    g.sample_size(20);
    g.bench_function("released_b32_from_embeddings", |b| {
        b.iter(|| {
            let scores = model::scores(model::tokens(cur.clone(), p), model::tokens(goal.clone(), p));
            step(&mut params, &mut adam, scores)
        })
    });
    let (tc, tg) = (model::tokens(cur.clone(), p), model::tokens(goal.clone(), p));
    g.bench_function("released_b32_from_tokens", |b| b.iter(|| step(&mut params, &mut adam, model::scores(tc.clone(), tg.clone()))));
    // What `lastmeter train` runs per step on flex: the score matrices are computed once per
    // sample before the first epoch.
    let scores = model::scores(tc.clone(), tg.clone());
    g.bench_function("released_b32_from_scores", |b| b.iter(|| step(&mut params, &mut adam, scores.clone())));
    // The same late in a run: from Adam's step ~16,600 on its bias correction `sqrt(1 -
    // beta2^t)` is 1.0 in f32, and the update skips that division (the same bits).
    let mut late = adam.clone();
    late.step = late.step.max(20_000);
    g.bench_function("released_b32_from_scores_late", |b| b.iter(|| step(&mut params, &mut late, scores.clone())));
    g.bench_function("released_b32_from_embeddings_burn", |b| {
        b.iter(|| {
            let scores = model::scores_burn(model::tokens_burn(cur.clone(), p), model::tokens_burn(goal.clone(), p));
            let out = train_step_burn(&mut params, &mut adam, boxes.clone(), scores, &labels).unwrap();
            (out, to_host(params.tensors[13].clone()).unwrap())
        })
    });
    g.finish();
}

/// FMAs per thread per timed iteration, in chains of 12 independent accumulators.
const FMA_ITERS: usize = 1 << 20;

/// `FMA_ITERS` rounds of 12 independent 8-lane FMAs; returns a value the optimiser must keep.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn fma_chains(seed: f32) -> f32 {
    use std::arch::x86_64::*;
    let (a, b) = (_mm256_set1_ps(0.999_999), _mm256_set1_ps(1e-7));
    let mut acc = [_mm256_set1_ps(seed); 12];
    for _ in 0..FMA_ITERS {
        for v in acc.iter_mut() {
            *v = _mm256_fmadd_ps(*v, a, b);
        }
    }
    let mut s = _mm256_setzero_ps();
    for v in acc {
        s = _mm256_add_ps(s, v);
    }
    let mut out = [0f32; 8];
    // SAFETY: `out` holds 8 floats.
    unsafe { _mm256_storeu_ps(out.as_mut_ptr(), s) };
    out.iter().sum()
}

fn machine(c: &mut Criterion) {
    let threads = rayon::current_num_threads();
    let mut g = c.benchmark_group("machine");
    g.sample_size(20);
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
        g.throughput(Throughput::Elements((threads * FMA_ITERS * 12 * 16) as u64));
        g.bench_function(format!("fma_peak_avx2_{threads}_threads"), |b| {
            // SAFETY: the CPU has AVX2 and FMA (checked above).
            b.iter(|| (0..threads).into_par_iter().map(|i| unsafe { fma_chains(i as f32) }).sum::<f32>())
        });
    }
    let n = Params::tensor_shapes(&DecoderConfig::released()).iter().map(|s| s[0] * s[1]).sum::<usize>();
    let (mut p, mut m, mut v) = (vec![1f32; n], vec![0.5f32; n], vec![0.25f32; n]);
    g.throughput(Throughput::Bytes((n * 4 * 6) as u64));
    g.bench_function("adam_traffic_3_arrays_read_write", |b| {
        b.iter(|| {
            p.par_chunks_mut(1 << 16).zip(m.par_chunks_mut(1 << 16)).zip(v.par_chunks_mut(1 << 16)).for_each(|((p, m), v)| {
                for i in 0..p.len() {
                    m[i] = m[i] * 0.9 + 0.1;
                    v[i] = v[i] * 0.999 + 0.001;
                    p[i] -= 1e-6 * m[i] / (v[i] + 1e-8);
                }
            })
        })
    });
    g.finish();
}

/// The thin-batch kernels of `nn::cpu::thin` alone on the released decoder's layer shapes (the
/// trunk's widest, `[32, 8192] x [8192, 1024]` with dX of its box half; a hidden layer,
/// `[32, 1024] x [1024, 1024]`; the box MLP's second, `[32, 512] x [512, 4096]`), the weight
/// tiled, in flops: the forward, and the backward (dX, dW, and Adam's update of the weight and
/// its moments in place), beside the `gemm` crate's forward on the widest (row-major).
fn layers(c: &mut Criterion) {
    use lastmeter::nn::cpu::{strided, thin};
    if !thin::available() {
        return;
    }
    for (k, n, dx_rows) in [(8192, 1024, 4096), (1024, 1024, 1024), (512, 4096, 512)] {
        let m = B;
        let layout = thin::Tiled { k, n };
        let x: Vec<f32> = (0..m * k).map(|i| ((i * 7919) % 1000) as f32 * 1e-3 - 0.5).collect();
        let dy: Vec<f32> = (0..m * n).map(|i| ((i * 104_729) % 1000) as f32 * 1e-6 - 5e-4).collect();
        let w: Vec<f32> = (0..k * n).map(|i| ((i * 15_485_863) % 1000) as f32 * 1e-5 - 5e-3).collect();
        let mut wt = layout.tile(&w);
        let (mut wm, mut wv) = (vec![0f32; layout.len()], vec![0f32; layout.len()]);
        let bias = vec![0.1f32; n];
        let mut y = vec![0f32; m * n];
        let mut dx = vec![0f32; m * dx_rows];
        let consts = lastmeter::train::adam::adam_consts(1e-4, 1);
        let mut g = c.benchmark_group(format!("layer_{m}x{k}x{n}"));
        g.sample_size(20);
        g.throughput(Throughput::Elements((2 * m * k * n) as u64));
        g.bench_function("thin_forward", |b| b.iter(|| thin::forward(&x, m, &wt, layout, &bias, &mut y)));
        if k == 8192 {
            g.bench_function("gemm_crate_forward", |b| {
                b.iter(|| strided::matmul(m, n, k, strided::Mat::rows(&x, k), strided::Mat::rows(&w, n), &mut y, n, false, true))
            });
        }
        g.throughput(Throughput::Elements((2 * m * k * n + 2 * m * dx_rows * n) as u64));
        g.bench_function("thin_backward_with_adam", |b| {
            b.iter(|| thin::backward(&x, &dy, m, &mut wt, layout, &mut dx, dx_rows, thin::Update::Adam { m: &mut wm, v: &mut wv, consts }))
        });
        g.finish();
    }
}

criterion_group!(benches, bench, machine, layers);
criterion_main!(benches);
