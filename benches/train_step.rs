//! One training step of the score decoder at the released size (embed_dim
//! 1024, pool 8, box_hidden 512, hidden 1024), batch 32, f32, CPU: forward,
//! cross-entropy, backward and Adam.
//!
//! - `from_embeddings`: from raw `[32, 1024, 16, 16]` current and goal
//!   embeddings (normalise, pool, score matrix inside the step): the same work
//!   as the reference's step, to compare with `tools/bench_train.py` on the
//!   same machine;
//! - `from_tokens`: what `lastmeter train` runs per step (the embedding side is
//!   computed once per dataset step, so a step starts from pooled tokens);
//! - `from_embeddings_burn`: `from_embeddings` with burn's ops and autodiff
//!   (the path of every other device, and the CPU's before the hand-written
//!   step of `src/train/cpu.rs`), for the speed-up in the same run.
//!
//! On flex the first two run the CPU fast path (`LASTMETER_CPU_KERNELS=0`
//! switches it off, as for the models).

use criterion::{Criterion, criterion_group, criterion_main};
use lastmeter::checkpoint::{random_file, to_device, to_host};
use lastmeter::models::decoder::DecoderConfig;
use lastmeter::train::model::{self, Adam, Params};
use lastmeter::train::trainer::{train_step_burn, train_step_on};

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
    let mut g = c.benchmark_group("train_step");
    g.sample_size(20);
    g.bench_function("released_b32_from_embeddings", |b| {
        b.iter(|| {
            let scores = model::scores(model::tokens(cur.clone(), p), model::tokens(goal.clone(), p));
            let out = train_step_on(&mut params, &mut adam, boxes.clone(), scores, &labels).unwrap();
            // The updated weights read back: the whole step has run.
            (out, to_host(params.tensors[13].clone()).unwrap())
        })
    });
    let (tc, tg) = (model::tokens(cur.clone(), p), model::tokens(goal.clone(), p));
    g.bench_function("released_b32_from_tokens", |b| {
        b.iter(|| {
            let scores = model::scores(tc.clone(), tg.clone());
            let out = train_step_on(&mut params, &mut adam, boxes.clone(), scores, &labels).unwrap();
            (out, to_host(params.tensors[13].clone()).unwrap())
        })
    });
    g.bench_function("released_b32_from_embeddings_burn", |b| {
        b.iter(|| {
            let scores = model::scores_burn(model::tokens_burn(cur.clone(), p), model::tokens_burn(goal.clone(), p));
            let out = train_step_burn(&mut params, &mut adam, boxes.clone(), scores, &labels).unwrap();
            (out, to_host(params.tensors[13].clone()).unwrap())
        })
    });
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
