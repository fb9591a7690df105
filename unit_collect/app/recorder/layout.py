"""What a rig writes into a store, and the checks that refuse a rig before it records into the wrong one.

A store holds one key set, one raw mocap layout and poses in one frame of reference, so a rig that would
write anything else is refused before the countdown (``FrameError`` saying what differs and which option
to change) rather than after minutes of recording. The CLI, the dashboard and the recorder all check here.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import zarr

from hardware.sensor import SensorInfo
from unit_collect.app.recorder.config import RecorderConfig
from unit_collect.core.conventions import (
    POSE3D_KEY,
    POSE6D_KEY,
    POSE_VALID_KEY,
    SHEAR_KEY,
    TACTILE_KEY,
    TIMESTAMP_KEY,
    TRUE_POSE6D_KEY,
)
from unit_collect.core.store import EpisodeMeta, EpisodeStore, FrameError

_POSE_KEYS = frozenset({POSE6D_KEY, POSE3D_KEY, POSE_VALID_KEY})


def frame_keys(info: SensorInfo, *, with_mocap: bool) -> frozenset[str]:
    """The per-frame keys a rig writes: the image and its time, the poses with a mocap source,
    ``shear`` from a sensor with markers, ``true_6Dpose`` from the simulator."""
    keys = {TACTILE_KEY, TIMESTAMP_KEY}
    if with_mocap:
        keys |= _POSE_KEYS
    if info.markers:
        keys.add(SHEAR_KEY)
    if info.kind == "sim":
        keys.add(TRUE_POSE6D_KEY)
    return frozenset(keys)


def check_store_keys(store: EpisodeStore, keys: frozenset[str]) -> None:
    """Raise ``FrameError`` when ``store`` already holds frames with other keys than ``keys``.

    A store takes one key set, so such an episode could never be committed: saying so before the
    countdown beats recording for minutes and failing on every frame.
    """
    required = store.required_keys  # None while any key set is accepted (a store of ours, no frames)
    if required is None:
        return
    have = set(required)
    missing, extra = sorted(have - keys), sorted(keys - have)
    if not (missing or extra):
        return
    parts = [f"this rig would not write {missing}"] if missing else []
    parts += [f"it would write {extra}, which the dataset does not have"] if extra else []
    if _POSE_KEYS & set(missing):
        hint = "record with mocap (--mocap sim or --mocap natnet://HOST[:PORT]) or into another dataset"
    elif _POSE_KEYS & set(extra):
        hint = "record with --mocap none or into another dataset"
    else:
        hint = "record with the sensor set-up this dataset was made with, or into another dataset"
    raise FrameError(f"{store.path} was recorded with other keys: {'; '.join(parts)}; {hint}")


#: Longest episode ``duration_s`` accepted (a day): a typo such as ``inf`` or ``1e308`` is refused.
MAX_EPISODE_S = 24 * 3600.0

PoseFrame = Literal["sensor", "world"]
#: Where an episode's ``extra`` says which frame its ``6Dpose`` is in (see :func:`pose_frame_of`).
POSE_FRAME_EXTRA = "pose_frame"

#: Raw mocap fields written per sample, besides ``<body>_pose`` and ``<body>_valid`` per rigid body.
_RAW_BASE_FIELDS = (TIMESTAMP_KEY, "t_received", "frame_number")


def check_duration(duration_s: float, rate_hz: float, *, name: str = "duration_s") -> None:
    """Raise ``ValueError`` (starting with ``name``) unless ``duration_s`` is finite, at most
    ``MAX_EPISODE_S`` and lasts at least one tick at ``rate_hz``."""
    if not math.isfinite(duration_s) or not 0 < duration_s <= MAX_EPISODE_S:
        raise ValueError(
            f"{name}: {duration_s!r} is out of range (allowed: > 0 and <= {MAX_EPISODE_S:g} s, a day)"
        )
    if round(duration_s * rate_hz) < 1:
        raise ValueError(f"{name}: {duration_s:g} s is shorter than one tick (1/{rate_hz:g} s)")


def raw_fields(bodies: tuple[str, ...]) -> frozenset[str]:
    """The fields of a raw mocap sample recorded for rigid ``bodies``."""
    return frozenset((*_RAW_BASE_FIELDS, *(f"{b}_{part}" for b in bodies for part in ("pose", "valid"))))


@dataclass(frozen=True)
class RigLayout:
    """What a rig writes into a store, all of which must match the store's earlier episodes: the
    per-frame ``keys``, the raw mocap stream and its fields (``None``/empty without mocap) and the frame
    of reference of ``6Dpose``: ``"sensor"`` (``T_sensor_object``) or ``"world"`` (single-body mode)."""

    keys: frozenset[str]
    raw_stream: str | None = None
    raw_fields: frozenset[str] = frozenset()
    pose_frame: PoseFrame | None = None


def rig_layout(info: SensorInfo, config: RecorderConfig, *, with_mocap: bool) -> RigLayout:
    """The :class:`RigLayout` of a sensor described by ``info`` recording with ``config``."""
    keys = frame_keys(info, with_mocap=with_mocap)
    if not with_mocap:
        return RigLayout(keys)
    bodies = tuple(b for b in (config.sensor_body, config.object_body) if b)
    frame: PoseFrame = "sensor" if config.sensor_body else "world"
    return RigLayout(keys, config.raw_stream, raw_fields(bodies), frame)


def pose_frame_of(meta: EpisodeMeta) -> PoseFrame | None:
    """The frame of an episode's ``6Dpose``: recorded in ``extra["pose_frame"]``; for episodes recorded
    before that, read from the recorder settings the CLI kept (``extra["recorder"]["sensor_body"]``);
    ``None`` when the metadata does not say."""
    frame = meta.extra.get(POSE_FRAME_EXTRA)
    if frame in ("sensor", "world"):
        return frame
    recorder = meta.extra.get("recorder")
    if isinstance(recorder, dict) and "sensor_body" in recorder:
        return "sensor" if recorder["sensor_body"] else "world"
    return None


def check_store_layout(store: EpisodeStore, layout: RigLayout) -> None:
    """Raise ``FrameError`` when ``store`` holds episodes that ``layout`` does not match: other frame
    keys (:func:`check_store_keys`), another pose frame of reference (world poses beside sensor-frame
    ones in one ``6Dpose`` array), or other raw mocap fields (other rigid bodies: the raw stream would
    be lost). Said before the countdown, not after minutes of recording."""
    check_store_keys(store, layout.keys)
    if store.n_frames == 0 or layout.pose_frame is None:
        return
    frames = {f for f in map(pose_frame_of, store.episode_metas()) if f is not None}
    if not frames and isinstance(store.conventions, dict) and POSE6D_KEY in store.keys:
        frames = {store.conventions.get("pose_frame")} & {"sensor", "world"}
    if frames and frames != {layout.pose_frame}:
        have = " and ".join(sorted(frames))
        how = "--sensor-body none (single-body mode)" if "world" in frames else "a --sensor-body"
        raise FrameError(
            f"{store.path} holds {have}-frame poses (6Dpose) but this rig would record "
            f"{layout.pose_frame}-frame poses; record with {how} like its other episodes, or into another "
            "dataset"
        )
    have_fields = _raw_stream_fields(store, layout.raw_stream) if layout.raw_stream else None
    if have_fields is not None and have_fields != layout.raw_fields:
        raise FrameError(
            f"{store.path} keeps raw mocap stream {layout.raw_stream!r} with fields {sorted(have_fields)}, "
            f"but this rig would record {sorted(layout.raw_fields)} (other rigid bodies); record with the "
            "--sensor-body / --object-body names of its other episodes, or into another dataset"
        )


def _raw_stream_fields(store: EpisodeStore, stream: str) -> frozenset[str] | None:
    """The fields of raw ``stream`` in ``store`` (``raw/<stream>/data/<field>``), ``None`` if absent."""
    if stream not in store.raw_streams:
        return None
    group = zarr.open_group(str(store.zarr_path), path=f"raw/{stream}/data", mode="r", zarr_format=2)
    return frozenset(group.array_keys())


def check_rate(config: RecorderConfig, info: SensorInfo) -> None:
    """Raise ``ValueError`` when ``config.rate_hz`` exceeds the sensor's frame rate."""
    fps = info.rate_hz
    if fps and config.rate_hz > float(fps) + 1e-6:
        raise ValueError(f"rate_hz {config.rate_hz} exceeds the frame rate of {info.spec} ({fps} Hz)")
