"""Request and response bodies of the API: the one source of truth for the wire types (-> OpenAPI)."""

from __future__ import annotations

from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, WithJsonSchema, field_validator, model_validator

from training.kinds import ALL_PRESETS, JOB_KINDS
from unit_collect.app.jobs import JobRecord
from unit_collect.app.recorder import FrameLosses, RecorderStatus
from unit_collect.app.service.paths import SafeName
from unit_collect.core.names import Label, ObjectName, Tag

Text = str  # free text; the page always shows it escaped (textContent), never as HTML
INT64_MIN, INT64_MAX = -(2**63), 2**63 - 1
#: A class label: an integer that fits int64 (what training stores it as; strict: ``true`` is not 1),
#: or a name (the label rule of unit_collect.core.names).
ClassLabel = Annotated[int, Field(strict=True, ge=INT64_MIN, le=INT64_MAX)] | Label
#: A (start, stop) range of stored frames, stop exclusive. Described as a plain two-integer array (not
#: JSON Schema 2020's prefixItems) so that every OpenAPI tool reads the items' type.
Span = Annotated[
    tuple[int, int],
    WithJsonSchema(
        {
            "type": "array",
            "items": {"type": "integer", "minimum": 0},
            "minItems": 2,
            "maxItems": 2,
            "description": "(start, stop) stored frames, stop exclusive",
        }
    ),
]


Review = Literal["unreviewed", "accepted", "rejected"]


class _Body(BaseModel):
    """Request bodies refuse unknown fields (a typo is an error, not silently ignored)."""

    model_config = ConfigDict(extra="forbid")


# --- health -------------------------------------------------------------------------------------------


class DeviceHealth(BaseModel):
    spec: str = Field(description="What was asked for (--sensor / --mocap).")
    connected: bool
    detail: str = Field("", description="Device info, or the error that keeps it from working.")


class HealthResponse(BaseModel):
    status: Literal["ok", "starting", "degraded", "review-only"] = Field(
        description="ok; starting: the devices are being connected (the pages work meanwhile); degraded: a "
        "device asked for is not working; review-only: started with --sensor none (episodes, splits and "
        "jobs work, recording does not)."
    )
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
    starting: bool = Field(False, description="The devices and the 3D viewer are still being started.")
    tasks: list[BackgroundTask] = Field(
        default_factory=list,
        description="Work going on in the background, e.g. the demo dataset being written.",
    )


class BackgroundTask(BaseModel):
    """Progress of a background job outside the queue, as it reports it in DATA_DIR/.progress/NAME.json."""

    title: str
    done: int = Field(ge=0)
    total: int = Field(ge=0)
    detail: str = ""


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
    frozen_split: str | None = Field(
        None, description="Digest of the dataset's frozen split; null when none is frozen yet."
    )


class EpisodeInfo(BaseModel):
    """One episode as the Episodes page lists it (the store's metadata plus its index)."""

    index: int
    uuid: str
    object: str | None
    duration_s: float | None = Field(description="Seconds after trimming.")
    n_frames: int | None = Field(description="Frames after trimming.")
    status: str
    deleted: bool
    tags: list[str]
    notes: str
    class_label: int | str | None
    trim: Span | None
    invalid_spans: list[Span]
    created: str
    recovered: bool
    stored_frames: int | None = Field(None, description="Frames on disk (before trimming).")
    stored_duration_s: float | None = Field(None, description="Seconds on disk (before trimming).")
    has_pose: bool = False
    review: Review = Field(
        "unreviewed",
        description="unreviewed (new episodes), accepted or rejected. Unreviewed and accepted episodes are "
        "trained on (the store's status 'valid'); rejected ones are kept but not trained on.",
    )
    rate_hz: float | None = Field(None, description="Measured frame rate of the recording (frames/s).")
    pose_valid_fraction: float | None = Field(
        None, description="Kept frames whose pose is tracked (pose_valid), 0-1; null without poses."
    )
    frames_lost: dict[str, int] = Field(
        default_factory=dict,
        description="Frames lost while recording, by cause (from the recorder's metadata, when it says).",
    )
    quality_tags: list[str] = Field(
        default_factory=list,
        description="Tags the recorder set (mocap_silent, ...): kept when the tags are edited.",
    )


class EpisodeLabels(_Body):
    """Fields a user edits; each is optional, only those given change.

    ``object``, ``class_label`` and ``split_group`` may be set to ``null`` (cleared); ``tags``, ``notes``,
    ``status`` and ``invalid_spans`` may not (send ``[]`` or ``""`` to clear them). Invalid spans that
    overlap or touch are merged, so the stored list is sorted and disjoint whatever order they came in.
    """

    object: ObjectName | None = None
    class_label: ClassLabel | None = Field(None, description="Class of the whole episode (int64 or a name).")
    tags: list[Tag] = Field(None, max_length=50, json_schema_extra={"default": None})  # type: ignore[assignment]
    notes: Text = Field(None, max_length=10_000, json_schema_extra={"default": None})  # type: ignore[assignment]
    status: Literal["valid", "rejected"] = Field(  # type: ignore[assignment]
        None,
        description="accept (valid) / reject (older spelling of review).",
        json_schema_extra={"default": None},
    )
    review: Review = Field(  # type: ignore[assignment]
        None,
        description="accepted / rejected / back to unreviewed (Accept, Reject on the Episodes page).",
        json_schema_extra={"default": None},
    )
    invalid_spans: list[Span] = Field(  # type: ignore[assignment]
        None,
        max_length=1000,
        description="(start, stop) stored-frame ranges whose pose is not trusted; merged when they overlap.",
        json_schema_extra={"default": None},
    )
    split_group: Label | None = None

    @field_validator("invalid_spans")
    @classmethod
    def _merge_spans(cls, spans: list[tuple[int, int]]) -> list[tuple[int, int]]:
        for start, stop in spans:
            if not 0 <= start < stop:
                raise ValueError(f"invalid span ({start}, {stop}): need 0 <= start < stop")
        merged: list[tuple[int, int]] = []
        for start, stop in sorted(spans):
            if merged and start <= merged[-1][1]:  # overlapping or adjacent: one span
                merged[-1] = (merged[-1][0], max(merged[-1][1], stop))
            else:
                merged.append((start, stop))
        return merged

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
    object: ObjectName = Field(description="Object pressed in this session.")


class RecordingStart(_Body):
    dataset: SafeName | None = Field(None, description="Defaults to the selected dataset.")
    object: ObjectName | None = Field(None, description="Defaults to the selected one.")
    countdown_s: float = Field(3.0, ge=0, le=30)
    duration_s: float | None = Field(None, gt=0, le=3600, description="Stop by itself after this long.")
    operator: Label | None = None
    session: Label | None = Field(None, description="Recording session id (episode metadata).")
    notes: Text = Field("", max_length=10_000)
    tags: list[Tag] = Field(default_factory=list, max_length=50)


class EpisodeEnd(BaseModel):
    index: int | None
    uuid: str | None = Field(None, description="Of the committed episode; null when nothing was committed.")
    frames: int
    duration_s: float
    tags: list[str]
    reason: str
    frames_lost: FrameLosses = Field(
        default_factory=FrameLosses,
        description="Ticks that wrote no frame, by cause (sensor, recorder, disk).",
    )


class RecordingStatus(BaseModel):
    """Who records what: shared by every browser, so a reload shows the same state."""

    dataset: str | None
    object: str | None
    health: RecorderStatus | None = Field(None, description="The recorder's health line (None: no sensor).")
    line: str = Field("", description="The health line as text.")
    last_result: EpisodeEnd | None = Field(
        None, description="How the last episode ended (Stop, its duration, ...); null before the first one."
    )
    sensor_error: str | None = None
    problem: str | None = Field(
        None, description="Why the selected dataset cannot take this rig's episodes (Record is refused)."
    )
    discardable: int | None = Field(
        None,
        description="Index of the episode Discard last would delete: the last one recorded into the selected "
        "dataset since it was selected, while it is still the dataset's last and not deleted.",
    )
    discarded: EpisodeInfo | None = Field(None, description="Only in the answer to discard-last.")


# --- jobs --------------------------------------------------------------------------------------------------


#: The job kinds and presets of the registry (training.kinds): the API accepts exactly these.
JobKindName = Literal[tuple(JOB_KINDS)]  # type: ignore[valid-type]
PresetName = Literal[ALL_PRESETS]  # type: ignore[valid-type]


class JobCreate(_Body):
    kind: JobKindName
    dataset: SafeName
    preset: PresetName = Field("tiny", description="A preset of the kind (GET /api/jobs/kinds lists them).")
    name: Text = Field("", max_length=120)
    representation: SafeName | None = Field(
        None, description="Job id of a pretraining run whose encoder the head/policy uses."
    )
    config: dict[str, Any] = Field(default_factory=dict, description="Overrides of the preset, nested.")
    resources: dict[str, Any] | None = Field(
        None,
        description="Cluster resources over the executor's defaults (GET /api/jobs/executor has their "
        "schema); only for a cluster executor.",
    )


class JobOut(JobRecord):
    progress: dict[str, Any] | None = Field(
        None, description="progress.json of the run (fraction, eta_s, ...)."
    )
    summary: dict[str, Any] | None = Field(None, description="summary.json once the job finished.")
    images: list[str] = Field(default_factory=list, description="PNG names under images/, oldest first.")
    cancellable: bool = Field(False, description="Cancel applies (queued or running).")
    resumable: bool = Field(False, description="Resume applies (ended without succeeding).")


class JobKindInfo(BaseModel):
    kind: str
    title: str
    schema_: dict[str, Any] = Field(alias="schema", description="JSON schema of the config model.")
    defaults: dict[str, dict[str, Any]] = Field(
        description="The resolved config of each preset (paths are placeholders, set from the job's fields)."
    )
    needs_representation: bool
    path_fields: list[str] = Field(
        description="Config fields set from the job's dataset/representation, not from the form."
    )

    model_config = ConfigDict(populate_by_name=True)


class ExecutorInfo(BaseModel):
    """Where the server's jobs run, and the resources a job may ask for there."""

    name: str = Field(description="local (subprocesses of the server) or slurm.")
    resources_schema: dict[str, Any] | None = Field(
        None, description="JSON schema of a job's resources; null when the executor takes none."
    )
    defaults: dict[str, Any] | None = Field(None, description="Resources a job gets when it names none.")
    shared_roots: list[str] = Field(
        default_factory=list, description="Folders the cluster sees; datasets and runs must be under one."
    )


class LogChunk(BaseModel):
    text: str
    offset: int = Field(description="Byte offset to ask for next.")


class MetricsChunk(BaseModel):
    records: list[dict[str, Any]]
    offset: int


HealthResponse.model_rebuild()
