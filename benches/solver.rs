#![allow(missing_docs)] // criterion_group! generates undocumented items.
//! Solver benchmarks (criterion): `cargo bench --bench solver`.
//!
//! - `frame/angleopt-16-warm`: one warm-started 16-link AngleOPT frame;
//! - `track/81` and `track/900`, `track/9000`: whole tracks (the shipped
//!   40 s example at 2 Hz; 30 s and 5 min of a periodically actuated
//!   actuator at 30 fps), for the cost per frame and its growth with frames;
//! - `links/N`: the 81-frame example on chains of 8..128 links;
//! - `frame/angleopt-16-general`: the same warm frame on the general SQP
//!   path, for the fast path's speed-up as a ratio in one run;
//! - `frame/angleopt-16-beyond-reach*`, `frame/angleopt-16-just-inside-reach*`,
//!   `frame/angleopt-16-beyond-bounds*`: tips no admissible shape reaches
//!   (beyond the chain's length; within it, below the straight chain's
//!   tip; beyond it, 1/30 s after a bent frame, so that the adaptive
//!   bounds keep the straight chain out of reach), by their fast paths and
//!   by the general path;
//! - `result-9000/*`: storing and loading a 9,000-frame job's result.

use std::hint::black_box;
use std::ops::ControlFlow;

use criterion::{criterion_group, criterion_main, BatchSize, Criterion, Throughput};
use eapshape::job::{JobInput, SolvedJob};
use eapshape::solver::{solve_track, AngleOpt, AngleOptOptions, Method, SolveOptions};
use eapshape::storage::codec;
use eapshape::{Chain, Point, TipTrack};

fn example() -> TipTrack {
    let path = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/tests/data/example_taper040/track.csv"
    );
    TipTrack::parse(&std::fs::read_to_string(path).unwrap()).unwrap()
}

/// A 30 fps track of an actuator driven by a slow periodic voltage: its
/// rest curvature tapers along the length and swings between 10 % and
/// 100 % of its peak every 20 s. Tips come from a fine 256-link chain, so
/// the shapes are not in AngleOPT's own family.
fn periodic_track(frames: usize) -> TipTrack {
    let fine = Chain::uniform(256, 20.0).unwrap();
    let arms = fine.joint_arms_mm();
    let (mut t, mut x, mut y) = (Vec::new(), Vec::new(), Vec::new());
    for k in 0..frames {
        let time = k as f64 / 30.0;
        let level = 0.55 - 0.45 * (2.0 * std::f64::consts::PI * time / 20.0).cos();
        let mut theta = Vec::with_capacity(256);
        let mut acc = std::f64::consts::FRAC_PI_2;
        for (j, m) in arms.iter().enumerate() {
            let s = fine.joint_arc_mm(j);
            acc -= 0.04 * level * (1.0 - 0.4 * s / 20.0) * m;
            theta.push(acc);
        }
        let tip = fine.tip(&theta);
        t.push(time);
        x.push(tip.x);
        y.push(tip.y);
    }
    TipTrack::new(t, x, y).unwrap()
}

fn solve(chain: &Chain, track: &TipTrack, options: &SolveOptions) -> usize {
    solve_track(chain, track, options, |_| ControlFlow::Continue(()))
        .unwrap()
        .frames
        .len()
}

/// Which tip a `frame/…` benchmark solves.
#[derive(Clone, Copy, PartialEq)]
enum Target {
    /// The example's frame 41, from the state after frame 40.
    Warm,
    /// Frame 41's direction, 0.03 mm beyond the chain's length.
    Beyond,
    /// A given tip, as a track's first frame.
    At(Point),
    /// 1/30 s after a first frame bent clockwise to 0.6 rad along an arc,
    /// that tip's direction 0.05 mm beyond the chain's length.
    BeyondBounds,
}

fn frame(c: &mut Criterion) {
    let chain = Chain::uniform(16, 20.0).unwrap();
    let track = example();
    let mut group = c.benchmark_group("frame");
    // The example's frame 41, and the same direction 0.03 mm beyond reach
    // (a noisy tip near the straight pose): by the straight chain's fast
    // path, and by the general path. Then a noisy tip just below the
    // straight one and a little to the side, inside the circle of the
    // last link (none of the shapes bent one way reaches it), as a first
    // frame: by the last link's fast path, and by the general path.
    let inside = Target::At(Point::new(0.039569, 19.955636));
    for (name, fast_path, which) in [
        ("angleopt-16-warm", true, Target::Warm),
        ("angleopt-16-general", false, Target::Warm),
        ("angleopt-16-beyond-reach", true, Target::Beyond),
        ("angleopt-16-beyond-reach-general", false, Target::Beyond),
        ("angleopt-16-just-inside-reach", true, inside),
        ("angleopt-16-just-inside-reach-general", false, inside),
        ("angleopt-16-beyond-bounds", true, Target::BeyondBounds),
        (
            "angleopt-16-beyond-bounds-general",
            false,
            Target::BeyondBounds,
        ),
    ] {
        let options = AngleOptOptions {
            fast_path,
            ..AngleOptOptions::default()
        };
        let (solver, t, target) = match which {
            // Solve up to frame 40, then time frame 41 from that warm state.
            Target::Warm | Target::Beyond => {
                let mut solver = AngleOpt::new(&chain, &options).unwrap();
                for k in 0..41 {
                    solver.solve_frame(track.times()[k], track.point(k));
                }
                let (t, mut target) = (track.times()[41], track.point(41));
                if which == Target::Beyond {
                    target *= (chain.length_mm() + 0.03) / target.norm();
                }
                (solver, t, target)
            }
            Target::At(target) => (AngleOpt::new(&chain, &options).unwrap(), 0.0, target),
            Target::BeyondBounds => {
                let mut solver = AngleOpt::new(&chain, &options).unwrap();
                let length = chain.length_mm();
                let kappa = -0.6 / length;
                let (s, c) = (std::f64::consts::FRAC_PI_2 + kappa * length).sin_cos();
                let tip = Point::new((s - 1.0) / kappa, -c / kappa);
                solver.solve_frame(0.0, tip);
                let target = tip * ((length + 0.05) / tip.norm());
                (solver, 1.0 / 30.0, target)
            }
        };
        group.bench_function(name, |b| {
            b.iter_batched(
                || solver.clone(),
                |mut s| black_box(s.solve_frame(t, target)),
                BatchSize::SmallInput,
            )
        });
    }
    group.finish();
}

fn tracks(c: &mut Criterion) {
    let chain = Chain::uniform(16, 20.0).unwrap();
    let mut group = c.benchmark_group("track");
    group.sample_size(10);
    for method in [Method::AngleOpt, Method::Track] {
        let options = SolveOptions {
            method,
            ..SolveOptions::default()
        };
        for (name, track) in [
            ("81", example()),
            ("900", periodic_track(900)),
            ("9000", periodic_track(9000)),
            ("9000-noisy", noisy(&periodic_track(9000))),
        ] {
            group.throughput(Throughput::Elements(track.len() as u64));
            group.bench_function(format!("{method}-{name}"), |b| {
                b.iter(|| solve(&chain, black_box(&track), &options))
            });
        }
    }
    group.finish();
}

/// The track with seeded Gaussian noise of 0.05 mm on x and y.
fn noisy(track: &TipTrack) -> TipTrack {
    let mut state = 7u64;
    let mut normal = move || {
        let mut u = || {
            state = state.wrapping_add(0x9E37_79B9_7F4A_7C15);
            let mut z = state;
            z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
            z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
            ((z ^ (z >> 31)) >> 11) as f64 / (1u64 << 53) as f64
        };
        let (a, b) = (u().max(1e-300), u());
        0.05 * (-2.0 * a.ln()).sqrt() * (2.0 * std::f64::consts::PI * b).cos()
    };
    let x = track.xs().iter().map(|v| v + normal()).collect();
    let y = track.ys().iter().map(|v| v + normal()).collect();
    TipTrack::new(track.times().to_vec(), x, y).unwrap()
}

fn links(c: &mut Criterion) {
    let track = example();
    let options = SolveOptions {
        method: Method::AngleOpt,
        ..SolveOptions::default()
    };
    let mut group = c.benchmark_group("links");
    for n in [8, 16, 32, 64, 128] {
        let chain = Chain::uniform(n, 20.0).unwrap();
        group.throughput(Throughput::Elements(track.len() as u64));
        group.bench_function(n.to_string(), |b| {
            b.iter(|| solve(&chain, black_box(&track), &options))
        });
    }
    group.finish();
}

/// Storing and loading a 9,000-frame result: encode the stored form,
/// decode it and rebuild the full report.
fn results(c: &mut Criterion) {
    let chain = Chain::uniform(16, 20.0).unwrap();
    let track = periodic_track(9000);
    let options = SolveOptions::default();
    let solution = solve_track(&chain, &track, &options, |_| ControlFlow::Continue(())).unwrap();
    let solved = SolvedJob {
        input: JobInput {
            chain,
            track,
            tip_rates: None,
        },
        solution,
    };
    let whole = codec::encode_whole(&solved);
    let chunked = codec::encode(&solved);
    let codec::Opened::Chunked { header, .. } =
        codec::open(codec::FORMAT, &chunked.header).unwrap()
    else {
        unreachable!()
    };
    let chunks: Vec<Vec<u8>> = chunked.chunks.iter().map(|c| c.2.clone()).collect();
    let mut group = c.benchmark_group("result-9000");
    group.sample_size(20);
    group.bench_function("encode", |b| b.iter(|| codec::encode(black_box(&solved))));
    group.bench_function("decode+report (stored whole)", |b| {
        b.iter(|| codec::decode(black_box(&whole)).unwrap().report())
    });
    group.bench_function("decode+report (from chunks)", |b| {
        b.iter(|| {
            codec::decode_window(&header, black_box(&chunks), 0..9_000)
                .unwrap()
                .report()
        })
    });
    group.finish();
}

criterion_group! {
    name = benches;
    config = Criterion::default();
    targets = frame, tracks, links, results
}
criterion_main!(benches);
