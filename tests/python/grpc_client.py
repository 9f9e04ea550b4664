#!/usr/bin/env python3
"""The README's Python example over gRPC, with stubs generated from
proto/ by grpcio-tools: SubmitJob -> WatchJob -> GetResult -> StreamShapes.

    python3 grpc_client.py 127.0.0.1:50051 tests/data/example_taper040/track_noisy.csv
"""
import atexit
import csv
import pathlib
import shutil
import sys
import tempfile

import grpc
from grpc_tools import protoc

ROOT = pathlib.Path(__file__).resolve().parents[2]


def stubs():
    """Generates the Python stubs of proto/ into a temporary directory,
    removed when the client exits (the modules are loaded by then)."""
    out = tempfile.mkdtemp(prefix="eapshape-stubs-")
    atexit.register(shutil.rmtree, out, ignore_errors=True)
    proto = ROOT / "proto"
    code = protoc.main([
        "protoc",
        f"-I{proto}",
        f"--python_out={out}",
        f"--grpc_python_out={out}",
        str(proto / "eapshape/v1/eapshape.proto"),
    ])
    if code != 0:
        sys.exit("protoc failed")
    sys.path.insert(0, out)
    from eapshape.v1 import eapshape_pb2, eapshape_pb2_grpc
    return eapshape_pb2, eapshape_pb2_grpc


def main(target, csv_path):
    pb, rpc = stubs()
    with open(csv_path, newline="") as f:
        rows = list(csv.DictReader(f))
    track = pb.TipTrack(
        t=[float(r["t"]) for r in rows],
        x=[float(r["x"]) for r in rows],
        y=[float(r["y"]) for r in rows],
    )
    with grpc.insecure_channel(target) as channel:
        service = rpc.ShapeServiceStub(channel)
        job = service.SubmitJob(pb.SubmitJobRequest(spec=pb.JobSpec(track=track)))
        print("submitted", job.id, job.status)
        for update in service.WatchJob(pb.WatchJobRequest(id=job.id)):
            job = update
        if job.status != "succeeded":
            sys.exit(f"job {job.id} ended {job.status}: {job.error}")
        report = service.GetResult(pb.GetResultRequest(id=job.id))
        streamed = list(service.StreamShapes(pb.StreamShapesRequest(id=job.id)))
        print("method", report.method, "frames", len(report.frames),
              "streamed", len(streamed))
        assert len(streamed) == len(report.frames) == len(rows)
        assert streamed[-1].tip == report.frames[-1].tip
        print("last tip", report.frames[-1].tip.x, report.frames[-1].tip.y)


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2])
