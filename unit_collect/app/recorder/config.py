"""The recorder's models: its config, its health line, what listeners get and how an episode ended.

Pydantic models at the boundary: the same :class:`RecorderConfig` drives the CLI, the dashboard form and
each episode's ``extra.recorder``; :class:`RecorderStatus` is what the service sends to every browser.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from unit_collect.core.conventions import DEFAULT_RATE_HZ, DEFAULT_TARGET_MINUTES

RecorderState = Literal["idle", "countdown", "recording"]
MocapState = Literal["none", "waiting", "ok", "silent"]

TAG_SENSOR_DISCONNECTED = "sensor_disconnected"
TAG_CLOCK_JUMP = "clock_jump"
TAG_MOCAP_SILENT = "mocap_silent"
TAG_MOCAP_RESTARTED = "mocap_restarted"


class RecorderConfig(BaseModel):
    """How to record; the same model drives the CLI, the dashboard form and the episode metadata."""

    model_config = ConfigDict(extra="forbid")

    rate_hz: float = Field(DEFAULT_RATE_HZ, gt=0, le=60, description="Tick rate (Hz), at most the sensor's.")
    countdown_s: float = Field(0.0, ge=0, le=60, description="Countdown before an episode starts (s).")
    max_gap_s: float = Field(0.05, gt=0, le=1, description="Longest mocap gap that is interpolated (s).")
    latency_offset_s: float = Field(
        0.0, ge=-1, le=1, description="Added to each frame time before looking up the poses (s)."
    )
    sensor_body: str | None = Field(
        "sensor", min_length=1, description="Mocap rigid body of the sensor; None: single-body mode."
    )
    object_body: str = Field("usb_plug", min_length=1, description="Mocap rigid body of the object.")
    target_minutes: float = Field(DEFAULT_TARGET_MINUTES, gt=0, description="Minutes wanted per object.")
    buffer_s: float = Field(10.0, ge=1, le=600, description="Pose history kept for alignment (s).")
    align_wait_s: float = Field(
        0.5, ge=0, le=2, description="How long a frame waits for the mocap sample after it (s)."
    )
    max_frame_age_ms: float = Field(
        500.0,
        gt=0,
        description="How long after its tick a frame captured in the tick's period may still arrive (ms).",
    )
    mocap_silent_s: float = Field(0.5, gt=0, description="No mocap frame for this long: 'silent' (s).")
    clock_jump_s: float = Field(0.2, gt=0, description="A wall-clock step larger than this is logged (s).")
    raw_stream: str = Field("mocap", min_length=1, description="Name of the raw mocap stream in the store.")

    @model_validator(mode="after")
    def _distinct_bodies(self) -> RecorderConfig:
        if self.sensor_body == self.object_body:
            raise ValueError(
                f"sensor_body and object_body are both {self.object_body!r}; name two rigid bodies, or set "
                "sensor_body=None for single-body mode"
            )
        return self


class FrameLosses(BaseModel):
    """Ticks of an episode that wrote no frame, by cause. Every tick writes a frame or counts one here."""

    model_config = ConfigDict(extra="forbid")

    sensor: int = Field(0, ge=0, description="The sensor captured no frame in the tick's period.")
    recorder: int = Field(
        0, ge=0, description="A frame was captured but the recorder took it too late (ring overwritten)."
    )
    disk: int = Field(0, ge=0, description="The frame was taken but the store refused to write it.")

    @property
    def total(self) -> int:
        """All lost frames."""
        return self.sensor + self.recorder + self.disk

    def text(self) -> str:
        """``lost 3 (sensor 2, recorder 1, disk 0)`` or ``lost 0``."""
        if not self.total:
            return "lost 0"
        return f"lost {self.total} (sensor {self.sensor}, recorder {self.recorder}, disk {self.disk})"


class RecorderStatus(BaseModel):
    """The health line: what a researcher at the rig needs to see while recording."""

    state: RecorderState
    object_name: str | None = None
    countdown_left_s: float = 0.0
    episode_frames: int = 0
    episode_s: float = 0.0
    measured_rate_hz: float = 0.0
    rate_hz: float
    dropped_frames: int = Field(
        0, description="Ticks of this episode that wrote no frame (frames_lost.total)."
    )
    frames_lost: FrameLosses = Field(
        default_factory=FrameLosses, description="This episode's lost frames by cause."
    )
    last_episode_frames_lost: FrameLosses | None = Field(
        None, description="Lost frames by cause of the episode that ended last (None before the first)."
    )
    late_ticks: int = Field(0, description="Ticks of this episode that ran more than half a period late.")
    pose_valid_fraction: float | None = None
    mocap: MocapState = "none"
    mocap_rate_hz: float = 0.0
    mocap_latency_ms: float | None = Field(None, description="Receive time minus exposure time (ms).")
    mocap_restarts: int = 0
    tracking: dict[str, bool] = Field(default_factory=dict, description="Body name -> tracked now.")
    disk_free_gb: float | None = None
    minutes_recorded: float = Field(0.0, description="Committed minutes for this object + current episode.")
    target_minutes: float
    clock_jumps: int = 0
    sensor_error: str | None = None
    last_episode: int | None = Field(None, description="Index of the last committed episode.")

    def line(self) -> str:
        """One line for a terminal."""
        parts = [self.state]
        if self.state == "countdown":
            parts.append(f"starts in {self.countdown_left_s:.1f}s")
        if self.state == "recording":
            parts.append(f"{self.episode_frames} frames {self.episode_s:.1f}s")
        parts.append(f"{self.measured_rate_hz:.1f}/{self.rate_hz:g} Hz")
        parts.append(self.frames_lost.text())
        if self.mocap == "none":
            parts.append("mocap none")
        else:
            lat = f" {self.mocap_latency_ms:.1f}ms" if self.mocap_latency_ms is not None else ""
            parts.append(f"mocap {self.mocap} {self.mocap_rate_hz:.0f}Hz{lat}")
            parts.append(" ".join(f"{k}:{'ok' if v else 'LOST'}" for k, v in self.tracking.items()))
            if self.pose_valid_fraction is not None:
                parts.append(f"valid {100 * self.pose_valid_fraction:.0f}%")
        if self.disk_free_gb is not None:
            parts.append(f"disk {self.disk_free_gb:.1f}GB")
        if self.object_name:
            parts.append(f"{self.object_name} {self.minutes_recorded:.1f}/{self.target_minutes:g} min")
        if self.clock_jumps:
            parts.append(f"clock jumps {self.clock_jumps}")
        if self.sensor_error:
            parts.append(f"SENSOR: {self.sensor_error}")
        return " | ".join(parts)


@dataclass(frozen=True)
class LiveFrame:
    """What frame listeners receive: one aligned frame (written to the store when ``recording``)."""

    image: np.ndarray
    timestamp: float
    index: int
    pose: np.ndarray | None
    pose_valid: bool
    true_pose: np.ndarray | None
    shear: np.ndarray | None
    recording: bool
    episode_frame: int | None


@dataclass(frozen=True)
class EpisodeResult:
    """How an episode ended: its store index and uuid (``None`` when not committed, e.g. cancelled in
    the countdown), frames, tags, and the frames lost by cause."""

    index: int | None
    frames: int
    duration_s: float
    tags: tuple[str, ...]
    reason: str
    uuid: str | None = None
    frames_lost: FrameLosses = field(default_factory=FrameLosses)

    def line(self) -> str:
        """The end-of-episode line of ``unit-collect record``."""
        tags = f", tags {', '.join(self.tags)}" if self.tags else ""
        if self.index is None:
            return f"no episode was committed ({self.reason})"
        return (
            f"episode {self.index} committed: {self.frames} frames, {self.duration_s:.1f} s, "
            f"{self.frames_lost.text()} ({self.reason}{tags})"
        )


FrameListener = Callable[[LiveFrame], None]
