//! Per-step latency of the whole pipeline at the real model sizes (seeded random
//! weights; the bundled photographs), on CPU: warm (current views only, the goal
//! computed once) and cold (goal + current, what the reference does every
//! step). Before timing, one run's per-stage breakdown is printed.
//!
//! `tools/bench_torch.py --case step_reference --case step_cached` times the same in PyTorch.

use std::path::Path;

use criterion::{Criterion, SamplingMode, criterion_group, criterion_main};
use lastmeter::pipeline::{Models, Policy, PolicyConfig, ViewSet};

fn views(set: &str) -> ViewSet {
    ViewSet::from_dir(Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/e2e/views").join(set)).unwrap()
}

fn bench(c: &mut Criterion) {
    let device = lastmeter::device::parse("cpu").unwrap();
    let mut policy = Policy::new(Models::random_real(0, &device).unwrap(), PolicyConfig::default());
    let (goal, current) = (views("goal"), views("moved"));
    let g = policy.set_goal(&goal, "chair").unwrap();
    eprintln!("goal stages (ms): {}", g.timings.to_json());
    let out = policy.step(&current).unwrap();
    eprintln!("warm step stages (ms): {} (views encoded {:?})", out.timings.to_json(), out.current.views_encoded);

    let mut g = c.benchmark_group("step");
    g.sample_size(10).sampling_mode(SamplingMode::Flat);
    g.bench_function("real_size_warm_current_only", |b| b.iter(|| policy.step(&current).unwrap()));
    g.bench_function("real_size_cold_goal_and_current", |b| {
        b.iter(|| {
            policy.set_goal(&goal, "chair").unwrap();
            policy.step(&current).unwrap()
        })
    });
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
