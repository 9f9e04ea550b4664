#!/usr/bin/env python3
"""The `track` method (and per-frame AngleOPT) on kinds of track the test
suite does not hold, against truth made outside the crate.

Each case is a curvature field kappa(s, t) (1/mm; negative bends towards
+x), integrated exactly here on 4,000 sub-steps per backbone: the truth's
16 joint positions at s = k L / 16 come from that integration, the tips
get Gaussian noise (numpy, seeded) and the odd glitch, and `eapshape
solve` runs on them. The figure is the RMS distance of the reported
joints from the truth's, over every frame but the glitches; a load-free
actuator is exactly such a curvature field, so this is the elastica
truth of tests/numerics without the loads.

Usage (from the repository root):

    cargo build --release
    pip install numpy
    python3 bench/unseen_tracks.py [NAME-FRAGMENT ...]
    BIN=/tmp/old/eapshape python3 bench/unseen_tracks.py glitch

Found (2026-12-21): step-driven tracks read as noise-free and their jumps
taken for glitches; a noise level extrapolated 24-fold on a profile that
changes sign (both fixed, docs/accuracy-history.md). Still poor: a motion
so fast for its frame rate that the smoother interpolates it
(`fast_sine_undersampled`: the noise is not seen, 0.085 mm), a profile
growing from uniform to a distributed load's (`quadratic_grows`, 0.062
mm), a constant non-linear profile at large deflection
(`clean_quadratic_large`, 0.077 mm, per-frame AngleOPT's level).

Found (2026-12-21, fifth session): a 2 mm glitch at the first or last
frame, or two in a row, went unflagged (`glitch_first_frame` 0.081 mm,
`glitch_last_frame` 0.074, `two_glitches_in_a_row` 0.133, on 1,401
frames 0.022; one mid-track 0.024): GCV preferred to interpolate the
whole track, noise and glitches alone. Fixed (0.024, 0.025, 0.023,
0.013 mm; docs/accuracy-history.md),
with `steps_0.1s_at_2fps` (frames caught mid-step, which must stay
motion) guarding the cure; and `three_glitches_in_a_row`, whose middle
glitch the spline had followed once its neighbours were left out (0.058
-> 0.022 mm).

Found (2026-12-21, sixth session): glitches on 15 % of the frames
(`glitches_15pct`, 12 of 81, 2-3 mm) all found by the smoother's passes
and all given back, as the noise's difference estimate, which sets the
scale they are judged at, took them in (noise_mm 0.54): 0.195 mm, worse
than per-frame AngleOPT (0.112). Fixed (0.024 mm, all 12 flagged; with
the passes' own scale taken the same way, 2-3 mm glitches on 25-30 % of
the frames too: 0.16-0.25 -> 0.019-0.027 mm; at 40 % the method breaks
down, 0.21-0.32 mm, nothing found). Still
poor: glitches of 0.4-0.8 mm, 8-17 sigma (`small_glitches_0.3_0.6mm`,
0.046 mm, none kept as outliers): the passes flag them, but a one-step
extrapolation of either side, which must accept the frames beside a step
of the drive, amplifies the noise 4.5-fold and does not refuse a jump
below 1.2 mm at sigma = 0.05 mm. Noise that is not one sigma for the
whole track: a burst of 0.3 mm noise over 5 s (motion blur, say) in a
0.05 mm track (`noise_burst_0.3_for_5s`, 0.03-0.11 mm over noise draws;
bursts of 0.1-0.15 mm 0.013-0.035): the method weighs every frame by
one sigma, and the burst's frames are neither noise at that sigma nor
glitches. Noise growing from 0.02 to 0.1 mm along a track was fine
(0.022 mm).

Found (2026-12-22): tips rounded to whole pixels, and nothing else, read
as noise-free (noise_mm 2e-6) where the tip rests or moves slowly, as the
rounded tip then holds still for frames on end; every pixel step became
an outlier (`pixels_0.2mm` 0.169 mm, 26 outliers; `pixels_0.5mm` 0.266;
`pixels_0.2mm_glitches` 0.098, 20 outliers for 2 glitches). Fixed: the
noise is never below the grid's rounding, step / sqrt(12) (0.041, 0.094,
0.042 mm with the two glitches alone flagged; docs/accuracy-history.md).
Still poor, and beyond what the tips alone can tell: noise correlated
from frame to frame (`correlated_noise_rho0.8` 0.047 mm, `rho0.95`
0.058, noise_mm 0.018 and 0.008: slow noise is motion to any smoother);
noise of 0.08 mm in x and 0.02 in y (`anisotropic_x0.08_y0.02`, 0.036
mm: one sigma for both coordinates).

Found (2026-12-22, second session): `fast_sine_undersampled` was not the
smoother's fault alone. Its noise hidden, the track counted as noise-free
and each shape was conditioned on its noisy tip, as on every drive too
fast for the frame rate. The joint fit's misfit is white there and is now
taken as the noise (docs/accuracy-history.md): `fast_sine_undersampled`
0.085 -> 0.024 mm, `fast_sine_period2.5` 0.107 -> 0.023,
`fast_sine_sigma0.02` 0.035 -> 0.010, `fast_sine_drifting_profile` 0.067 ->
0.028, `fast_quadratic_noisy` 0.060 -> 0.045; clean, and with clean shapes
outside the family at that rate (whose misfit is smooth in the amplitude),
the tips are met exactly as before (`fast_sine_clean`,
`fast_quadratic_clean`). And a drive that jumps to a new random level at
every frame (`random_level_every_frame`: a pseudo-random test signal whose
response is faster than the frame interval) had been averaged away: its
motion is white in time, the smoother took it all for noise (noise_mm 1.7
mm) and the evidence never left that mode, 1.56 mm where per-frame
AngleOPT is at 0.003 clean and 0.138 noisy. Its misfit lies along the tip
path, and the evidence run from each frame's own tip is now tried there:
0.023 mm (noise_mm 0.042); on 1,201 frames, with the weights then chosen
on the whole track, 0.024 (`random_level_1201_frames`). Still poor: such
a drive with a glitch (0.051: the smoother flags nothing at its sigma of
1.7 mm), and with levels of both signs (0.238; 0.024 with
`--no-adaptive`, whose per-frame bounds assume smooth motion).

Found (2026-12-22, third session): `small_glitches_0.3_0.6mm` (0.5-0.75
mm glitches) was the sides' fault alone: the passes flagged all six, and
the quadratic through the three frames on one side of each, noise gain
sqrt(20), explained it as motion. Each side now predicts from the longest
window (3-16 frames) whose quadratic agrees with every shorter window's
(Lepski's rule, docs/accuracy-history.md): 0.0457 -> 0.0250 mm, all six
flagged (over 8 noise draws 0.041 -> 0.019, 46 of 48 flagged);
`rise_0.4s_at_2fps` 0.0195 -> 0.0155 (noise_mm 0.034 -> 0.047),
`anisotropic_x0.08_y0.02` 0.0357 -> 0.0325, `noise_burst_0.3_for_5s`
0.055 -> 0.049 (over 8 draws 0.049 -> 0.047, three draws worse, one
0.031 -> 0.065: the burst's frames are neither noise at one sigma nor
glitches, whatever is flagged), every other kind the same. And
`three_glitches_in_a_row` on other noise draws: none of the three was
flagged on two of 8 (0.11-0.12 mm), as the spline followed the middle
one and then interpolated it alone among frames left out; a frame
between two flagged ones is now flagged with them (8 draws 0.044 ->
0.019 mm, all found). Still poor: the anisotropic noise (0.0395 on the
default draw, 0.025-0.041 on the others): the joint fit is given one
noise level for both coordinates (noise_mm 0.037 against their RMS of
0.058); a sigma per coordinate in the glitch judgement alone, tried,
left the figure at 0.0396.

Added the same session, to try both changes on glitches they were not
made on (start of session -> end): `four_glitches_in_a_row` and
`glitches_every_other_frame` 0.024 either way (all found);
`small_glitches_30fps_sine` (12 glitches of 0.5-1 mm on 1,201 frames)
0.0109 -> 0.0067 mm, none -> all flagged; `glitch_beside_a_step` (a 2 mm
glitch on the frame after a square wave's jump) 0.0265 either way, found.
And `small_glitches_both_ways_flips` (0.6-0.8 mm glitches on a 4 fps
sine swinging +-8 mm): 0.0403 -> 0.0321 mm with one of four flagged, as
the judgement's scale was never below the second-difference estimate,
which the drive's own second differences inflate there (0.071 mm at
sigma = 0.05; it guards step drives, whose passes' median falls to 0.6
sigma); where that estimate is well above the passes' median, the
smoother's own estimates on windows now set the scale: 0.0246, three of
four flagged (`square_wave_at_2fps` 0.0279 -> 0.0290).

Seen over 4 noise draws of every kind (the figures above are the default
draw's), and left for the next session: `quadratic_grows` 0.062 mm on the
default draw but 0.165-0.169 on the other three, where per-frame AngleOPT
is at 0.107-0.117 (`track` worse than the per-frame method);
`fast_sine_drifting_profile` 0.028 and 0.033 on two draws, 0.085 on the
other two, which read as noise-free (noise_mm 0.0000: the joint fit's
misfit did not pass as white noise there) and so are per-frame
AngleOPT's level. As wide as their noise makes them: the noise burst
0.017-0.104, correlated noise at rho = 0.95 0.021-0.059.

Fixed (2026-12-22, fourth session): `quadratic_grows` on those three
draws, 0.165-0.169 -> 0.052-0.063 mm. A transient of the evidence's fixed
point (one Gauss-Newton step a round) had held the profile constant, at
a fit sigma of 0.077 mm against the tips' 0.045; where a fit ends so, it
is run again with the shapes at each round's MAP, and that mode kept on
decisively higher evidence (36 nats there). Every other of the 212 runs
(53 kinds x 4 draws) byte-identical. Also fixed: on the fourth draw the
smoother's noise_mm was 0.028-0.036 mm on rises at 2 frames a second
(`gap_16s`, `large_deflection`, `rise_0.4s_at_2fps`, `late_start_t1000`,
`counter_clockwise`; GCV undersmoothed) where the draw's own RMS is
0.049-0.052; read off the joint fit's white misfit, robustly, where the
two disagree: 0.040-0.052 on four of the five (`counter_clockwise`
0.0364), every backbone unchanged.

Fixed (2026-12-24): `fast_sine_drifting_profile` on draws 3 and 4,
0.085 -> 0.036 and 0.032 mm (noise_mm 0 -> 0.053 and 0.048). The
smoother read the track as noise-free, and the fixed point, started at
the noise-free level, held the profile at a fit sigma of 0.083 mm; a
track read as noise-free now gets the second run too, started at the
fit's sigma (26-32 nats higher there). And the second run starts only
where the held profile's misfit is not white: 15 of the 212 runs instead
of 20, none of the eight drives that jump every frame (their solve
-16 to -30 % in instructions). Every other backbone and noise_mm
unchanged. With each draw's own noise given (`--noise-mm`), the 2.5 s
fast sine and both drives that jump every frame had fallen to one shape
for every frame (2.10, 1.56, 1.47 mm): the run from each frame's own tip
was tried only for an estimated sigma. Now at the given sigma too
(0.023-0.030 mm, the estimated figures). And a misfit the smoother did
not see now counts as noise at a von Neumann ratio of 0.25, not 0.5: a
2.5 s sine in the tests, on one noise draw at 0.48, had read as
noise-free (0.129 mm); 0 of 24 draws here did, and every answer here is
unchanged. With twice the noise given, `random_level_1201_frames` had a
fifth of its frames flagged by the smoother (2.8-3.3 mm); they now keep
their tips where their profile reaches them (0.024). Still poor with a
sigma given 2x off either way: see docs/accuracy-history.md.

Fixed (2026-12-24, later): a sigma given below the track's scatter had
the smoother flag ordinary frames (`glitches_15pct` with half its sigma
given: 71 of 81 flagged, 0.786 mm; `taper_sigma0.2` with 0.025 given:
0.67-1.46 mm, 33-43 outliers); glitches are now judged at the larger of
the given sigma and the track's own, which the report gives as
`track_fit.tips_noise_mm`. Half each draw's sigma given, the 212 runs'
mean 0.0345 -> 0.0259 mm (estimated 0.0257), worst 0.786 -> 0.117. Twice
the sigma given still oversmooths (24 runs over 0.1 mm). And noise that
differs between the axes is weighed by axis (the smoother reads
sigma_y / sigma_x, `track_fit.noise_xy_mm` reports the split):
`anisotropic_x0.08_y0.02` 0.026-0.040 -> 0.014-0.021 mm; three more
anisotropic kinds (224 runs), the mild 0.06 / 0.04 within the gate and
unchanged. And a burst of noise is weighed by its own level
(`track_fit.burst_frames`): `noise_burst_0.3_for_5s` 0.017-0.104 ->
0.017-0.044 mm.

Found (2026-12-25), over twelve noise draws of every kind (seeds 1-12,
672 runs): `fast_sine_drifting_profile` on draw 6 at 0.108 mm (the rest
0.028-0.043), the held profile's misfit read as white at a von Neumann
ratio of 0.52, where white noise on 81 frames gives under 0.72 once in a
thousand. Fixed (0.043; docs/accuracy-history.md), every other run the
same. And `four_glitches_in_a_row` on draws 27 and 35 of 40 (0.070,
0.083 mm, one of the four flagged): the first pass flagged the run's
edges and the next interpolated its middle two. Fixed (0.019, 0.010)
with a gap of up to two frames between flags left out with them;
`noise_burst_0.3_for_5s` draw 1 0.039 -> 0.025 by the same change.

Found (2026-12-25, second session): an actuator curling past half a turn.
With the tip-deflection bound at its default, half a turn, such frames
are met exactly by another shape and come back `ok` (a 4.5 rad curl 1.7
mm from the truth); raised to a full turn (`--max-tip-deflection`, the
`curl_*_full_turn` kinds), clockwise curls were followed (0.021 mm at 4.5
rad) but counter-clockwise ones not at all (10.5 mm at 4.5 rad, 8.3 at
6): `atan2` read the chord of a tip below the clamp's line on the -x side
a full turn off, and the fit started on the other side; at the default
bound the same tracks gave angles of hundreds of radians, status `ok`.
Fixed (0.020 and 0.025 mm; `kinematics::heading_rad`), every other run
the same. Such frames at the default bound (`curl_cw_4.5rad`,
`curl_ccw_4.5rad`) now come back `at_max_deflection`, printed as "at
bound" (2026-12-25, third session).

`BIN=path/to/eapshape` runs another build (to compare two versions on the
same tracks). Not part of the test suite: it needs numpy.
"""

import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

L = 20.0
LINKS = 16
FINE = 4000
BIN = Path(os.environ.get("BIN") or Path(__file__).resolve().parent.parent / "target" / "release" / "eapshape")
OUT = Path("/tmp/eapshape_unseen_tracks")


def joints(kappa, t):
    """The truth's joint positions: heading pi/2 + int_0^s kappa, exactly
    integrated on FINE midpoint sub-steps."""
    ds = L / FINE
    s = (np.arange(FINE) + 0.5) * ds
    k = kappa(s, t) + 0.0 * s
    edges = np.concatenate([[0.0], np.cumsum(k * ds)])
    heading = 0.5 * (edges[:-1] + edges[1:]) + math.pi / 2
    x = np.concatenate([[0.0], np.cumsum(np.cos(heading) * ds)])
    y = np.concatenate([[0.0], np.cumsum(np.sin(heading) * ds)])
    at = (np.arange(LINKS + 1) * FINE) // LINKS
    return np.stack([x[at], y[at]], axis=1)


def case(name, times, kappa, sigma=0.05, glitches=None, seed=1, rho=0.0, pixel_mm=None, args=()):
    """`sigma`: the tip noise (mm), a pair (x, y), or a function of the
    times giving it frame by frame; `rho`: the noise's correlation from one
    frame to the next (AR(1)); `pixel_mm`: the tips then rounded to whole
    pixels of that size about an origin off the clamp, as a tracker that
    reports pixels writes them; `args`: options of `eapshape solve` the
    case is run with, before any other."""
    rng = np.random.default_rng(seed)
    times = np.asarray(times, dtype=float)
    truth = np.array([joints(kappa, t) for t in times])
    tips = truth[:, -1, :].copy()
    white = rng.normal(0.0, 1.0, tips.shape)
    for k in range(1, len(white)):
        white[k] = rho * white[k - 1] + math.sqrt(1.0 - rho * rho) * white[k]
    if callable(sigma):
        tips += white * sigma(times)[:, None]
    else:
        tips += white * np.broadcast_to(np.asarray(sigma, dtype=float), (2,))
    for k, jump in (glitches or {}).items():
        tips[k] += jump
    if pixel_mm:
        origin = np.array([-3.137, 0.071])
        tips = np.round((tips - origin) / pixel_mm) * pixel_mm + origin
    return dict(name=name, times=times, truth=truth, tips=tips, glitches=sorted(glitches or {}),
                args=list(args))


def run(c, *extra):
    OUT.mkdir(exist_ok=True)
    path = OUT / f"{c['name']}.json"
    path.write_text(json.dumps({"t": c["times"].tolist(), "x": c["tips"][:, 0].tolist(),
                                "y": c["tips"][:, 1].tolist()}))
    start = time.perf_counter()
    p = subprocess.run([str(BIN), "solve", str(path), *c["args"], *extra],
                       capture_output=True, text=True)
    wall = time.perf_counter() - start
    if p.returncode != 0:
        return dict(error=p.stderr.strip()[:200])
    report = json.loads(p.stdout)
    got = np.array([f["joints"] for f in report["frames"]])
    keep = [k for k in range(len(got)) if k not in c["glitches"]]
    per_frame = np.sqrt(((got[keep] - c["truth"][keep]) ** 2).sum(-1).mean(-1))
    return dict(rms=float(np.sqrt((per_frame ** 2).mean())), worst=float(per_frame.max()),
                noise=report.get("noise_mm"), method=report["method"], wall_ms=1e3 * wall,
                outliers=[k for k, f in enumerate(report["frames"]) if f["status"] == "outlier"],
                at_bound=report["status_counts"].get("at_max_deflection", 0))


def grid(rate_hz, duration_s, t0=0.0):
    return t0 + np.arange(int(round(duration_s * rate_hz)) + 1) / rate_hz


def rise(t, tau):
    return 1.0 - np.exp(-t / tau)


def u(s):
    return 2.0 * s / L - 1.0


def switched(t, response_s, every_s=10.0, until_s=40.0):
    """A square-wave drive switched on at every_s - 0.1 s, then off, on..."""
    level, sign, at = 0.0, 1.0, every_s - 0.1
    while at < until_s:
        level = level + sign * np.where(t >= at, 1.0 - np.exp(-np.clip(t - at, 0, None) / response_s), 0.0)
        sign, at = -sign, at + every_s
    return level


def cases():
    taper = lambda s, t: -0.045 * rise(t, 8) * (1 - 0.5 * s / L)
    rng = np.random.default_rng(5)
    glitches = {int(k): rng.choice([-1, 1], 2) * rng.uniform(2, 3, 2)
                for k in rng.choice(np.arange(3, 78), 4, replace=False)}
    jittered = np.cumsum(np.concatenate([[0], rng.uniform(0.1, 1.0, 80)]))
    yield from (case(f"taper_sigma{s}", grid(2, 40), taper, sigma=s) for s in (0.0, 0.02, 0.05, 0.1, 0.2))
    yield case("both_ways_profile_flips", grid(4, 40),
               lambda s, t: 0.04 * np.sin(2 * np.pi * t / 10) * (1 + 0.4 * np.sin(2 * np.pi * t / 40) * u(s)))
    yield case("quadratic_grows", grid(2, 40),
               lambda s, t: -0.04 * rise(t, 5) * ((1 - t / 40) + (t / 40) * 3 * (1 - s / L) ** 2))
    yield case("glitches_5pct", grid(2, 40), taper, glitches=glitches)
    yield case("gap_16s", np.concatenate([grid(2, 12), grid(2, 10, 28)]),
               lambda s, t: 0.04 * np.sin(2 * np.pi * t / 16) * (1 - 0.3 * s / L))
    yield case("jittered_steps", jittered, taper)
    yield case("at_rest_bent", grid(2, 30), lambda s, t: -0.03 + 0 * s)
    yield case("at_rest_straight", grid(2, 30), lambda s, t: 0 * s)
    yield case("large_deflection", grid(2, 30), lambda s, t: -0.13 * rise(t, 6) * (1 - 0.2 * s / L))
    yield case("rise_0.4s_at_2fps", grid(2, 30), lambda s, t: -0.045 * rise(t, 0.4) * (1 - 0.3 * s / L))
    yield case("square_wave_at_2fps", grid(2, 39.5), lambda s, t: -0.04 * switched(t, 0.01) * (1 - 0.3 * s / L))
    yield case("square_wave_at_2fps_clean", grid(2, 39.5),
               lambda s, t: -0.04 * switched(t, 0.01) * (1 - 0.3 * s / L), sigma=0.0)
    yield case("steps_0.8s_at_2fps", grid(2, 60), lambda s, t: -0.04 * switched(t, 0.8, 15, 60) * (1 - 0.3 * s / L))
    yield case("fast_sine_undersampled", grid(2, 32), lambda s, t: 0.035 * np.sin(2 * np.pi * t / 4) * (1 - 0.3 * s / L))
    yield case("late_start_t1000", grid(2, 30, 1000.0), lambda s, t: -0.045 * rise(t - 1000, 6) + 0 * s)
    yield case("counter_clockwise", grid(2, 30), lambda s, t: 0.045 * rise(t, 6) * (1 - 0.4 * s / L))
    yield case("glitch_15mm", grid(2, 30), taper, glitches={30: np.array([15.0, -8.0])})
    yield case("30fps_3000_frames", grid(30, 100), lambda s, t: 0.04 * np.sin(2 * np.pi * t / 20) * (1 - 0.4 * s / L))
    yield case("short_14_frames", grid(2, 6.5), taper)
    g = np.array([2.0, -2.0])
    yield case("glitch_first_frame", grid(2, 40), taper, glitches={0: g})
    yield case("glitch_last_frame", grid(2, 40), taper, glitches={80: g})
    yield case("two_glitches_in_a_row", grid(2, 40), taper, glitches={30: g, 31: 1.1 * g})
    yield case("three_glitches_in_a_row", grid(2, 40), taper, glitches={30: g, 31: 1.1 * g, 32: 0.9 * g})
    yield case("two_in_a_row_1401_frames", grid(2, 700),
               lambda s, t: 0.035 * np.sin(2 * np.pi * t / 40) * (1 - 0.3 * s / L),
               glitches={700: g, 701: 1.1 * g})
    yield case("steps_0.1s_at_2fps", grid(2, 39.5), lambda s, t: -0.04 * switched(t, 0.1) * (1 - 0.3 * s / L))
    many = {int(k): rng.choice([-1, 1], 2) * rng.uniform(2, 3, 2)
            for k in rng.choice(np.arange(2, 79), 12, replace=False)}
    yield case("glitches_15pct", grid(2, 40), taper, glitches=many)
    small = {int(k): rng.choice([-1, 1], 2) * rng.uniform(0.3, 0.6, 2)
             for k in rng.choice(np.arange(2, 79), 6, replace=False)}
    yield case("small_glitches_0.3_0.6mm", grid(2, 40), taper, glitches=small)
    yield case("noise_burst_0.3_for_5s", grid(2, 40), taper,
               sigma=lambda t: np.where((t >= 15) & (t < 20), 0.3, 0.05))
    yield case("pixels_0.2mm", grid(2, 40), taper, sigma=0.0, pixel_mm=0.2)
    yield case("pixels_0.5mm", grid(2, 40), taper, sigma=0.0, pixel_mm=0.5)
    yield case("pixels_0.2mm_glitches", grid(2, 40), taper, sigma=0.0, pixel_mm=0.2,
               glitches={20: np.array([2.0, -2.0]), 50: np.array([-2.4, 2.2])})
    yield case("pixels_0.2mm_noise_0.02_30fps", grid(30, 40),
               lambda s, t: 0.04 * np.sin(2 * np.pi * t / 20) * (1 - 0.3 * s / L), sigma=0.02, pixel_mm=0.2)
    yield case("correlated_noise_rho0.8", grid(2, 40), taper, rho=0.8)
    yield case("correlated_noise_rho0.95", grid(2, 40), taper, rho=0.95)
    yield case("anisotropic_x0.08_y0.02", grid(2, 40), taper, sigma=(0.08, 0.02))
    yield case("anisotropic_x0.02_y0.08", grid(2, 40), taper, sigma=(0.02, 0.08))
    yield case("anisotropic_x0.06_y0.04", grid(2, 40), taper, sigma=(0.06, 0.04))
    yield case("anisotropic_both_ways_glitches", grid(4, 40),
               lambda s, t: 0.04 * np.sin(2 * np.pi * t / 10) * (1 + 0.4 * np.sin(2 * np.pi * t / 40) * u(s)),
               sigma=(0.07, 0.025), glitches={30: np.array([2.0, -2.0]), 95: np.array([-2.4, 2.2])})
    fast = lambda s, t: 0.035 * np.sin(2 * np.pi * t / 4) * (1 - 0.3 * s / L)
    fast_quadratic = lambda s, t: -0.1 * np.sin(2 * np.pi * t / 4) ** 2 * (1 - 0.2 * s / L) * (1 + 0.3 * u(s) ** 2)
    yield case("fast_sine_clean", grid(2, 32), fast, sigma=0.0)
    yield case("fast_sine_sigma0.02", grid(2, 32), fast, sigma=0.02)
    yield case("fast_sine_period2.5", grid(2, 32),
               lambda s, t: 0.035 * np.sin(2 * np.pi * t / 2.5) * (1 - 0.3 * s / L))
    yield case("fast_sine_drifting_profile", grid(2, 40),
               lambda s, t: 0.04 * np.sin(2 * np.pi * t / 4) * (1 + 0.4 * np.sin(2 * np.pi * t / 40) * u(s)))
    yield case("fast_quadratic_clean", grid(2, 30), fast_quadratic, sigma=0.0)
    yield case("fast_quadratic_noisy", grid(2, 30), fast_quadratic)
    levels = np.random.default_rng(9).uniform(0, 1, 61)
    yield case("random_level_every_frame", np.arange(61) * 0.5,
               lambda s, t: -0.06 * np.interp(t, np.arange(61) * 0.5, levels) * (1 - 0.3 * s / L))
    many_levels = np.random.default_rng(7).uniform(0, 1, 1201)
    yield case("random_level_1201_frames", np.arange(1201) * 0.5,
               lambda s, t: -0.06 * np.interp(t, np.arange(1201) * 0.5, many_levels) * (1 - 0.3 * s / L))
    yield case("four_glitches_in_a_row", grid(2, 40), taper,
               glitches={30: g, 31: 1.1 * g, 32: 0.9 * g, 33: 1.05 * g})
    yield case("glitches_every_other_frame", grid(2, 40), taper,
               glitches={30: g, 32: -1.1 * g, 34: 0.9 * g})
    few_pixels = {int(k): rng.uniform(0.5, 1.0) * np.array([math.cos(a), math.sin(a)])
                  for k, a in zip(rng.choice(np.arange(10, 1190), 12, replace=False), rng.uniform(0, 6.3, 12))}
    yield case("small_glitches_30fps_sine", grid(30, 40),
               lambda s, t: 0.04 * np.sin(2 * np.pi * t / 20) * (1 - 0.3 * s / L), glitches=few_pixels)
    yield case("small_glitches_both_ways_flips", grid(4, 40),
               lambda s, t: 0.04 * np.sin(2 * np.pi * t / 10) * (1 + 0.4 * np.sin(2 * np.pi * t / 40) * u(s)),
               glitches={20: np.array([0.6, 0.3]), 57: np.array([-0.5, 0.5]), 101: np.array([0.4, -0.7]),
                         140: np.array([-0.8, -0.2])})
    yield case("glitch_beside_a_step", grid(2, 39.5), lambda s, t: -0.04 * switched(t, 0.01) * (1 - 0.3 * s / L),
               glitches={21: np.array([1.5, -1.5])})
    yield case("clean_quadratic_large", grid(2, 30),
               lambda s, t: -0.13 * rise(t, 6) * (1 - 0.2 * s / L) * (1 + 0.3 * u(s) ** 2), sigma=0.0)
    full_turn = ["--max-tip-deflection", str(2 * math.pi)]
    for bound, args in (("", ()), ("_full_turn", full_turn)):
        yield case(f"curl_cw_4.5rad{bound}", grid(2, 30),
                   lambda s, t: -4.5 / (0.85 * L) * rise(t, 6) * (1 - 0.3 * s / L), args=args)
        yield case(f"curl_ccw_4.5rad{bound}", grid(2, 30),
                   lambda s, t: 4.5 / (0.85 * L) * rise(t, 6) * (1 - 0.3 * s / L), args=args)
    yield case("curl_ccw_6rad_full_turn", grid(2, 30), lambda s, t: 6.0 / L * rise(t, 6) + 0 * s, args=full_turn)


def main():
    wanted = sys.argv[1:]
    print(f"{'case':<28} {'frames':>6}  track: rms  worst  noise_mm  outliers  ms | angleopt rms"
          "   (at bound: frames at_max_deflection, track / angleopt)")
    for c in cases():
        if wanted and not any(w in c["name"] for w in wanted):
            continue
        t, a = run(c), run(c, "--method", "angleopt")
        if "error" in t:
            print(f"{c['name']:<28} error: {t['error']}")
            continue
        bound = f"   at bound: {t['at_bound']} / {a.get('at_bound')}" if t["at_bound"] or a.get("at_bound") else ""
        print(f"{c['name']:<28} {len(c['times']):>6}  {t['rms']:.4f} {t['worst']:.3f} {t['noise']:.3g} "
              f"{t['outliers']} {t['wall_ms']:.0f} | {a.get('rms', float('nan')):.4f}{bound}")


if __name__ == "__main__":
    main()
