"""The one source of truth for UniT Collect's conventions.

Every module that writes or reads frames, poses or timestamps takes its units, orders, shapes and key
names from here; stores record them in their attributes (:func:`conventions_attrs`) so a dataset says
what it holds without our code or docs.

Summary (see docs/conventions.md):
- Time: seconds, float64, this host's wall clock (UTC epoch), taken at capture (not at arrival).
- Position: metres. Rotation: unit quaternion, scalar LAST, ``(qx, qy, qz, qw)``.
- A pose is a ``(7,)`` float vector ``(x, y, z, qx, qy, qz, qw)``: the object's pose in the sensor
  frame for ``6Dpose`` (``T_sensor_object``), its rotation alone for ``3Dpose``.
- World frame: Z up, right-handed (Motive streams Y up; :mod:`hardware.natnet` converts on receipt).
- Tactile images: ``(240, 320, 3)`` uint8, colour order BGR (as in the UniT data and checkpoints).
- Model input: ``(3, 128, 160)`` float32 in ``[0, 1]``, bilinear resize, same colour order as stored.
"""

from __future__ import annotations

from typing import Final, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict

# --- data keys (diffusion_policy / UniT replay-buffer names) --------------------------------------
TACTILE_KEY: Final = "tactile_image"
POSE6D_KEY: Final = "6Dpose"
POSE3D_KEY: Final = "3Dpose"
TIMESTAMP_KEY: Final = "timestamp"
POSE_VALID_KEY: Final = "pose_valid"
LABEL_KEY: Final = "label"
SHEAR_KEY: Final = "shear"
TRUE_POSE6D_KEY: Final = "true_6Dpose"  # simulator ground truth, only in simulated episodes
#: Per-frame bool: the object touches the gel (simulated episodes: the simulator's truth). Frames without
#: contact carry interpolated poses (lift-off, travel): pose jobs use contact frames only.
CONTACT_KEY: Final = "contact"
CONTACT_AREA_KEY: Final = "contact_area_mm2"  # per-frame float32: the touching area, mm^2 of gel

# --- shapes -----------------------------------------------------------------------------------------
TACTILE_HEIGHT: Final = 240
TACTILE_WIDTH: Final = 320
TACTILE_SHAPE: Final = (TACTILE_HEIGHT, TACTILE_WIDTH, 3)
MODEL_INPUT_HW: Final = (128, 160)
MARKER_GRID: Final = (7, 9)  # rows x columns of gel markers at 240x320
POSE6D_DIM: Final = 7
POSE3D_DIM: Final = 4

# --- orders and units -------------------------------------------------------------------------------
ColorOrder = Literal["BGR", "RGB"]
COLOR_ORDER: Final[ColorOrder] = "BGR"
QUAT_ORDER: Final = "xyzw"
POSITION_UNIT: Final = "m"
TIME_UNIT: Final = "s"
TIME_BASE: Final = "host wall clock, seconds since the UTC epoch, at capture"
POSE_FRAME: Final = "sensor"  # 6Dpose is T_sensor_object
WORLD_UP: Final = "z"

# --- what counts as an image key ----------------------------------------------------------------------
#: The smallest height and width of an image frame: smaller uint8 grids are features, not pictures.
MIN_IMAGE_SIDE: Final = 32
IMAGE_CHANNELS: Final = (1, 3, 4)


def is_image(frame_shape: tuple[int, ...], dtype: object) -> bool:
    """THE rule for "is this per-frame key an image?", used by the store (1-frame chunks, the image codec),
    the loader (scaled to [0, 1], resized, channels first) and the split audit.

    An image frame is uint8, ``(H, W)`` or ``(H, W, C)`` with ``C`` in 1, 3 or 4, and both ``H`` and ``W``
    at least :data:`MIN_IMAGE_SIDE` (32) pixels: a 48x48 thumbnail is an image, a 7x9 marker grid is not.
    """
    shape = tuple(int(v) for v in frame_shape)
    if np.dtype(dtype) != np.uint8 or len(shape) not in (2, 3):  # type: ignore[call-overload]
        return False
    if len(shape) == 3 and shape[2] not in IMAGE_CHANNELS:
        return False
    return min(shape[:2]) >= MIN_IMAGE_SIDE


def is_colour_image(frame_shape: tuple[int, ...], dtype: object) -> bool:
    """An image by :func:`is_image` with three channels: what the models take (tactile frames, cameras)."""
    return is_image(frame_shape, dtype) and len(frame_shape) == 3 and int(frame_shape[2]) == 3


DEFAULT_RATE_HZ: Final = 10.0
DEFAULT_TARGET_MINUTES: Final = 20.0
DEFAULT_SPLIT_SEED: Final = 42


class Conventions(BaseModel):
    """The conventions a store was written with; saved in the store's root attributes."""

    model_config = ConfigDict(frozen=True, extra="allow")

    color_order: ColorOrder = COLOR_ORDER
    quaternion_order: str = QUAT_ORDER
    position_unit: str = POSITION_UNIT
    time_unit: str = TIME_UNIT
    time_base: str = TIME_BASE
    pose_frame: str = POSE_FRAME
    world_up: str = WORLD_UP
    tactile_shape: tuple[int, int, int] = TACTILE_SHAPE


def conventions_attrs(**overrides: object) -> dict:
    """The conventions as a JSON-ready dict for zarr attributes (``overrides`` e.g. ``color_order``)."""
    return Conventions(**overrides).model_dump(mode="json")
