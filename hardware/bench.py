"""Capture-side benchmarks (``unit-collect bench capture`` calls these; figures in docs/benchmarks.md).

::

    bench_decode(n_frames: int = 20, *, crop: str = "1/7", quality: int = 90) -> dict
    bench_sim_render(n_frames: int = 24, *, object_name: str = "usb_plug", render_size=(240, 320),
                     batch_size: int = 4, with_shadow: bool = False) -> dict
    bench_sim_sensor(duration_s: float = 30.0, *, render_size=(240, 320), rate_hz: float = 10.0) -> dict

``bench_decode`` times the GelSight Mini frame path on a synthetic, realistic 3280x2464 MJPG frame
(:func:`synthetic_mini_frame`: gel shading, 7x9 markers, a contact, sensor noise; about 1 MB at JPEG
quality 90) on ONE core: a full-size decode + crop + resize against the reduced-size decode that
:func:`hardware.gelsight.decode_frame` does. ``bench_sim_render`` measures the simulated Mini's
frames per second (taxim + markers, no disk cache) and its start-up time; ``bench_sim_sensor`` runs the
live simulated sensor and reports the rate it delivered, the frames it skipped and the CPU it used.
"""

from __future__ import annotations

import time

import cv2
import numpy as np

from hardware.gelsight import RAW_HEIGHT, RAW_WIDTH, choose_reduction, decode_frame, process_image
from hardware.markers import draw_markers, marker_grid_px


def synthetic_mini_frame(seed: int = 0, width: int = RAW_WIDTH, height: int = RAW_HEIGHT) -> np.ndarray:
    """A BGR uint8 frame that looks like a raw Mini frame: gel shading, markers, a contact, noise."""
    rng = np.random.default_rng(seed)
    # Smooth parts (LED shading, vignette, the contact's coloured rim) at 1/8 size, then upscaled.
    sh, sw = height // 8, width // 8
    yy, xx = np.mgrid[0:sh, 0:sw].astype(np.float32)
    u, v = xx / sw - 0.5, yy / sh - 0.5
    shading = np.stack([120 + 60 * u - 40 * v, 130 - 50 * u + 30 * v, 110 + 40 * v + 30 * np.cos(6 * u)], -1)
    shading *= np.clip(1.2 - 2.2 * (u**2 + v**2), 0.2, 1.0)[..., None]
    cx, cy = rng.uniform(0.35, 0.65) * sw, rng.uniform(0.35, 0.65) * sh
    rad = np.hypot(xx - cx, yy - cy) / (0.12 * sh)
    ang = np.arctan2(yy - cy, xx - cx)
    rim = np.exp(-((rad - 1.0) ** 2) / 0.05)[..., None]
    shading += rim * 60 * np.stack([np.cos(ang), np.cos(ang + 2.1), np.cos(ang + 4.2)], axis=-1)
    frame = cv2.resize(
        np.clip(shading, 0, 255).astype(np.uint8), (width, height), interpolation=cv2.INTER_LINEAR
    )
    # Fine texture + sensor noise at full size: sized so the JPEG is about 1 MB, like a real frame.
    noise = np.empty((height, width, 3), np.int16)
    cv2.setRNGSeed(seed)
    cv2.randn(noise, 0, 17)
    frame = np.clip(frame.astype(np.int16) + noise, 0, 255).astype(np.uint8)
    scale = width / 320.0 * (1 - 2 / 7)  # markers sit in the cropped field of view
    grid = marker_grid_px(240, 320) * np.float32(scale) + np.float32([width / 7, height / 7])
    return draw_markers(frame, grid, radius_px=3.5 * scale, darkness=0.85)


def synthetic_mjpg(
    seed: int = 0, quality: int = 90, width: int = RAW_WIDTH, height: int = RAW_HEIGHT
) -> bytes:
    """:func:`synthetic_mini_frame` as JPEG bytes (what the Mini sends per frame)."""
    ok, buf = cv2.imencode(
        ".jpg", synthetic_mini_frame(seed, width, height), [cv2.IMWRITE_JPEG_QUALITY, quality]
    )
    if not ok:
        raise RuntimeError("OpenCV could not encode a JPEG")
    return buf.tobytes()


def _time_ms(fn, n: int) -> float:
    fn()  # warm-up
    times = []
    for _ in range(n):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return float(np.median(times) * 1000.0)


def bench_decode(n_frames: int = 20, *, crop: str = "1/7", quality: int = 90) -> dict:
    """Decode + crop + resize of a 3280x2464 MJPG frame on one core: full vs reduced decode (ms, median).

    Returns ``{"frame_bytes", "full_ms", "reduced_ms", "speedup", "reduction", "n_frames", "threads"}``.
    """
    data = np.frombuffer(synthetic_mjpg(quality=quality), np.uint8)
    reduction = choose_reduction(RAW_WIDTH, RAW_HEIGHT, crop)
    threads = cv2.getNumThreads()
    cv2.setNumThreads(1)  # one core: the sensor's 25 fps must fit in one
    try:
        full_ms = _time_ms(lambda: process_image(cv2.imdecode(data, cv2.IMREAD_COLOR), crop), n_frames)
        reduced_ms = _time_ms(lambda: decode_frame(data, crop, reduction), n_frames)
    finally:
        cv2.setNumThreads(threads)
    return {
        "frame_bytes": int(data.size),
        "full_ms": round(full_ms, 2),
        "reduced_ms": round(reduced_ms, 2),
        "speedup": round(full_ms / reduced_ms, 2),
        "reduction": reduction,
        "n_frames": n_frames,
        "threads": 1,
    }


def bench_sim_render(
    n_frames: int = 24,
    *,
    object_name: str = "usb_plug",
    render_size: tuple[int, int] = (240, 320),
    batch_size: int = 4,
    with_shadow: bool = False,
) -> dict:
    """Frames per second of the simulated Mini (contact frames only, no disk cache) and its start-up (s).

    Returns ``{"fps", "ms_per_frame", "startup_s", "render_size", "batch_size", "with_shadow", "n_frames"}``.
    """
    from hardware.sim.render import SimRenderer
    from hardware.sim.scenario import Scenario

    t0 = time.perf_counter()
    renderer = SimRenderer(
        render_size=render_size, with_shadow=with_shadow, batch_size=batch_size, disk_cache=False
    )
    renderer.warm_up()
    startup_s = time.perf_counter() - t0
    scenario = Scenario(object_name, seed=0, motion="pose" if object_name == "usb_plug" else "slide")
    # Contact frames only: no-contact frames reuse the background and would flatter the figure.
    times = []
    cycle = 0
    while len(times) < n_frames:
        start, end = scenario.contact_window(cycle)
        times.extend(np.linspace(start + 0.1, end - 0.1, 6))
        cycle += 1
    times = np.asarray(times[:n_frames])
    contact = scenario.contact(times)
    t0 = time.perf_counter()
    renderer.render(scenario.object, contact.T_sensor_object, contact.anchor)
    seconds = time.perf_counter() - t0
    return {
        "fps": round(n_frames / seconds, 2),
        "ms_per_frame": round(1000.0 * seconds / n_frames, 1),
        "startup_s": round(startup_s, 2),
        "render_size": list(render_size),
        "batch_size": batch_size,
        "with_shadow": with_shadow,
        "n_frames": n_frames,
    }


def bench_sim_sensor(
    duration_s: float = 30.0, *, render_size: tuple[int, int] = (240, 320), rate_hz: float = 10.0
) -> dict:
    """The live simulated Mini (disk cache off) read for ``duration_s``: delivered rate, skips, CPU.

    Returns ``{"rate_hz", "frames", "dropped", "cpu_cores", "connect_s", "render_size", "final_render_size",
    "duration_s"}``;
    ``cpu_cores`` is this process's CPU time (all threads) per wall-clock second.
    """
    import resource

    from hardware.sim.sensor import SimSensor

    sensor = SimSensor.from_spec(
        "usb_plug", motion="pose", rate_hz=rate_hz, render_size=render_size, disk_cache=False
    )
    t0 = time.perf_counter()
    sensor.connect()
    connect_s = time.perf_counter() - t0
    try:
        usage0, wall0 = resource.getrusage(resource.RUSAGE_SELF), time.perf_counter()
        dropped0 = sensor.dropped
        stamps = []
        while time.perf_counter() - wall0 < duration_s:
            stamps.append(sensor.read(timeout_ms=10_000).timestamp)
        usage1, wall1 = resource.getrusage(resource.RUSAGE_SELF), time.perf_counter()
        dropped = sensor.dropped - dropped0
        final_size = sensor.info.settings["render_size"]
    finally:
        sensor.disconnect()
    cpu = (usage1.ru_utime - usage0.ru_utime) + (usage1.ru_stime - usage0.ru_stime)
    span = stamps[-1] - stamps[0] if len(stamps) > 1 else float("nan")
    return {
        "rate_hz": round((len(stamps) - 1) / span, 2),
        "frames": len(stamps),
        "dropped": dropped,
        "cpu_cores": round(cpu / (wall1 - wall0), 2),
        "connect_s": round(connect_s, 2),
        "render_size": list(render_size),
        "final_render_size": final_size,  # smaller if the sensor had to degrade (adaptive)
        "duration_s": duration_s,
    }
