"""Optional bearer-token authentication and TLS credentials for the server.

Clients send the metadata ``authorization: Bearer <token>``. A missing or wrong token gets
``UNAUTHENTICATED``. Health checks (``grpc.health.v1``) stay open so that supervisors can probe
a server without holding its token.
"""

from __future__ import annotations

import hmac
from pathlib import Path

import grpc

from mapper.service.limits import ServiceError

OPEN_PREFIXES = ("/grpc.health.v1.Health/",)


def _abort_handler(handler: grpc.RpcMethodHandler, message: str) -> grpc.RpcMethodHandler:
    def abort(request, context):
        context.abort(grpc.StatusCode.UNAUTHENTICATED, message)

    def abort_stream(request, context):
        context.abort(grpc.StatusCode.UNAUTHENTICATED, message)
        yield  # pragma: no cover - abort raises

    if handler.request_streaming and handler.response_streaming:
        return grpc.stream_stream_rpc_method_handler(abort_stream)
    if handler.request_streaming:
        return grpc.stream_unary_rpc_method_handler(abort)
    if handler.response_streaming:
        return grpc.unary_stream_rpc_method_handler(abort_stream)
    return grpc.unary_unary_rpc_method_handler(abort)


class BearerTokenInterceptor(grpc.ServerInterceptor):
    """Rejects calls whose ``authorization`` metadata is not ``Bearer <token>``."""

    def __init__(self, token: str) -> None:
        if not token:
            raise ServiceError("token: must not be empty")
        self._expected = f"Bearer {token}".encode()

    def intercept_service(self, continuation, handler_call_details):
        handler = continuation(handler_call_details)
        if handler is None or handler_call_details.method.startswith(OPEN_PREFIXES):
            return handler
        got = None
        for key, value in handler_call_details.invocation_metadata or ():
            if key == "authorization":
                got = value.encode() if isinstance(value, str) else bytes(value)
                break
        if got is None:
            return _abort_handler(handler, "authorization: missing bearer token")
        if not hmac.compare_digest(got, self._expected):
            return _abort_handler(handler, "authorization: wrong bearer token")
        return handler


def read_token(value: str | None) -> str | None:
    """A token given as ``@FILE`` is read from that file (first line); else used as is."""
    if not value:
        return None
    if value.startswith("@"):
        path = Path(value[1:])
        try:
            token = path.read_text().strip()
        except OSError as e:
            raise ServiceError(f"--token: cannot read {path}: {e}") from e
        if not token:
            raise ServiceError(f"--token: {path} is empty")
        return token
    return value


def server_credentials(cert: str | Path, key: str | Path) -> grpc.ServerCredentials:
    """TLS credentials from a PEM certificate chain and its private key."""
    try:
        chain = Path(cert).read_bytes()
        private = Path(key).read_bytes()
    except OSError as e:
        raise ServiceError(f"--tls-cert/--tls-key: {e}") from e
    return grpc.ssl_server_credentials([(private, chain)])
