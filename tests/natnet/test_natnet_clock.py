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
    clock = ClockSync(F, jump_s=0.25, confirm=5, confirm_s=0.5)
    _feed(clock, 100.0, np.full(50, 0.001))
    _feed(clock, 99.0, np.full(1, 0.001), t0=0.5)  # host clock stepped back 1 s
    assert clock.offset_s == pytest.approx(99.001) and clock.resets == 1
    _feed(clock, 101.0, np.full(30, 0.001), t0=0.6)  # 0.3 s of late packets (or the start of a jump)
    assert clock.offset_s == pytest.approx(99.001) and clock.resets == 1
    _feed(clock, 101.0, np.full(30, 0.001), t0=0.9)  # it persists past confirm_s: a real jump
    assert clock.offset_s == pytest.approx(101.001) and clock.resets == 2


def test_a_server_clock_that_went_back_is_a_restart_at_once() -> None:
    """Motive restarted: its transmit ticks start again near 0 while the host's time goes on, so the
    offset rises by the server's uptime. That is the server's own evidence: no confirmation wait."""
    clock = ClockSync(F, jump_s=0.25)
    _feed(clock, 100.0, np.full(300, 0.001))  # 3 s of server uptime
    _feed(clock, 103.5, np.full(1, 0.001), t0=0.0)  # its clock restarted at 0, 3.5 s of host time later
    assert clock.resets == 1 and clock.offset_s == pytest.approx(103.501)


def test_a_stalled_reader_s_backlog_never_moves_the_estimate() -> None:
    """A process that did not read its socket for 0.8 s reads 100 late packets at once: each far above
    the offset, all received within a few ms. That is lateness, not a jump: no restart."""
    clock = ClockSync(F, jump_s=0.25)
    _feed(clock, 100.0, np.full(200, 0.001))  # 2 s of packets at 100 Hz, 1 ms delay
    read_at = 2.0 + 0.8 + 100.0
    for i in range(100):  # sent from 2.0 s to 2.99 s, all read at 2.8 s (plus a few us each)
        server_s = 2.0 + i / 100
        clock.observe(round(server_s * F), max(read_at + i * 1e-5, server_s + 100.001), now_mono=2.8)
    assert clock.resets == 0 and clock.offset_s == pytest.approx(100.001)


def test_errors() -> None:
    with pytest.raises(ValueError, match="positive"):
        ClockSync(0)
    clock = ClockSync(F)
    with pytest.raises(RuntimeError, match="offset is unknown"):
        clock.to_host(1)
    _feed(clock, 5.0, np.full(3, 0.001))
    clock.reset(2 * F)
    assert clock.offset_s is None and clock.frequency_hz == 2 * F
