"""Settings of the dashboard service (pydantic-settings; environment prefix ``UNIT_COLLECT_``).

The service refuses an unsafe configuration instead of warning about it: binding an interface other than
loopback without an access token raises :class:`UnsafeSettings` before anything listens.
"""

from __future__ import annotations

import ipaddress
import logging
from pathlib import Path
from typing import Literal

from pydantic import Field, field_validator, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

logger = logging.getLogger(__name__)

LOOPBACK_NAMES = frozenset({"localhost", "localhost.localdomain", "ip6-localhost"})


class UnsafeSettings(Exception):
    """The settings would expose the rig to the network without an access token.

    Not a ValueError on purpose: pydantic passes it through unchanged instead of folding it into a
    ValidationError, so callers can tell an unsafe setup from a typo.
    """


def is_loopback(host: str) -> bool:
    """True when ``host`` (a name or an IP address) only listens on this machine."""
    if host.lower() in LOOPBACK_NAMES:
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


class ServiceSettings(BaseSettings):
    """Everything `unit-collect serve` can be told; each field is also ``UNIT_COLLECT_<NAME>``."""

    model_config = SettingsConfigDict(env_prefix="UNIT_COLLECT_", extra="forbid")

    data_dir: Path = Field(Path("data"), description="Root of datasets, splits, runs and the job database.")
    sensor: str = Field(
        "sim", description="Sensor spec for open_sensor: sim, sim:OBJECT, gelsight[:SERIAL], video:PATH."
    )
    mocap: str = Field("sim", description="Mocap spec for open_mocap: none, sim, natnet://HOST[:PORT].")
    host: str = Field("127.0.0.1", description="Interface to bind; anything but loopback needs a token.")
    port: int = Field(8000, ge=0, le=65535, description="API port (0 picks a free one).")
    token: str | None = Field(
        None, min_length=16, description="Access token for the API, the WebSockets and the 3D viewer."
    )
    viewer: bool = Field(True, description="Start the viser 3D viewer.")
    viewer_port: int | None = Field(
        None,
        ge=0,
        le=65535,
        description="viser's port on 127.0.0.1 (browsers use /viewer/); default: API port + 1 (0: any free).",
    )
    job_slots: int = Field(1, ge=1, le=64, description="Training jobs that may run at once (one per GPU).")
    gpus: list[str] = Field(
        default_factory=list, description="GPU ids, one job each (CUDA_VISIBLE_DEVICES); overrides job_slots."
    )
    sim_render_size: tuple[int, int] | None = Field(
        None, description="Render the simulated Mini at (H, W) instead of 240x320 (faster; sim only)."
    )
    sim_mocap_rate_hz: float = Field(
        120.0, gt=0, le=360, description="Camera rate of the simulated Motive (Hz; mocap sim only)."
    )
    capture: Literal["process", "thread"] = Field(
        "process", description="Where the sensor captures: a process of its own, or a thread of the server."
    )
    live_rate_hz: float = Field(10.0, gt=0, le=60, description="Rate of the live view (frames per second).")
    live_jpeg_quality: int = Field(80, ge=10, le=100, description="JPEG quality of live frames.")
    target_minutes: float = Field(20.0, gt=0, description="Minutes of contact to record per object.")
    cancel_grace_s: float = Field(10.0, gt=0, description="Seconds between SIGTERM and SIGKILL on cancel.")
    weights_dir: Path | None = Field(
        None,
        description="Folder of model files a job form may name (e.g. an LPIPS checkpoint); default "
        "DATA_DIR/weights. A path typed in a form must lie in it or in the data directory.",
    )
    executor: Literal["local", "slurm"] = Field(
        "local",
        description="Where training jobs run: local subprocesses, or a SLURM cluster (docs/cluster.md).",
    )
    executor_config: Path | None = Field(
        None,
        description="Executor config file (default: $UNIT_COLLECT_EXECUTOR_CONFIG, else "
        "~/.config/unit-collect/executor.yaml).",
    )

    @field_validator("sensor", "mocap")
    @classmethod
    def _not_blank(cls, value: str) -> str:
        if not value.strip():
            raise ValueError("must not be empty")
        return value.strip()

    @model_validator(mode="after")
    def _token_when_exposed(self) -> ServiceSettings:
        if not is_loopback(self.host) and not self.token:
            raise UnsafeSettings(
                f"binding {self.host!r} exposes the rig to the network: set an access token "
                "(--token or UNIT_COLLECT_TOKEN, at least 16 characters) or bind 127.0.0.1"
            )
        return self

    @property
    def slots(self) -> list[str | None]:
        """One entry per job slot: a GPU id, or None where no GPU is pinned."""
        return list(self.gpus) if self.gpus else [None] * self.job_slots

    @property
    def auth_required(self) -> bool:
        """Whether every API and WebSocket request must carry the token."""
        return self.token is not None

    @property
    def datasets_dir(self) -> Path:
        return self.data_dir / "datasets"

    @property
    def runs_dir(self) -> Path:
        return self.data_dir / "runs"

    @property
    def jobs_db(self) -> Path:
        return self.data_dir / "jobs.sqlite"

    @property
    def weights_folder(self) -> Path:
        """Where model files named in a job form are looked up (``weights_dir``, else DATA_DIR/weights)."""
        return self.weights_dir if self.weights_dir is not None else self.data_dir / "weights"
