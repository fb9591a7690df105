"""Request and response bodies of the API: the one source of truth for the wire types (-> OpenAPI)."""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from unit_collect.jobs import JobRecord
from unit_collect.recorder import RecorderStatus
from unit_collect.service.paths import SafeName

Text = str  # free text; the page always shows it escaped (textContent), never as HTML


class _Body(BaseModel):
    """Request bodies refuse unknown fields (a typo is an error, not silently ignored)."""

    model_config = ConfigDict(extra="forbid")


# --- health -------------------------------------------------------------------------------------------


class DeviceHealth(BaseModel):
    spec: str = Field(description="What was asked for (--sensor / --mocap).")
    connected: bool
    detail: str = Field("", description="Device info, or the error that keeps it from working.")


class HealthResponse(BaseModel):
    status: Literal["ok", "degraded"]
    version: str
    data_dir: str
    disk_free_gb: float | None
    sensor: DeviceHealth
    mocap: DeviceHealth
    recording: RecordingStatus | None
    viewer_port: int | None = Field(
        None, description="viser's port on 127.0.0.1 (browsers open it at /viewer/); null with --no-viewer."
    )
    jobs_running: int
    jobs_queued: int
    auth_required: bool
    hints: list[str] = Field(
        default_factory=list,
        description="Setup problems to show the user, e.g. datasets outside DATA_DIR/datasets/ (not listed).",
    )


# --- datasets and episodes ------------------------------------------------------------------------------


class DatasetCreate(_Body):
    name: SafeName = Field(description="Directory name under the data directory's datasets/.")


class ObjectMinutes(BaseModel):
    object: str | None
    episodes: int
    minutes: float


class DatasetInfo(BaseModel):
    name: str
    episodes: int = Field(description="Episodes that are not deleted.")
    deleted: int
    frames: int
    minutes: float
    objects: list[ObjectMinutes]
    target_minutes: float
    recording: bool = Field(description="The rig is recording into this dataset now.")


class EpisodeInfo(BaseModel):
    """One episode as the Episodes page lists it (the store's metadata plus its index)."""

    index: int
    uuid: str
    object: str | None
    duration_s: float | None
    n_frames: int | None = Field(description="Frames after trimming.")
    status: str
    deleted: bool
    tags: list[str]
    notes: str
    class_label: int | str | None
    trim: tuple[int, int] | None
    invalid_spans: list[tuple[int, int]]
    created: str
    recovered: bool
    stored_frames: int | None = Field(None, description="Frames on disk (before trimming).")
    has_pose: bool = False


class EpisodeLabels(_Body):
    """Fields a user edits; each is optional, only those given change."""

    object: Text | None = Field(None, max_length=200)
    class_label: int | Text | None = Field(None, description="Class of the whole episode.")
    tags: list[Text] | None = Field(None, max_length=50)
    notes: Text | None = Field(None, max_length=10_000)
    status: Literal["valid", "rejected"] | None = Field(None, description="accept (valid) / reject.")
    invalid_spans: list[tuple[int, int]] | None = Field(
        None, max_length=1000, description="(start, stop) stored-frame ranges whose pose is not trusted."
    )
    split_group: Text | None = Field(None, max_length=200)

    @model_validator(mode="after")
    def _something(self) -> EpisodeLabels:
        if not self.model_fields_set:
            raise ValueError("give at least one field to change")
        return self


class TrimRequest(_Body):
    start: int = Field(ge=0, description="First stored frame kept.")
    stop: int = Field(gt=0, description="One past the last stored frame kept.")

    @model_validator(mode="after")
    def _ordered(self) -> TrimRequest:
        if self.stop <= self.start:
            raise ValueError(f"stop ({self.stop}) must be greater than start ({self.start})")
        return self


class EpisodeSeries(BaseModel):
    """Per-frame series of an episode for the pose plots (stored frames, before trimming)."""

    timestamp: list[float]
    pose: list[list[float]] | None = Field(None, description="(N, 7) T_sensor_object, xyz metres + xyzw.")
    pose_valid: list[bool] | None = None
    true_pose: list[list[float]] | None = None


# --- recording ---------------------------------------------------------------------------------------------


class RecordingSelect(_Body):
    dataset: SafeName
    object: Text = Field(min_length=1, max_length=200, description="Object pressed in this session.")


class RecordingStart(_Body):
    dataset: SafeName | None = Field(None, description="Defaults to the selected dataset.")
    object: Text | None = Field(
        None, min_length=1, max_length=200, description="Defaults to the selected one."
    )
    countdown_s: float = Field(3.0, ge=0, le=30)
    duration_s: float | None = Field(None, gt=0, le=3600, description="Stop by itself after this long.")
    operator: Text | None = Field(None, max_length=200)
    notes: Text = Field("", max_length=10_000)
    tags: list[Text] = Field(default_factory=list, max_length=50)


class EpisodeEnd(BaseModel):
    index: int | None
    frames: int
    duration_s: float
    tags: list[str]
    reason: str


class RecordingStatus(BaseModel):
    """Who records what: shared by every browser, so a reload shows the same state."""

    dataset: str | None
    object: str | None
    health: RecorderStatus | None = Field(None, description="The recorder's health line (None: no sensor).")
    line: str = Field("", description="The health line as text.")
    last_result: EpisodeEnd | None = None
    sensor_error: str | None = None


# --- jobs --------------------------------------------------------------------------------------------------


class JobCreate(_Body):
    kind: Literal["pretrain", "pose", "classify", "policy"]
    dataset: SafeName
    preset: Literal["paper", "small", "tiny"] = "tiny"
    name: Text = Field("", max_length=120)
    representation: SafeName | None = Field(
        None, description="Job id of a pretraining run whose encoder the head/policy uses."
    )
    config: dict[str, Any] = Field(default_factory=dict, description="Overrides of the preset, nested.")


class JobOut(JobRecord):
    progress: dict[str, Any] | None = Field(
        None, description="progress.json of the run (fraction, eta_s, ...)."
    )
    summary: dict[str, Any] | None = Field(None, description="summary.json once the job finished.")
    images: list[str] = Field(default_factory=list, description="PNG names under images/, oldest first.")


class JobKindInfo(BaseModel):
    kind: str
    title: str
    schema_: dict[str, Any] = Field(alias="schema", description="JSON schema of the config model.")
    defaults: dict[str, dict[str, Any]] = Field(
        description="The resolved config of each preset (paths are placeholders, set from the job's fields)."
    )
    needs_representation: bool

    model_config = ConfigDict(populate_by_name=True)


class LogChunk(BaseModel):
    text: str
    offset: int = Field(description="Byte offset to ask for next.")


class MetricsChunk(BaseModel):
    records: list[dict[str, Any]]
    offset: int


HealthResponse.model_rebuild()
