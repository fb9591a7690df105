"""The capture benchmark (``unit-collect bench capture``): a simulated recording measured against the
truth, under a background load the benchmark makes itself.

:func:`bench_recording` records with the simulated Mini and the simulated Motive (real UDP, real client,
real store in a temporary folder), with the sensor capturing in a process of its own or in a thread of
this one, and reports the frames lost by cause, the tick jitter, the alignment error against the
simulator's truth and the CPU used. :class:`BackgroundLoad` runs what the rig competes with on a lab PC:
busy-loop CPU hogs and a tiny UniT pretraining job on a simulated dataset, each a subprocess.
"""

from __future__ import annotations

import logging
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from unit_collect.app.recorder.config import RecorderConfig
from unit_collect.app.recorder.engine import Recorder
from unit_collect.app.recorder.rig import CaptureMode, RigSpec, open_rig

log = logging.getLogger(__name__)

#: Frames whose true relative speed is below this are left out of the time error (it divides by speed).
MIN_SPEED_M_S = 0.002
#: The unit-collect console command of this interpreter.
CLI = [sys.executable, "-c", "from unit_collect.app.cli import main; main()"]


def process_cpu_s(pid: int) -> float | None:
    """CPU seconds (user + system) that process ``pid`` has used so far (Linux ``/proc``), else ``None``."""
    import os

    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return None
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


class BackgroundLoad:
    """``hogs`` busy-loop processes (``python -c 'while 1: pass'``) and, with ``train``, a tiny UniT
    pretraining job (``unit-collect train pretrain --preset tiny`` on a small simulated dataset), from
    ``__enter__`` to ``__exit__``. Everything is a subprocess of this one, killed at the end."""

    def __init__(self, *, hogs: int = 0, train: bool = False) -> None:
        self.hogs = hogs
        self.train = train
        self._procs: list[subprocess.Popen] = []
        self._job: subprocess.Popen | None = None
        self._tmp: tempfile.TemporaryDirectory | None = None

    def describe(self) -> str:
        """What runs, e.g. ``2 CPU hogs + tiny pretraining job``."""
        parts = [f"{self.hogs} CPU hog{'s' * (self.hogs != 1)}"] if self.hogs else []
        parts += ["tiny pretraining job"] if self.train else []
        return " + ".join(parts) or "no added load"

    @property
    def job_state(self) -> str | None:
        """``running``, ``exited N`` or ``None`` without a job."""
        if self._job is None:
            return None
        code = self._job.poll()
        return "running" if code is None else f"exited {code}"

    def __enter__(self) -> BackgroundLoad:
        if self.train:
            self._tmp = tempfile.TemporaryDirectory(prefix="unit-collect-load-")
            root = Path(self._tmp.name)
            data = root / "train-data"
            dataset = [
                "sim-dataset",
                str(data),
                "--objects",
                "ball,usb_plug",
                "--episodes",
                "2",
                "--frames",
                "8",
            ]
            subprocess.run([*CLI, *dataset], check=True, stdout=subprocess.DEVNULL)
            job = ["train", "pretrain", str(data), "--out", str(root / "run"), "--preset", "tiny"]
            job += ["--steps", "1000000", "--batch-size", "4", "--device", "cpu"]
            self._job = subprocess.Popen([*CLI, *job], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
            self._procs.append(self._job)
        for _ in range(self.hogs):
            self._procs.append(subprocess.Popen([sys.executable, "-c", "while 1: pass"]))
        return self

    def __exit__(self, *exc: object) -> None:
        for proc in self._procs:
            proc.kill()
        for proc in self._procs:
            proc.wait()
        self._procs.clear()
        if self._tmp is not None:
            self._tmp.cleanup()
            self._tmp = None


def _percentiles(values: Any, scale: float = 1.0) -> dict[str, float | None]:
    v = np.asarray(values, dtype=np.float64) * scale
    if v.size == 0:
        return {"p50": None, "p99": None, "max": None}
    return {"p50": float(np.percentile(v, 50)), "p99": float(np.percentile(v, 99)), "max": float(v.max())}


def bench_recording(
    *,
    minutes: float,
    rate_hz: float = 10.0,
    mocap_rate_hz: float = 120.0,
    seed: int = 0,
    motion: str = "random",
    render_size: tuple[int, int] | None = None,
    capture: CaptureMode = "process",
    warmup_s: float = 10.0,
) -> dict[str, Any]:
    """Record ``minutes`` with the simulated rig and measure it against the simulator's truth; the rig is
    live ``warmup_s`` before the episode starts (as at the dashboard, where the preview runs first).

    Alignment error per frame: position ``|p - p_true|`` (mm) and rotation angle (rad) of ``6Dpose``
    against ``true_6Dpose``; as a time error, the position error projected on the true relative velocity
    divided by the speed (``e . v / |v|^2``: how far in time the recorded pose is from the true one along
    the motion), over frames moving faster than 2 mm/s. CPU: this process's CPU time (recorder, store,
    simulated Motive, NatNet client, and with ``capture="thread"`` the simulated Mini's renderer) over the
    wall time; with ``capture="process"`` the capture process's CPU is given apart.
    """
    from unit_collect.core import geometry as geo
    from unit_collect.core.conventions import POSE6D_KEY, POSE_VALID_KEY, TIMESTAMP_KEY, TRUE_POSE6D_KEY
    from unit_collect.core.store import EpisodeMeta, EpisodeStore

    spec = RigSpec(
        object_name="usb_plug",
        seed=seed,
        motion=motion,  # type: ignore[arg-type]  (checked by the CLI)
        mocap_rate_hz=mocap_rate_hz,
        sim_render_size=render_size,
        capture=capture,
    )
    rig = open_rig(spec)
    duration_s = minutes * 60.0
    with (
        tempfile.TemporaryDirectory(prefix="unit-collect-bench-") as tmp,
        EpisodeStore.create(Path(tmp) / "bench") as store,
    ):
        with Recorder(store, rig.sensor, rig.mocap, RecorderConfig(rate_hz=rate_hz)) as rec:  # type: ignore[arg-type]
            time.sleep(warmup_s)
            pid = getattr(rig.sensor, "pid", None)
            cpu0, wall0, child0 = time.process_time(), time.monotonic(), process_cpu_s(pid) if pid else None
            rec.start_episode(EpisodeMeta(object="usb_plug"), duration_s=duration_s)
            rec.wait(duration_s + 60.0)
            cpu, wall = time.process_time() - cpu0, time.monotonic() - wall0
            child1 = process_cpu_s(pid) if pid else None
            lateness = rec.tick_lateness_s
            settings = rig.sensor.info.settings  # type: ignore[union-attr]
        result = rec.last_result
        if store.n_episodes == 0:
            raise RuntimeError(
                f"the simulated recording committed no episode ({result.reason if result else '?'})"
            )
        ep, meta = store.episode(0), store.episode_meta(0)
        numbers = store.raw("mocap", 0)["frame_number"]
        t = ep[TIMESTAMP_KEY]
        valid = ep[POSE_VALID_KEY]
        pose = ep[POSE6D_KEY].astype(np.float64)
        truth = ep[TRUE_POSE6D_KEY].astype(np.float64)
    stats = meta.extra["recording"]
    pos_err = np.linalg.norm(pose[:, :3] - truth[:, :3], axis=1)[valid]
    rot_err = geo.quat_angle(pose[:, 3:], truth[:, 3:])[valid]
    # True relative velocity by central differences of the scenario (1 ms apart).
    h = 1e-3
    scenario = rig.scenario
    vel = (scenario.relative_pose(t + h)[:, :3] - scenario.relative_pose(t - h)[:, :3]) / (2 * h)  # type: ignore[union-attr]
    speed = np.linalg.norm(vel, axis=1)
    moving = valid & (speed > MIN_SPEED_M_S)
    err = pose[:, :3] - truth[:, :3]
    time_err = np.einsum("ij,ij->i", err[moving], vel[moving]) / speed[moving] ** 2
    return {
        "capture": capture,
        "minutes": minutes,
        "warmup_s": warmup_s,
        "rate_hz": rate_hz,
        "mocap_rate_hz": mocap_rate_hz,
        "motion": motion,
        "render_size": list(render_size or (240, 320)),
        "render_size_at_end": list(settings.get("render_size", render_size or (240, 320))),
        "ticks": stats["frames"] + stats["dropped_frames"],
        "frames": stats["frames"],
        "frames_lost": stats["dropped_frames"],
        "frames_lost_by_cause": stats["frames_lost"],
        "late_ticks": stats["late_ticks"],
        "sim_sensor_late_frames": int(settings.get("dropped", 0)),
        "tick_jitter_ms": _percentiles(lateness, 1e3),
        "pose_valid_fraction": float(valid.mean()) if len(valid) else 0.0,
        "tags": list(meta.tags),
        "position_error_mm": _percentiles(pos_err, 1e3),
        "rotation_error_rad": _percentiles(rot_err),
        "time_error_ms": _percentiles(np.abs(time_err), 1e3),
        "time_error_frames": int(moving.sum()),
        "median_time_shift_ms": float(np.median(time_err) * 1e3) if moving.any() else None,
        "time_error_over_1ms": int((np.abs(time_err) > 1e-3).sum()),
        "cpu_fraction_of_one_core": cpu / wall,
        "capture_process_cpu_fraction": (child1 - child0) / wall
        if child0 is not None and child1 is not None
        else None,
        "mocap_frames": len(numbers),
        "mocap_frames_missing": int(np.clip(np.diff(numbers) - 1, 0, None).sum()),
    }


def recording_lines(r: dict[str, Any]) -> list[str]:
    """The report of one :func:`bench_recording` for a terminal."""

    def pc(d: dict[str, float | None], unit: str, fmt: str = ".2f") -> str:
        if d["p50"] is None:
            return "n/a"
        return f"p50 {d['p50']:{fmt}} {unit}, p99 {d['p99']:{fmt}} {unit} (max {d['max']:{fmt}})"

    size = "x".join(map(str, r["render_size"]))
    end = "x".join(map(str, r["render_size_at_end"]))
    lost = r["frames_lost_by_cause"]
    child = r.get("capture_process_cpu_fraction")
    cpu = f"CPU {100 * r['cpu_fraction_of_one_core']:.0f}% of one core in this process"
    cpu += f" + {100 * child:.0f}% in the capture process" if child is not None else " (capture included)"
    return [
        f"recording ({r['capture']} capture): sim Mini {size} + sim Motive {r['mocap_rate_hz']:g} Hz over "
        f"UDP, {r['rate_hz']:g} Hz for {r['minutes']:g} min ({r['motion']})",
        f"  ticks {r['ticks']}, frames {r['frames']}, lost {r['frames_lost']} (sensor {lost['sensor']}, "
        f"recorder {lost['recorder']}, disk {lost['disk']}; sim renderer skipped "
        f"{r['sim_sensor_late_frames']}, rendered at {end} at the end), late ticks {r['late_ticks']}; "
        f"tick jitter {pc(r['tick_jitter_ms'], 'ms')}",
        f"  alignment vs truth ({100 * r['pose_valid_fraction']:.1f}% valid): position "
        f"{pc(r['position_error_mm'], 'mm', '.4f')}; rotation {pc(r['rotation_error_rad'], 'rad', '.5f')}",
        f"  as time: {pc(r['time_error_ms'], 'ms', '.3f')} over {r['time_error_frames']} moving frames "
        f"(median shift {r['median_time_shift_ms'] or 0:+.3f} ms, {r['time_error_over_1ms']} over 1 ms)",
        f"  {cpu}; mocap frames {r['mocap_frames']}, missing {r['mocap_frames_missing']}",
    ]
