"""Per-episode metadata (:class:`EpisodeMeta`), stored as plain JSON in the store's root attributes.

Every field is JSON-native so that ``json.load(open(".../replay_buffer.zarr/.zattrs"))["episodes"]``
reads it without our code. The store fills ``n_frames``, ``raw_samples``, ``duration_s`` and
``rate_hz`` itself when an episode is committed; users set the rest.
"""

from __future__ import annotations

import uuid as uuid_lib
from datetime import datetime, timezone
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

EpisodeStatus = Literal["valid", "rejected"]

#: Fields that only the store sets (``relabel`` refuses them).
STORE_MANAGED_FIELDS = frozenset({"uuid", "n_frames", "raw_samples", "recovered", "deleted", "trim"})


#: What an episode uuid may look like: safe in file names, URLs and logs (no '/', no leading '.').
UUID_PATTERN = r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,127}$"


def _utc_now() -> datetime:
    return datetime.now(timezone.utc)


def new_uuid() -> str:
    """A fresh episode uuid (32 lowercase hex digits)."""
    return uuid_lib.uuid4().hex


class EpisodeMeta(BaseModel):
    """What one episode is: who recorded what, with which sensor, and whether to use it.

    ``trim`` is ``(start, stop)`` in frames relative to the episode's first stored frame (stop
    exclusive); readers that go through :class:`~unit_collect.core.store.EpisodeStore` see only that range,
    ``compact()`` makes it physical. ``invalid_spans`` lists ``(start, stop)`` frame ranges (relative,
    stop exclusive) whose pose should not be trusted (tracking lost, slipping contact, ...).
    """

    model_config = ConfigDict(extra="forbid", validate_assignment=True)

    uuid: str = Field(
        default_factory=new_uuid,
        pattern=UUID_PATTERN,
        description="Stable id, kept across merges: letters, digits, '_', '-', '.' (not first), <= 128.",
    )
    object: str | None = Field(None, description="Name of the pressed object, e.g. 'allen_key'.")
    sensor_serial: str | None = Field(None, description="GelSight serial, e.g. 'R0B 2G3K-V8RN', or 'sim'.")
    crop_profile: str | None = Field(None, description="Name of the crop used to make 240x320 frames.")
    operator: str | None = Field(None, description="Who recorded the episode.")
    session: str | None = Field(None, description="Recording session id (e.g. one sitting at the rig).")
    notes: str = Field("", description="Free text.")
    created: datetime = Field(default_factory=_utc_now, description="When recording started (UTC).")
    duration_s: float | None = Field(None, ge=0, description="Last minus first frame timestamp, seconds.")
    rate_hz: float | None = Field(None, ge=0, description="Measured frame rate, frames per second.")
    status: EpisodeStatus = Field("valid", description="'rejected' episodes are kept but not trained on.")
    recovered: bool = Field(False, description="Frames salvaged from a writer that died mid-episode.")
    deleted: bool = Field(False, description="Soft-deleted: hidden from splits/loaders until compact().")
    tags: list[str] = Field(default_factory=list)
    trim: tuple[int, int] | None = Field(None, description="(start, stop) frames kept, relative.")
    class_label: int | str | None = Field(None, description="Class of the whole episode (classification).")
    split_group: str | None = Field(None, description="Episodes sharing a group stay on one split side.")
    invalid_spans: list[tuple[int, int]] = Field(default_factory=list)
    camera: dict[str, Any] = Field(default_factory=dict, description="Camera settings read back.")
    n_frames: int | None = Field(None, ge=0, description="Stored frames (set by the store).")
    raw_samples: dict[str, int] = Field(default_factory=dict, description="Samples per raw stream.")
    extra: dict[str, Any] = Field(default_factory=dict, description="Anything else, JSON-serialisable.")

    @field_validator("created")
    @classmethod
    def _aware(cls, value: datetime) -> datetime:
        # Naive datetimes are ambiguous across machines; read them as UTC.
        return value if value.tzinfo is not None else value.replace(tzinfo=timezone.utc)

    @field_validator("invalid_spans")
    @classmethod
    def _spans_ordered(cls, spans: list[tuple[int, int]]) -> list[tuple[int, int]]:
        for start, stop in spans:
            if not 0 <= start <= stop:
                raise ValueError(f"invalid span ({start}, {stop}): need 0 <= start <= stop")
        return spans

    @model_validator(mode="after")
    def _trim_in_range(self) -> EpisodeMeta:
        if self.trim is not None:
            start, stop = self.trim
            if not 0 <= start < stop:
                raise ValueError(f"trim ({start}, {stop}): need 0 <= start < stop")
            if self.n_frames is not None and stop > self.n_frames:
                raise ValueError(f"trim ({start}, {stop}) goes past the episode's {self.n_frames} frames")
        return self

    @property
    def is_active(self) -> bool:
        """True if splits and loaders should use this episode (not deleted, not rejected)."""
        return not self.deleted and self.status == "valid"

    def to_json(self) -> dict[str, Any]:
        """The JSON dict stored in the zarr attributes."""
        return self.model_dump(mode="json")
