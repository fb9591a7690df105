"""The one training loop shared by every job (pretraining, pose, classification, policy).

A job builds its models and a ``step_fn(batch, step) -> {name: float}``, then hands them to :class:`Loop`,
which owns everything else:

- seeding and deterministic kernels (:func:`setup_runtime`), device choice, bf16 autocast and
  channels_last on CUDA, DDP when launched by ``torchrun`` (``RANK``/``WORLD_SIZE`` in the environment);
- a resumable, seed-determined data order (:class:`ResumableBatchSampler`), so a resumed run sees
  exactly the batches the uninterrupted run would have seen;
- checkpoints ``latest.pt`` / ``best.pt`` holding the job's state (models, optimisers, schedulers) plus
  step, epoch, RNG states and the open metrics window, so a resume continues bit-identically on CPU;
- SIGTERM / SIGINT: finish the current step, write ``latest.pt``, mark the run ``cancelled``;
- ``metrics.jsonl``, ``progress.json`` (fraction, ETA, state, last error) and a tqdm bar on a TTY.
"""

from __future__ import annotations

import contextlib
import logging
import math
import os
import random
import signal
import sys
import time
import traceback
from collections.abc import Callable, Iterator, Sequence
from contextlib import AbstractContextManager, nullcontext
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn
from torch.utils.data import DataLoader, Dataset, Sampler

from training.config import ConfigError, TrainerConfig
from training.data import DataError
from training.losses import LPIPSWeightsError
from training.rundir import REPLACED_MESSAGE, Progress, RunDir, RunDirError
from training.vqgan import CheckpointError

log = logging.getLogger(__name__)

StepFn = Callable[[Any, int], dict[str, float]]

#: Errors caused by what the user asked for (bad store, config, checkpoint, weights path, run dir): they are
#: reported in one line, without a traceback, which is kept for real internal failures.
USER_ERRORS: tuple[type[Exception], ...] = (
    DataError,
    ConfigError,
    CheckpointError,
    LPIPSWeightsError,
    RunDirError,
)


class JobCancelled(RuntimeError):
    """Raised by :meth:`Loop.run` after a SIGTERM/SIGINT, once ``latest.pt`` is written."""


# --- runtime --------------------------------------------------------------------------------------


@dataclass
class Runtime:
    """Where and how a job runs: device, precision, and its place in a DDP group."""

    device: torch.device
    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    amp: bool = False
    channels_last: bool = False

    @property
    def is_main(self) -> bool:
        """True on the process that writes the run directory (rank 0)."""
        return self.rank == 0

    @property
    def distributed(self) -> bool:
        return self.world_size > 1

    def autocast(self) -> AbstractContextManager:
        """bf16 autocast on CUDA when enabled, else a no-op."""
        if self.amp and self.device.type == "cuda":
            return torch.autocast("cuda", dtype=torch.bfloat16)
        return nullcontext()

    def prepare(self, module: nn.Module) -> nn.Module:
        """Move ``module`` to the device (channels_last on CUDA when enabled)."""
        module = module.to(self.device)
        if self.channels_last and self.device.type == "cuda":
            module = module.to(memory_format=torch.channels_last)
        return module

    def to_device(self, x: torch.Tensor) -> torch.Tensor:
        """Move a batch tensor to the device (4-D tensors channels_last on CUDA when enabled)."""
        x = x.to(self.device, non_blocking=True)
        if self.channels_last and self.device.type == "cuda" and x.dim() == 4:
            x = x.contiguous(memory_format=torch.channels_last)
        return x

    def wrap_ddp(self, module: nn.Module) -> nn.Module:
        """DDP-wrap a trainable module when running under torchrun; the module itself otherwise."""
        if not self.distributed or not any(p.requires_grad for p in module.parameters()):
            return module
        ids = [self.local_rank] if self.device.type == "cuda" else None
        return nn.parallel.DistributedDataParallel(module, device_ids=ids)


def seed_everything(seed: int) -> None:
    """Seed python, numpy and torch (CPU and CUDA)."""
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def resolve_device(name: str) -> torch.device:
    """``cpu`` / ``cuda`` / ``auto`` (CUDA when torch sees a GPU, else CPU) as a torch device.

    A GPU asked for but absent, or an unknown name, is a :class:`ConfigError` (the user's to fix).
    """
    if name not in {"cpu", "cuda", "auto"}:
        raise ConfigError(f"unknown device {name!r} (use cpu, cuda or auto)")
    if name == "cuda" and not torch.cuda.is_available():
        raise ConfigError(
            "--device cuda was asked for but torch sees no CUDA device; use --device cpu or auto"
        )
    return torch.device("cuda" if name == "cuda" or (name == "auto" and torch.cuda.is_available()) else "cpu")


def is_main_process() -> bool:
    """True unless this process is a non-zero torchrun rank (only rank 0 writes the run directory)."""
    return int(os.environ.get("RANK", "0")) == 0


def init_distributed(cfg: TrainerConfig) -> bool:
    """Join the DDP group when launched by torchrun (``WORLD_SIZE`` > 1; nccl on CUDA, else gloo);
    returns True when this process is part of a group of several."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    use_cuda = resolve_device(cfg.device).type == "cuda"
    if use_cuda:
        torch.cuda.set_device(int(os.environ.get("LOCAL_RANK", "0")))
    if world > 1 and not torch.distributed.is_initialized():
        torch.distributed.init_process_group("nccl" if use_cuda else "gloo")
    return world > 1


def setup_runtime(cfg: TrainerConfig) -> Runtime:
    """Seed, pick the device, set determinism and threads, and join the DDP group under torchrun."""
    rank = int(os.environ.get("RANK", "0"))
    world = int(os.environ.get("WORLD_SIZE", "1"))
    local_rank = int(os.environ.get("LOCAL_RANK", "0"))
    use_cuda = resolve_device(cfg.device).type == "cuda"
    device = torch.device("cuda", local_rank) if use_cuda else torch.device("cpu")
    if cfg.threads is not None:
        torch.set_num_threads(cfg.threads)
    init_distributed(cfg)
    seed_everything(cfg.seed + rank)
    torch.use_deterministic_algorithms(cfg.deterministic, warn_only=True)
    if use_cuda:
        torch.backends.cudnn.benchmark = not cfg.deterministic
        torch.backends.cuda.matmul.allow_tf32 = True
        torch.backends.cudnn.allow_tf32 = True
    return Runtime(device, rank, world, local_rank, amp=cfg.amp and use_cuda, channels_last=cfg.channels_last)


def unwrap(module: nn.Module) -> nn.Module:
    """The module inside a DDP wrapper (or the module itself)."""
    return module.module if isinstance(module, nn.parallel.DistributedDataParallel) else module


# --- data order -----------------------------------------------------------------------------------


class ResumableBatchSampler(Sampler[list[int]]):
    """Batches of indices in an order fixed by ``(seed, epoch)``, sharded by rank, resumable mid-epoch.

    Every rank gets ``ceil(n / world)`` indices per epoch (the permutation is padded by wrapping, as
    torch's DistributedSampler does); the last batch of an epoch may be short.
    """

    def __init__(
        self,
        indices: Sequence[int],
        batch_size: int,
        *,
        seed: int,
        shuffle: bool = True,
        rank: int = 0,
        world_size: int = 1,
    ) -> None:
        if len(indices) == 0:
            raise ValueError("no samples to train on")
        self.indices = np.asarray(indices, dtype=np.int64)
        self.batch_size = batch_size
        self.seed = seed
        self.shuffle = shuffle
        self.rank = rank
        self.world_size = world_size
        self.epoch = 0
        self.start_batch = 0

    @property
    def per_rank(self) -> int:
        return math.ceil(len(self.indices) / self.world_size)

    def __len__(self) -> int:
        """Batches per epoch (independent of the resume offset)."""
        return math.ceil(self.per_rank / self.batch_size)

    def set_position(self, epoch: int, start_batch: int = 0) -> None:
        """Continue at batch ``start_batch`` of ``epoch``."""
        self.epoch, self.start_batch = epoch, start_batch

    def __iter__(self) -> Iterator[list[int]]:
        if self.shuffle:
            g = torch.Generator().manual_seed(self.seed * 1_000_003 + self.epoch)
            order = self.indices[torch.randperm(len(self.indices), generator=g).numpy()]
        else:
            order = self.indices
        total = self.per_rank * self.world_size
        order = np.resize(order, total)  # wrap-pad so every rank gets the same count
        mine = order[self.rank :: self.world_size]
        for b in range(self.start_batch, len(self)):
            yield mine[b * self.batch_size : (b + 1) * self.batch_size].tolist()
        self.start_batch = 0


def make_loader(
    dataset: Dataset,
    sampler: ResumableBatchSampler,
    *,
    num_workers: int,
    pin: bool,
    collate_fn: Callable[[Any], Any] | None = None,
) -> DataLoader:
    """A DataLoader over ``sampler``; its own generator keeps worker seeding off the global RNG."""
    return DataLoader(
        dataset,
        batch_sampler=sampler,
        collate_fn=collate_fn,
        num_workers=num_workers,
        pin_memory=pin,
        persistent_workers=False,
        generator=torch.Generator().manual_seed(sampler.seed),
    )


# --- RNG state and checkpoints --------------------------------------------------------------------


def rng_state() -> dict[str, Any]:
    """python / numpy / torch (and CUDA) RNG states."""
    state = {"python": random.getstate(), "numpy": np.random.get_state(), "torch": torch.get_rng_state()}
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict[str, Any]) -> None:
    """Restore what :func:`rng_state` returned."""
    random.setstate(state["python"])
    np.random.set_state(state["numpy"])
    torch.set_rng_state(state["torch"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def save_checkpoint(path: Path, state: dict[str, Any]) -> None:
    """``torch.save`` through a temp file and a rename, so a kill never leaves half a checkpoint."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save(state, tmp)
    os.replace(tmp, path)


def cosine_with_warmup(optimizer: torch.optim.Optimizer, warmup_steps: int, total_steps: int) -> Any:
    """LambdaLR: linear warm-up to the peak lr over ``warmup_steps``, then cosine decay to 0."""

    def factor(step: int) -> float:
        if step < warmup_steps:
            return (step + 1) / max(1, warmup_steps)
        progress = (step - warmup_steps) / max(1, total_steps - warmup_steps)
        return 0.5 * (1.0 + math.cos(math.pi * min(1.0, progress)))

    return torch.optim.lr_scheduler.LambdaLR(optimizer, factor)


# --- stop signal ----------------------------------------------------------------------------------


class StopSignal:
    """SIGTERM/SIGINT set a flag that the loop checks after each step (the safe point).

    Re-entering an active instance (the loop inside :func:`run_job`) keeps its handlers and flag.
    """

    def __init__(self) -> None:
        self.requested = False
        self._previous: dict[int, Any] = {}
        self._depth = 0

    def __enter__(self) -> StopSignal:
        self._depth += 1
        if self._depth > 1:
            return self
        for sig in (signal.SIGTERM, signal.SIGINT):
            # Outside the main thread signal handlers cannot be set: run without them.
            with contextlib.suppress(ValueError):
                self._previous[sig] = signal.signal(sig, self._handle)
        return self

    def _handle(self, signum: int, _frame: Any) -> None:
        log.warning("received %s: stopping after the current step", signal.Signals(signum).name)
        self.requested = True

    def __exit__(self, *exc: object) -> None:
        self._depth -= 1
        if self._depth > 0:
            return
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)
        self._previous.clear()


# The StopSignal of the job running in this process (set by run_job, used by Loop.run).
_ACTIVE_STOP: list[StopSignal] = []


# --- the loop -------------------------------------------------------------------------------------


@dataclass
class _Window:
    """Sums of the step metrics since the last metrics line."""

    sums: dict[str, float] = field(default_factory=dict)
    count: int = 0
    samples: int = 0
    seconds: float = 0.0

    def add(self, metrics: dict[str, float], samples: int, seconds: float) -> None:
        for k, v in metrics.items():
            self.sums[k] = self.sums.get(k, 0.0) + float(v)
        self.count += 1
        self.samples += samples
        self.seconds += seconds


EvalFn = Callable[[int, int], dict[str, float]]


class Loop:
    """Runs ``step_fn`` over the data for the configured steps/epochs with logging, checkpoints, resume.

    ``state_fn()`` returns the job's resumable state (state dicts of models, optimisers, schedulers);
    ``load_fn(state)`` puts it back. ``eval_fn(step, epoch)`` (optional) runs every ``eval_every_epochs``
    epochs or every ``eval_every_steps`` steps, and at the end; its ``best_key`` value (lower is better
    unless ``best_mode='max'``) picks ``best.pt``. ``hook_fn(step)`` (optional) runs after every step.
    """

    def __init__(
        self,
        run: RunDir,
        rt: Runtime,
        cfg: TrainerConfig,
        dataset: Dataset,
        indices: Sequence[int],
        *,
        job_config: dict[str, Any],
        state_fn: Callable[[], dict[str, Any]],
        load_fn: Callable[[dict[str, Any]], None],
        eval_fn: EvalFn | None = None,
        eval_every_epochs: int | None = 1,
        eval_every_steps: int | None = None,
        best_key: str | None = None,
        best_mode: str = "min",
        batch_size_of: Callable[[Any], int] | None = None,
        collate_fn: Callable[[Any], Any] | None = None,
    ) -> None:
        self.run_dir = run
        self.rt = rt
        self.cfg = cfg
        self.job_config = job_config
        self.state_fn = state_fn
        self.load_fn = load_fn
        self.eval_fn = eval_fn
        self.eval_every_epochs = eval_every_epochs
        self.eval_every_steps = eval_every_steps
        self.best_key = best_key
        self.best_mode = best_mode
        self.batch_size_of = batch_size_of or _batch_size
        self.collate_fn = collate_fn
        self.sampler = ResumableBatchSampler(
            indices, cfg.batch_size, seed=cfg.seed, rank=rt.rank, world_size=rt.world_size
        )
        self.dataset = dataset
        self.steps_per_epoch = len(self.sampler)
        self.total_steps = cfg.steps if cfg.steps is not None else cfg.epochs * self.steps_per_epoch
        self.step = 0
        self.best: float | None = None
        self.window = _Window()
        self.last_eval: dict[str, float] = {}
        self.last_eval_step: int | None = None
        self.started = time.time()
        self._bar: Any = None

    # --- state ---
    def _checkpoint_state(self) -> dict[str, Any]:
        return {
            **self.state_fn(),
            "config": self.job_config,
            "step": self.step,
            "best": self.best,
            "total_steps": self.total_steps,
            "steps_per_epoch": self.steps_per_epoch,
            "last_eval": self.last_eval,
            "last_eval_step": self.last_eval_step,
            "window": self.window.__dict__.copy(),
            "rng": rng_state(),
            "saved_at": time.time(),
        }

    def save(self, name: str = "latest") -> Path:
        """Write ``checkpoints/<name>.pt`` (rank 0 only) and return its path."""
        path = self.run_dir.checkpoints_dir / f"{name}.pt"
        if self.rt.is_main:
            save_checkpoint(path, self._checkpoint_state())
        return path

    def resume(self) -> None:
        """Load ``latest.pt``: job state, step, best, RNG and the open metrics window."""
        path = self.run_dir.latest_checkpoint
        if not path.is_file():
            raise CheckpointError(f"cannot resume: {path} does not exist (the run never saved a checkpoint)")
        try:
            state = torch.load(path, map_location="cpu", weights_only=False)
        except Exception as exc:  # truncated or overwritten file: the user's to fix, not a crash
            raise CheckpointError(f"cannot read checkpoint {path}: {exc}") from None
        if not isinstance(state, dict) or "step" not in state or "rng" not in state:
            raise CheckpointError(f"{path} is not a checkpoint of this trainer (no step / rng state)")
        saved_job = state.get("config", {}).get("job")
        if saved_job != self.job_config.get("job"):
            raise CheckpointError(f"{path} is a {saved_job!r} checkpoint, not {self.job_config.get('job')!r}")
        step = int(state["step"])
        if step > self.total_steps:
            raise RunDirError(_beyond_message(self.run_dir, step, self.total_steps))
        self.load_fn(state)
        self.step = step
        self.best = state.get("best")
        # The last evaluation's metrics, so a resumed run's summary has them even if it trains no step.
        self.last_eval = dict(state.get("last_eval") or {})
        self.last_eval_step = state.get("last_eval_step")
        self.window = _Window(**state.get("window", {}))
        set_rng_state(state["rng"])
        if self.rt.is_main:
            self.run_dir.truncate_metrics(self.step)
        log.info("resumed %s at step %d of %d", self.run_dir.path, self.step, self.total_steps)

    # --- progress ---
    def _progress(self, state: str, message: str = "", error: str | None = None) -> None:
        if not self.rt.is_main:
            return
        done = self.step / self.total_steps if self.total_steps else 1.0
        elapsed = time.time() - self.started
        rate = self.window.samples / self.window.seconds if self.window.seconds > 0 else None
        eta = None
        if state == "running" and self._steps_this_run > 0:
            eta = elapsed / self._steps_this_run * (self.total_steps - self.step)
        self.run_dir.write_progress(
            Progress(
                state=state,
                fraction=min(1.0, done),
                step=self.step,
                total_steps=self.total_steps,
                epoch=self.step // self.steps_per_epoch,
                eta_s=eta,
                samples_per_s=rate,
                started_at=self.started,
                message=message,
                last_error=error,
                pid=os.getpid(),
            )
        )

    def _log_window(self, epoch: int, lr: float | None) -> None:
        w = self.window
        if w.count == 0:
            return
        record: dict[str, Any] = {"kind": "train", "step": self.step, "epoch": epoch}
        record.update({k: v / w.count for k, v in w.sums.items()})
        if lr is not None:
            record["lr"] = lr
        record["samples_per_s"] = w.samples / w.seconds if w.seconds > 0 else None
        if self.rt.is_main:
            self.run_dir.append_metrics(record)
            if self._bar is not None:
                self._bar.set_postfix({k: f"{v:.4g}" for k, v in record.items() if k in w.sums})
        self.window = _Window()

    def _evaluate(self, epoch: int) -> None:
        if self.eval_fn is None:
            return
        metrics = self.eval_fn(self.step, epoch)
        self.last_eval = metrics
        self.last_eval_step = self.step
        if self.rt.is_main:
            self.run_dir.append_metrics({"kind": "eval", "step": self.step, "epoch": epoch, **metrics})
        if self.best_key is not None and self.best_key in metrics:
            value = metrics[self.best_key]
            better = self.best is None or (
                value < self.best if self.best_mode == "min" else value > self.best
            )
            if better:
                self.best = value
                self.save("best")

    def _eval_due(self, end_of_epoch: bool) -> bool:
        if self.eval_every_steps is not None:
            return self.step % self.eval_every_steps == 0
        if self.eval_every_epochs is not None and end_of_epoch:
            return (self.step // self.steps_per_epoch) % self.eval_every_epochs == 0
        return False

    def _stop_requested(self, stop: StopSignal) -> bool:
        flag = stop.requested
        if self.rt.distributed:
            t = torch.tensor([1.0 if flag else 0.0], device=self.rt.device)
            torch.distributed.all_reduce(t)
            flag = bool(t.item() > 0)
        return flag

    # --- main ---
    def run(self, step_fn: StepFn, *, lr_fn: Callable[[], float] | None = None) -> dict[str, float]:
        """Train to ``total_steps``; returns the last evaluation's metrics (empty without ``eval_fn``).

        Raises :class:`JobCancelled` after writing ``latest.pt`` when SIGTERM/SIGINT arrived.
        """
        self._steps_this_run = 0
        show_bar = self.rt.is_main and sys.stderr.isatty()
        if show_bar:
            from tqdm import tqdm

            self._bar = tqdm(total=self.total_steps, initial=self.step, dynamic_ncols=True, unit="step")
        self._progress("running", "training")
        last_progress = time.time()
        pin = self.rt.device.type == "cuda"
        if self.step >= self.total_steps and self.eval_fn is not None and self.last_eval_step != self.step:
            # Resumed exactly at the end (e.g. stopped at step N, resumed with --steps N): the final
            # evaluation has not run yet.
            self._evaluate(self.step // self.steps_per_epoch)
            self.save("latest")
        try:
            with _ACTIVE_STOP[-1] if _ACTIVE_STOP else StopSignal() as stop:
                while self.step < self.total_steps:
                    epoch, start_batch = divmod(self.step, self.steps_per_epoch)
                    self.sampler.set_position(epoch, start_batch)
                    loader = make_loader(
                        self.dataset,
                        self.sampler,
                        num_workers=self.cfg.num_workers,
                        pin=pin,
                        collate_fn=self.collate_fn,
                    )
                    t0 = time.perf_counter()
                    for batch in loader:
                        metrics = step_fn(batch, self.step)
                        self.step += 1
                        self._steps_this_run += 1
                        t1 = time.perf_counter()
                        self.window.add(metrics, self.batch_size_of(batch) * self.rt.world_size, t1 - t0)
                        t0 = t1
                        if self._bar is not None:
                            self._bar.update(1)
                        end_of_epoch = self.step % self.steps_per_epoch == 0
                        finished = self.step >= self.total_steps
                        if self.step % self.cfg.log_every == 0 or finished:
                            self._log_window(self.step // self.steps_per_epoch, lr_fn() if lr_fn else None)
                        if self._eval_due(end_of_epoch) or finished:
                            self._evaluate(self.step // self.steps_per_epoch)
                        if self.step % self.cfg.checkpoint_every == 0 or finished:
                            self.save("latest")
                        if self._stop_requested(stop):
                            self.save("latest")
                            self._progress("cancelled", f"stopped by signal at step {self.step}; resumable")
                            raise JobCancelled(f"stopped at step {self.step}; resume with --resume")
                        if time.time() - last_progress > 1.0 or finished:
                            self._progress("running", f"step {self.step}/{self.total_steps}")
                            last_progress = time.time()
                        if finished:
                            break
                    t0 = time.perf_counter()
        finally:
            if self._bar is not None:
                self._bar.close()
                self._bar = None
        return self.last_eval

    def finish(self, summary: dict[str, Any]) -> None:
        """Write ``summary.json`` and mark the run done."""
        if self.rt.is_main:
            self.run_dir.write_summary(summary)
        self._steps_this_run = 0
        self._progress("done", "finished")


def _batch_size(batch: Any) -> int:
    if isinstance(batch, torch.Tensor):
        return batch.shape[0]
    if isinstance(batch, dict):
        return _batch_size(next(iter(batch.values())))
    if isinstance(batch, (list, tuple)):
        return _batch_size(batch[0])
    return 1


# --- opening a run directory ----------------------------------------------------------------------


def _beyond_message(run: RunDir, step: int, total: int) -> str:
    return (
        f"cannot resume {run.path}: it is at step {step}, beyond the {total} steps asked for; "
        f"ask for more (e.g. --steps {step + 1} or more), or leave the run as it is"
    )


def _finished_summary(run: RunDir, cfg: TrainerConfig) -> dict[str, Any] | None:
    """On ``--resume``: the run's summary when it already finished the steps asked for (nothing to do);
    None when there is training (or the final evaluation) left. Asking for fewer steps than the run's
    checkpoint holds is a :class:`RunDirError`. Reads only the checkpoint's counters (memory-mapped)."""
    path = run.latest_checkpoint
    try:
        state = torch.load(path, map_location="cpu", weights_only=False, mmap=True)
    except Exception as exc:  # truncated or overwritten file: the user's to fix, not a crash
        raise CheckpointError(f"cannot read checkpoint {path}: {exc}") from None
    if not isinstance(state, dict) or "step" not in state:
        raise CheckpointError(f"{path} is not a checkpoint of this trainer (no step / rng state)")
    step = int(state["step"])
    per_epoch = state.get("steps_per_epoch")
    total = cfg.steps if cfg.steps is not None else (cfg.epochs * per_epoch if per_epoch else None)
    if total is None or step < total:
        return None
    if step > total:
        raise RunDirError(_beyond_message(run, step, total))
    progress = run.read_progress() if run.progress_path.is_file() else None
    summary = run.read_summary()
    if summary is None or progress is None or progress.state != "done" or progress.step != step:
        return None  # stopped or killed exactly at the end: the final evaluation and summary are left
    log.warning("%s already finished its %d steps: nothing to do (summary.json kept)", run.path, step)
    return summary


def open_run(out: Path | str, config: Any, *, resume: bool) -> tuple[RunDir, dict[str, Any] | None]:
    """Check the device, prepare the run directory ``out`` and write ``config.json`` (rank 0 only; the
    other torchrun ranks wait for it), for a job whose ``config.trainer`` is a :class:`TrainerConfig`.

    Returns ``(run, summary)``: ``summary`` is not None when ``resume`` finds the run already finished
    (the caller returns it and changes nothing). Raises :class:`ConfigError` / :class:`RunDirError` /
    :class:`CheckpointError` before anything is written.
    """
    cfg: TrainerConfig = config.trainer
    resolve_device(cfg.device)  # a GPU asked for and absent: say so before any file exists
    run = RunDir(out)
    if resume and run.latest_checkpoint.is_file():
        done = _finished_summary(run, cfg)
        if done is not None:
            return run, done
    distributed = init_distributed(cfg)
    failure: Exception | None = None
    if is_main_process():
        try:
            run.prepare(resume=resume)
            run.write_config(config)
        except Exception as exc:
            run.release()
            failure = exc
    if distributed:
        # Rank 0 alone prepares (another rank would clear its fresh files); the others learn how it went.
        message = [None if failure is None else str(failure)]
        torch.distributed.broadcast_object_list(message, src=0)
        if failure is None and message[0] is not None:
            raise RunDirError(message[0])
    if failure is not None:
        raise failure
    return run, None


# --- job wrapper ----------------------------------------------------------------------------------


def run_job(run: RunDir, body: Callable[[], dict[str, Any]]) -> dict[str, Any]:
    """Run a job body with a ``train.log`` file handler; a crash marks the run ``failed`` with its error.

    :class:`JobCancelled` propagates unchanged (the loop already wrote ``cancelled``).
    """
    run.path.mkdir(parents=True, exist_ok=True)
    handler = logging.FileHandler(run.log_path)
    handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
    root = logging.getLogger()
    root.addHandler(handler)
    if root.level > logging.INFO or root.level == logging.NOTSET:
        root.setLevel(logging.INFO)
    if run.replaced_earlier:
        # Already said on the console by RunDir.prepare: repeat it in train.log only.
        handler.handle(
            log.makeRecord(log.name, logging.WARNING, __file__, 0, REPLACED_MESSAGE, (run.path,), None)
        )
    try:
        # Handlers from the start: a SIGTERM during setup (e.g. caching latents) stops after the first step.
        with StopSignal() as stop:
            _ACTIVE_STOP.append(stop)
            try:
                return body()
            finally:
                _ACTIVE_STOP.pop()
    except JobCancelled as exc:
        log.warning("cancelled: %s", exc)
        raise
    except RunDirError as exc:
        # A resume that does not fit the run (Loop.resume): the run stays as it was, not failed.
        log.error("not resumed: %s", exc)
        raise
    except BaseException as exc:
        previous = run.read_progress() if run.progress_path.is_file() else None
        progress = previous or Progress()
        progress.state = "failed"
        progress.last_error = f"{type(exc).__name__}: {exc}"
        progress.message = "failed"
        progress.updated_at = time.time()
        if is_main_process():
            run.write_progress(progress)
        if isinstance(exc, USER_ERRORS):
            log.error("job failed: %s", exc)
        else:
            log.error("job failed: %s\n%s", exc, traceback.format_exc())
        raise
    finally:
        root.removeHandler(handler)
        handler.close()
        run.release()
