#!/usr/bin/env python3
"""Speed of eapshape (the default track method, or --method angleopt)
against scipy's SLSQP on the same frames.

SLSQP is the open equivalent of the paper's MATLAB fmincon SQP. Both solve
every frame of the same track, warm-started from the previous frame, under
the same physical constraints (one bending direction, monotone deflection)
and the same adaptive bounds; SLSQP minimises the paper's objective
||tip(theta) - X||^2 (eq. 18) with analytic gradients.

Usage (from the repository root):

    cargo build --release
    pip install numpy scipy
    python3 bench/slsqp_compare.py [TRACK.csv] [--repeats N] [--method M]

Prints the scipy release, the time per frame of each and our speed-up as
a ratio measured in this one run. Not part of the test suite: it needs scipy.
"""

import argparse
import math
import re
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import scipy
from scipy.optimize import minimize

ROOT = Path(__file__).resolve().parent.parent
N, L = 16, 20.0
Q0, BETA = 1.0, 2.0  # eapshape's default adaptive bounds (rad/s, -)


def read_track(path):
    lines = Path(path).read_text().split()
    rows = [tuple(map(float, l.split(","))) for l in lines[1:]]
    return np.array(rows)


def slsqp_track(track):
    l = np.full(N, L / N)
    s_end = np.cumsum(l)

    def tip(theta):
        return np.array([l @ np.cos(theta), l @ np.sin(theta)])

    theta = None
    t_prev = None
    per_frame = []
    residuals = []
    for t, x, y in track:
        target = np.array([x, y])
        sign = -1.0 if x > 0 else 1.0
        if theta is None or np.ptp(theta) < 1e-9:
            # The arc whose chord points at the target (the straight chain
            # is singular), as eapshape starts.
            kappa = 2.0 * (math.atan2(y, x) - math.pi / 2) / L
            arms = np.concatenate(([l[0] / 2], (l[:-1] + l[1:]) / 2))
            start = math.pi / 2 + kappa * np.cumsum(arms)
        else:
            start = theta
        lo = np.full(N, math.pi / 2 - math.pi if sign < 0 else math.pi / 2)
        hi = np.full(N, math.pi / 2 if sign < 0 else math.pi / 2 + math.pi)
        if theta is not None:
            reach = Q0 * (1 + BETA * s_end / L) * (t - t_prev)
            lo = np.maximum(lo, theta - reach)
            hi = np.minimum(hi, theta + reach)
        start = np.clip(start, lo, hi)
        # sigma * q_i >= 0 for q = D theta - (pi/2, 0, ..., 0).
        d = np.eye(N) - np.eye(N, k=-1)
        e1 = np.zeros(N)
        e1[0] = math.pi / 2
        cons = {
            "type": "ineq",
            "fun": lambda th, s=sign: s * (d @ th - e1),
            "jac": lambda th, s=sign: s * d,
        }

        def f(th):
            r = tip(th) - target
            return r @ r

        def g(th):
            r = tip(th) - target
            return 2 * (r[0] * (-l * np.sin(th)) + r[1] * (l * np.cos(th)))

        started = time.perf_counter()
        res = minimize(f, start, jac=g, method="SLSQP", bounds=list(zip(lo, hi)),
                       constraints=[cons], options={"ftol": 1e-16, "maxiter": 200})
        per_frame.append(time.perf_counter() - started)
        theta = res.x
        t_prev = t
        residuals.append(np.linalg.norm(tip(theta) - target))
    return per_frame, residuals


def ours(track_path, repeats, method):
    binary = ROOT / "target" / "release" / "eapshape"
    if not binary.exists():
        sys.exit("build first: cargo build --release")
    per_frame = []
    for _ in range(repeats):
        out = subprocess.run([str(binary), "solve", str(track_path), "--timings",
                              "--method", method],
                             capture_output=True, text=True, check=True)
        m = re.search(r"\(([\d.]+) µs/frame\)", out.stderr)
        per_frame.append(float(m.group(1)) * 1e-6)
    return per_frame


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("track", nargs="?",
                   default=ROOT / "tests/data/example_taper040/track.csv")
    p.add_argument("--repeats", type=int, default=20)
    p.add_argument("--method", default="track",
                   help="eapshape's method (track, the default, or angleopt)")
    args = p.parse_args()
    track = read_track(args.track)

    slsqp_runs = [slsqp_track(track) for _ in range(3)]
    slsqp_frame = min(statistics.mean(run[0]) for run in slsqp_runs)
    slsqp_warm = min(statistics.median(run[0][1:]) for run in slsqp_runs)
    slsqp_res = max(max(run[1]) for run in slsqp_runs)
    our_frame = statistics.median(ours(args.track, args.repeats, args.method))

    print(f"track: {args.track} ({len(track)} frames, {N} links)")
    # SLSQP's own time per frame moves with the machine and perhaps the
    # scipy release (1.5-2.5 ms/frame with 1.17.1 in one session, 0.5-1.9
    # ms on earlier days whose release went unrecorded): a ratio is only
    # comparable with one made against the same release.
    print(f"scipy {scipy.__version__}, numpy {np.__version__}")
    print(f"scipy SLSQP : {slsqp_frame * 1e3:8.3f} ms/frame mean, "
          f"{slsqp_warm * 1e3:.3f} ms median warm frame, worst residual {slsqp_res:.2e} mm")
    print(f"eapshape    : {our_frame * 1e6:8.3f} µs/frame ({args.method}, whole track, "
          f"median of {args.repeats})")
    print(f"speed-up    : {slsqp_frame / our_frame:8.1f}x (mean frame), "
          f"{slsqp_warm / our_frame:.1f}x against SLSQP's median warm frame")


if __name__ == "__main__":
    main()
