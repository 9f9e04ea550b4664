#!/usr/bin/env bash
# Redraws the README's pictures with the release binary:
#   cargo build --release && docs/pictures/make.sh
# shapes, tip, angles and rates: the public example track in this folder
# (a tapered actuator driven sinusoidally through neutral, tip noise
# sigma = 0.05 mm, two tracking glitches, dropped frames), solved with the
# track method. model: four simulated step responses (constant-curvature
# arcs whose curvature rises to 0.02 V /mm with a time constant of 8 s,
# tip noise 0.003 mm), fitted with `eapshape fit`.
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
bin="${EAPSHAPE:-$here/../../target/release/eapshape}"
work="$(mktemp -d)"
trap 'rm -rf "$work"' EXIT

"$bin" solve "$here/sine_glitch_noisy.csv" --method track > "$work/report.json"
for kind in shapes tip angles rates; do
  "$bin" plot "$work/report.json" --kind "$kind" -o "$here/$kind.svg"
done

python3 - "$work" <<'PY'
import math, random, sys
random.seed(7)
for v in (0.25, 0.5, 0.75, 1.0):
    with open(f"{sys.argv[1]}/step-{v}.csv", "w") as f:
        f.write("t,x,y\n")
        for k in range(81):
            t = 0.5 * k
            kappa = 0.02 * v * (1 - math.exp(-t / 8)) + 1e-9
            x = (1 - math.cos(20 * kappa)) / kappa + random.gauss(0, 0.003)
            y = math.sin(20 * kappa) / kappa + random.gauss(0, 0.003)
            f.write(f"{t},{x:.6f},{y:.6f}\n")
PY
tracks=()
for v in 0.25 0.5 0.75 1.0; do tracks+=(--track "$v:$work/step-$v.csv"); done
"$bin" fit "${tracks[@]}" > "$work/model.json"
"$bin" plot "$work/model.json" --kind model "${tracks[@]}" -o "$here/model.svg"
ls -l "$here"/*.svg
