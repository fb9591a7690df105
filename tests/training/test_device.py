"""`--device` names resolve the same way in jobs and benchmarks (training.trainer.resolve_device)."""

from __future__ import annotations

import pytest
import torch

from training.config import ConfigError
from training.trainer import resolve_device


def test_auto_is_cuda_only_when_torch_sees_a_gpu() -> None:
    assert resolve_device("auto").type == ("cuda" if torch.cuda.is_available() else "cpu")
    assert resolve_device("cpu") == torch.device("cpu")


def test_bad_device_names_are_refused() -> None:
    with pytest.raises(ValueError, match="unknown device 'tpu'"):
        resolve_device("tpu")
    if not torch.cuda.is_available():
        with pytest.raises(ConfigError, match="no CUDA device"):
            resolve_device("cuda")


def test_policy_bench_runs_with_the_default_device() -> None:
    from training.policy.bench import bench_policy

    rows = bench_policy(["tiny"], device="auto", steps=1, batch_size=2, threads=1)
    assert rows and all(r.device == resolve_device("auto").type for r in rows)
