"""The 10 Hz recorder: one package, one module per concept.

- :mod:`~unit_collect.app.recorder.engine`: :class:`Recorder`, the tick loop and episodes;
- :mod:`~unit_collect.app.recorder.ticks`: which frame each tick takes (read late if need be);
- :mod:`~unit_collect.app.recorder.mocap_health`: pose buffers, alignment, the mocap stream's health;
- :mod:`~unit_collect.app.recorder.episode`: the episode being written and its metadata counters;
- :mod:`~unit_collect.app.recorder.threads`: the listener and disk-writer threads;
- :mod:`~unit_collect.app.recorder.layout`: what a rig writes, and the checks against a store;
- :mod:`~unit_collect.app.recorder.config`: configs and status models;
- :mod:`~unit_collect.app.recorder.rig`: one rig spec, ``open_rig`` and ``episode_meta`` for every front end.

See docs/recording.md.
"""

from __future__ import annotations

from unit_collect.app.recorder.config import (
    TAG_CLOCK_JUMP,
    TAG_MOCAP_RESTARTED,
    TAG_MOCAP_SILENT,
    TAG_SENSOR_DISCONNECTED,
    EpisodeResult,
    FrameListener,
    FrameLosses,
    LiveFrame,
    MocapState,
    RecorderConfig,
    RecorderState,
    RecorderStatus,
)
from unit_collect.app.recorder.engine import Recorder
from unit_collect.app.recorder.layout import (
    MAX_EPISODE_S,
    POSE_FRAME_EXTRA,
    PoseFrame,
    RigLayout,
    check_duration,
    check_rate,
    check_store_keys,
    check_store_layout,
    frame_keys,
    pose_frame_of,
    raw_fields,
    rig_layout,
)
from unit_collect.app.recorder.rig import CaptureMode, DeviceRig, RigSpec, episode_meta, open_rig

__all__ = [
    "MAX_EPISODE_S",
    "POSE_FRAME_EXTRA",
    "TAG_CLOCK_JUMP",
    "TAG_MOCAP_RESTARTED",
    "TAG_MOCAP_SILENT",
    "TAG_SENSOR_DISCONNECTED",
    "CaptureMode",
    "DeviceRig",
    "EpisodeResult",
    "FrameListener",
    "FrameLosses",
    "LiveFrame",
    "MocapState",
    "PoseFrame",
    "Recorder",
    "RecorderConfig",
    "RecorderState",
    "RecorderStatus",
    "RigLayout",
    "RigSpec",
    "check_duration",
    "check_rate",
    "check_store_keys",
    "check_store_layout",
    "episode_meta",
    "frame_keys",
    "open_rig",
    "pose_frame_of",
    "raw_fields",
    "rig_layout",
]
