"""The clock-offset estimate: minimum delay wins, drift is followed, jumps restart it."""

from __future__ import annotations

import numpy as np
import pytest

from hardware.natnet.clock import ClockSync

F = 1_000_000  # ticks per second


def _feed(clock: ClockSync, offset: float, delays: np.ndarray, t0: float = 0.0, rate: float = 100.0) -> None:
    """Packets sent at server seconds t0 + i/rate, received ``delay`` later on a clock ``offset`` ahead."""
    for i, delay in enumerate(delays):
        server_s = t0 + i / rate
        clock.observe(round(server_s * F), server_s + offset + delay, now_mono=server_s)


def test_offset_is_the_least_delayed_packet() -> None:
    clock = ClockSync(F)
    rng = np.random.default_rng(0)
    delays = 0.0002 + rng.exponential(0.002, 300)
    delays[137] = 0.00005
    _feed(clock, 1_700_000_000.0, delays)
    assert clock.offset_s == pytest.approx(1_700_000_000.00005, abs=2e-6)
    # mid-exposure ticks 3 ms before a transmit map to 3 ms before the host time of that transmit
    assert clock.to_host(5 * F) == pytest.approx(1_700_000_005.00005, abs=2e-6)


def test_window_follows_drift() -> None:
    clock = ClockSync(F, window_s=2.0)
    for i in range(2000):  # 20 s at 100 Hz, the host clock gaining 50 ppm... here exaggerated to 1000 ppm
        server_s = i / 100
        clock.observe(round(server_s * F), server_s * 1.001 + 10.0 + 0.0001, now_mono=server_s)
    assert clock.offset_s == pytest.approx(10.0 + 0.0001 + 0.001 * 17.99, abs=3e-4)


def test_backward_jump_is_taken_at_once_forward_jump_after_confirmation() -> None:
    clock = ClockSync(F, jump_s=0.25, confirm=5)
    _feed(clock, 100.0, np.full(50, 0.001))
    _feed(clock, 99.0, np.full(1, 0.001), t0=0.5)  # host clock stepped back 1 s
    assert clock.offset_s == pytest.approx(99.001) and clock.resets == 1
    _feed(clock, 101.0, np.full(3, 0.001), t0=0.6)  # a few late packets (or the start of a jump)
    assert clock.offset_s == pytest.approx(99.001) and clock.resets == 1
    _feed(clock, 101.0, np.full(5, 0.001), t0=0.7)  # it persists: a real jump
    assert clock.offset_s == pytest.approx(101.001) and clock.resets == 2


def test_errors() -> None:
    with pytest.raises(ValueError, match="positive"):
        ClockSync(0)
    clock = ClockSync(F)
    with pytest.raises(RuntimeError, match="offset is unknown"):
        clock.to_host(1)
    _feed(clock, 5.0, np.full(3, 0.001))
    clock.reset(2 * F)
    assert clock.offset_s is None and clock.frequency_hz == 2 * F
