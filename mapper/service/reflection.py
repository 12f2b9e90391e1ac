"""gRPC server reflection under both names clients ask for: ``grpc.reflection.v1`` (grpcurl's
newer releases, Postman, grpcui) and ``grpc.reflection.v1alpha`` (older tools).

grpcio-reflection implements only v1alpha. The v1 protocol is the same on the wire: the
same messages with the same field numbers and types, only the proto package differs. So one
servicer answers both, registered a second time under the v1 method name. The v1 file
descriptor is derived from the v1alpha one with the package renamed and added to the
descriptor pool, so that reflection can describe the v1 service too.
"""

from __future__ import annotations

from collections.abc import Iterable

import grpc
from google.protobuf import descriptor_pb2, descriptor_pool
from grpc_reflection.v1alpha import reflection, reflection_pb2, reflection_pb2_grpc

V1ALPHA_SERVICE = reflection.SERVICE_NAME
V1_PACKAGE = "grpc.reflection.v1"
V1_SERVICE = f"{V1_PACKAGE}.ServerReflection"
V1_FILE = "grpc/reflection/v1/reflection.proto"
_METHOD = "ServerReflectionInfo"


def _v1_file_proto() -> descriptor_pb2.FileDescriptorProto:
    """The v1 reflection file: v1alpha's messages and service under the v1 package."""
    old = reflection_pb2.DESCRIPTOR.package
    fdp = descriptor_pb2.FileDescriptorProto()
    reflection_pb2.DESCRIPTOR.CopyToProto(fdp)
    fdp.name = V1_FILE
    fdp.package = V1_PACKAGE
    fdp.ClearField("options")  # Java/C# names of the v1alpha package

    def renamed(type_name: str) -> str:
        prefix = f".{old}."
        return (
            f".{V1_PACKAGE}." + type_name[len(prefix) :]
            if type_name.startswith(prefix)
            else type_name
        )

    for msg in fdp.message_type:
        for f in msg.field:
            if f.type_name:
                f.type_name = renamed(f.type_name)
    for svc in fdp.service:
        for m in svc.method:
            m.input_type = renamed(m.input_type)
            m.output_type = renamed(m.output_type)
    return fdp


def register_v1_descriptor(pool: descriptor_pool.DescriptorPool | None = None) -> None:
    """Add the v1 reflection file to ``pool`` (the default pool) unless it is there."""
    pool = descriptor_pool.Default() if pool is None else pool
    try:
        pool.FindFileByName(V1_FILE)
    except KeyError:
        pool.AddSerializedFile(_v1_file_proto().SerializeToString())


def enable_reflection(server: grpc.Server, service_names: Iterable[str]) -> None:
    """Serve reflection v1 and v1alpha on ``server`` for ``service_names`` (the reflection
    services themselves are added to the list)."""
    register_v1_descriptor()
    names = tuple(dict.fromkeys((*service_names, V1_SERVICE, V1ALPHA_SERVICE)))
    servicer = reflection.ReflectionServicer(names)
    reflection_pb2_grpc.add_ServerReflectionServicer_to_server(servicer, server)
    v1 = grpc.method_handlers_generic_handler(
        V1_SERVICE,
        {
            _METHOD: grpc.stream_stream_rpc_method_handler(
                servicer.ServerReflectionInfo,
                request_deserializer=reflection_pb2.ServerReflectionRequest.FromString,
                response_serializer=reflection_pb2.ServerReflectionResponse.SerializeToString,
            )
        },
    )
    server.add_generic_rpc_handlers((v1,))
