"""``python -m unit_collect.app.cli``: the ``unit-collect`` command (as the job queue and torchrun run it)."""

from unit_collect.app.cli import main

main()
