"""`unit-collect split`: make, save, show and audit a dataset's train/val/test split (docs/splits.md)."""

from __future__ import annotations

import json
from enum import Enum
from pathlib import Path
from typing import Any

import typer

from unit_collect.core.store.errors import count_noun


class Mode(str, Enum):
    """Split modes (see unit_collect.core.splits)."""

    unit = "unit"
    stable = "stable"


def _fail(message: str) -> typer.Exit:
    typer.echo(f"error: {message}", err=True)
    return typer.Exit(2)


def _summary(split: Any, indices: dict[str, list[int]], saved: bool, dataset: Path) -> str:
    lines = [f"{split.mode} split of {dataset} (seed {split.seed}, group by {split.group_by or 'episode'})"]
    for side in ("train", "val", "test"):
        lines.append(
            f"  {side:5s} {count_noun(len(indices[side]), 'episode'):>14s}: {_ranges(indices[side])}"
        )
    if split.excluded:
        reasons: dict[str, int] = {}
        for e in split.excluded:
            reasons[e.reason] = reasons.get(e.reason, 0) + 1
        lines.append("  excluded " + ", ".join(f"{n} {r}" for r, n in sorted(reasons.items())))
    state = "saved into the store" if saved else "not saved (--dry-run)"
    lines.append(f"  digest {split.digest[:16]}, {state}")
    return "\n".join(lines)


def _ranges(indices: list[int]) -> str:
    """Compact '0-3, 7, 9-12' form of sorted episode indices."""
    if not indices:
        return "-"
    parts, start, prev = [], indices[0], indices[0]
    for i in [*indices[1:], None]:
        if i is not None and i == prev + 1:
            prev = i
            continue
        parts.append(f"{start}" if start == prev else f"{start}-{prev}")
        if i is not None:
            start = prev = i
    return ", ".join(parts)


def _audit_summary(report: Any) -> str:
    if report.clean:
        return (
            f"leakage audit ({report.key}): clean, {report.frames_compared} frames compared "
            f"({report.frames_without_contact} without contact), {report.seconds:.1f} s"
        )
    lines = [
        f"leakage audit ({report.key}): {report.n_pairs} near-duplicate frame pairs across sides "
        f"({', '.join(f'{k} {v}' for k, v in report.pairs_by_sides.items())}) in {report.episode_pairs} "
        f"episode pairs; closest:"
    ]
    for p in report.pairs[:10]:
        lines.append(
            f"  {p.side_a} episode {p.episode_a} frame {p.frame_a} ~ {p.side_b} episode {p.episode_b} "
            f"frame {p.frame_b} (distance {p.distance})"
        )
    return "\n".join(lines)


def split_command(
    ctx: typer.Context,
    dataset: Path = typer.Argument(..., help="Dataset directory (holding replay_buffer.zarr)."),
    val_ratio: float = typer.Option(
        0.1, "--val-ratio", help="Fraction of episodes (or groups) for val; 0 = none."
    ),
    test_ratio: float = typer.Option(0.0, "--test-ratio", help="Fraction of episodes (or groups) for test."),
    seed: int = typer.Option(42, "--seed", help="Random seed (UniT's protocol: 42)."),
    mode: Mode = typer.Option(
        Mode.unit, "--mode", help="unit: identical to diffusion_policy/UniT; stable: hash of episode uuid."
    ),
    group_by: str | None = typer.Option(
        None,
        "--group-by",
        help="Keep episodes sharing this field on one side: object, session, split_group, ...",
    ),
    max_train_episodes: int | None = typer.Option(
        None, "--max-train-episodes", help="Keep at most this many training episodes (diffusion_policy)."
    ),
    as_json: bool = typer.Option(
        False, "--json", help="Print episode indices per side as JSON (train/val/test)."
    ),
    dry_run: bool = typer.Option(False, "--dry-run", help="Compute and print the split without saving it."),
    audit: bool = typer.Option(False, "--audit", help="Also look for near-duplicate frames across sides."),
    audit_threshold: float = typer.Option(
        0.25,
        "--audit-threshold",
        min=0.0,
        help="Relative distance counted as a near-duplicate (0 = identical, ~1.4 = unrelated frames).",
    ),
    show: bool = typer.Option(False, "--show", help="Print the split saved in the store; make no new one."),
) -> None:
    """Split a dataset by episode into train/val/test and freeze the split into the store."""
    from pydantic import ValidationError

    from unit_collect.core import splits
    from unit_collect.core.store import EpisodeStore, StoreError

    if show:
        # --show prints what is saved; silently ignoring a ratio or seed given with it would mislead.
        making = ("val_ratio", "test_ratio", "seed", "mode", "group_by", "max_train_episodes", "dry_run")
        given = [
            f"--{name.replace('_', '-')}"
            for name in making
            # typer ships its own click: compare the source's name, not click's enum
            if getattr(ctx.get_parameter_source(name), "name", "DEFAULT") != "DEFAULT"
        ]
        if given:
            raise _fail(
                f"--show prints the split saved in the store and makes no new one: drop {', '.join(given)}"
                " (or drop --show to make a split with them)"
            )
    try:
        config = None
        if not show:
            config = splits.SplitConfig(
                mode=mode.value,
                val_ratio=val_ratio,
                test_ratio=test_ratio,
                seed=seed,
                group_by=group_by,
                max_train_episodes=max_train_episodes,
            )
        write = not (show or dry_run)
        store = EpisodeStore.open(dataset, mode="a" if write else "r")
        try:
            split = splits.load_split(store) if config is None else splits.make_split(store, config)
            if write:
                splits.save_split(store, split)
            indices = splits.split_indices(store, split)
            report = splits.audit_leakage(store, split, threshold=audit_threshold) if audit else None
        finally:
            store.close()
    except ValidationError as exc:
        raise _fail("; ".join(_option_error(e) for e in exc.errors())) from None
    except (splits.SplitError, StoreError) as exc:
        raise _fail(str(exc)) from None

    if as_json:
        out: dict[str, Any] = {side: indices[side] for side in ("train", "val", "test")}
        out["excluded"] = [e.model_dump() for e in split.excluded]
        out.update(
            mode=split.mode,
            seed=split.seed,
            group_by=split.group_by,
            digest=split.digest,
            saved=write or show,
        )
        if report is not None:
            out["audit"] = report.model_dump(mode="json")
        typer.echo(json.dumps(out))
        return
    typer.echo(_summary(split, indices, saved=write or show, dataset=dataset))
    if report is not None:
        typer.echo(_audit_summary(report))


def _option_error(error: dict) -> str:
    field = str(error["loc"][0]).replace("_", "-") if error["loc"] else "options"
    message = str(error["msg"]).removeprefix("Value error, ")
    return f"--{field}: {message}" if error["loc"] else message


def register(app: typer.Typer, bench: typer.Typer) -> None:
    """Add this module's commands to the root app and the bench group."""
    app.command("split", no_args_is_help=True)(split_command)
