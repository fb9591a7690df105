"""Simulated datasets written offline through the real store, by the function and by the CLI."""

from __future__ import annotations

import numpy as np
import pytest
from typer.testing import CliRunner

from hardware.sim import object_label
from hardware.sim.render import SimRenderer
from unit_collect.app.cli import app
from unit_collect.app.sim_dataset import write_sim_dataset
from unit_collect.core.store import EpisodeStore, StoreExistsError


@pytest.fixture(scope="module")
def renderer() -> SimRenderer:
    return SimRenderer(disk_cache=False)


def test_tiny_dataset_has_every_key_and_the_truth(tmp_path, renderer: SimRenderer) -> None:
    path = tmp_path / "sim"
    summary = write_sim_dataset(
        path, objects=["ball", "usb_plug"], episodes=2, frames=4, seed=1, renderer=renderer
    )
    assert summary.episodes == 4 and summary.frames == 16
    store = EpisodeStore.open(path)
    assert store.n_episodes == 4 and store.n_frames == 16
    assert {
        "tactile_image",
        "6Dpose",
        "3Dpose",
        "true_6Dpose",
        "timestamp",
        "pose_valid",
        "shear",
        "label",
    } <= set(store.keys)
    metas = store.episode_metas()
    assert [m.object for m in metas] == ["ball", "ball", "usb_plug", "usb_plug"]
    assert [m.class_label for m in metas] == [object_label("ball")] * 2 + [object_label("usb_plug")] * 2
    assert all(m.sensor_serial == "sim" for m in metas)
    assert metas[2].extra["scenario"]["motion"] == "pose" and metas[0].extra["scenario"]["motion"] == "random"
    ep = store.episode(2)
    assert ep["tactile_image"].shape == (4, 240, 320, 3) and ep["shear"].shape == (4, 7, 9, 2)
    assert np.array_equal(ep["6Dpose"], ep["true_6Dpose"]) and np.array_equal(
        ep["3Dpose"], ep["6Dpose"][:, 3:]
    )
    assert np.allclose(np.diff(ep["timestamp"]), 0.1) and ep["pose_valid"].all()
    assert (ep["label"] == object_label("usb_plug")).all()
    # Every episode starts in contact and shows it: frames differ from one another.
    assert np.abs(ep["tactile_image"][0].astype(int) - ep["tactile_image"][-1].astype(int)).mean() > 0.3
    assert not np.array_equal(store.episode(0)["6Dpose"], store.episode(1)["6Dpose"])  # own scenarios


def test_same_seed_same_dataset_and_refuses_to_overwrite(tmp_path, renderer: SimRenderer) -> None:
    a, b = tmp_path / "a", tmp_path / "b"
    write_sim_dataset(a, objects=["nut"], episodes=1, frames=4, seed=7, renderer=renderer)
    write_sim_dataset(b, objects=["nut"], episodes=1, frames=4, seed=7, renderer=renderer)
    ea, eb = EpisodeStore.open(a).episode(0), EpisodeStore.open(b).episode(0)
    for key in ("tactile_image", "6Dpose", "shear", "timestamp"):
        assert np.array_equal(ea[key], eb[key]), key
    with pytest.raises(StoreExistsError):
        write_sim_dataset(a, objects=["nut"], episodes=1, frames=4, seed=7, renderer=renderer)
    write_sim_dataset(a, objects=["nut"], episodes=1, frames=4, seed=8, renderer=renderer, append=True)
    assert EpisodeStore.open(a).n_episodes == 2


def test_pose_noise(tmp_path, renderer: SimRenderer) -> None:
    write_sim_dataset(
        tmp_path / "n", objects=["usb_plug"], episodes=1, frames=4, renderer=renderer, pose_noise_mm=0.5
    )
    ep = EpisodeStore.open(tmp_path / "n").episode(0)
    err_mm = np.linalg.norm(ep["6Dpose"][:, :3] - ep["true_6Dpose"][:, :3], axis=1) * 1e3
    assert 0.05 < err_mm.mean() < 3.0


def test_cli_sim_dataset(tmp_path) -> None:
    runner = CliRunner()
    out = tmp_path / "cli"
    result = runner.invoke(
        app, ["sim-dataset", str(out), "--objects", "screw,allen_key", "--episodes", "1", "--frames", "3"]
    )
    assert result.exit_code == 0, result.output
    assert "wrote 2 episodes, 6 frames of screw, allen_key" in result.output
    assert [m.object for m in EpisodeStore.open(out).episode_metas()] == ["screw", "allen_key"]
    bad = runner.invoke(app, ["sim-dataset", str(tmp_path / "x"), "--objects", "teapot"])
    assert bad.exit_code == 2 and "known objects" in bad.output
    again = runner.invoke(app, ["sim-dataset", str(out), "--objects", "screw", "--frames", "2"])
    assert again.exit_code == 2 and "pass --append" in again.output


def test_append_and_a_repeated_object_add_new_episodes_not_copies(tmp_path, renderer: SimRenderer) -> None:
    """Each episode is seeded from (seed, its index in the store, object): an append with the same seed
    continues the sequence, and an object named twice gets two different episodes."""
    path = tmp_path / "sd"
    write_sim_dataset(path, objects=["ball"], episodes=2, frames=2, renderer=renderer)
    write_sim_dataset(path, objects=["ball"], episodes=2, frames=2, renderer=renderer, append=True)
    store = EpisodeStore.open(path)
    poses = [store.episode(i)["6Dpose"] for i in range(store.n_episodes)]
    assert len(poses) == 4
    for i in range(4):
        for j in range(i + 1, 4):
            assert not np.array_equal(poses[i], poses[j]), (i, j)
    starts = [float(store.episode(i)["timestamp"][0]) for i in range(4)]
    assert starts == sorted(starts)  # one timeline across the appends
    twice = tmp_path / "twice"
    write_sim_dataset(twice, objects=["ball", "ball"], episodes=1, frames=2, renderer=renderer)
    rep = EpisodeStore.open(twice)
    assert rep.n_episodes == 2
    assert not np.array_equal(rep.episode(0)["tactile_image"], rep.episode(1)["tactile_image"])
    # and still reproducible: the same call on a fresh folder gives the same episodes
    again = tmp_path / "again"
    write_sim_dataset(again, objects=["ball", "ball"], episodes=1, frames=2, renderer=renderer)
    assert np.array_equal(EpisodeStore.open(again).episode(1)["6Dpose"], rep.episode(1)["6Dpose"])


def test_contact_flags_and_area_come_from_the_simulated_truth(tmp_path, renderer: SimRenderer) -> None:
    path = tmp_path / "hold"
    write_sim_dataset(
        path,
        objects=["allen_key"],
        episodes=1,
        frames=6,
        seed=3,
        renderer=renderer,
        motion="hold",
        scenario={"pose_yaw_deg": 60.0},
    )
    store = EpisodeStore.open(path)
    ep = store.episode(0)
    assert ep["contact"].dtype == bool and ep["contact"].all()
    assert ep["contact_area_mm2"].dtype == np.float32 and (ep["contact_area_mm2"] > 1.0).all()
    assert store.episode_meta(0).extra["scenario"]["pose_yaw_deg"] == 60.0
    # The default ball scenario lifts off: those frames say so, with zero area.
    write_sim_dataset(tmp_path / "ball", objects=["ball"], episodes=1, frames=30, seed=0, renderer=renderer)
    ball = EpisodeStore.open(tmp_path / "ball").episode(0)
    assert not ball["contact"].all() and ball["contact"].any()
    assert (ball["contact_area_mm2"][~ball["contact"]] == 0).all()


def test_cli_scenario_motion_and_render_size(tmp_path) -> None:
    runner = CliRunner()
    out = tmp_path / "hold"
    args = ["sim-dataset", str(out), "--objects", "allen_key", "--episodes", "1", "--frames", "3"]
    result = runner.invoke(
        app,
        [*args, "--motion", "hold", "--scenario", "pose_yaw_deg=90", "--render-size", "120x160"],
    )
    assert result.exit_code == 0, result.output
    store = EpisodeStore.open(out)
    scenario = store.episode_metas()[0].extra["scenario"]
    assert scenario["motion"] == "hold" and scenario["pose_yaw_deg"] == 90
    assert store.spec("tactile_image").shape[:2] == (240, 320)  # stored at full size either way
    assert bool(np.asarray(store.read_range("contact", 0, 3)).all())  # hold: always on the gel
    for bad, says in (
        (["--scenario", "yaw=3"], "FIELD one of"),
        (["--scenario", "offset_mm=100"], "--scenario offset_mm"),
        (["--render-size", "12x"], "use HxW"),
        (["--motion", "wiggle"], "wiggle"),
    ):
        refused = runner.invoke(app, ["sim-dataset", str(tmp_path / "x"), *bad])
        assert refused.exit_code == 2 and says in refused.output, (bad, refused.output)
    assert not (tmp_path / "x").exists()


def test_help_says_lift_off_poses_are_interpolated() -> None:
    text = CliRunner().invoke(app, ["sim-dataset", "--help"], terminal_width=200).output
    assert "INTERPOLATED" in text and "contact" in text and "--render-size" in text
