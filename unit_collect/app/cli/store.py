"""`unit-collect store info|verify|compact|merge` and `unit-collect bench store`.

Errors a user can cause (a path that is not a store, a store locked by a recorder, incompatible
stores) print one line and exit with status 2. ``verify`` exits 0 when the store is clean, 1 on any
error (committed data missing or damaged), 3 when it reports only warnings (leftovers that the next
writer repairs, or files another tool changed).
"""

from __future__ import annotations

import json
from collections.abc import Callable, Iterator
from contextlib import ExitStack, contextmanager
from pathlib import Path

import typer

EXIT_BAD_INPUT = 2

DatasetArg = typer.Argument(..., help="Dataset directory (holds replay_buffer.zarr) or the .zarr itself.")


@contextmanager
def _user_errors() -> Iterator[None]:
    """Turn store errors into one line on stderr and exit status 2 (no traceback)."""
    from unit_collect.core.store import StoreError

    try:
        yield
    except (StoreError, OSError, ValueError) as exc:
        typer.echo(f"error: {_describe_error(exc)}", err=True)
        raise typer.Exit(EXIT_BAD_INPUT) from None


def _describe_error(exc: Exception) -> str:
    """The message of a store error, or "PATH: reason" for an OS error (never a bare "[Errno N]")."""
    from unit_collect.core.store import StoreError

    if isinstance(exc, OSError) and not isinstance(exc, StoreError) and exc.strerror:
        where = f"{exc.filename}: " if exc.filename is not None else ""
        return f"{where}{exc.strerror.lower()}"
    return str(exc)


def info(
    dataset: Path = DatasetArg, as_json: bool = typer.Option(False, "--json", help="Print JSON.")
) -> None:
    """Summarise a store: episodes, frames, keys, codecs, size on disk."""
    from unit_collect.core.store import EpisodeStore

    with _user_errors(), EpisodeStore.open(dataset, mode="r") as store:
        summary = store.info()
    typer.echo(summary.model_dump_json(indent=2) if as_json else summary.summary())


def verify(
    dataset: Path = DatasetArg,
    quick: bool = typer.Option(
        False, "--quick", help="Skip decoding every chunk (checks lengths and records)."
    ),
    as_json: bool = typer.Option(False, "--json", help="Print the report as JSON."),
) -> None:
    """Check a store: episode ends, array lengths, metadata, and that every chunk decodes.

    Exit status 0 when clean, 1 when any error is found (each one names the array and chunk), 3 when
    only warnings are (e.g. what an interrupted write left: the next open for writing repairs it).
    """
    from unit_collect.core.store import EpisodeStore

    with _user_errors(), EpisodeStore.open(dataset, mode="r") as store:
        report = store.verify(decode=not quick)
    typer.echo(report.model_dump_json(indent=2) if as_json else report.summary())
    if report.exit_code:
        raise typer.Exit(report.exit_code)


def compact(
    dataset: Path = DatasetArg,
    drop_rejected: bool = typer.Option(
        False, "--drop-rejected", help="Also remove episodes marked rejected."
    ),
) -> None:
    """Remove soft-deleted episodes for good and apply trims (rewrites the store; needs the writer lock)."""
    from unit_collect.core.store import EpisodeStore, count_noun

    with _user_errors(), EpisodeStore.open(dataset, mode="a") as store:
        before = store.n_frames
        removed = store.compact(drop_rejected=drop_rejected)
        typer.echo(
            f"compacted {store.zarr_path}: removed {count_noun(removed, 'episode')}, frames {before} -> "
            f"{store.n_frames}, {count_noun(store.n_episodes, 'episode')} left"
        )


def merge(
    dst: Path = typer.Argument(..., help="Dataset to merge into (created if it does not exist)."),
    sources: list[Path] = typer.Argument(..., help="Datasets whose episodes are appended."),
) -> None:
    """Append the episodes of SOURCES to DST (skips soft-deleted ones and uuids DST already has).

    Every source is checked against DST and against the other sources before anything is written:
    on any incompatibility DST is neither created nor changed.
    """
    from unit_collect.core.store import EpisodeStore, NotAStoreError, StoreError, count_noun

    with _user_errors(), ExitStack() as stack:
        srcs = [stack.enter_context(EpisodeStore.open(src, mode="r")) for src in sources]
        for src in srcs:  # a source missing committed frames is refused before DST is touched
            src.check_complete()
        for j, later in enumerate(srcs):  # sources must agree with each other (DST may be new or empty)
            for earlier in srcs[:j]:
                if earlier.zarr_path.resolve() != later.zarr_path.resolve():
                    try:
                        earlier.check_mergeable(later)
                    except StoreError as exc:  # its text says "into": these are two sources
                        raise StoreError(
                            f"the sources {earlier.path} and {later.path} cannot go into one store: {exc}"
                        ) from None
        try:
            store = stack.enter_context(EpisodeStore.open(dst, mode="a"))
        except NotAStoreError:
            # Create DST only where nothing is in the way (a file, or a directory with other content).
            if dst.exists() and (not dst.is_dir() or any(dst.iterdir())):
                raise
            store = None
        if store is not None:
            for src in srcs:
                store.check_mergeable(src)
        else:
            store = stack.enter_context(EpisodeStore.create(dst))
        for path, src in zip(sources, srcs, strict=True):
            report = store.merge(src)
            empty = f", {report.skipped_empty} empty (nothing to store)" if report.skipped_empty else ""
            typer.echo(
                f"{path}: added {count_noun(len(report.added), 'episode')}, "
                f"skipped {len(report.skipped_duplicates)} "
                f"already present and {report.skipped_deleted} deleted{empty}"
            )
        typer.echo(
            f"{store.zarr_path}: {count_noun(store.n_episodes, 'episode')}, "
            f"{count_noun(store.n_frames, 'frame')}"
        )


def bench_store(
    frames: int = typer.Option(600, "--frames", min=10, help="Frames written per layout."),
    reads: int = typer.Option(1000, "--reads", min=10, help="Random single-frame reads per measurement."),
    workdir: Path | None = typer.Option(None, "--workdir", help="Where to write the temporary stores."),
    codecs: bool = typer.Option(False, "--codecs", help="Also compare the candidate image codecs."),
    as_json: bool = typer.Option(False, "--json", help="Print the figures as JSON instead of the summary."),
    json_out: Path | None = typer.Option(
        None,
        "--json-out",
        metavar="PATH",
        help="Also write the figures as JSON to PATH (its folder is created).",
    ),
) -> None:
    """Live-write rate, random-read rate vs diffusion_policy's layout, and bytes per frame (one core)."""
    from unit_collect.core.store.bench import run_codec_bench, run_store_bench

    with _user_errors():
        for folder in (workdir, json_out.parent if json_out else None):
            if folder is not None:  # like mkdir -p, before the run so a bad path costs no figures
                folder.mkdir(parents=True, exist_ok=True)
        if json_out is not None and json_out.is_dir():
            raise ValueError(f"--json-out {json_out} is a directory; give a file name")
        result = run_store_bench(frames, reads, workdir=workdir)
        table = run_codec_bench(min(frames, 40)) if codecs else []
        figures = json.dumps({**result.model_dump(), "codecs": [c.model_dump() for c in table]}, indent=2)
        if json_out is not None:
            json_out.write_text(figures + "\n")
    if as_json:
        typer.echo(figures)
        return
    typer.echo(result.summary())
    if table:
        typer.echo("image codecs, one 240x320x3 frame per chunk, per CPU-second:")
        for c in table:
            typer.echo(
                f"  {c.codec:40s} encode {c.encode_per_s:6.0f}/s  "
                f"decode {c.decode_per_s:6.0f}/s  {c.ratio:.2f}x"
            )


def register(app: typer.Typer, bench: typer.Typer) -> None:
    """Add this module's commands to the root app and the bench group."""
    store_app = typer.Typer(help="Inspect, check and maintain episode stores.", no_args_is_help=True)
    commands: list[tuple[str, Callable[..., None]]] = [
        ("info", info),
        ("verify", verify),
        ("compact", compact),
        ("merge", merge),
    ]
    for name, fn in commands:
        store_app.command(name)(fn)
    app.add_typer(store_app, name="store")
    bench.command("store")(bench_store)
