"""The simulated GelSight Mini: a :class:`~hardware.sensor.TactileSensor` that renders a :class:`Scenario`.

``open_sensor("sim")`` / ``open_sensor("sim:usb_plug", motion="pose", seed=3)`` make one; pass
``scenario=`` to share the scenario with the simulated Motive (the recorder does, so recorded poses can
be checked against the truth). Frames are due at ``scenario.start_time + k / rate_hz`` on the host
clock and stamped with exactly that time; ``true_pose`` is the scenario's ``T_sensor_object`` at it.

Holding 10 Hz on two shared cores: the scenario is deterministic, so a render thread works up to
``lookahead_s`` ahead of the clock in small batches (taxim costs about 50-90 ms per 240x320 frame on
one core); frames without contact reuse one background render, and rendered frames are cached on disk
(:class:`~hardware.sim.render.SimRenderer`), so a replayed scenario costs no taxim time at all. If the
renderer still falls behind, frames that are already late are skipped (counted in ``dropped``) rather
than delivered stale.
"""

from __future__ import annotations

import logging
import math
import threading
import time

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from hardware.errors import ReadTimeout
from hardware.sensor import DeviceRoots, SensorInfo, TactileFrame, TactileSensor
from hardware.sim.render import SimRenderer
from hardware.sim.scenario import Motion, Scenario, ScenarioConfig

log = logging.getLogger(__name__)

_ADAPT_MARGIN = 0.8  # a frame costing more than this share of the frame period cannot hold the rate


class SimSensorConfig(BaseModel):
    """Options of the simulated sensor."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    rate_hz: float = Field(10.0, gt=0.0, le=60.0, description="frame rate")
    render_size: tuple[int, int] = Field((240, 320), description="taxim resolution (H, W); output is 240x320")
    with_shadow: bool = Field(False, description="taxim shadows (3-5x slower)")
    markers: bool = Field(True, description="draw the 7x9 marker grid and report shear")
    lookahead_s: float = Field(1.0, ge=0.0, le=30.0, description="how far ahead of the clock to render")
    late_s: float = Field(
        0.5,
        gt=0.0,
        le=10.0,
        description="a frame due less than this long ago is still delivered (stamped with its own time)",
    )
    batch_size: int = Field(4, ge=1, le=32, description="frames per taxim call")
    cache_dir: str | None = Field(None, description="cache folder (default ~/.cache/unit_collect)")
    disk_cache: bool = Field(True, description="keep rendered frames on disk")
    adaptive: bool = Field(
        True, description="if taxim cannot keep up with rate_hz, halve the render size once (logged)"
    )


def default_motion(object_name: str) -> Motion:
    """The motion an object makes unless told otherwise, in every front end (``record``, the dashboard,
    ``sim-dataset``): ``pose`` for the USB plug (held at varying angles in a gripper, for pose learning),
    ``random`` (press, slide, twist, roll) for the others."""
    return "pose" if object_name == "usb_plug" else "random"


def sim_info(
    spec: str = "sim", config: SimSensorConfig | None = None, object_name: str = "ball"
) -> SensorInfo:
    """The :class:`SensorInfo` of a simulated Mini."""
    config = config or SimSensorConfig()
    return SensorInfo(
        spec=spec,
        kind="sim",
        name="Simulated GelSight Mini (taxim, GelSight Mini calibration)",
        serial="sim",
        device=None,
        raw_size=(config.render_size[1], config.render_size[0]),
        crop=None,
        rate_hz=config.rate_hz,
        settings={
            "object": object_name,
            "render_size": list(config.render_size),
            "with_shadow": config.with_shadow,
        },
        markers=config.markers,
    )


def render_at(
    scenario: Scenario, times: np.ndarray, renderer: SimRenderer
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Frames ``(N, 240, 320, 3)``, shear ``(N, 7, 9, 2)``, true poses ``(N, 7)`` at ``times``."""
    contact = scenario.contact(np.asarray(times, np.float64).reshape(-1))
    images, shear = renderer.render(scenario.object, contact.T_sensor_object, contact.anchor)
    return images, shear, contact.T_sensor_object


class SimSensor(TactileSensor):
    """A simulated GelSight Mini driven by a :class:`~hardware.sim.scenario.Scenario` (see module doc)."""

    def __init__(
        self,
        scenario: Scenario | None = None,
        *,
        config: SimSensorConfig | None = None,
        renderer: SimRenderer | None = None,
        **options: object,
    ) -> None:
        super().__init__()
        self.scenario = scenario if scenario is not None else Scenario(start_time=time.time())
        self.config = config if config is not None else SimSensorConfig(**options)
        if config is not None and options:
            raise TypeError(f"SimSensor: pass either config= or options, not both ({sorted(options)})")
        c = self.config
        self.renderer = renderer or SimRenderer(
            render_size=c.render_size,
            with_shadow=c.with_shadow,
            markers=c.markers,
            batch_size=c.batch_size,
            cache_dir=c.cache_dir,
            disk_cache=c.disk_cache,
        )
        self.dropped = 0  # frames skipped because they were late
        self._fallback: SimRenderer | None = None  # the half-size renderer the adaptive mode switches to
        self._fallback_warm: threading.Thread | None = None
        self._frames: dict[int, TactileFrame] = {}
        self._ready = threading.Condition()
        self._render_stop = threading.Event()
        self._render_thread: threading.Thread | None = None
        self._next_k = 0  # next frame index the capture thread hands out
        self._render_k = 0  # next frame index the render thread renders
        self._render_error: BaseException | None = None

    @classmethod
    def from_spec(
        cls,
        object_name: str | None = None,
        *,
        scenario: Scenario | None = None,
        scenario_config: ScenarioConfig | None = None,
        seed: int = 0,
        motion: Motion | None = None,
        start_time: float | None = None,
        **options: object,
    ) -> SimSensor:
        """The sensor of ``sim[:OBJECT]``: a new scenario unless ``scenario`` (or its ``scenario_config``,
        which is what crosses into a capture process) is given; ``motion`` defaults to
        :func:`default_motion` of the object."""
        if scenario is None and scenario_config is not None:
            scenario = Scenario.from_config(scenario_config)
        if scenario is None:
            name = object_name or "ball"
            scenario = Scenario(
                name,
                seed=seed,
                motion=motion or default_motion(name),
                start_time=time.time() if start_time is None else start_time,
            )
        elif object_name and object_name != scenario.config.object_name:
            raise ValueError(
                f"sim:{object_name} conflicts with the scenario's object {scenario.config.object_name!r}"
            )
        return cls(scenario, **options)

    @property
    def info(self) -> SensorInfo:
        """Simulator settings (object, render size, shadows, rate)."""
        name = self.scenario.config.object_name
        info = sim_info(f"sim:{name}", self.config, name)
        info.settings.update(
            {
                "seed": self.scenario.config.seed,
                "motion": self.scenario.config.motion,
                "dropped": self.dropped,
                "render_size": list(self.renderer.render_size),  # after any adaptive downsizing
            }
        )
        return info

    @property
    def period_s(self) -> float:
        """Time between frames."""
        return 1.0 / self.config.rate_hz

    def frame_time(self, k: int) -> float:
        """Host time (s) of frame ``k`` of the schedule."""
        return self.scenario.config.start_time + k * self.period_s

    # --- device -----------------------------------------------------------------------------------
    def _open(self) -> None:
        # taxim start-up and every jit happen before frames are due, also for the half size that the
        # adaptive fallback switches to, so that switch never stalls the stream either.
        self.renderer.warm_up()
        self._fallback = self._half_renderer() if self.config.adaptive else None
        if self._fallback is not None:  # compiled beside the stream (the first frames need not wait)
            self._fallback_warm = threading.Thread(
                target=self._fallback.warm_up, name="sim-warm", daemon=True
            )
            self._fallback_warm.start()
        # What a contact frame costs on this CPU now (without the disk cache, which would flatter it):
        # a renderer that cannot hold the rate starts at the fallback size instead of skipping frames.
        frame_s = self._frame_cost()
        if self.config.adaptive and frame_s > _ADAPT_MARGIN * self.period_s:
            self._degrade(frame_s)
            frame_s /= 2
        batch_s = max(0.3, frame_s * self.config.batch_size)
        # The first frames lie on the scenario's grid (so frames repeat across runs), far enough ahead
        # that the first batch, rendered here, is ready before they are due.
        k0 = math.ceil((time.time() + batch_s + 0.1 - self.scenario.config.start_time) / self.period_s)
        ks = np.arange(k0, k0 + self.config.batch_size)
        first = self._render_batch(ks)
        with self._ready:
            self._frames = first
            self._next_k = k0
            self._render_k = int(ks[-1]) + 1
            self._render_error = None
        self._render_stop.clear()
        self._render_thread = threading.Thread(target=self._render_loop, name="sim-render", daemon=True)
        self._render_thread.start()

    def _frame_cost(self) -> float:
        """Seconds one contact frame takes to render here now (a batch of them, no disk cache)."""
        r = self.renderer
        probe = SimRenderer(
            render_size=r.render_size,
            with_shadow=r.with_shadow,
            markers=r.markers,
            batch_size=r.batch_size,
            disk_cache=False,
        )
        t_touch, t_release = self.scenario.contact_window(0)
        poses = self.scenario.relative_pose(np.linspace(t_touch, t_release, r.batch_size + 2)[1:-1])
        t0 = time.perf_counter()
        probe.render(self.scenario.object, poses)
        return (time.perf_counter() - t0) / len(poses)

    def _close(self) -> None:
        self._render_stop.set()
        with self._ready:
            self._ready.notify_all()
        if self._render_thread is not None:
            self._render_thread.join(timeout=10.0)
            self._render_thread = None

    def _due_k(self) -> int:
        return math.floor((time.time() - self.scenario.config.start_time) / self.period_s)

    def _render_loop(self) -> None:
        ahead = max(1, round(self.config.lookahead_s * self.config.rate_hz))
        batch = self.config.batch_size
        batch_s = 0.0  # how long the last batch took
        slow = 0  # batches in a row that took longer than the frames they make
        while not self._render_stop.is_set():
            with self._ready:
                # Never render frames that will be late when done; rest when `ahead` frames are ready.
                due = self._due_k()
                lead = math.ceil(batch_s / self.period_s)  # frames that fall due while a batch renders
                if self._render_k > due + max(ahead, lead):  # far enough ahead: rest
                    self._ready.wait(self.period_s / 2)
                    continue
                start = max(self._render_k, self._next_k, due + 1 + lead)
            ks = np.arange(start, start + batch)
            try:
                t0 = time.perf_counter()
                rendered = self._render_batch(ks)
                batch_s = time.perf_counter() - t0
                slow = slow + 1 if batch_s > _ADAPT_MARGIN * batch * self.period_s else 0
                if slow >= 3 and self.config.adaptive:
                    slow = 0
                    self._degrade(batch_s / batch)
            except Exception as exc:  # reported to the reader via _grab
                log.exception("sim render failed")
                with self._ready:
                    self._render_error = exc
                    self._ready.notify_all()
                return
            with self._ready:
                self._frames.update(rendered)
                self._render_k = int(ks[-1]) + 1
                for old in [k for k in self._frames if k < self._next_k]:
                    del self._frames[old]
                self._ready.notify_all()

    def _half_renderer(self) -> SimRenderer | None:
        """A renderer at half the size (the adaptive fallback), ``None`` at 120x160 or below."""
        old = self.renderer
        h, w = old.render_size
        if h <= 120:
            return None
        return SimRenderer(
            render_size=(h // 2, w // 2),
            with_shadow=old.with_shadow,
            markers=old.markers,
            batch_size=old.batch_size,
            cache_dir=old.cache_root,
            disk_cache=old.disk_cache,
        )

    def _degrade(self, frame_s: float) -> None:
        """Render at half the size from now on (down to 120x160), because the CPU cannot hold the rate."""
        h, w = self.renderer.render_size
        fallback, self._fallback = self._fallback or self._half_renderer(), None
        if fallback is None:
            return
        if self._fallback_warm is not None:
            self._fallback_warm.join()  # compiled since connect: the switch costs no compile mid-stream
        self.renderer = fallback
        log.warning(
            "sim: %.0f ms per frame cannot hold %.0f Hz on this CPU: rendering at %dx%d instead of %dx%d",
            1000 * frame_s,
            self.config.rate_hz,
            h // 2,
            w // 2,
            h,
            w,
        )

    def _render_batch(self, ks: np.ndarray) -> dict[int, TactileFrame]:
        """Frames ``ks`` of the schedule, rendered now."""
        times = np.array([self.frame_time(int(k)) for k in ks])
        images, shear, poses = render_at(self.scenario, times, self.renderer)
        return {
            int(k): TactileFrame(
                images[i], times[i], int(k), shear[i] if self.config.markers else None, poses[i]
            )
            for i, k in enumerate(ks)
        }

    def _grab(self) -> TactileFrame:
        deadline = time.monotonic() + 5.0
        with self._ready:
            while True:
                if self._render_error is not None:
                    raise ReadTimeout(f"sim: the renderer stopped: {self._render_error!r}")
                k = self._next_k
                # Frames due more than late_s ago are skipped (so are frames the renderer skipped);
                # later ones are delivered even if late, stamped with their own time.
                oldest = math.ceil(
                    (time.time() - self.config.late_s - self.scenario.config.start_time) / self.period_s
                )
                if k not in self._frames and self._frames and min(self._frames) > k:
                    oldest = max(oldest, min(self._frames))
                if k < oldest:
                    self.dropped += oldest - k
                    log.debug("sim: skipped %d late frames", oldest - k)
                    for old in range(k, oldest):
                        self._frames.pop(old, None)
                    self._next_k = k = oldest
                frame = self._frames.get(k)
                if frame is not None:
                    break
                if time.monotonic() > deadline:
                    raise ReadTimeout("sim: no frame rendered within 5 s (is the CPU overloaded?)")
                self._ready.wait(0.05)
        wait = frame.timestamp - time.time()
        if wait > 0:
            time.sleep(wait)  # release each frame at its time, as a camera would
        with self._ready:
            self._frames.pop(k, None)
            self._next_k = k + 1
            self._ready.notify_all()
        return frame


def open_spec(spec: str, **options: object) -> SimSensor:
    """The registry's factory for ``sim`` and ``sim:OBJECT`` (``options``: :meth:`SimSensor.from_spec`'s)."""
    object_name = spec.partition(":")[2].strip()
    return SimSensor.from_spec(object_name or None, **options)  # type: ignore[arg-type]


def find(roots: DeviceRoots) -> list[SensorInfo]:
    """The registry's finder: the simulator is always there (``roots`` are not looked at)."""
    return [sim_info()]
