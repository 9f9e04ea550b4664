#!/usr/bin/env python3
"""Peak server memory while a 1,000,000-frame result is read (issue 11).

Starts the release binary on a fresh SQLite file, submits a 1M-frame CSV
track (constant-curvature: the storage and the reading are measured here,
not a solver), waits for it, then reads the result the ways a client may
(the whole document streamed as JSON, as NDJSON, ranges of it) and reports
the server's resident memory (VmRSS, and the peak VmHWM reset before each
reading with /proc/PID/clear_refs) and the time and size of each reading.

    cargo build --release && python3 bench/big_result.py [FRAMES]
"""
import json
import math
import os
import re
import subprocess
import sys
import tempfile
import time
import urllib.request

FRAMES = int(sys.argv[1]) if len(sys.argv) > 1 else 1_000_000
BIN = os.path.join(os.path.dirname(__file__), "..", "target", "release", "eapshape")


def memory_mb(pid):
    status = open(f"/proc/{pid}/status").read()
    get = lambda k: int(re.search(rf"^{k}:\s+(\d+) kB", status, re.M).group(1)) / 1024
    return get("VmHWM"), get("VmRSS")


def reset_peak(pid):
    with open(f"/proc/{pid}/clear_refs", "w") as f:
        f.write("5")


def main():
    tmp = tempfile.mkdtemp(prefix="eapshape-big-")
    server = subprocess.Popen(
        [BIN, "serve", "--database-url", f"sqlite://{tmp}/db.sqlite",
         "--http-addr", "127.0.0.1:0", "--grpc-addr", "127.0.0.1:0",
         "--workers", "1", "--max-body-bytes", str(256 << 20)],
        stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    try:
        line = server.stdout.readline()
        http = "http://" + re.search(r"http=(\S+)", line).group(1)
        rows = ["t,x,y"]
        for k in range(FRAMES):
            kappa = -0.04 * math.sin(k / FRAMES * 6.0)
            s, c = math.sin(math.pi / 2 + kappa * 20), math.cos(math.pi / 2 + kappa * 20)
            x, y = ((s - 1) / kappa, -c / kappa) if abs(kappa) > 1e-9 else (0.0, 20.0)
            rows.append(f"{k * 0.01:.2f},{x:.5f},{y:.5f}")
        body = ("\n".join(rows) + "\n").encode()
        started = time.time()
        req = urllib.request.Request(f"{http}/v1/jobs?method=constant-curvature", data=body,
                                     headers={"content-type": "text/csv"})
        job = json.load(urllib.request.urlopen(req))
        while True:
            info = json.load(urllib.request.urlopen(f"{http}/v1/jobs/{job['id']}"))
            if info["status"] in ("succeeded", "failed", "cancelled"):
                break
            time.sleep(0.2)
        assert info["status"] == "succeeded", info
        peak, rss = memory_mb(server.pid)
        print(f"{FRAMES} frames ({len(body) / 1e6:.0f} MB CSV) submitted and solved in "
              f"{time.time() - started:.1f} s; server peak so far {peak:.0f} MB (the solve), RSS {rss:.0f} MB")
        path = f"{http}/v1/jobs/{job['id']}/result"
        print("| reading | bytes | seconds | server RSS before | peak during |")
        print("| --- | --- | --- | --- | --- |")
        for name, query, accept in [
            ("whole result, JSON (streamed)", "", "application/json"),
            ("whole result, NDJSON (streamed)", "", "application/x-ndjson"),
            ("frames 500,000-510,000, JSON", "?from=500000&to=510000", "application/json"),
            ("frames 500,000-510,000, protobuf", "?from=500000&to=510000", "application/x-protobuf"),
        ]:
            reset_peak(server.pid)
            _, before = memory_mb(server.pid)
            t0 = time.time()
            r = urllib.request.urlopen(urllib.request.Request(path + query, headers={"accept": accept}))
            n = 0
            while True:
                chunk = r.read(1 << 20)
                if not chunk:
                    break
                n += len(chunk)
            peak, _ = memory_mb(server.pid)
            print(f"| {name} | {n / 1e6:,.0f} MB | {time.time() - t0:.1f} | {before:.0f} MB | {peak:.0f} MB |")
    finally:
        server.kill()
        server.wait()
        subprocess.run(["rm", "-rf", tmp])


if __name__ == "__main__":
    main()
