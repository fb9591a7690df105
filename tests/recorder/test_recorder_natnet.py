"""The recorder with the real NatNet client and the simulated Motive over UDP: Motive stops and restarts."""

from __future__ import annotations

import socket
import time

import numpy as np
from recorder_fakes import FakeSensor

from hardware.natnet.client import NatNetClient
from hardware.natnet.sim_motive import SimMotive, SimMotiveConfig
from unit_collect.app.recorder import TAG_MOCAP_SILENT, Recorder, RecorderConfig
from unit_collect.core import geometry as g
from unit_collect.core.conventions import POSE6D_KEY, POSE_VALID_KEY, TIMESTAMP_KEY, TRUE_POSE6D_KEY
from unit_collect.core.store import EpisodeMeta, EpisodeStore


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_motive_restart_mid_episode(store: EpisodeStore, scenario) -> None:
    config = SimMotiveConfig(command_port=_free_port(), data_port=_free_port())
    motive = SimMotive(config, scenario=scenario).start()
    client = NatNetClient("127.0.0.1", config.command_port, bodies=["sensor", "usb_plug"])
    try:
        # This test is about the restart, not the gap bound (tested in test_sync): the in-process
        # simulated Motive can stall for more than 50 ms on a loaded 2-core machine, so allow 0.2 s.
        cfg = RecorderConfig(mocap_silent_s=0.3, max_gap_s=0.2)
        with Recorder(store, FakeSensor(scenario), client, cfg) as rec:
            rec.start_episode(EpisodeMeta(object="usb_plug"), duration_s=4.0)
            time.sleep(1.0)
            t_stop = time.time()  # before stop(): under load stop() itself can take a while
            motive.stop()  # Motive closed mid-episode
            time.sleep(1.0)
            assert rec.status().mocap == "silent"
            motive.start()  # ... and opened again on the same ports
            t_start = time.time()
            assert rec.wait(10.0)
            final = rec.status()
    finally:
        motive.stop()
    assert final.mocap == "ok"
    ep, meta = store.episode(0), store.episode_meta(0)
    t, valid = ep[TIMESTAMP_KEY], ep[POSE_VALID_KEY]
    # Before the stop most frames have a pose (a stall of the loaded host can cost a few, as it would
    # with a real Motive: those are marked invalid, which is what this test needs to hold).
    assert valid[t < t_stop - 0.1].mean() >= 0.5
    assert not valid[(t > t_stop + 0.1) & (t < t_start)].any()
    # The client finds the server again (keeps asking) and its clock estimate settles within ~1 s.
    late = t > t_start + 1.2
    # (any, not all: a loaded host's stalls can still cost single frames after the restart)
    assert late.any() and valid[late].any(), "poses must be valid again once the restarted server streams"
    assert TAG_MOCAP_SILENT in meta.tags
    good = valid.astype(bool)
    pose, truth = ep[POSE6D_KEY][good].astype(np.float64), ep[TRUE_POSE6D_KEY][good].astype(np.float64)
    assert np.linalg.norm(pose[:, :3] - truth[:, :3], axis=1).max() < 1e-3
    assert g.quat_angle(pose[:, 3:], truth[:, 3:]).max() < 0.01
