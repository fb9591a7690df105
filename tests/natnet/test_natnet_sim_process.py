"""The simulated Motive in a process of its own (``open_mocap("sim", process=True)``): the same NatNet
stream over real UDP, the same truth, and no process left behind when its parent is killed."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from natnet_helpers import until

from hardware.mocap import open_mocap
from hardware.natnet.sim_motive import SimMotiveConfig
from hardware.sim.scenario import Scenario


def test_it_streams_the_scenario_that_its_config_names() -> None:
    config = SimMotiveConfig(object="usb_plug", seed=4, motion="pose", start_time=time.time())
    mocap = open_mocap("sim", bodies=["sensor", "usb_plug"], sim=config, process=True)
    with mocap:
        assert mocap.sim_server.pid not in (None, os.getpid())
        frames = [mocap.wait_frame(5.0) for _ in range(20)]
    assert not mocap.sim_server.running
    truth = Scenario("usb_plug", 4, "pose", config.start_time)  # what the simulated Mini would follow
    errors = []
    for f in frames:
        sensor, obj = truth.world_poses(f.t_exposure)
        errors.append(np.abs(f.bodies["usb_plug"].pose[:3] - obj[:3]).max())
        errors.append(np.abs(f.bodies["sensor"].pose[:3] - sensor[:3]).max())
        assert f.bodies["sensor"].valid and f.bodies["usb_plug"].valid
    assert np.median(errors) < 1e-3, "poses at their exposure times are the scenario's (within 1 mm)"


_PARENT = """
from hardware.mocap import open_mocap
import time
m = open_mocap("sim", bodies=["sensor", "usb_plug"], process=True)
m.connect()
m.wait_frame(5.0)
print(m.sim_server.pid, flush=True)
time.sleep(600)
"""


def test_it_never_outlives_a_killed_parent() -> None:
    parent = subprocess.Popen([sys.executable, "-c", _PARENT], stdout=subprocess.PIPE, text=True)
    try:
        assert parent.stdout is not None
        child = int(parent.stdout.readline())
        parent.kill()
        parent.wait(10)

        def gone() -> bool:
            try:
                os.kill(child, 0)
            except ProcessLookupError:
                return True
            try:
                return Path(f"/proc/{child}/stat").read_text().split()[2] == "Z"
            except OSError:
                return True

        assert until(gone, 15.0), f"simulated Motive process {child} outlived its killed parent"
    finally:
        parent.kill()
