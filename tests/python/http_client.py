#!/usr/bin/env python3
"""The README's Python example over HTTP (requests): submit a CSV tip track
as a job, wait for it, fetch the shapes.

    python3 http_client.py http://127.0.0.1:8080 tests/data/example_taper040/track_noisy.csv
"""
import sys
import time

import requests


def solve(base, csv_path):
    with open(csv_path, "rb") as f:
        r = requests.post(
            f"{base}/v1/jobs",
            data=f.read(),
            headers={"Content-Type": "text/csv"},
            timeout=10,
        )
    r.raise_for_status()
    job = r.json()
    print("submitted", job["id"], "columns", job["track_columns"])
    while job["status"] in ("queued", "running"):
        time.sleep(0.1)
        job = requests.get(f"{base}/v1/jobs/{job['id']}", timeout=10).json()
    if job["status"] != "succeeded":
        sys.exit(f"job {job['id']} ended {job['status']}: {job.get('error')}")
    report = requests.get(f"{base}/v1/jobs/{job['id']}/result", timeout=30).json()
    last = report["frames"][-1]
    print("method", report["method"], "noise_mm", round(report["noise_mm"], 4))
    print("frames", len(report["frames"]), "tip rms", report["rms"])
    print("last tip", last["tip"], "joints", len(last["joints"]))
    return report


if __name__ == "__main__":
    solve(sys.argv[1], sys.argv[2])
