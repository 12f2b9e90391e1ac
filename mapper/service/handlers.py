"""Registration of the MapperService methods with request decoding that cannot fail.

gRPC's own decoding answers a malformed request with INTERNAL ("Exception deserializing
request!") and a traceback in the log per call; inside a client stream it can leave the
handler waiting for a request that never comes, so that shutdown hangs. Here every method
decodes its request itself: bytes that do not parse become a :class:`Malformed` marker and
the call ends with INVALID_ARGUMENT naming the message type.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Iterator
from typing import Any

import grpc
from google.protobuf.message import DecodeError

from mapper.service.proto_gen import mapper_pb2 as pb

SERVICE = pb.DESCRIPTOR.services_by_name["MapperService"]


class Malformed:
    """Stands for request bytes that did not parse as ``type_name``."""

    def __init__(self, type_name: str, n_bytes: int, error: str) -> None:
        self.type_name = type_name
        self.n_bytes = n_bytes
        self.error = error

    def message(self, where: str = "request") -> str:
        return (
            f"{where}: {self.n_bytes} bytes are not a valid {self.type_name} ({self.error}); "
            "serialize the request with the generated protobuf code of mapper/v1/mapper.proto"
        )


def _decoder(cls: Any) -> Callable[[bytes], Any]:
    name = cls.DESCRIPTOR.full_name

    def decode(data: bytes):
        try:
            return cls.FromString(data)
        except (DecodeError, ValueError, RuntimeError) as e:
            return Malformed(name, len(data), str(e) or type(e).__name__)

    return decode


def _encoder(cls: Any) -> Callable[[Any], bytes]:
    def encode(response) -> bytes:
        # A handler may hand back the wire bytes themselves: a large answer is built as
        # bytes from numpy arrays, and parsing it into a message only for gRPC to write
        # it out again cost 0.25 ms per 10 000-point distance answer.
        return response if isinstance(response, bytes) else cls.SerializeToString(response)

    return encode


def _checked_iterator(requests: Iterator, context: grpc.ServicerContext) -> Iterator:
    for i, r in enumerate(requests):
        if isinstance(r, Malformed):
            context.abort(grpc.StatusCode.INVALID_ARGUMENT, r.message(f"stream message {i}"))
        yield r


def _wrap(fn: Callable, client_streaming: bool, server_streaming: bool) -> Callable:
    if client_streaming:
        if server_streaming:

            @functools.wraps(fn)
            def stream_stream(requests, context):
                yield from fn(_checked_iterator(requests, context), context)

            return stream_stream

        @functools.wraps(fn)
        def stream_unary(requests, context):
            return fn(_checked_iterator(requests, context), context)

        return stream_unary

    if server_streaming:

        @functools.wraps(fn)
        def unary_stream(request, context):
            if isinstance(request, Malformed):
                context.abort(grpc.StatusCode.INVALID_ARGUMENT, request.message())
            yield from fn(request, context)

        return unary_stream

    @functools.wraps(fn)
    def unary_unary(request, context):
        if isinstance(request, Malformed):
            context.abort(grpc.StatusCode.INVALID_ARGUMENT, request.message())
        return fn(request, context)

    return unary_unary


_KINDS = {
    (False, False): grpc.unary_unary_rpc_method_handler,
    (False, True): grpc.unary_stream_rpc_method_handler,
    (True, False): grpc.stream_unary_rpc_method_handler,
    (True, True): grpc.stream_stream_rpc_method_handler,
}


def add_servicer(servicer: Any, server: grpc.Server) -> None:
    """Register every method of ``mapper.v1.MapperService`` (as the proto declares them)
    of ``servicer`` on ``server``, with the decoding above."""
    handlers = {}
    for m in SERVICE.methods:
        req = getattr(pb, m.input_type.name)
        resp = getattr(pb, m.output_type.name)
        streams = (m.client_streaming, m.server_streaming)
        handlers[m.name] = _KINDS[streams](
            _wrap(getattr(servicer, m.name), *streams),
            request_deserializer=_decoder(req),
            response_serializer=_encoder(resp),
        )
    server.add_generic_rpc_handlers(
        (grpc.method_handlers_generic_handler(SERVICE.full_name, handlers),)
    )
