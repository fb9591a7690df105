"""The 3D view: a viser server started by the service, embedded in the page with an iframe.

viser has no authentication, so it listens on ``127.0.0.1`` only, whatever ``--host`` says; browsers
reach it through the service at ``/viewer/`` (:mod:`unit_collect.app.service.viewer_proxy`), behind the
same token as the API.

Two views share one scene (viser has a single scene for all its clients):

- **live**: the sensor and object rigid bodies at their mocap world poses (Z up, metres), as frames with
  meshes (a box the size of a GelSight Mini, the object as a sphere or box), updated from the mocap
  stream at most at the live rate and only when a body moved (each update makes the browsers draw).
  Without mocap the sensor sits at the origin and the object at the aligned (or simulated)
  ``T_sensor_object`` of each frame.
- **episode**: a recorded episode in the sensor frame (placed where the live sensor was first seen, so
  the same camera shows it): the object's trajectory as a line, and the object at the frame the
  Episodes page's scrubber points to.

viser speaks scalar-first quaternions (``wxyz``); poses here are ``xyzw``
(:mod:`unit_collect.core.conventions`) and are converted with :func:`unit_collect.core.geometry.xyzw_to_wxyz`.
"""

from __future__ import annotations

import logging
import threading
import time
from typing import Any

import numpy as np

from unit_collect.app.recorder import LiveFrame
from unit_collect.app.service.rig import Rig
from unit_collect.app.service.settings import ServiceSettings
from unit_collect.core.geometry import xyzw_to_wxyz

logger = logging.getLogger(__name__)

SENSOR_BOX_M = (0.032, 0.028, 0.024)  # GelSight Mini body, roughly
OBJECT_SIZE_M = 0.012
MAX_RATE_HZ = 20.0
VIEWER_HOST = "127.0.0.1"  # never another interface: viser has no access control of its own


def _mesh(kind: str, color: tuple[int, int, int]) -> Any:
    """A coloured trimesh: the sensor body, a ball, or a generic box for any other object."""
    import trimesh

    if kind == "sensor":
        mesh = trimesh.creation.box(extents=SENSOR_BOX_M)
    elif kind == "ball":
        mesh = trimesh.creation.icosphere(radius=OBJECT_SIZE_M / 2)
    else:
        mesh = trimesh.creation.box(extents=(2 * OBJECT_SIZE_M, OBJECT_SIZE_M, OBJECT_SIZE_M / 2))
    mesh.visual.face_colors = (*color, 255)
    return mesh


class LiveScene:
    """Owns the viser server and the scene nodes; thread-safe updates."""

    def __init__(self, server: Any, rig: Rig) -> None:
        self.server = server
        self.rig = rig
        self.mode = "live"
        self._lock = threading.Lock()
        self._last_update = 0.0
        self._episode_poses: np.ndarray | None = None
        self._anchor: tuple[float, float, float] | None = None  # where the sensor was last seen
        self._rate_hz = min(MAX_RATE_HZ, rig.settings.live_rate_hz)
        self._sent: dict[str, np.ndarray] = {}
        scene = server.scene
        scene.add_grid("/grid", width=2.0, height=2.0, cell_size=0.1, section_size=0.5)
        self._live = scene.add_frame("/live", show_axes=False)
        self._sensor = scene.add_frame("/live/sensor", axes_length=0.04, axes_radius=0.002)
        scene.add_mesh_trimesh("/live/sensor/body", _mesh("sensor", (90, 90, 110)), position=(0, 0, -0.012))
        self._object = scene.add_frame("/live/object", axes_length=0.03, axes_radius=0.0015)
        obj = rig.object_name or "object"
        scene.add_mesh_trimesh("/live/object/body", _mesh("ball" if obj == "ball" else "box", (220, 120, 40)))
        self._episode = scene.add_frame("/episode", show_axes=False, visible=False)
        scene.add_frame("/episode/sensor", axes_length=0.01, axes_radius=0.0006)
        scene.add_mesh_trimesh(
            "/episode/sensor/body", _mesh("sensor", (90, 90, 110)), scale=0.25, position=(0, 0, -0.003)
        )
        self._episode_object = scene.add_frame("/episode/object", axes_length=0.006, axes_radius=0.0004)
        self._remove_frame = rig.add_frame_listener(self._on_frame)
        self._mocap = rig.mocap
        config = rig.recorder_config()
        self._bodies = ((config.sensor_body, self._sensor), (config.object_body, self._object))
        if self._mocap is not None:
            self._mocap.add_listener(self._on_mocap)

    @classmethod
    def start(cls, settings: ServiceSettings, rig: Rig) -> LiveScene:
        """Start viser on ``127.0.0.1``, port ``settings.viewer_port`` (default: the API port + 1; 0: a
        free one; taken: the next free one)."""
        import viser

        if settings.viewer_port is not None:
            port = settings.viewer_port
        else:
            port = settings.port + 1 if settings.port else 0
        server = viser.ViserServer(host=VIEWER_HOST, port=port, label="UniT Collect", verbose=False)
        server.gui.configure_theme(control_width="small", show_logo=False, show_share_button=False)
        server.gui.main_panel.dock_right()  # what viser's deprecated control_layout="collapsible" did
        server.gui.main_panel.minimize()  # a rail at the side: the scene gets the whole view
        logger.info("3D viewer on %s:%d (served at /viewer/)", VIEWER_HOST, server.get_port())
        return cls(server, rig)

    @property
    def port(self) -> int:
        """viser's port on ``127.0.0.1``."""
        return int(self.server.get_port())

    def stop(self) -> None:
        self._remove_frame()
        if self._mocap is not None:
            self._mocap.remove_listener(self._on_mocap)
        self.server.stop()

    # --- live ------------------------------------------------------------------------------------------

    def _due(self) -> bool:
        """At most the live rate: every update is a message that makes the browsers draw a frame."""
        now = time.monotonic()
        if now - self._last_update < 1.0 / self._rate_hz:
            return False
        self._last_update = now
        return True

    def _moved(self, key: str, pose: np.ndarray) -> bool:
        """Whether ``pose`` differs from what was sent for ``key`` (0.01 mm, ~0.001 deg): a body that
        stays put sends nothing, so the browsers draw nothing."""
        last = self._sent.get(key)
        if last is not None and np.allclose(last, pose, atol=1e-5, rtol=0):
            return False
        self._sent[key] = np.array(pose, dtype=np.float64)
        return True

    def _on_mocap(self, frame: Any) -> None:
        """Mocap receive thread: move the live bodies to their world poses."""
        if self.mode != "live" or not self._due():
            return
        with self._lock, self.server.atomic():
            for name, handle in self._bodies:
                sample = frame.bodies.get(name) if name else None
                if (
                    sample is not None
                    and sample.valid
                    and np.all(np.isfinite(sample.pose))
                    and self._moved(name, sample.pose)
                ):
                    handle.position = tuple(sample.pose[:3])
                    handle.wxyz = tuple(xyzw_to_wxyz(sample.pose[3:]))
                    if handle is self._sensor:
                        self._look_at(tuple(float(v) for v in sample.pose[:3]))

    def _look_at(self, point: tuple[float, float, float]) -> None:
        """Aim new browsers' cameras at the sensor the first time it is seen (objects are centimetres)."""
        first = self._anchor is None
        self._anchor = point
        if first:
            x, y, z = point
            self.server.initial_camera.look_at = point
            self.server.initial_camera.position = (x + 0.05, y - 0.05, z + 0.04)
            self._episode.position = point

    def _on_frame(self, frame: LiveFrame) -> None:
        """Without mocap: sensor at the origin, object at the frame's relative pose."""
        if self._mocap is not None or self.mode != "live":
            return
        pose = frame.pose if frame.pose is not None else frame.true_pose
        if (
            pose is None
            or not np.all(np.isfinite(pose))
            or not self._due()
            or not self._moved("object", pose)
        ):
            return
        with self._lock, self.server.atomic():
            self._sensor.position = (0.0, 0.0, 0.0)
            self._look_at((0.0, 0.0, 0.0))
            self._object.position = tuple(pose[:3])
            self._object.wxyz = tuple(xyzw_to_wxyz(pose[3:]))

    # --- episode ------------------------------------------------------------------------------------------

    def show_live(self) -> None:
        with self._lock:
            self.mode = "live"
            self._live.visible = True
            self._episode.visible = False

    def show_episode(self, poses: np.ndarray) -> None:
        """Show an episode's ``T_sensor_object`` poses ``(N, 7)``; NaN rows (untracked) are skipped."""
        poses = np.asarray(poses, dtype=np.float64)
        good = poses[np.all(np.isfinite(poses), axis=1)]
        with self._lock:
            self.mode = "episode"
            self._episode_poses = poses
            self._live.visible = False
            self._episode.visible = True
            if len(good) >= 2:
                points = np.stack([good[:-1, :3], good[1:, :3]], axis=1).astype(np.float32)
                self.server.scene.add_line_segments(
                    "/episode/trajectory", points, colors=(30, 120, 220), thickness=0.0006
                )
            else:
                self.server.scene.remove_by_name("/episode/trajectory")
        self.show_episode_frame(0)

    def show_episode_frame(self, index: int) -> None:
        """Put the episode's object at frame ``index`` (clipped to the episode)."""
        with self._lock:
            poses = self._episode_poses
            if poses is None or not len(poses):
                return
            pose = poses[int(np.clip(index, 0, len(poses) - 1))]
            if np.all(np.isfinite(pose)):
                self._episode_object.position = tuple(pose[:3])
                self._episode_object.wxyz = tuple(xyzw_to_wxyz(pose[3:]))
