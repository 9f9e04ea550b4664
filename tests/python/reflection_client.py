#!/usr/bin/env python3
"""A client that knows nothing but the server's address: it lists and
describes the services by reflection (grpcio-reflection, which speaks
grpc.reflection.v1alpha), builds the request messages from the
descriptors it was sent, and calls Solve.

    python3 reflection_client.py 127.0.0.1:50051
"""
import sys

import grpc
from google.protobuf import descriptor_pool, message_factory
from grpc_reflection.v1alpha.proto_reflection_descriptor_database import (
    ProtoReflectionDescriptorDatabase,
)

SERVICE = "eapshape.v1.ShapeService"


def main(target):
    with grpc.insecure_channel(target) as channel:
        database = ProtoReflectionDescriptorDatabase(channel)
        services = sorted(database.get_services())
        print("services", services)
        assert SERVICE in services, services
        pool = descriptor_pool.DescriptorPool(database)
        service = pool.FindServiceByName(SERVICE)
        methods = sorted(m.name for m in service.methods)
        print("methods", methods)
        solve = service.methods_by_name["Solve"]
        request_type = message_factory.GetMessageClass(solve.input_type)
        response_type = message_factory.GetMessageClass(solve.output_type)
        request = request_type()
        request.spec.track.t.extend([0.5 * k for k in range(5)])
        request.spec.track.x.extend([0.0, 0.5, 1.0, 1.5, 2.0])
        request.spec.track.y.extend([20.0, 19.99, 19.97, 19.94, 19.9])
        call = channel.unary_unary(
            f"/{SERVICE}/Solve",
            request_serializer=lambda m: m.SerializeToString(),
            response_deserializer=response_type.FromString,
        )
        report = call(request, timeout=10)
        print("solved", report.method, len(report.frames), "frames; last tip",
              round(report.frames[-1].tip.x, 6), round(report.frames[-1].tip.y, 6))
        assert len(report.frames) == 5


if __name__ == "__main__":
    main(sys.argv[1])
