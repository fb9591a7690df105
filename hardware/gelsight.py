"""The real GelSight Mini on Linux, through OpenCV's V4L2 backend, and the frame path it shares with replay.

Finding it. A Mini is a UVC camera named ``GelSight Mini R0B XXXX-XXXX`` (the serial at the end) that
makes two ``/dev/video`` nodes: the video node (sysfs ``index`` 0) and a metadata node (``index`` 1).
:func:`find_gelsight_cameras` reads ``/sys/class/video4linux/video*/{name,index}`` and
``/dev/v4l/by-id`` (both roots injectable, so tests use a fake tree) and keeps the video nodes;
``gelsight:SERIAL`` picks one unit among several (any unambiguous part of the serial: ``2G3K-V8RN``,
``2g3kv8rn``, ``R0B 2G3K-V8RN``). A missing sensor raises ``DeviceNotFound`` listing what was found.

Frames. The Mini only streams MJPG 3280x2464. :func:`decode_frame` decodes the JPEG at a reduced size
(libjpeg's DCT scaling through ``IMREAD_REDUCED_COLOR_4``: about 2.5x cheaper than a full decode,
because the inverse DCT and colour conversion shrink while the entropy decoding stays), crops the
marker-free border (``crop="1/7"`` per side like the older SDK, ``"sdk2025"`` for the 2025 SDK's 15 %,
``"none"``, or a fraction such as ``"0.1"``) and resizes to 320x240 with ``INTER_AREA``. The same function
serves ``video:PATH`` replays (:mod:`hardware.video`).

Capture. 1-frame V4L2 buffer, a few frames flushed after opening, the timestamp taken right after
``grab()`` (before the decode), raw MJPG bytes fetched with ``CAP_PROP_CONVERT_RGB=0``. Manual exposure
180, white balance 4500 K and gain 0 (the SDK scripts' values) are applied with ``v4l2-ctl`` when it is
installed (OpenCV's ``CAP_PROP_*`` otherwise), read back and stored in ``info.settings`` (and so in
each episode's metadata); settings the camera ignored are listed under ``settings["ignored"]``.
Read time-outs, frozen streams (identical frames for ``frozen_after_s``) and a vanished device node
raise in the capture thread, which logs them and reconnects (:class:`hardware.sensor.TactileSensor`).
"""

from __future__ import annotations

import logging
import os
import re
import shutil
import subprocess
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

import cv2
import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator

from hardware.errors import DeviceDisconnected, DeviceNotFound, HardwareError, ReadTimeout
from hardware.markers import MarkerTracker
from hardware.sensor import DeviceRoots, FrozenDetector, SensorInfo, TactileFrame, TactileSensor
from unit_collect.core.conventions import TACTILE_HEIGHT, TACTILE_WIDTH

log = logging.getLogger(__name__)

RAW_WIDTH, RAW_HEIGHT = 3280, 2464  # the Mini's only mode
NOMINAL_FPS = 25.0  # about 18.75 fps measured on Linux
GELSIGHT_NAME = "GelSight Mini"
CROP_PROFILES = {"1/7": 1.0 / 7.0, "sdk2025": 0.15, "none": 0.0}
_REDUCED_FLAGS = {
    1: cv2.IMREAD_COLOR,
    2: cv2.IMREAD_REDUCED_COLOR_2,
    4: cv2.IMREAD_REDUCED_COLOR_4,
    8: cv2.IMREAD_REDUCED_COLOR_8,
}


class FrameDecodeError(HardwareError):
    """A frame's bytes are not a decodable JPEG (truncated USB transfer, wrong format)."""


class SettingsIgnored(HardwareError):
    """The camera did not take a setting (``strict_settings=True``)."""


def crop_fraction(crop: str | float) -> float:
    """Border cut from EACH side, as a fraction: ``"1/7"``, ``"sdk2025"``, ``"none"`` or a number."""
    if isinstance(crop, (int, float)):
        value = float(crop)
    elif crop in CROP_PROFILES:
        value = CROP_PROFILES[crop]
    else:
        try:
            num, _, den = str(crop).partition("/")
            value = float(num) / float(den) if den else float(num)
        except ValueError:
            raise ValueError(
                f"crop {crop!r}: use one of {', '.join(CROP_PROFILES)}, a fraction like '0.1' or '1/8'"
            ) from None
    if not 0.0 <= value < 0.5:
        raise ValueError(f"crop {crop!r}: the border per side must be in [0, 0.5), got {value}")
    return value


def choose_reduction(raw_width: int, raw_height: int, crop: str | float) -> int:
    """The largest JPEG scale-down (1, 2, 4, 8) that still leaves at least 320x240 after the crop."""
    keep = 1.0 - 2.0 * crop_fraction(crop)
    for factor in (8, 4, 2):
        if raw_width / factor * keep >= TACTILE_WIDTH and raw_height / factor * keep >= TACTILE_HEIGHT:
            return factor
    return 1


def process_image(image: np.ndarray, crop: str | float = "1/7") -> np.ndarray:
    """Crop the border and resize a decoded BGR image to ``(240, 320, 3)`` uint8 (INTER_AREA)."""
    if image.ndim != 3 or image.shape[2] != 3:
        raise FrameDecodeError(f"expected an HxWx3 BGR image, got shape {image.shape}")
    h, w = image.shape[:2]
    if h > w:  # some drivers report the sensor's width and height swapped
        image = cv2.rotate(image, cv2.ROTATE_90_CLOCKWISE)
        h, w = w, h
    f = crop_fraction(crop)
    dy, dx = round(h * f), round(w * f)
    cropped = image[dy : h - dy, dx : w - dx]
    _ch, cw = cropped.shape[:2]
    interp = cv2.INTER_AREA if cw >= TACTILE_WIDTH else cv2.INTER_LINEAR
    return cv2.resize(cropped, (TACTILE_WIDTH, TACTILE_HEIGHT), interpolation=interp)


def jpeg_size(data: np.ndarray) -> tuple[int, int] | None:
    """``(width, height)`` from a JPEG's frame header (SOF marker), or ``None`` if there is none."""
    buf = data.tobytes() if isinstance(data, np.ndarray) else bytes(data)
    i, n = 2, len(buf)
    while i + 9 < n:
        if buf[i] != 0xFF:
            return None
        marker = buf[i + 1]
        if marker == 0xFF:  # fill byte
            i += 1
            continue
        length = int.from_bytes(buf[i + 2 : i + 4], "big")
        if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):
            return int.from_bytes(buf[i + 7 : i + 9], "big"), int.from_bytes(buf[i + 5 : i + 7], "big")
        i += 2 + length
    return None


def decode_frame(
    data: bytes | np.ndarray, crop: str | float = "1/7", reduction: int | None = 4
) -> np.ndarray:
    """MJPG bytes -> ``(240, 320, 3)`` uint8 BGR: reduced-size decode, crop, INTER_AREA resize.

    ``reduction`` is the JPEG DCT scale-down (1, 2, 4 or 8; ``None``: the largest that keeps 320x240
    after cropping, from the frame's own size). Raises :class:`FrameDecodeError` on bytes that do not
    decode.
    """
    buf = np.frombuffer(data, np.uint8) if isinstance(data, (bytes, bytearray, memoryview)) else data
    buf = np.ascontiguousarray(buf, dtype=np.uint8).reshape(-1)
    if buf.size < 4 or buf[0] != 0xFF or buf[1] != 0xD8:
        raise FrameDecodeError(f"frame of {buf.size} bytes is not a JPEG (no SOI marker)")
    if reduction is None:
        size = jpeg_size(buf[:65536])
        reduction = choose_reduction(*(size or (RAW_WIDTH, RAW_HEIGHT)), crop)
    if reduction not in _REDUCED_FLAGS:
        raise ValueError(f"reduction must be one of {sorted(_REDUCED_FLAGS)}, got {reduction}")
    image = cv2.imdecode(buf, _REDUCED_FLAGS[reduction])
    if image is None:
        raise FrameDecodeError(f"JPEG frame of {buf.size} bytes did not decode (truncated?)")
    return process_image(image, crop)


# --- finding cameras ----------------------------------------------------------------------------------
def _norm_serial(text: str) -> str:
    return re.sub(r"[^0-9A-Z]", "", text.upper())


@dataclass(frozen=True)
class CameraNode:
    """One V4L2 video node as found in sysfs."""

    device: str  # /dev/videoN
    number: int  # N
    name: str  # sysfs name, e.g. "GelSight Mini R0B 2G3K-V8RN"
    node_index: int  # 0: the video node of its device, 1: metadata
    by_id: str | None = None  # /dev/v4l/by-id/... link to it

    @property
    def is_gelsight(self) -> bool:
        """True for a GelSight Mini."""
        return GELSIGHT_NAME.lower() in self.name.lower()

    @property
    def serial(self) -> str:
        """Serial as printed after the model name (``R0B 2G3K-V8RN``), or the node name."""
        idx = self.name.lower().find(GELSIGHT_NAME.lower())
        if idx >= 0:
            rest = self.name[idx + len(GELSIGHT_NAME) :].strip()
            if rest:
                return rest
        return self.name

    def matches(self, serial: str) -> bool:
        """True if ``serial`` names this unit (any part of the serial, case and punctuation ignored)."""
        wanted = _norm_serial(serial)
        return bool(wanted) and wanted in _norm_serial(self.serial)

    def describe(self) -> str:
        """One line for error messages and `unit-collect devices`."""
        return f"{self.device} {self.name!r}" + (f" ({self.by_id})" if self.by_id else "")

    def to_info(self) -> SensorInfo:
        """Its :class:`SensorInfo` (before connecting: no settings yet)."""
        return SensorInfo(
            spec=f"gelsight:{self.serial.split()[-1]}",
            kind="gelsight",
            name=self.name,
            serial=self.serial,
            device=self.device,
            raw_size=(RAW_WIDTH, RAW_HEIGHT),
            rate_hz=NOMINAL_FPS,
        )


def find_gelsight_cameras(
    *,
    sysfs_root: str | os.PathLike = "/sys/class/video4linux",
    by_id_root: str | os.PathLike = "/dev/v4l/by-id",
    dev_root: str | os.PathLike = "/dev",
) -> list[CameraNode]:
    """Every video-capture node (sysfs ``index`` 0), GelSight or not, sorted by number.

    The roots are parameters so that tests (and containers with unusual mounts) can point elsewhere.
    """
    root = Path(sysfs_root)
    if not root.is_dir():
        return []
    links: dict[str, str] = {}
    by_id = Path(by_id_root)
    if by_id.is_dir():
        for link in sorted(by_id.iterdir()):
            links[os.path.basename(os.path.realpath(link))] = str(link)
    nodes = []
    for entry in sorted(root.iterdir()):
        m = re.fullmatch(r"video(\d+)", entry.name)
        if not m:
            continue
        try:
            name = (entry / "name").read_text().strip()
        except OSError:
            continue
        try:
            node_index = int((entry / "index").read_text().strip())
        except (OSError, ValueError):
            node_index = 0
        if node_index != 0:  # metadata node of a UVC camera, not a picture stream
            continue
        device = str(Path(dev_root) / entry.name)
        nodes.append(CameraNode(device, int(m.group(1)), name, node_index, links.get(entry.name)))
    return sorted(nodes, key=lambda n: n.number)


def select_camera(
    serial: str | None,
    *,
    sysfs_root: str | os.PathLike = "/sys/class/video4linux",
    by_id_root: str | os.PathLike = "/dev/v4l/by-id",
    dev_root: str | os.PathLike = "/dev",
) -> CameraNode:
    """The one GelSight Mini named by ``serial`` (or the only one); ``DeviceNotFound`` lists what was seen."""
    cameras = find_gelsight_cameras(sysfs_root=sysfs_root, by_id_root=by_id_root, dev_root=dev_root)
    minis = [c for c in cameras if c.is_gelsight]
    chosen = [c for c in minis if c.matches(serial)] if serial else minis
    if len(chosen) == 1:
        return chosen[0]
    seen = "; ".join(c.describe() for c in cameras) or "no video capture devices at all"
    what = f"GelSight Mini with serial {serial!r}" if serial else "GelSight Mini"
    if not chosen:
        raise DeviceNotFound(
            f"no {what} found (cameras found: {seen}). Check the USB cable, "
            "`v4l2-ctl --list-devices` and `unit-collect devices`."
        )
    raise DeviceNotFound(
        f"{len(chosen)} GelSight Minis match {serial or 'gelsight'}: {seen}; "
        "name one with gelsight:SERIAL (see `unit-collect devices`)"
    )


# --- camera controls --------------------------------------------------------------------------------
class V4L2Controls:
    """Camera controls through ``v4l2-ctl`` (one subprocess per call; used only at connect)."""

    # UVC control names changed in Linux 5.x; try the new name first.
    ALIASES: ClassVar[dict[str, tuple[str, ...]]] = {
        "auto_exposure": ("auto_exposure", "exposure_auto"),
        "exposure": ("exposure_time_absolute", "exposure_absolute"),
        "auto_white_balance": ("white_balance_automatic", "white_balance_temperature_auto"),
        "white_balance": ("white_balance_temperature",),
        "gain": ("gain",),
    }

    def __init__(self, device: str, executable: str | None = None) -> None:
        self.device = device
        self.executable = executable or shutil.which("v4l2-ctl")

    @property
    def available(self) -> bool:
        """True if v4l2-ctl is installed."""
        return self.executable is not None

    def _run(self, *args: str) -> str:
        if self.executable is None:
            raise FileNotFoundError("v4l2-ctl")
        result = subprocess.run(
            [self.executable, "-d", self.device, *args],
            capture_output=True,
            text=True,
            timeout=5.0,
            check=False,
        )
        if result.returncode != 0:
            raise OSError(f"v4l2-ctl {' '.join(args)}: {result.stderr.strip() or result.returncode}")
        return result.stdout

    def names(self) -> set[str]:
        """The device's control names."""
        return set(re.findall(r"^\s*(\w+)\s+0x[0-9a-f]+", self._run("--list-ctrls"), re.MULTILINE))

    def apply(self, wanted: dict[str, int]) -> dict[str, Any]:
        """Set controls (our names, see ALIASES) in order; return what the device reports back."""
        have = self.names()
        readback: dict[str, Any] = {}
        for key, value in wanted.items():
            name = next((n for n in self.ALIASES[key] if n in have), None)
            if name is None:
                readback[key] = None
                continue
            try:
                self._run(f"--set-ctrl={name}={value}")
                out = self._run(f"--get-ctrl={name}")
                readback[key] = int(out.split(":")[-1].strip())
            except (OSError, ValueError, subprocess.TimeoutExpired) as exc:
                log.warning("%s: control %s=%s failed: %s", self.device, name, value, exc)
                readback[key] = None
        return readback


class GelSightConfig(BaseModel):
    """Capture options of a real GelSight Mini."""

    model_config = ConfigDict(extra="forbid")

    crop: str = Field("1/7", description="border per side: '1/7', 'sdk2025' (15 %), 'none' or a fraction")
    reduction: int | None = Field(None, description="JPEG DCT scale-down 1/2/4/8; None: largest that fits")
    exposure: int | None = Field(180, ge=1, description="manual exposure (V4L2 units); None: leave as is")
    white_balance_k: int | None = Field(
        4500, ge=2000, le=10000, description="fixed white balance; None: leave"
    )
    gain: int | None = Field(0, ge=0, description="gain; None: leave as is")
    flush_frames: int = Field(5, ge=0, le=100, description="frames dropped after opening")
    read_timeout_ms: float = Field(1000.0, gt=0.0, description="a grab slower than this is a time-out")
    frozen_after_s: float = Field(2.0, gt=0.0, description="identical frames this long: frozen stream")
    markers: bool = Field(False, description="track the 7x9 markers and report shear")
    strict_settings: bool = Field(False, description="raise when the camera ignores a setting")

    @field_validator("crop")
    @classmethod
    def _crop_ok(cls, crop: str) -> str:
        crop_fraction(crop)
        return crop

    @field_validator("reduction")
    @classmethod
    def _reduction_ok(cls, reduction: int | None) -> int | None:
        if reduction is not None and reduction not in _REDUCED_FLAGS:
            raise ValueError(f"reduction must be one of {sorted(_REDUCED_FLAGS)} or None, got {reduction}")
        return reduction


CaptureFactory = Callable[[int | str, int], Any]  # cv2.VideoCapture's signature


class GelSightMini(TactileSensor):
    """A real GelSight Mini (see the module docstring)."""

    def __init__(
        self,
        serial: str | None = None,
        *,
        config: GelSightConfig | None = None,
        sysfs_root: str | os.PathLike = "/sys/class/video4linux",
        by_id_root: str | os.PathLike = "/dev/v4l/by-id",
        dev_root: str | os.PathLike = "/dev",
        capture_factory: CaptureFactory = cv2.VideoCapture,
        controls_factory: Callable[[str], V4L2Controls] = V4L2Controls,
        reconnect_attempts: int = 3,
        reconnect_delay_s: float = 0.5,
        **options: Any,
    ) -> None:
        super().__init__(reconnect_attempts=reconnect_attempts, reconnect_delay_s=reconnect_delay_s)
        self.serial = serial
        self.config = config if config is not None else GelSightConfig(**options)
        self.sysfs_root = sysfs_root
        self.by_id_root = by_id_root
        self.dev_root = dev_root
        self._capture_factory = capture_factory
        self._controls_factory = controls_factory
        self._camera: CameraNode | None = None
        self._cap: Any = None
        self._settings: dict[str, Any] = {}
        self._frozen = FrozenDetector(self.config.frozen_after_s)
        self._tracker = MarkerTracker() if self.config.markers else None
        self._reduction = self.config.reduction  # None: chosen per frame from the JPEG's own size
        self.corrupt_frames = 0  # frames skipped because their JPEG did not decode

    @property
    def info(self) -> SensorInfo:
        """Device, serial, crop and the settings read back at connect."""
        cam = self._camera
        serial = cam.serial if cam else (self.serial or "")
        return SensorInfo(
            spec=f"gelsight:{serial.split()[-1]}" if serial else "gelsight",
            kind="gelsight",
            name=cam.name if cam else GELSIGHT_NAME,
            serial=serial,
            device=cam.device if cam else None,
            raw_size=(RAW_WIDTH, RAW_HEIGHT),
            crop=f"{self.config.crop} per side ({crop_fraction(self.config.crop):.3f})",
            rate_hz=NOMINAL_FPS,
            settings=dict(self._settings),
            markers=self.config.markers,
        )

    # --- device -----------------------------------------------------------------------------------
    def _open(self) -> None:
        cam = select_camera(
            self.serial, sysfs_root=self.sysfs_root, by_id_root=self.by_id_root, dev_root=self.dev_root
        )
        self._camera = cam
        cap = self._capture_factory(cam.number, cv2.CAP_V4L2)
        if cap is None or not cap.isOpened():
            raise DeviceNotFound(
                f"{cam.describe()} exists but could not be opened (in use by another program? "
                "permissions: add yourself to the 'video' group)"
            )
        cap.set(cv2.CAP_PROP_FOURCC, cv2.VideoWriter_fourcc(*"MJPG"))
        cap.set(cv2.CAP_PROP_FRAME_WIDTH, RAW_WIDTH)
        cap.set(cv2.CAP_PROP_FRAME_HEIGHT, RAW_HEIGHT)
        cap.set(cv2.CAP_PROP_BUFFERSIZE, 1)  # a deeper V4L2 queue makes frames hundreds of ms stale
        cap.set(cv2.CAP_PROP_CONVERT_RGB, 0)  # hand us the MJPG bytes: we decode at reduced size
        cap.set(cv2.CAP_PROP_READ_TIMEOUT_MSEC, self.config.read_timeout_ms)
        self._cap = cap
        self._settings = self._apply_settings(cam, cap)
        for _ in range(self.config.flush_frames):
            cap.grab()
        self._frozen.reset()
        if self._tracker is not None:
            self._tracker.reset()
        log.info("opened %s, settings %s", cam.describe(), self._settings)

    def _close(self) -> None:
        if self._cap is not None:
            try:
                self._cap.release()
            except Exception as exc:  # a yanked device may fail to release; we are dropping it anyway
                log.debug("release failed: %s", exc)
            self._cap = None

    def _apply_settings(self, cam: CameraNode, cap: Any) -> dict[str, Any]:
        c = self.config
        wanted: dict[str, int] = {}
        if c.exposure is not None:
            wanted["auto_exposure"] = 1  # V4L2_EXPOSURE_MANUAL
            wanted["exposure"] = c.exposure
        if c.white_balance_k is not None:
            wanted["auto_white_balance"] = 0
            wanted["white_balance"] = c.white_balance_k
        if c.gain is not None:
            wanted["gain"] = c.gain
        controls = self._controls_factory(cam.device)
        if controls.available:
            readback = controls.apply(wanted)
            via = "v4l2-ctl"
        else:
            readback = self._apply_with_opencv(cap, wanted)
            via = "opencv"
        ignored = sorted(k for k, v in wanted.items() if readback.get(k) is not None and readback[k] != v)
        unsupported = sorted(k for k in wanted if readback.get(k) is None)
        settings: dict[str, Any] = {
            "via": via,
            **readback,
            "fourcc": "MJPG",
            "buffer_size": 1,
            "crop": self.config.crop,
            "reduction": self._reduction or choose_reduction(RAW_WIDTH, RAW_HEIGHT, self.config.crop),
        }
        fourcc = int(cap.get(cv2.CAP_PROP_FOURCC) or 0)
        if fourcc:
            settings["fourcc"] = "".join(chr((fourcc >> (8 * i)) & 0xFF) for i in range(4))
        settings["raw_size"] = [
            int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)),
            int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT)),
        ]
        if ignored:
            settings["ignored"] = ignored
            msg = f"{cam.describe()}: camera ignored settings {ignored} (asked {wanted}, got {readback})"
            if c.strict_settings:
                raise SettingsIgnored(msg)
            log.warning("%s", msg)
        if unsupported:
            settings["unsupported"] = unsupported
        return settings

    @staticmethod
    def _apply_with_opencv(cap: Any, wanted: dict[str, int]) -> dict[str, Any]:
        props = {
            "auto_exposure": cv2.CAP_PROP_AUTO_EXPOSURE,
            "exposure": cv2.CAP_PROP_EXPOSURE,
            "auto_white_balance": cv2.CAP_PROP_AUTO_WB,
            "white_balance": cv2.CAP_PROP_WB_TEMPERATURE,
            "gain": cv2.CAP_PROP_GAIN,
        }
        readback: dict[str, Any] = {}
        for key, value in wanted.items():
            ok = cap.set(props[key], value)
            got = cap.get(props[key])
            readback[key] = round(got) if ok and got is not None and got >= 0 else None
        return readback

    def _grab(self) -> TactileFrame:
        cap = self._cap
        cam = self._camera
        if cap is None or cam is None:
            raise DeviceDisconnected("GelSight Mini: not open")
        for _ in range(3):  # a single corrupt USB transfer is skipped, not a reason to reconnect
            t0 = time.monotonic()
            ok = cap.grab()
            timestamp = time.time()  # right after the grab: the decode below must not delay it
            if not ok:
                if not os.path.exists(cam.device):
                    raise DeviceDisconnected(f"{cam.describe()}: the device node is gone (unplugged?)")
                raise ReadTimeout(
                    f"{cam.describe()}: grab failed after {1000 * (time.monotonic() - t0):.0f} ms"
                )
            elapsed_ms = 1000 * (time.monotonic() - t0)
            if elapsed_ms > self.config.read_timeout_ms:
                raise ReadTimeout(f"{cam.describe()}: grab took {elapsed_ms:.0f} ms")
            ok, raw = cap.retrieve()
            if not ok or raw is None:
                raise ReadTimeout(f"{cam.describe()}: retrieve returned no data")
            raw = np.asarray(raw)
            try:
                if raw.ndim == 3:  # the backend decoded it anyway (CONVERT_RGB not honoured)
                    image = process_image(raw, self.config.crop)
                else:
                    image = decode_frame(raw, self.config.crop, self._reduction)
            except FrameDecodeError as exc:
                self.corrupt_frames += 1
                log.warning("%s: skipped a corrupt frame: %s", cam.describe(), exc)
                continue
            self._frozen.check(image, timestamp, cam.describe())
            shear = self._tracker.update(image) if self._tracker is not None else None
            return TactileFrame(image, timestamp, 0, shear, None)
        raise FrameDecodeError(f"{cam.describe()}: three corrupt frames in a row")


def open_spec(spec: str, **options: Any) -> GelSightMini:
    """The registry's factory for ``gelsight`` and ``gelsight:SERIAL`` (options: :class:`GelSightMini`'s)."""
    serial = spec.partition(":")[2].strip()
    return GelSightMini(serial=serial or None, **options)


def find(roots: DeviceRoots) -> list[SensorInfo]:
    """The registry's finder: the GelSight Minis attached (video nodes named ``GelSight Mini ...``)."""
    cameras = find_gelsight_cameras(sysfs_root=roots.sysfs, by_id_root=roots.by_id, dev_root=roots.dev)
    return [cam.to_info() for cam in cameras if cam.is_gelsight]
