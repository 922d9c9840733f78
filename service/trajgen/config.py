"""Service settings: one `Settings` built once in `trajgen serve` from flags and TRAJGEN_* env."""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import BaseModel, Field, SecretStr, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

from trajgen.engine.batcher import BatcherConfig
from trajgen import limits


class HttpSettings(BaseModel):
    """REST transport (TRAJGEN_HTTP__PORT, TRAJGEN_HTTP__CORS_ORIGINS='["https://a.example"]')."""

    port: int = Field(8000, ge=0, le=65535)
    cors_origins: list[str] = Field(default_factory=list, description="allowlist; empty = CORS off")
    max_body_bytes: int = Field(limits.MAX_BODY_BYTES, ge=1)
    max_in_flight: int = Field(limits.MAX_IN_FLIGHT_REQUESTS, ge=1,
                               description="requests worked on at once; beyond it 429 at once")


class GrpcSettings(BaseModel):
    """gRPC transport (TRAJGEN_GRPC__PORT, ...)."""

    port: int = Field(50051, ge=0, le=65535)
    max_receive_message_bytes: int = Field(limits.GRPC_MAX_RECEIVE_MESSAGE_BYTES, ge=1)
    max_send_message_bytes: int = Field(limits.GRPC_MAX_SEND_MESSAGE_BYTES, ge=1)
    max_in_flight: int = Field(limits.MAX_IN_FLIGHT_REQUESTS, ge=1,
                               description="requests worked on at once; beyond it "
                                           "RESOURCE_EXHAUSTED at once")


class BatcherSettings(BaseModel):
    """Micro-batcher limits (TRAJGEN_BATCHER__MAX_QUEUE_ROWS, ...); defaults from BatcherConfig."""

    max_batch_rows: int = BatcherConfig.max_batch_rows
    max_delay_s: float = BatcherConfig.max_delay_s
    max_queue_rows: int = BatcherConfig.max_queue_rows
    default_timeout_s: float = BatcherConfig.default_timeout_s
    inline_max_rows: int = BatcherConfig.inline_max_rows

    def to_config(self) -> BatcherConfig:
        """The engine's BatcherConfig (which checks the values)."""
        return BatcherConfig(max_batch_rows=self.max_batch_rows, max_delay_s=self.max_delay_s,
                             max_queue_rows=self.max_queue_rows,
                             default_timeout_s=self.default_timeout_s,
                             inline_max_rows=self.inline_max_rows)


class Settings(BaseSettings):
    """Everything `trajgen serve` can be told; env TRAJGEN_*, nested groups with `__`."""

    model_config = SettingsConfigDict(env_prefix="TRAJGEN_", env_nested_delimiter="__",
                                      extra="forbid")

    host: str = "0.0.0.0"
    model: Path | None = Field(None, description="model directory; None = the bundled model")
    api_token: SecretStr | None = Field(None, description="bearer token; None = auth off")
    drain_grace_s: float = Field(5.0, ge=0, description="SIGTERM: time to finish queued work")
    compile_cache_dir: Path | None = Field(
        None, description="persistent JAX compilation cache (must be writable, and trusted: "
                          "JAX loads executables from it); None = off")
    kernels: Literal[limits.KERNEL_CHOICES] = Field(  # type: ignore[valid-type]
        limits.DEFAULT_KERNELS, description="planner implementation: auto, native or jax "
                                            "(limits.KERNEL_CHOICES)")
    cpu_async_dispatch: bool = Field(
        limits.DEFAULT_CPU_ASYNC_DISPATCH,
        description="JAX's asynchronous dispatch on the CPU backend (limits.py says why off)")
    colocate_threads: bool = Field(
        limits.DEFAULT_COLOCATE_THREADS,
        description="pin the event loop and the device thread to one CPU (limits.py says why)")
    event_loop: Literal[limits.EVENT_LOOP_CHOICES] = Field(  # type: ignore[valid-type]
        limits.DEFAULT_EVENT_LOOP, description="asyncio event loop: auto (uvloop where installed), "
                                               "uvloop or asyncio (limits.EVENT_LOOP_CHOICES)")
    http: HttpSettings = Field(default_factory=HttpSettings)
    grpc: GrpcSettings = Field(default_factory=GrpcSettings)
    batcher: BatcherSettings = Field(default_factory=BatcherSettings)

    @model_validator(mode="after")
    def _check(self) -> Settings:
        if self.api_token is not None and not self.api_token.get_secret_value():
            raise ValueError("api_token must not be empty (leave it unset to turn auth off)")
        self.batcher.to_config()  # raises ValueError with BatcherConfig's message
        return self
