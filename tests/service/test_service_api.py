"""The REST API on a real episode store: datasets, episodes, labels, trim, delete/undo, splits, errors."""

from __future__ import annotations

import subprocess
import sys

import pytest
from fastapi.testclient import TestClient
from service_helpers import N_FRAMES

from unit_collect.store import EpisodeStore

EP = "/api/datasets/ds/episodes"


def test_datasets_list_minutes_per_object(client: TestClient) -> None:
    (info,) = [d for d in client.get("/api/datasets").json() if d["name"] == "ds"]
    assert info["episodes"] == 6
    objects = {o["object"]: o for o in info["objects"]}
    assert objects["ball"]["episodes"] == 3 and objects["nut"]["episodes"] == 3
    # 12 frames at 10 Hz: 1.1 s measured (last minus first timestamp) per episode, as the store says.
    assert objects["ball"]["minutes"] == pytest.approx(3 * 1.1 / 60, rel=0.05)


def test_create_dataset_then_conflict(client: TestClient) -> None:
    assert client.post("/api/datasets", json={"name": "fresh"}).status_code == 201
    again = client.post("/api/datasets", json={"name": "fresh"})
    assert again.status_code == 409 and "already exists" in again.json()["detail"]


def test_episode_list_frames_and_series(client: TestClient) -> None:
    episodes = client.get(EP).json()
    assert [e["index"] for e in episodes] == list(range(6))
    assert episodes[2]["object"] == "nut" and episodes[2]["n_frames"] == N_FRAMES
    frame = client.get(f"{EP}/0/frames/3")
    assert frame.status_code == 200 and frame.headers["content-type"] == "image/jpeg"
    assert frame.content[:2] == b"\xff\xd8"
    assert client.get(f"{EP}/0/thumbnail").content[:2] == b"\xff\xd8"
    series = client.get(f"{EP}/0/series").json()
    assert len(series["timestamp"]) == N_FRAMES and len(series["pose"]) == N_FRAMES
    assert series["pose"][-1][0] == pytest.approx(0.002)
    missing = client.get(f"{EP}/0/frames/{N_FRAMES}")
    assert missing.status_code == 404 and "frames 0..11" in missing.json()["detail"]


def test_labels_trim_delete_undo_persist(client: TestClient, data_dir) -> None:
    label = {
        "object": "<b>nut</b>",
        "tags": ["slip", "edge"],
        "notes": "pressed <script>x</script>",
        "class_label": 3,
        "status": "rejected",
        "invalid_spans": [[2, 5]],
    }
    body = client.patch(f"{EP}/1", json=label).json()
    assert (
        body["object"] == "<b>nut</b>" and body["status"] == "rejected" and body["invalid_spans"] == [[2, 5]]
    )
    assert client.post(f"{EP}/1/trim", json={"start": 2, "stop": 9}).json()["n_frames"] == 7
    assert client.delete(f"{EP}/1").json()["deleted"] is True
    # Persisted in the store on disk (read with a second, read-only handle).
    meta = EpisodeStore.open(data_dir / "datasets" / "ds", mode="r").episode_meta(1)
    assert (meta.trim, meta.deleted, meta.tags, meta.class_label) == ((2, 9), True, ["slip", "edge"], 3)
    assert client.post(f"{EP}/1/undelete").json()["deleted"] is False
    restored = client.post(f"{EP}/1/trim", json={"start": 0, "stop": N_FRAMES}).json()
    assert restored["trim"] is None and restored["n_frames"] == N_FRAMES


@pytest.mark.parametrize(
    ("method", "path", "body", "status", "words"),
    [
        ("post", f"{EP}/0/trim", {"start": 5, "stop": 99}, 422, "need 0 <= start < stop <= 12"),
        ("post", f"{EP}/0/trim", {"start": 5, "stop": 5}, 422, "must be greater than start"),
        ("patch", f"{EP}/0", {}, 422, "at least one field"),
        ("patch", f"{EP}/0", {"uuid": "x"}, 422, "Extra inputs are not permitted"),
        ("patch", f"{EP}/0", {"invalid_spans": [[3, 40]]}, 422, "invalid span (3, 40)"),
        ("patch", f"{EP}/0", {"status": "maybe"}, 422, "status"),
        ("get", f"{EP}/99", None, 404, "out of range"),
        ("get", "/api/datasets/nope/episodes", None, 404, "no dataset 'nope'"),
        (
            "post",
            "/api/jobs",
            {"kind": "pretrain", "dataset": "ds", "config": {"trainer": {"steps": 0}}},
            422,
            "trainer.steps",
        ),
        (
            "post",
            "/api/jobs",
            {"kind": "pretrain", "dataset": "ds", "config": {"data": {"dataset": "/etc"}}},
            422,
            "set by the job's dataset",
        ),
        ("post", "/api/jobs", {"kind": "pose", "dataset": "ds", "preset": "tiny"}, 422, "representation"),
        ("post", "/api/jobs", {"kind": "policy", "dataset": "ds", "preset": "small"}, 422, "unknown preset"),
        ("post", "/api/jobs", {"kind": "rm -rf", "dataset": "ds"}, 422, "kind"),
        ("get", "/api/jobs/no-such-job", None, 404, "no job"),
        ("post", "/api/recording/start", {}, 503, "no sensor"),
        ("get", "/api/viewer", None, 503, "viewer is off"),
        ("get", "/api/datasets/ds/split", None, 404, "no saved split"),
    ],
)
def test_bad_input_is_a_clear_json_4xx(client, method, path, body, status, words) -> None:
    kwargs = {"json": body} if body is not None else {}
    response = getattr(client, method)(path, **kwargs)
    assert response.status_code == status, response.text
    assert response.headers["content-type"].startswith("application/json")
    assert words in response.json()["detail"]


def test_split_preview_freeze_view_audit(client: TestClient) -> None:
    config = {"mode": "unit", "val_ratio": 0.34, "seed": 42, "group_by": "object"}
    preview = client.post("/api/datasets/ds/split/preview", json=config).json()
    assert preview["frozen"] is False
    assert client.get("/api/datasets/ds/split").status_code == 404  # a preview saves nothing
    frozen = client.put("/api/datasets/ds/split", json=config).json()
    assert frozen["frozen"] and frozen["split"]["digest"]
    sides = frozen["indices"]
    objects = [e["object"] for e in client.get(EP).json()]
    # Grouped by object: each object's episodes are all on one side, and both sides are used.
    for side in ("train", "val"):
        assert len({objects[i] for i in sides[side]}) == 1
    assert client.get("/api/datasets/ds/split").json()["split"]["digest"] == frozen["split"]["digest"]
    audit = client.get("/api/datasets/ds/split/audit").json()
    assert audit["frames_compared"] > 0 and "n_pairs" in audit
    bad = client.put("/api/datasets/ds/split", json={**config, "val_ratio": 1.5})
    assert bad.status_code == 422


def test_job_kinds_carry_schema_and_preset_defaults(client: TestClient) -> None:
    kinds = {k["kind"]: k for k in client.get("/api/jobs/kinds").json()}
    assert set(kinds) == {"pretrain", "pose", "classify", "policy"}
    pretrain = kinds["pretrain"]
    steps = pretrain["schema"]["$defs"]["TrainerConfig"]["properties"]["steps"]
    assert {"type": "integer", "minimum": 1} in steps["anyOf"]
    assert pretrain["defaults"]["tiny"]["trainer"]["steps"] == 200
    assert kinds["pose"]["needs_representation"] and not pretrain["needs_representation"]


def test_service_never_imports_torch() -> None:
    code = (
        "import sys\nfrom unit_collect.service.app import create_app\n"
        "from unit_collect.service.settings import ServiceSettings\n"
        "create_app(ServiceSettings(sensor='none', mocap='none', viewer=False)).openapi()\n"
        "print('torch' in sys.modules)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def test_stores_outside_datasets_dir_get_a_warning_and_a_health_hint(tmp_path, caplog) -> None:
    from service_helpers import make_dataset

    from unit_collect.service.app import create_app
    from unit_collect.service.datasets import layout_hints
    from unit_collect.service.settings import ServiceSettings

    make_dataset(tmp_path / "stray", ["ball"])  # a new user's mistake: DIR/NAME instead of DIR/datasets/NAME
    make_dataset(tmp_path / "datasets" / "placed", ["ball"])
    settings = ServiceSettings(data_dir=tmp_path, sensor="none", mocap="none", viewer=False)
    with caplog.at_level("WARNING"), TestClient(create_app(settings), base_url="http://127.0.0.1") as client:
        assert [d["name"] for d in client.get("/api/datasets").json()] == ["placed"]
        (hint,) = client.get("/api/health").json()["hints"]
    assert str(tmp_path / "stray") in hint and str(tmp_path / "datasets" / "NAME") in hint
    assert hint in caplog.text  # the same words are logged at start
    # --data pointing at a dataset itself.
    assert "is itself a dataset" in layout_hints(tmp_path / "stray", tmp_path / "stray" / "datasets")[0]
