"""The service's long-lived state, built once per app in its lifespan and reached through ``deps``."""

from __future__ import annotations

import logging
import threading
from dataclasses import dataclass, field

from unit_collect.app.jobs import JobQueue
from unit_collect.app.jobs.settings import load_settings, make_executor
from unit_collect.app.service.datasets import DatasetRegistry, check_data_dir, layout_hints
from unit_collect.app.service.hub import LiveHub
from unit_collect.app.service.rig import Rig
from unit_collect.app.service.scene import LiveScene
from unit_collect.app.service.settings import ServiceSettings
from unit_collect.app.service.trash import Trash

logger = logging.getLogger(__name__)


@dataclass
class ServiceContext:
    """Settings, datasets, job queue, rig (sensor + mocap + recorder), live hub and 3D scene.

    The devices and the 3D viewer are brought up on a background thread (:meth:`start_devices`): the
    simulated Mini alone takes 10-20 s to start (taxim on jax), and the pages, the episodes, splits and
    jobs need none of it. Until it is done ``starting`` is true and health says so.
    """

    settings: ServiceSettings
    datasets: DatasetRegistry
    jobs: JobQueue
    rig: Rig
    live: LiveHub
    trash: Trash
    scene: LiveScene | None = None
    starting: bool = False
    _bring_up: threading.Thread | None = field(default=None, repr=False)

    @classmethod
    def open(cls, settings: ServiceSettings) -> ServiceContext:
        """Create the data directory layout and open the job queue (the devices: :meth:`start_devices`).

        Raises :class:`~unit_collect.app.service.datasets.DataDirError`, creating nothing, when the data
        directory is a datasets folder or a dataset, and
        :class:`~unit_collect.app.jobs.executor.ExecutorError` when the executor's config is missing or wrong.
        """
        check_data_dir(settings.data_dir, settings.datasets_dir)
        for path in (settings.data_dir, settings.datasets_dir, settings.runs_dir):
            path.mkdir(parents=True, exist_ok=True)
        datasets = DatasetRegistry(settings.datasets_dir)
        for hint in layout_hints(settings.data_dir, settings.datasets_dir):
            logger.warning("%s", hint)
        executor = make_executor(
            settings.executor,
            load_settings(settings.executor_config),
            slots=settings.slots,
            cancel_grace_s=settings.cancel_grace_s,
        )
        jobs = JobQueue(settings.jobs_db, settings.runs_dir, executor=executor)
        jobs.start()
        rig = Rig(settings, datasets)
        live = LiveHub(rig, rate_hz=settings.live_rate_hz, jpeg_quality=settings.live_jpeg_quality)
        trash = Trash(settings.data_dir, settings.datasets_dir)
        return cls(settings=settings, datasets=datasets, jobs=jobs, rig=rig, live=live, trash=trash)

    def start_devices(self, *, background: bool = True) -> None:
        """Connect the devices, bind the recorder, start the 3D viewer and the live reader.

        In the background by default (the server answers meanwhile); a device that fails is reported by
        health, never fatal."""
        self.starting = True
        if not background:
            self._bring_up_devices()
            return
        self._bring_up = threading.Thread(target=self._bring_up_devices, name="bring-up", daemon=True)
        self._bring_up.start()

    def _bring_up_devices(self) -> None:
        try:
            self.rig.open()
            if self.settings.viewer:
                self.scene = LiveScene.start(self.settings, self.rig)
            self.live.sensor_ready()
            logger.info("devices ready: %s", self.rig.sensor_error or "sensor connected")
        except Exception:
            logger.exception("starting the devices failed")
        finally:
            self.starting = False

    def close(self) -> None:
        """Stop recording (committing the episode), the viewer, the devices and the job queue."""
        if self._bring_up is not None:
            self._bring_up.join(timeout=60)  # a device still connecting: let it finish, then close it
        if self.scene is not None:
            self.scene.stop()
        self.rig.close()
        self.jobs.close()
        self.datasets.close()
