"""Fakes of the tactile-sensor tests: a fake sysfs tree, a fake V4L2 capture, fake v4l2-ctl, real JPEGs.

Only the hardware that is not attached is faked (the /sys and /dev trees of GelSight Minis, the OpenCV
capture object); frames are real 3280x2464 MJPG bytes, decoded by the real frame path.
"""

from __future__ import annotations

import functools
import os
import threading
from pathlib import Path
from typing import ClassVar

import cv2
import numpy as np

from hardware.bench import synthetic_mjpg


@functools.lru_cache(maxsize=4)
def mini_jpeg(seed: int) -> bytes:
    """A realistic 3280x2464 MJPG frame (about 1 MB), made once per seed."""
    return synthetic_mjpg(seed=seed)


class FakeSysfs:
    """A /sys/class/video4linux + /dev/v4l/by-id tree in a temporary folder."""

    def __init__(self, root: Path) -> None:
        self.sysfs = root / "sys" / "class" / "video4linux"
        self.dev = root / "dev"
        self.by_id = self.dev / "v4l" / "by-id"
        self.sysfs.mkdir(parents=True)
        self.by_id.mkdir(parents=True)

    def add_node(self, number: int, name: str, index: int, by_id: str | None = None) -> str:
        node = self.sysfs / f"video{number}"
        node.mkdir()
        (node / "name").write_text(name + "\n")
        (node / "index").write_text(f"{index}\n")
        dev = self.dev / f"video{number}"
        dev.write_text("")  # stands in for the character device
        if by_id:
            os.symlink(f"../../video{number}", self.by_id / by_id)
        return str(dev)

    def add_mini(self, first: int, serial: str) -> None:
        """A GelSight Mini: its video node and its metadata node, as the uvcvideo driver makes them."""
        name = f"GelSight Mini R0B {serial}"
        link = f"usb-GelSight_GelSight_Mini_R0B_{serial}_{serial}-video-index"
        self.add_node(first, name, 0, link + "0")
        self.add_node(first + 1, name, 1, link + "1")

    def remove(self, number: int) -> None:
        """Unplug: the sysfs node and the device file disappear."""
        node = self.sysfs / f"video{number}"
        for f in node.iterdir():
            f.unlink()
        node.rmdir()
        (self.dev / f"video{number}").unlink()


class FakeCapture:
    """Stands in for ``cv2.VideoCapture`` on a V4L2 Mini: MJPG bytes out, properties in, failure on demand."""

    def __init__(self, frames: list[bytes], *, fps: float = 50.0) -> None:
        self.frames = [np.frombuffer(f, np.uint8).reshape(1, -1) for f in frames]
        self.props: dict[int, float] = {}
        self.grabs = 0
        self.fail = threading.Event()  # grab() returns False from now on
        self.frozen = False  # keep returning the same frame
        self.period = 1.0 / fps
        self.opened = True
        self.released = False

    def isOpened(self) -> bool:  # OpenCV's method name
        return self.opened

    def set(self, prop: int, value: float) -> bool:
        self.props[prop] = value
        return True

    def get(self, prop: int) -> float:
        if prop == cv2.CAP_PROP_FOURCC:
            return float(cv2.VideoWriter_fourcc(*"MJPG"))
        return float(self.props.get(prop, 0.0))

    def grab(self) -> bool:
        threading.Event().wait(self.period)
        if self.fail.is_set():
            return False
        self.grabs += 1
        return True

    def retrieve(self) -> tuple[bool, np.ndarray]:
        i = 0 if self.frozen else self.grabs % len(self.frames)
        return True, self.frames[i]

    def release(self) -> None:
        self.released = True


class FakeControls:
    """Stands in for v4l2-ctl: remembers what was set, reads it back (optionally ignoring a control)."""

    applied: ClassVar[list[dict]] = []

    def __init__(self, device: str, ignore: tuple[str, ...] = ()) -> None:
        self.device = device
        self.ignore = ignore

    available = True

    def apply(self, wanted: dict[str, int]) -> dict:
        FakeControls.applied.append(dict(wanted))
        return {k: (v + 1 if k in self.ignore else v) for k, v in wanted.items()}


FAKE_V4L2_CTL = '''#!{python}
"""A stand-in for v4l2-ctl on a GelSight Mini with an older kernel's control names."""
import json, sys
from pathlib import Path

state_file = Path(__file__).with_suffix(".json")
state = json.loads(state_file.read_text()) if state_file.exists() else {{
    "gain": 0, "white_balance_temperature_auto": 1, "white_balance_temperature": 4600,
    "exposure_auto": 3, "exposure_absolute": 157,
}}
limits = {{"white_balance_temperature": (2800, 4000)}}  # this unit cannot go warmer than 4000 K
args = sys.argv[1:]
if args[:1] != ["-d"] or len(args) != 3:
    sys.exit("usage: v4l2-ctl -d DEV CMD")
cmd = args[2]
if cmd == "--list-ctrls":
    for name, value in state.items():
        print(f"{{name:>32}} 0x0098{{abs(hash(name)) % 10000:04d}} (int)    : value={{value}}")
elif cmd.startswith("--set-ctrl="):
    name, value = cmd[len("--set-ctrl="):].split("=")
    if name not in state:
        sys.exit(f"unknown control '{{name}}'")
    lo, hi = limits.get(name, (-10**9, 10**9))
    state[name] = min(max(int(value), lo), hi)
    state_file.write_text(json.dumps(state))
elif cmd.startswith("--get-ctrl="):
    name = cmd[len("--get-ctrl="):]
    print(f"{{name}}: {{state[name]}}")
else:
    sys.exit(f"unknown command {{cmd}}")
'''


def make_fake_v4l2_ctl(folder: Path) -> str:
    """Write the fake v4l2-ctl executable into ``folder``; returns its path."""
    import sys

    path = folder / "v4l2-ctl"
    path.write_text(FAKE_V4L2_CTL.format(python=sys.executable))
    path.chmod(0o755)
    return str(path)
