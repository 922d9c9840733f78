"""gRPC clients (grpc and grpc.aio) over the client's own generated stubs of trajgen.v1.

States come back as one float32 bytes field (STATES_ENCODING_FLOAT32_LE), Generate's goals go as
one float64 bytes field (`goals_float64_le`; packed_goals=False: a message a goal), and the
receive limit is raised to what the server may send (gRPC's default is 4 MiB).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, TypeVar

import grpc

from trajgen_client import _core
from trajgen_client._base import AsyncClient, SyncClient
from trajgen_client._config import (
    DEFAULT_RETRY,
    DEFAULT_TIMEOUT_S,
    GRPC_MAX_RECEIVE_MESSAGE_BYTES,
    VERSION,
    RetryPolicy,
)
from trajgen_client._errors import from_grpc
from trajgen_client._proto.trajgen.v1 import trajgen_pb2_grpc as pb_grpc

T = TypeVar("T")
ChannelOptions = Sequence[tuple[str, Any]]

# grpc.health.v1.Health/Check for the server as a whole: HealthCheckRequest{service: ""} is the
# empty message, and HealthCheckResponse{status: SERVING (1)} encodes as field 1, varint 1. Two
# fixed byte strings spare the client a dependency on grpcio-health-checking.
_HEALTH_CHECK = "/grpc.health.v1.Health/Check"
_HEALTH_ALL_SERVICES = b""
_HEALTH_SERVING = b"\x08\x01"


def _options(options: ChannelOptions) -> list[tuple[str, Any]]:
    return [("grpc.max_receive_message_length", GRPC_MAX_RECEIVE_MESSAGE_BYTES),
            ("grpc.primary_user_agent", f"trajgen-client/{VERSION}"), *options]


def _metadata(token: str | None) -> tuple[tuple[str, str], ...]:
    return (("authorization", f"Bearer {token}"),) if token else ()


class GrpcClient(SyncClient):
    """The gRPC API, blocking.

    Args:
      target: "host:port", e.g. "127.0.0.1:50051".
      token: bearer token (sent as `authorization` metadata), when the service has auth on.
      timeout_s: deadline of a call that gives no timeout_ms, retries included.
      retry: backoff for RESOURCE_EXHAUSTED (honouring retry-after-ms) and UNAVAILABLE.
      credentials: TLS channel credentials (None: plaintext).
      options: extra channel options, after (so overriding) the client's own.
      packed_goals: send Generate's goals as one bytes field (`goals_float64_le`, 40 bytes a
        goal) rather than a message a goal: less work on both sides for many goals. A server from
        before trajgen.v1 had that field sees no goals and answers INVALID_ARGUMENT ("goals");
        False sends messages, which every server reads.
    """

    def __init__(self, target: str, *, token: str | None = None,
                 timeout_s: float = DEFAULT_TIMEOUT_S, retry: RetryPolicy = DEFAULT_RETRY,
                 credentials: grpc.ChannelCredentials | None = None,
                 options: ChannelOptions = (), packed_goals: bool = True) -> None:
        super().__init__(timeout_s=timeout_s, retry=retry, packed_goals=packed_goals)
        self._channel = (grpc.secure_channel(target, credentials, _options(options)) if credentials
                         else grpc.insecure_channel(target, _options(options)))
        self._stub = pb_grpc.TrajectoryServiceStub(self._channel)
        self._metadata = _metadata(token)

    def _once(self, op: _core.Operation[T], timeout_s: float) -> T:
        method = getattr(self._stub, op.grpc_method)
        try:
            reply = method(op.message(timeout_s), timeout=timeout_s, metadata=self._metadata)
        except grpc.RpcError as exc:
            raise from_grpc(exc) from None
        return op.grpc_decode(reply)

    def ready(self) -> bool:
        check = self._channel.unary_unary(_HEALTH_CHECK)
        try:
            return check(_HEALTH_ALL_SERVICES, timeout=self.timeout_s) == _HEALTH_SERVING
        except grpc.RpcError:
            return False

    def close(self) -> None:
        self._channel.close()


class AsyncGrpcClient(AsyncClient):
    """The gRPC API as coroutines (grpc.aio); arguments as `GrpcClient`.

    The channel opens on first use, in the running event loop, and belongs to that loop: use
    one client within one loop.
    """

    def __init__(self, target: str, *, token: str | None = None,
                 timeout_s: float = DEFAULT_TIMEOUT_S, retry: RetryPolicy = DEFAULT_RETRY,
                 credentials: grpc.ChannelCredentials | None = None,
                 options: ChannelOptions = (), packed_goals: bool = True) -> None:
        super().__init__(timeout_s=timeout_s, retry=retry, packed_goals=packed_goals)
        self._target, self._credentials, self._options = target, credentials, _options(options)
        self._channel: grpc.aio.Channel | None = None
        self._stub: pb_grpc.TrajectoryServiceStub | None = None
        self._metadata = _metadata(token)

    def _open(self) -> grpc.aio.Channel:
        if self._channel is None:
            self._channel = (
                grpc.aio.secure_channel(self._target, self._credentials, self._options)
                if self._credentials else grpc.aio.insecure_channel(self._target, self._options))
            self._stub = pb_grpc.TrajectoryServiceStub(self._channel)
        return self._channel

    async def _once(self, op: _core.Operation[T], timeout_s: float) -> T:
        self._open()
        method = getattr(self._stub, op.grpc_method)
        try:
            reply = await method(op.message(timeout_s), timeout=timeout_s,
                                 metadata=self._metadata)
        except grpc.RpcError as exc:
            raise from_grpc(exc) from None
        return op.grpc_decode(reply)

    async def ready(self) -> bool:
        check = self._open().unary_unary(_HEALTH_CHECK)
        try:
            return await check(_HEALTH_ALL_SERVICES, timeout=self.timeout_s) == _HEALTH_SERVING
        except grpc.RpcError:
            return False

    async def close(self) -> None:
        if self._channel is not None:
            await self._channel.close()
            self._channel = self._stub = None
