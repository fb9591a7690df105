"""Episode exports for the Episodes page: a CSV of the per-frame series and an MP4 of the tactile video
with the pose written on each frame.

The MP4 is written by OpenCV's ``VideoWriter``. Which codecs this OpenCV wheel can write was checked
(opencv-python-headless 5.1): no H.264 (its FFmpeg offers only the hardware ``h264_v4l2m2m``, which needs
a device); MPEG-4 Part 2 (``mp4v``) encodes a 640x480 frame in ~15 ms; VP9 in MP4 (``vp09``) plays in
browsers but takes ~0.5 s a frame on one core (a minute-long episode: five minutes). So the export is
MPEG-4 Part 2, which VLC, mpv, QuickTime and video editors open (browsers do not play it); VP9 is the
fallback where ``mp4v`` is missing. :data:`CODECS` is that order.
"""

from __future__ import annotations

import csv
import io
import logging
import tempfile
from pathlib import Path

import cv2
import numpy as np

from unit_collect.app.service.datasets import episode_arrays
from unit_collect.app.service.errors import Unavailable
from unit_collect.core.conventions import TACTILE_KEY
from unit_collect.core.store import EpisodeStore

logger = logging.getLogger(__name__)

#: (fourcc, what it is) tried in this order.
CODECS = (("mp4v", "MPEG-4 Part 2"), ("VP90", "VP9"))
POSE_COLUMNS = ("x_mm", "y_mm", "z_mm", "qx", "qy", "qz", "qw")


def _pose_cells(pose: np.ndarray) -> list[str]:
    """A ``T_sensor_object`` row (metres + xyzw) as the CSV's cells: position in mm, the quaternion."""
    return [f"{v * 1000:.4f}" for v in pose[:3]] + [f"{v:.6f}" for v in pose[3:7]]


def episode_csv(store: EpisodeStore, index: int) -> str:
    """One row per stored frame: ``frame, kept, invalid_span, timestamp, t_s``, the pose (mm + xyzw),
    ``pose_valid``, and the simulator's true pose when the dataset has it. ``kept`` is false for frames
    the trim leaves out; ``invalid_span`` is true inside a span marked invalid on the Episodes page."""
    meta = store.episode_meta(index)
    full = store.episode_range(index)
    n = full.stop - full.start
    data = episode_arrays(store, index)
    start, stop = meta.trim or (0, n)
    invalid = np.zeros(n, dtype=bool)
    for a, b in meta.invalid_spans:
        invalid[a:b] = True
    ts = data["timestamp"]
    header = ["frame", "kept", "invalid_span", "timestamp", "t_s"]
    if data["pose"] is not None:
        header += [*POSE_COLUMNS, "pose_valid"]
    if data["true_pose"] is not None:
        header += [f"true_{c}" for c in POSE_COLUMNS]
    out = io.StringIO()
    writer = csv.writer(out, lineterminator="\n")
    writer.writerow(header)
    for i in range(n):
        row: list[object] = [i, int(start <= i < stop), int(invalid[i])]
        row += [f"{ts[i]:.6f}", f"{ts[i] - ts[0]:.6f}"] if ts is not None else ["", ""]
        if data["pose"] is not None:
            valid = data["pose_valid"]
            ok = bool(valid[i]) if valid is not None else True
            row += (_pose_cells(data["pose"][i]) if ok else [""] * 7) + [int(ok)]
        if data["true_pose"] is not None:
            row += _pose_cells(data["true_pose"][i])
        writer.writerow(row)
    return out.getvalue()


def _overlay(image: np.ndarray, lines: list[tuple[str, tuple[int, int, int]]]) -> np.ndarray:
    """``image`` (BGR) enlarged 2x with text lines at the top left, on a dark band for contrast."""
    frame = cv2.resize(image, (image.shape[1] * 2, image.shape[0] * 2), interpolation=cv2.INTER_LINEAR)
    band = 22 * len(lines) + 8
    frame[:band] = (frame[:band] * 0.35).astype(np.uint8)
    for k, (text, colour) in enumerate(lines):
        cv2.putText(frame, text, (8, 22 + 22 * k), cv2.FONT_HERSHEY_SIMPLEX, 0.55, colour, 1, cv2.LINE_AA)
    return frame


def episode_mp4(store: EpisodeStore, index: int, *, fps: float | None = None) -> tuple[bytes, str]:
    """The episode's kept frames as an MP4 with frame number, time and pose on each; returns the bytes and
    the codec used. 503 when OpenCV can encode none of :data:`CODECS`."""
    meta = store.episode_meta(index)
    full = store.episode_range(index)
    n = full.stop - full.start
    start, stop = meta.trim or (0, n)
    data = episode_arrays(store, index)
    ts = data["timestamp"]
    rate = fps or meta.rate_hz or 10.0
    with tempfile.TemporaryDirectory(prefix="unit-collect-export-") as tmp:
        path = Path(tmp) / "episode.mp4"
        writer, codec = _open_writer(path, rate, (640, 480))
        try:
            for i in range(start, stop):
                image = store.read_frames(TACTILE_KEY, [full.start + i])[0]
                when = f"  t {ts[i] - ts[0]:.2f} s" if ts is not None else ""
                lines = [(f"episode {index}  frame {i}{when}", (255, 255, 255))]
                pose, valid = data["pose"], data["pose_valid"]
                if pose is None:
                    pose, valid = data["true_pose"], None
                if pose is not None:
                    ok = bool(valid[i]) if valid is not None else True
                    xyz = " ".join(f"{v * 1000:+.1f}" for v in pose[i][:3])
                    quat = " ".join(f"{v:+.3f}" for v in pose[i][3:7])
                    if ok:
                        lines += [(f"xyz mm {xyz}", (120, 255, 120)), (f"xyzw {quat}", (120, 255, 120))]
                    else:
                        lines += [("pose not tracked", (80, 80, 255))]
                writer.write(_overlay(image, lines))
        finally:
            writer.release()
        return path.read_bytes(), codec


def _open_writer(path: Path, fps: float, size: tuple[int, int]) -> tuple[cv2.VideoWriter, str]:
    for fourcc, name in CODECS:
        writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*fourcc), fps, size)
        if writer.isOpened():
            return writer, name
        writer.release()
    raise Unavailable("this OpenCV build encodes no MP4 video (neither MPEG-4 Part 2 nor VP9)")
