"""The REST API on a real episode store: datasets, episodes, labels, trim, delete/undo, splits, errors."""

from __future__ import annotations

import subprocess
import sys

import pytest
from fastapi.testclient import TestClient
from service_helpers import N_FRAMES

from unit_collect.core.store import EpisodeStore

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
        "object": "<b onclick='x()'>nut",  # markup is kept as text ("/" is never part of a name)
        "tags": ["slip", "edge"],
        "notes": "pressed <script>x</script>",
        "class_label": 3,
        "status": "rejected",
        "invalid_spans": [[2, 5]],
    }
    body = client.patch(f"{EP}/1", json=label).json()
    assert (
        body["object"] == "<b onclick='x()'>nut"
        and body["status"] == "rejected"
        and body["invalid_spans"] == [[2, 5]]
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
        ("patch", f"{EP}/0", {"uuid": "x"}, 422, "is not a field of this request"),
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
        ("get", "/api/datasets/ds/split", None, 404, "no frozen split yet"),
    ],
)
def test_bad_input_is_a_clear_json_4xx(client, method, path, body, status, words) -> None:
    kwargs = {"json": body} if body is not None else {}
    response = getattr(client, method)(path, **kwargs)
    assert response.status_code == status, response.text
    assert response.headers["content-type"].startswith("application/json")
    assert words in response.json()["detail"]
    assert isinstance(response.json()["errors"], list)  # the documented shape, for every 4xx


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
    (integer,) = [s for s in steps["anyOf"] if s.get("type") == "integer"]
    assert integer["minimum"] == 1 and integer["maximum"] >= 1  # the form checks both bounds
    assert pretrain["defaults"]["tiny"]["trainer"]["steps"] == 200
    assert kinds["pose"]["needs_representation"] and not pretrain["needs_representation"]


def test_service_never_imports_torch() -> None:
    code = (
        "import sys\nfrom unit_collect.app.service.app import create_app\n"
        "from unit_collect.app.service.settings import ServiceSettings\n"
        "create_app(ServiceSettings(sensor='none', mocap='none', viewer=False)).openapi()\n"
        "print('torch' in sys.modules)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def test_stores_outside_datasets_dir_get_a_warning_and_a_health_hint(tmp_path, caplog) -> None:
    from service_helpers import make_dataset

    from unit_collect.app.service.app import create_app
    from unit_collect.app.service.datasets import layout_hints
    from unit_collect.app.service.settings import ServiceSettings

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


@pytest.mark.parametrize(
    ("method", "path", "content", "status", "loc", "msg"),
    [
        # EpisodeLabels allowed null here and the store then refused it with pydantic's raw dump.
        ("patch", f"{EP}/0", '{"notes": null}', 422, "body.notes", "must be text"),
        ("patch", f"{EP}/0", '{"tags": null}', 422, "body.tags", "must be a list"),
        ("patch", f"{EP}/0", '{"invalid_spans": null}', 422, "body.invalid_spans", "must be a list"),
        ("patch", f"{EP}/0", '{"notes": x}', 422, "body", "malformed JSON at position 10"),
        ("patch", f"{EP}/0", "[" * 50_000 + "]" * 50_000, 400, "body", "nested too deep"),
        (
            "post",
            "/api/jobs",
            '{"kind": "pretrain", "dataset": "ds", "config": {"trainer": {"steps": 0}}}',
            422,
            "body.config.trainer.steps",
            "greater than or equal to 1",
        ),
    ],
)
def test_error_bodies_list_the_fields_not_a_raw_dump(client, method, path, content, status, loc, msg) -> None:
    response = client.request(
        method.upper(), path, content=content, headers={"Content-Type": "application/json"}
    )
    assert response.status_code == status, response.text
    body = response.json()
    assert any(e["loc"] == loc and msg in e["msg"] for e in body["errors"]), body
    assert "errors.pydantic.dev" not in body["detail"] and "validation error for" not in body["detail"]
    assert "body.1" not in response.text  # a character offset is not a field


def test_label_rules_object_tags_class_and_merged_spans(client: TestClient) -> None:
    def patch(**fields: object) -> object:
        return client.patch(f"{EP}/3", json=fields)

    assert patch(object="").status_code == 422  # the same rule as Record: at least one character
    assert patch(tags=["x" * 101]).status_code == 422
    assert patch(class_label=2**63).status_code == 422  # does not fit int64
    assert patch(class_label=2**63 - 1).json()["class_label"] == 2**63 - 1
    assert patch(class_label=-(2**63)).json()["class_label"] == -(2**63)
    # Overlapping and touching spans, in any order, are stored merged and sorted.
    merged = patch(invalid_spans=[[6, 9], [2, 5], [4, 6], [10, 11], [11, 12]]).json()
    assert merged["invalid_spans"] == [[2, 9], [10, 12]]
    assert patch(invalid_spans=[[3, 3]]).status_code == 422  # empty span
    assert patch(invalid_spans=[]).json()["invalid_spans"] == []
    assert patch(object=None).json()["object"] is None  # object may be cleared; notes/tags may not


def test_freeze_never_replaces_a_frozen_split_silently(client: TestClient, data_dir) -> None:
    from service_helpers import make_dataset

    make_dataset(data_dir / "datasets" / "frz", ["ball", "nut", "ball", "nut"], seed=3)
    url = "/api/datasets/frz/split"
    assert client.get("/api/datasets/frz").json()["frozen_split"] is None
    first = client.put(url, json={"val_ratio": 0.25, "seed": 1})  # the old spelling: a first freeze
    assert first.status_code == 200 and first.json()["replaced"] is None
    digest = first.json()["split"]["digest"]
    assert client.get("/api/datasets/frz").json()["frozen_split"] == digest
    again = client.put(url, json={"val_ratio": 0.25, "seed": 1})  # the same split: nothing to confirm
    assert again.status_code == 200 and again.json()["split"]["digest"] == digest
    other = {"val_ratio": 0.5, "seed": 7}
    refused = client.put(url, json=other)
    assert refused.status_code == 409 and digest[:12] in refused.json()["detail"]
    assert client.get(url).json()["split"]["digest"] == digest  # untouched
    replaced = client.put(url, json={**other, "replace": True}).json()
    assert replaced["replaced"] == digest and replaced["split"]["digest"] != digest
    assert client.get("/api/datasets/frz").json()["frozen_split"] == replaced["split"]["digest"]


def test_messages_speak_the_dashboard_not_the_python_api(client: TestClient) -> None:
    client.post("/api/datasets", json={"name": "taken"})
    taken = client.post("/api/datasets", json={"name": "taken"}).json()["detail"]
    assert "already exists" in taken and "EpisodeStore" not in taken and "exist_ok" not in taken
    grouped = client.post("/api/datasets/ds/split/preview", json={"group_by": "no_such_field"})
    assert grouped.status_code == 422
    assert "Group by no_such_field" in grouped.json()["detail"] and "--group-by" not in grouped.text
    missing = client.get("/api/datasets/taken/split").json()["detail"]
    assert "Splits page" in missing and "unit-collect" not in missing and "SplitConfig" not in missing


def test_trimmed_episodes_show_the_kept_duration(client: TestClient) -> None:
    before = client.get(f"{EP}/4").json()
    minutes = client.get("/api/datasets/ds").json()["minutes"]
    trimmed = client.post(f"{EP}/4/trim", json={"start": 0, "stop": 6}).json()
    # 12 frames at 10 Hz span 1.1 s; the first 6 span 0.5 s.
    assert trimmed["duration_s"] == pytest.approx(0.5) and trimmed["n_frames"] == 6
    assert trimmed["stored_duration_s"] == pytest.approx(before["duration_s"]) == pytest.approx(1.1)
    after = client.get("/api/datasets/ds").json()["minutes"]
    assert after == pytest.approx(minutes - 0.6 / 60)
    client.post(f"{EP}/4/trim", json={"start": 0, "stop": N_FRAMES})


def test_review_only_server_says_so(client: TestClient) -> None:
    health = client.get("/api/health").json()  # started with --sensor none
    assert health["status"] == "review-only"


def test_a_datasets_folder_as_data_dir_is_refused_before_anything_is_created(tmp_path) -> None:
    from service_helpers import make_dataset

    from unit_collect.app.service.app import create_app
    from unit_collect.app.service.datasets import DataDirError
    from unit_collect.app.service.settings import ServiceSettings

    folder = tmp_path / "datasets"
    make_dataset(folder / "ball_ds", ["ball"])
    before = sorted(p.name for p in folder.iterdir())
    settings = ServiceSettings(data_dir=folder, sensor="none", mocap="none", viewer=False)
    with pytest.raises(DataDirError, match=f"use --data {tmp_path}$"), TestClient(create_app(settings)):
        pass
    cli = subprocess.run(
        [
            sys.executable,
            "-c",
            "from unit_collect.app.cli import main; main()",
            "serve",
            "--data",
            str(folder),
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert cli.returncode == 2 and f"use --data {tmp_path}" in cli.stderr
    assert "mv" not in cli.stderr
    assert sorted(p.name for p in folder.iterdir()) == before  # no datasets/, runs/ or jobs.sqlite in it


def test_split_views_give_minutes_per_side_and_warn_about_an_empty_side(client: TestClient) -> None:
    view = client.post("/api/datasets/ds/split/preview", json={"mode": "stable", "val_ratio": 0.1}).json()
    sides = view["indices"]
    assert view["minutes"]["train"] == pytest.approx(len(sides["train"]) * 1.1 / 60, rel=0.05)
    empty = [side for side in ("val",) if not sides[side]]
    assert [w.split(" side")[0] for w in view["warnings"]] == [f"the {s}" for s in empty]
    fine = client.post("/api/datasets/ds/split/preview", json={"val_ratio": 0.34}).json()
    assert fine["warnings"] == [] and fine["minutes"]["val"] > 0
    assert client.post("/api/datasets/ds/split/preview", json={"seed": "7"}).status_code == 422  # no coercion
