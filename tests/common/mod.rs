//! Shared test helpers: reference shapes known independently of the
//! solvers (analytic arcs, an elastica solved by shooting, the simulated
//! example in `tests/data/`), a seeded noise source, and backbone errors.
#![allow(dead_code)]

use std::f64::consts::FRAC_PI_2;

use eapshape::{Chain, Point, TipTrack};

/// A reference shape: its backbone as a function of arc length.
pub trait Backbone {
    /// The point at arc length `s` (mm).
    fn at(&self, s: f64) -> Point;
}

/// A circular arc of length `l` from the origin, tangent +y at the base,
/// with signed curvature `kappa` (1/mm; + counter-clockwise).
pub struct Arc {
    pub kappa: f64,
}

impl Backbone for Arc {
    fn at(&self, s: f64) -> Point {
        let k = self.kappa;
        if k.abs() < 1e-12 {
            return Point::new(0.0, s);
        }
        // θ(s) = π/2 + κ s; x = ∫cos θ, y = ∫sin θ.
        Point::new(
            ((FRAC_PI_2 + k * s).sin() - 1.0) / k,
            -(FRAC_PI_2 + k * s).cos() / k,
        )
    }
}

/// A backbone tabulated at equally spaced arc lengths (linear in between).
pub struct Tabulated {
    pub ds: f64,
    pub points: Vec<Point>,
}

impl Backbone for Tabulated {
    fn at(&self, s: f64) -> Point {
        let u = (s / self.ds).clamp(0.0, (self.points.len() - 1) as f64);
        let i = (u.floor() as usize).min(self.points.len() - 2);
        let f = u - i as f64;
        self.points[i] * (1.0 - f) + self.points[i + 1] * f
    }
}

/// An inextensible Kirchhoff elastica, clamped at the origin along +y, with
/// rest curvature `kappa0(s)`, a constant force `force` (N·mm⁻²-scaled:
/// force divided by EI, 1/mm²) at the free end and a uniform distributed
/// load `distributed` (per unit length, over EI: 1/mm³; gravity). Solved by
/// shooting on the clamp moment with RK4 on a fine grid:
///
/// `θ'(s) = κ0(s) + m(s)`, `m' = −(cos θ · F_y(s) − sin θ · F_x(s))`,
/// `m(L) = 0`, where `m` is the bending moment over EI and
/// `F(s) = force + distributed · (L − s)` the load carried at `s`.
pub struct Elastica {
    pub length: f64,
    pub steps: usize,
    pub kappa0: Box<dyn Fn(f64) -> f64>,
    pub force: Point,
    pub distributed: Point,
}

impl Elastica {
    /// Integrates from the clamp with bending moment `m0` at s = 0; returns
    /// (points at every step, moment at the tip).
    fn shoot(&self, m0: f64) -> (Vec<Point>, f64) {
        let h = self.length / self.steps as f64;
        // state: x, y, θ, m
        let rhs = |s: f64, st: [f64; 4]| -> [f64; 4] {
            let (_, _, th, m) = (st[0], st[1], st[2], st[3]);
            let f = self.force + self.distributed * (self.length - s);
            [
                th.cos(),
                th.sin(),
                (self.kappa0)(s) + m,
                -(th.cos() * f.y - th.sin() * f.x),
            ]
        };
        let mut st = [0.0, 0.0, FRAC_PI_2, m0];
        let mut pts = vec![Point::new(0.0, 0.0)];
        for k in 0..self.steps {
            let s = k as f64 * h;
            let k1 = rhs(s, st);
            let add = |a: [f64; 4], b: [f64; 4], c: f64| {
                [
                    a[0] + c * b[0],
                    a[1] + c * b[1],
                    a[2] + c * b[2],
                    a[3] + c * b[3],
                ]
            };
            let k2 = rhs(s + h / 2.0, add(st, k1, h / 2.0));
            let k3 = rhs(s + h / 2.0, add(st, k2, h / 2.0));
            let k4 = rhs(s + h, add(st, k3, h));
            for i in 0..4 {
                st[i] += h / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i]);
            }
            pts.push(Point::new(st[0], st[1]));
        }
        (pts, st[3])
    }

    /// Solves the boundary-value problem (moment zero at the free end).
    pub fn solve(&self) -> Tabulated {
        let (mut a, mut b) = (0.0, 1e-3);
        let (_, mut fa) = self.shoot(a);
        let (_, mut fb) = self.shoot(b);
        for _ in 0..100 {
            if fb.abs() < 1e-13 {
                break;
            }
            let c = b - fb * (b - a) / (fb - fa);
            a = b;
            fa = fb;
            b = c;
            fb = self.shoot(b).1;
        }
        assert!(fb.abs() < 1e-10, "elastica shooting did not converge: {fb}");
        Tabulated {
            ds: self.length / self.steps as f64,
            points: self.shoot(b).0,
        }
    }
}

/// The simulated example with its true shapes, from `tests/data/`.
pub struct Example {
    pub track: TipTrack,
    pub noisy: TipTrack,
    pub truth: Vec<Tabulated>,
}

pub fn data_dir() -> std::path::PathBuf {
    std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/example_taper040")
}

pub fn example() -> Example {
    let dir = data_dir();
    let read = |name: &str| std::fs::read_to_string(dir.join(name)).unwrap();
    let shapes: serde_json::Value = serde_json::from_str(&read("shapes.json")).unwrap();
    let truth = shapes["frames"]
        .as_array()
        .unwrap()
        .iter()
        .map(|f| {
            let pts: Vec<Point> = f["points"]
                .as_array()
                .unwrap()
                .iter()
                .map(|p| Point::new(p[1].as_f64().unwrap(), p[2].as_f64().unwrap()))
                .collect();
            Tabulated {
                ds: 0.5,
                points: pts,
            }
        })
        .collect();
    Example {
        track: TipTrack::parse(&read("track.csv")).unwrap(),
        noisy: TipTrack::parse(&read("track_noisy.csv")).unwrap(),
        truth,
    }
}

/// RMS distance (mm) between the chain's backbone and the truth, over
/// `samples` equally spaced arc lengths.
pub fn backbone_rms(chain: &Chain, theta: &[f64], truth: &dyn Backbone, samples: usize) -> f64 {
    let l = chain.length_mm();
    let sum: f64 = (0..samples)
        .map(|k| {
            let s = l * k as f64 / (samples - 1) as f64;
            (chain.backbone_at(theta, s) - truth.at(s)).norm_squared()
        })
        .sum();
    (sum / samples as f64).sqrt()
}

/// A seeded normal-noise source (SplitMix64 + Box-Muller), so tests with
/// noise are reproducible without a dependency.
pub struct Noise(u64);

impl Noise {
    pub fn new(seed: u64) -> Self {
        Self(seed)
    }

    pub fn uniform(&mut self) -> f64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^= z >> 31;
        (z >> 11) as f64 / (1u64 << 53) as f64
    }

    pub fn normal(&mut self, sigma: f64) -> f64 {
        let u1 = self.uniform().max(1e-300);
        let u2 = self.uniform();
        sigma * (-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()
    }
}

/// A track from the tips of reference shapes at the given times, with
/// optional Gaussian noise.
pub fn track_of(
    times: &[f64],
    shapes: &[&dyn Backbone],
    length: f64,
    noise: Option<(f64, u64)>,
) -> TipTrack {
    let mut rng = noise.map(|(_, seed)| Noise::new(seed));
    let sigma = noise.map_or(0.0, |(s, _)| s);
    let (mut x, mut y) = (Vec::new(), Vec::new());
    for shape in shapes {
        let tip = shape.at(length);
        let (nx, ny) = match rng.as_mut() {
            Some(r) => (r.normal(sigma), r.normal(sigma)),
            None => (0.0, 0.0),
        };
        x.push(tip.x + nx);
        y.push(tip.y + ny);
    }
    TipTrack::new(times.to_vec(), x, y).unwrap()
}

/// The tip of an actuator whose rest curvature tapers linearly to 60 % at
/// the free end (like the shipped simulation) with peak curvature
/// `kappa` (1/mm, clockwise), by forward kinematics of a fine 256-link
/// chain: a reference independent of the solvers' 16-link chains.
pub fn taper_tip(kappa: f64, length: f64) -> Point {
    let fine = Chain::uniform(256, length).unwrap();
    let arms = fine.joint_arms_mm();
    let mut acc = FRAC_PI_2;
    let theta: Vec<f64> = arms
        .iter()
        .enumerate()
        .map(|(j, m)| {
            acc -= kappa * (1.0 - 0.4 * fine.joint_arc_mm(j) / length) * m;
            acc
        })
        .collect();
    fine.tip(&theta)
}

/// A step response of a voltage-driven taper actuator: the peak curvature
/// grows with the voltage (faster than linearly) and settles with a time
/// constant that shortens as the voltage rises, so the tip track is not a
/// polynomial and depends non-linearly on V.
pub fn step_response(voltage: f64, times: &[f64], length: f64) -> TipTrack {
    let k_final = 0.05 * voltage * (0.8 + 0.2 * voltage);
    let tau = 9.0 * (1.0 - 0.35 * voltage);
    let (mut x, mut y) = (Vec::new(), Vec::new());
    for t in times {
        let p = taper_tip(k_final * (1.0 - (-t / tau).exp()), length);
        x.push(p.x);
        y.push(p.y);
    }
    TipTrack::new(times.to_vec(), x, y).unwrap()
}

/// The physical constraints checked apart from the solver's own
/// `FrameConstraints`: every deflection of one sign, its size growing (weakly)
/// from base to tip.
pub fn assert_physical(theta: &[f64], what: &str) {
    let d: Vec<f64> = theta.iter().map(|t| t - FRAC_PI_2).collect();
    let sign = d
        .iter()
        .copied()
        .find(|x| x.abs() > 1e-9)
        .map_or(1.0, f64::signum);
    for i in 0..d.len() {
        assert!(
            sign * d[i] >= -1e-9,
            "{what}: d[{i}] = {} has the wrong sign",
            d[i]
        );
        if i > 0 {
            assert!(
                d[i - 1].abs() <= d[i].abs() + 1e-9,
                "{what}: |d| decreases at {i}: {d:?}"
            );
        }
    }
}

/// The largest difference between two shapes' angles, rad.
pub fn max_apart(a: &[f64], b: &[f64]) -> f64 {
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f64::max)
}
