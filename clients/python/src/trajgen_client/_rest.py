"""REST clients over httpx: JSON requests; generate answers come back as protobuf
(`Accept: application/x-protobuf`, the gRPC GenerateResponse message, decoded by the same code)."""

from __future__ import annotations

from typing import Any, TypeVar

import httpx

from trajgen_client import _core
from trajgen_client._base import AsyncClient, SyncClient
from trajgen_client._config import DEFAULT_RETRY, DEFAULT_TIMEOUT_S, VERSION, RetryPolicy
from trajgen_client._errors import from_http, from_httpx

T = TypeVar("T")


def _headers(token: str | None) -> dict[str, str]:
    headers = {"user-agent": f"trajgen-client/{VERSION}"}
    if token:
        headers["authorization"] = f"Bearer {token}"
    return headers


def _request(http: httpx.Client | httpx.AsyncClient, op: _core.Operation[Any],
             timeout_s: float) -> httpx.Request:
    content = op.content(timeout_s)
    headers = {"accept": op.http_accept}
    if content is not None:
        headers["content-type"] = _core.JSON
    return http.build_request(op.http_method, op.http_path, content=content, headers=headers,
                              timeout=httpx.Timeout(timeout_s))


def _decode(op: _core.Operation[T], response: httpx.Response) -> T:
    if response.is_error:
        raise from_http(response)
    return op.http_decode(response)


class RestClient(SyncClient):
    """The REST API, blocking.

    Args:
      base_url: e.g. "http://127.0.0.1:8000".
      token: bearer token, when the service has TRAJGEN_API_TOKEN set.
      timeout_s: deadline of a call that gives no timeout_ms, retries included.
      retry: backoff for 429 (honouring Retry-After) and 503 / unreachable.
      http: an httpx.Client to use instead of a new one (TLS, proxies); its base_url and headers
        are left alone, so set them yourself. Closed with this client.
    """

    def __init__(self, base_url: str, *, token: str | None = None,
                 timeout_s: float = DEFAULT_TIMEOUT_S, retry: RetryPolicy = DEFAULT_RETRY,
                 http: httpx.Client | None = None) -> None:
        super().__init__(timeout_s=timeout_s, retry=retry)
        self._http = http or httpx.Client(base_url=base_url, headers=_headers(token))

    def _once(self, op: _core.Operation[T], timeout_s: float) -> T:
        try:
            response = self._http.send(_request(self._http, op, timeout_s))
        except httpx.TransportError as exc:
            raise from_httpx(exc) from exc
        return _decode(op, response)

    def ready(self) -> bool:
        try:
            return self._http.get("/readyz", timeout=self.timeout_s).status_code == 200
        except httpx.TransportError:
            return False

    def close(self) -> None:
        self._http.close()


class AsyncRestClient(AsyncClient):
    """The REST API as coroutines; arguments as `RestClient` (`http`: an httpx.AsyncClient)."""

    def __init__(self, base_url: str, *, token: str | None = None,
                 timeout_s: float = DEFAULT_TIMEOUT_S, retry: RetryPolicy = DEFAULT_RETRY,
                 http: httpx.AsyncClient | None = None) -> None:
        super().__init__(timeout_s=timeout_s, retry=retry)
        self._http = http or httpx.AsyncClient(base_url=base_url, headers=_headers(token))

    async def _once(self, op: _core.Operation[T], timeout_s: float) -> T:
        try:
            response = await self._http.send(_request(self._http, op, timeout_s))
        except httpx.TransportError as exc:
            raise from_httpx(exc) from exc
        return _decode(op, response)

    async def ready(self) -> bool:
        try:
            return (await self._http.get("/readyz", timeout=self.timeout_s)).status_code == 200
        except httpx.TransportError:
            return False

    async def close(self) -> None:
        await self._http.aclose()
