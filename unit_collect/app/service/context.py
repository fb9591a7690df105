"""The service's long-lived state, built once per app in its lifespan and reached through ``deps``."""

from __future__ import annotations

import logging
from dataclasses import dataclass

from unit_collect.app.jobs import JobQueue
from unit_collect.app.jobs.settings import load_settings, make_executor
from unit_collect.app.service.datasets import DatasetRegistry, check_data_dir, layout_hints
from unit_collect.app.service.hub import LiveHub
from unit_collect.app.service.rig import Rig
from unit_collect.app.service.scene import LiveScene
from unit_collect.app.service.settings import ServiceSettings

logger = logging.getLogger(__name__)


@dataclass
class ServiceContext:
    """Settings, datasets, job queue, rig (sensor + mocap + recorder), live hub and 3D scene."""

    settings: ServiceSettings
    datasets: DatasetRegistry
    jobs: JobQueue
    rig: Rig
    live: LiveHub
    scene: LiveScene | None

    @classmethod
    def open(cls, settings: ServiceSettings) -> ServiceContext:
        """Create the data directory layout, open the job queue, connect the devices, start the viewer.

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
        scene = None
        try:
            rig.open()
            if settings.viewer:
                scene = LiveScene.start(settings, rig)
        except BaseException:
            rig.close()
            jobs.close()
            raise
        live = LiveHub(rig, rate_hz=settings.live_rate_hz, jpeg_quality=settings.live_jpeg_quality)
        return cls(settings=settings, datasets=datasets, jobs=jobs, rig=rig, live=live, scene=scene)

    def close(self) -> None:
        """Stop recording (committing the episode), the viewer, the devices and the job queue."""
        if self.scene is not None:
            self.scene.stop()
        self.rig.close()
        self.jobs.close()
        self.datasets.close()
