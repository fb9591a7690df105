"""A ring of fixed-size frame slots in shared memory: one capture process writes, the recorder reads.

Layout of the mapping (all little-endian, every field 8-byte aligned)::

    header      count (frames written), heartbeat (writer's wall clock), writer pid, slots, H, W, C,
                info sequence numbers, info length, error length
    info        the writer's SensorInfo + SensorStats as JSON (rewritten when they change)
    error       why the writer stopped (UTF-8), empty while it runs
    slot meta   per slot: begin, end (sequence numbers), index, timestamp, flags
    slot data   per slot: image (H, W, C) uint8, shear (7, 9, 2) float32, true pose (7,) float64

Frame ``q`` (1, 2, ...; ``count`` is the newest) lives in slot ``(q - 1) % slots``. The writer stores
``begin = q``, then the data, then ``end = q``, then ``count = q``; a reader that finds ``end == q`` before
copying and ``begin == q`` after it has an untorn copy (the writer had not started on the slot's next
frame, ``q + slots``). x86 keeps stores in order and loads in order, which is all this needs. Nothing
here locks, so neither side can ever block the other.

The mapping is a file under ``/dev/shm`` (memory, not disk), unlinked as soon as the writer has mapped
it: a killed process never leaves it behind.
"""

from __future__ import annotations

import contextlib
import json
import mmap
import os
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from hardware.sensor import TactileFrame
from unit_collect.core.conventions import MARKER_GRID, TACTILE_SHAPE

_MAGIC = int.from_bytes(b"UNITRING", "big")  # refuses a file that is not a ring
_FIELDS = (
    "magic",
    "count",
    "heartbeat",
    "pid",
    "slots",
    "h",
    "w",
    "c",
    "info_begin",
    "info_end",
    "info_len",
    "err_len",
)
_HEADER_BYTES = 4096
_INFO_BYTES = 64 * 1024
_ERROR_BYTES = 4096
_SHEAR_SHAPE = (*MARKER_GRID, 2)
_HAS_SHEAR, _HAS_POSE = 1, 2
# The numpy views on the mapping: dropped on close, or mmap refuses to unmap.
_VIEWS = (
    *("_head_u", "_head_f", "_info", "_error"),
    *("_begin", "_end", "_index", "_stamp", "_flags", "_images", "_shear", "_pose"),
)


def shm_dir() -> Path:
    """``/dev/shm`` where it exists (Linux), else the temporary folder."""
    return Path("/dev/shm") if Path("/dev/shm").is_dir() else Path(tempfile.gettempdir())


class FrameRing:
    """The shared frame ring (see the module docstring). Make it with :meth:`create`, map it in the
    other process with :meth:`attach`."""

    def __init__(self, path: Path, fd: int) -> None:
        self.path = path
        size = os.fstat(fd).st_size
        self._mm = mmap.mmap(fd, size)
        os.close(fd)
        head = np.ndarray((len(_FIELDS),), np.float64, self._mm, 0)  # the heartbeat is the only float
        self._head_u = np.ndarray((len(_FIELDS),), np.uint64, self._mm, 0)
        self._head_f = head
        if int(self._head_u[0]) != _MAGIC:
            self.close()
            raise ValueError(f"{path} is not a frame ring")
        self.slots, h, w, c = (int(self._head_u[_FIELDS.index(k)]) for k in ("slots", "h", "w", "c"))
        self.shape = (h, w, c)
        offset = _HEADER_BYTES + _INFO_BYTES + _ERROR_BYTES
        self._info = np.ndarray((_INFO_BYTES,), np.uint8, self._mm, _HEADER_BYTES)
        self._error = np.ndarray((_ERROR_BYTES,), np.uint8, self._mm, _HEADER_BYTES + _INFO_BYTES)
        n = self.slots
        self._begin = np.ndarray((n,), np.uint64, self._mm, offset)
        self._end = np.ndarray((n,), np.uint64, self._mm, offset + 8 * n)
        self._index = np.ndarray((n,), np.int64, self._mm, offset + 16 * n)
        self._stamp = np.ndarray((n,), np.float64, self._mm, offset + 24 * n)
        self._flags = np.ndarray((n,), np.uint64, self._mm, offset + 32 * n)
        offset += 40 * n
        self._images = np.ndarray((n, h, w, c), np.uint8, self._mm, offset)
        offset += n * h * w * c
        offset += (-offset) % 8
        self._shear = np.ndarray((n, *_SHEAR_SHAPE), np.float32, self._mm, offset)
        offset += n * int(np.prod(_SHEAR_SHAPE)) * 4
        self._pose = np.ndarray((n, 7), np.float64, self._mm, offset)

    # --- making and mapping -------------------------------------------------------------------------
    @classmethod
    def create(cls, slots: int, shape: tuple[int, int, int] = TACTILE_SHAPE) -> FrameRing:
        """A new, empty ring of ``slots`` frames of ``shape`` under :func:`shm_dir`."""
        if slots < 2:
            raise ValueError(f"a frame ring needs at least 2 slots, got {slots}")
        h, w, c = shape
        size = _HEADER_BYTES + _INFO_BYTES + _ERROR_BYTES + 40 * slots + slots * h * w * c + 8
        size += slots * (int(np.prod(_SHEAR_SHAPE)) * 4 + 7 * 8)
        fd, name = tempfile.mkstemp(prefix="unit-collect-ring-", dir=shm_dir())
        os.ftruncate(fd, size)
        head = np.zeros(len(_FIELDS), np.uint64)
        for key, value in (("magic", _MAGIC), ("slots", slots), ("h", h), ("w", w), ("c", c)):
            head[_FIELDS.index(key)] = value
        os.pwrite(fd, head.tobytes(), 0)
        return cls(Path(name), fd)

    @classmethod
    def attach(cls, path: str | Path) -> FrameRing:
        """Map the ring at ``path`` that another process created."""
        return cls(Path(path), os.open(path, os.O_RDWR))

    def unlink(self) -> None:
        """Remove the file (both mappings stay valid until closed); safe to call twice."""
        with contextlib.suppress(FileNotFoundError):
            os.unlink(self.path)

    def close(self) -> None:
        """Unmap (arrays taken from the ring before are copies, so they stay valid)."""
        for name in _VIEWS:
            self.__dict__.pop(name, None)
        with contextlib.suppress(BufferError):  # a view is still alive somewhere: the mapping goes with it
            self._mm.close()

    # --- the writer ---------------------------------------------------------------------------------
    def write(self, frame: TactileFrame) -> None:
        """Store ``frame`` as the newest (the oldest slot is overwritten)."""
        count = self._field("count")
        q = count + 1
        s = count % self.slots
        self._begin[s] = q
        self._images[s] = frame.image
        flags = 0
        if frame.shear is not None:
            self._shear[s] = frame.shear
            flags |= _HAS_SHEAR
        if frame.true_pose is not None:
            self._pose[s] = frame.true_pose
            flags |= _HAS_POSE
        self._index[s] = frame.index
        self._stamp[s] = frame.timestamp
        self._flags[s] = flags
        self._end[s] = q
        self._set("count", q)

    def beat(self, wall_time: float, pid: int) -> None:
        """The writer is alive at host time ``wall_time``."""
        self._head_f[_FIELDS.index("heartbeat")] = wall_time
        self._set("pid", pid)

    def set_info(self, info: dict[str, Any]) -> None:
        """Publish the writer's info (a JSON-able dict, at most 64 KiB encoded)."""
        data = np.frombuffer(json.dumps(info).encode()[:_INFO_BYTES], np.uint8)
        version = self._field("info_end") + 1
        self._set("info_begin", version)
        self._info[: len(data)] = data
        self._set("info_len", len(data))
        self._set("info_end", version)

    def set_error(self, message: str) -> None:
        """Say why the writer stops (read by :attr:`error`)."""
        data = np.frombuffer(message.encode()[:_ERROR_BYTES], np.uint8)
        self._error[: len(data)] = data
        self._set("err_len", len(data))

    # --- readers ------------------------------------------------------------------------------------
    @property
    def count(self) -> int:
        """Frames written so far."""
        return self._field("count")

    @property
    def heartbeat(self) -> float:
        """The writer's last sign of life (host epoch s; 0 before the first)."""
        return float(self._head_f[_FIELDS.index("heartbeat")])

    @property
    def error(self) -> str:
        """Why the writer stopped ('' while it runs)."""
        return bytes(self._error[: self._field("err_len")]).decode(errors="replace")

    def info(self) -> tuple[int, dict[str, Any] | None]:
        """``(version, info)`` as last published (``(0, None)`` before the first)."""
        for _ in range(100):
            version = self._field("info_end")
            if version == 0:
                return 0, None
            data = bytes(self._info[: self._field("info_len")])
            if self._field("info_begin") == version:
                return version, json.loads(data)
        raise RuntimeError(f"{self.path}: the info never settled (the writer rewrites it all the time?)")

    def latest(self) -> TactileFrame | None:
        """The newest frame (a copy), ``None`` before the first."""
        for _ in range(100):
            q = self.count
            if q == 0:
                return None
            frame = self._read(q)
            if frame is not None:
                return frame
        return None

    def since(self, after_index: int) -> list[TactileFrame]:
        """Copies of the frames held whose index is above ``after_index``, oldest first."""
        newest = self.count
        wanted = []
        for q in range(newest, max(newest - self.slots, 0), -1):
            s = (q - 1) % self.slots
            if int(self._end[s]) != q or int(self._index[s]) <= after_index:
                break
            wanted.append(q)
        frames = (self._read(q) for q in reversed(wanted))
        return [f for f in frames if f is not None]

    def _read(self, q: int) -> TactileFrame | None:
        s = (q - 1) % self.slots
        if int(self._end[s]) != q:
            return None
        image = self._images[s].copy()
        flags = int(self._flags[s])
        shear = self._shear[s].copy() if flags & _HAS_SHEAR else None
        pose = self._pose[s].copy() if flags & _HAS_POSE else None
        index, stamp = int(self._index[s]), float(self._stamp[s])
        if int(self._begin[s]) != q:  # overwritten while we copied
            return None
        return TactileFrame(image, stamp, index, shear, pose)

    def _field(self, name: str) -> int:
        return int(self._head_u[_FIELDS.index(name)])

    def _set(self, name: str, value: int) -> None:
        self._head_u[_FIELDS.index(name)] = value
