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
