//! Criterion bench of the estimator step (predict + full update + adaptive Q) on the
//! deterministic synthetic stream that `boxtrack bench` times too
//! (`estimator::synthetic::bench_stream`). `cargo bench --bench estimator`.

use std::time::{Duration, Instant};

use boxtrack::camera::Intrinsics;
use boxtrack::estimator::synthetic::{bench_config, bench_stream, Sample, BENCH_WARMUP_STEPS};
use boxtrack::estimator::{EstimatorConfig, TargetEstimator};
use boxtrack::geometry::CameraMount;
use criterion::{criterion_group, criterion_main, Criterion};

/// Timed steps per warmed-up estimator; longer runs restart (untimed) from a fresh one.
const CHUNK: usize = 10_000;

/// Times `iters` steps: chunks of the stream, each after an untimed warm-up.
fn run(cfg: EstimatorConfig, samples: &[Sample], iters: u64) -> Duration {
    let mut left = iters as usize;
    let mut total = Duration::ZERO;
    while left > 0 {
        let mut est = TargetEstimator::new(cfg, Intrinsics::default(), CameraMount::default()).unwrap();
        let (warm, timed) = samples.split_at(BENCH_WARMUP_STEPS);
        for s in warm {
            est.step(s.t_s, &s.vehicle, s.bbox.as_ref()).unwrap();
        }
        let n = left.min(CHUNK);
        let t0 = Instant::now();
        for s in &timed[..n] {
            criterion::black_box(est.step(s.t_s, &s.vehicle, s.bbox.as_ref()).unwrap());
        }
        total += t0.elapsed();
        left -= n;
    }
    total
}

fn bench(c: &mut Criterion) {
    let samples = bench_stream(BENCH_WARMUP_STEPS + CHUNK, &Intrinsics::default(), &CameraMount::default());
    let mut g = c.benchmark_group("estimator_step");
    for (name, cfg) in [
        ("adaptive_q_n150", bench_config(true, 150)),
        ("constant_q", bench_config(false, 150)),
        ("adaptive_q_n1500", bench_config(true, 1500)),
    ] {
        g.bench_function(name, |b| b.iter_custom(|iters| run(cfg, &samples, iters)));
    }
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
