"""The ``unit-collect`` command. Each sub-command lives in its own module of this package.

Modules register their commands on the root app (and on the ``bench`` group) through a
``register(app, bench)`` function, and import heavy dependencies (torch, jax, fastapi) inside the
command bodies so that ``unit-collect --help`` stays fast and the service never pulls in torch.
"""

from __future__ import annotations

import logging

import typer

from unit_collect.app.cli import capture, demo, science, serve, sim, split, store, train

OWN_PACKAGES = ("unit_collect", "hardware", "training")  # logged at INFO by default

app = typer.Typer(
    name="unit-collect",
    help="Collect GelSight Mini + OptiTrack episodes, store and split them, and train UniT on them.",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
)
bench = typer.Typer(
    help="Benchmarks: figures measured on this machine (see docs/benchmarks.md).", no_args_is_help=True
)
app.add_typer(bench, name="bench")


@app.callback()
def _root(verbose: bool = typer.Option(False, "--verbose", "-v", help="Log debug messages.")) -> None:
    # Our packages log at INFO (DEBUG with -v); libraries (jax, httpx, ...) only warnings and worse.
    logging.basicConfig(
        level=logging.DEBUG if verbose else logging.WARNING,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )
    for package in OWN_PACKAGES:
        logging.getLogger(package).setLevel(logging.DEBUG if verbose else logging.INFO)


for _module in (store, split, sim, capture, train, serve, demo, science):
    _module.register(app, bench)


def main() -> None:
    """Console-script entry point."""
    app()
