"""The simulated Motive in a process of its own (``open_mocap("sim", process=True)``): the same NatNet
stream over real UDP, the same truth (that it never outlives a killed parent is tested with the capture
process, tests/hardware/test_capture_process.py)."""

from __future__ import annotations

import os
import time

import numpy as np

from hardware.mocap import open_mocap
from hardware.natnet.sim_motive import SimMotiveConfig
from hardware.sim.scenario import Scenario


def test_it_streams_the_scenario_that_its_config_names() -> None:
    config = SimMotiveConfig(object="usb_plug", seed=4, motion="pose", start_time=time.time())
    mocap = open_mocap("sim", bodies=["sensor", "usb_plug"], sim=config, process=True)
    with mocap:
        assert mocap.sim_server.pid not in (None, os.getpid())
        frames = [mocap.wait_frame(30.0) for _ in range(20)]  # the bound only catches a hang
    assert not mocap.sim_server.running
    truth = Scenario("usb_plug", 4, "pose", config.start_time)  # what the simulated Mini would follow
    errors = []
    for f in frames:
        sensor, obj = truth.world_poses(f.t_exposure)
        errors.append(np.abs(f.bodies["usb_plug"].pose[:3] - obj[:3]).max())
        errors.append(np.abs(f.bodies["sensor"].pose[:3] - sensor[:3]).max())
        assert f.bodies["sensor"].valid and f.bodies["usb_plug"].valid
    assert np.median(errors) < 1e-3, "poses at their exposure times are the scenario's (within 1 mm)"
