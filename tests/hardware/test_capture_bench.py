"""The capture benchmarks run and report what they promise (their figures are not asserted here)."""

from __future__ import annotations

import cv2

from hardware.bench import bench_decode, bench_sim_render


def test_bench_decode_reports_both_paths() -> None:
    threads = cv2.getNumThreads()
    result = bench_decode(n_frames=1)
    keys = {"frame_bytes", "full_ms", "reduced_ms", "speedup", "reduction", "n_frames", "threads"}
    assert set(result) == keys and result["threads"] == 1 and result["reduction"] == 4
    assert result["full_ms"] > 0 and result["reduced_ms"] > 0 and result["frame_bytes"] > 0.7e6
    assert cv2.getNumThreads() == threads  # the one-core setting is undone


def test_bench_sim_render_reports_fps() -> None:
    result = bench_sim_render(n_frames=2, batch_size=2)
    assert result["fps"] > 0 and result["render_size"] == [240, 320] and result["n_frames"] == 2
