"""A stand-in for `unit-collect train` that honours its process contract, for the job-queue tests.

The real trainer needs ~30 s to import torch on a busy machine; the queue's own behaviour (argv, SIGTERM,
exit codes, run-directory files, resume) is what these tests check, and the browser test runs a real
tiny pretraining end to end. Usage (as the queue calls it):
``stand_in_trainer.py train KIND DATASET --out RUN_DIR --config FILE [--resume | --auto-resume]``; like the
trainer it saves ``checkpoints/latest.pt`` (here: the step as text) and ``--auto-resume`` continues from it
when there is one, else starts afresh.
Environment: STAND_IN_STEPS (default 5), STAND_IN_STEP_S (0.05), STAND_IN_FAIL_AT (step, optional).
"""

from __future__ import annotations

import json
import os
import signal
import sys
import time
from pathlib import Path

from training.rundir import Progress, RunDir


def main(argv: list[str]) -> int:
    _, kind, dataset = argv[:3]
    out = Path(argv[argv.index("--out") + 1])
    config = json.loads(Path(argv[argv.index("--config") + 1]).read_text())
    run = RunDir(out)
    resume = "--resume" in argv or ("--auto-resume" in argv and run.can_resume())
    run.path.mkdir(parents=True, exist_ok=True)
    if not resume:
        run.config_path.write_text(json.dumps(config))
    start = int(run.latest_checkpoint.read_text()) if resume else 0
    steps = int(os.environ.get("STAND_IN_STEPS", "5"))
    fail_at = int(os.environ.get("STAND_IN_FAIL_AT", "-1"))
    stop = {"now": False}
    signal.signal(signal.SIGTERM, lambda *_: stop.update(now=True))
    print(f"stand-in {kind} on {dataset} from step {start} (resume={resume})", flush=True)
    print(f"stand-in niceness {os.getpriority(os.PRIO_PROCESS, 0)}", flush=True)
    for step in range(start + 1, steps + 1):
        if stop["now"]:
            run.write_progress(
                Progress(state="cancelled", step=step - 1, total_steps=steps, fraction=(step - 1) / steps)
            )
            print("cancelled by SIGTERM", flush=True)
            return 3
        if step == fail_at:
            run.write_progress(
                Progress(state="failed", step=step, total_steps=steps, last_error="loss is NaN")
            )
            return 1
        time.sleep(float(os.environ.get("STAND_IN_STEP_S", "0.05")))
        run.append_metrics({"step": step, "kind": "train", "loss": 1.0 / step})
        run.checkpoints_dir.mkdir(exist_ok=True)
        run.latest_checkpoint.write_text(str(step))
        run.write_progress(
            Progress(state="running", step=step, total_steps=steps, fraction=step / steps, eta_s=1.0)
        )
    run.write_progress(Progress(state="done", step=steps, total_steps=steps, fraction=1.0))
    run.write_summary({"steps": steps, "final_loss": 1.0 / steps})
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
