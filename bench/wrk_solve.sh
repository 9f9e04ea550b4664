#!/usr/bin/env bash
# Load test of POST /v1/solve with wrk (a separate, lean load generator):
# the release server on a temporary SQLite file, the shipped 81-frame
# track, 1 / 16 / 64 connections for 4 s each, JSON and protobuf answers.
#
#   apt-get install wrk && cargo build --release && bash bench/wrk_solve.sh
#
# Compare with the raw figures `cargo bench --bench service_load` prints.
set -euo pipefail
cd "$(dirname "$0")/.."
command -v wrk >/dev/null || { echo "needs wrk (apt-get install wrk)"; exit 1; }
bin=target/release/eapshape
[ -x "$bin" ] || { echo "build first: cargo build --release"; exit 1; }
dir=$(mktemp -d)
trap 'kill "$pid" 2>/dev/null; rm -rf "$dir"' EXIT
"$bin" serve --database-url "sqlite://$dir/db" --http-addr 127.0.0.1:0 --grpc-addr 127.0.0.1:0 \
  > "$dir/out" 2>/dev/null &
pid=$!
for _ in $(seq 1 100); do grep -q listening "$dir/out" 2>/dev/null && break; sleep 0.1; done
addr=$(sed -n 's/.*http=\([^ ]*\).*/\1/p' "$dir/out")
body=$(python3 - <<'EOF'
import json
rows = [l.split(",") for l in open("tests/data/example_taper040/track.csv").read().split()[1:]]
t, x, y = (list(map(float, c)) for c in zip(*rows))
print(json.dumps({"track": {"t": t, "x": x, "y": y}}))
EOF
)
for accept in application/json application/x-protobuf; do
  cat > "$dir/post.lua" <<EOF
wrk.method = "POST"
wrk.body = [[$body]]
wrk.headers["Content-Type"] = "application/json"
wrk.headers["Accept"] = "$accept"
EOF
  for c in 1 16 64; do
    out=$(wrk -t1 -c"$c" -d4s --latency -s "$dir/post.lua" "http://$addr/v1/solve")
    rps=$(echo "$out" | awk '/Requests\/sec/ {print $2}')
    p50=$(echo "$out" | awk '$1 == "50%" {print $2}')
    p99=$(echo "$out" | awk '$1 == "99%" {print $2}')
    echo "$accept, $c connections: $rps req/s, p50 $p50, p99 $p99"
  done
done
