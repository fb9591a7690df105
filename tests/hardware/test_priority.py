"""hardware.priority: the device niceness from UNIT_COLLECT_DEVICE_NICE, and what a thread does with it."""

from __future__ import annotations

import os
import threading

import pytest

from hardware.priority import DEFAULT_DEVICE_NICE, DEVICE_NICE_ENV, device_nice, raise_thread_priority


@pytest.mark.parametrize(
    ("value", "nice"),
    [(None, DEFAULT_DEVICE_NICE), ("", DEFAULT_DEVICE_NICE), ("0", 0), (" 5 ", 5), ("-20", -20), ("19", 19)],
)
def test_the_device_niceness_is_the_variable_or_the_default(
    monkeypatch: pytest.MonkeyPatch, value: str | None, nice: int
) -> None:
    if value is None:
        monkeypatch.delenv(DEVICE_NICE_ENV, raising=False)
    else:
        monkeypatch.setenv(DEVICE_NICE_ENV, value)
    assert device_nice() == nice


@pytest.mark.parametrize("value", ["-21", "20", "high", "1.5"])
def test_a_bad_device_niceness_is_an_error_naming_the_variable(
    monkeypatch: pytest.MonkeyPatch, value: str
) -> None:
    monkeypatch.setenv(DEVICE_NICE_ENV, value)
    with pytest.raises(ValueError, match=f"UNIT_COLLECT_DEVICE_NICE='{value}'"):
        device_nice()


def test_a_recording_thread_with_a_bad_variable_keeps_its_priority(monkeypatch: pytest.MonkeyPatch) -> None:
    """A thread cannot refuse a recording: it runs on at its niceness (the CLIs refuse the value)."""
    monkeypatch.setenv(DEVICE_NICE_ENV, "high")
    seen: list[tuple[int | None, int]] = []

    def body() -> None:
        before = os.getpriority(os.PRIO_PROCESS, threading.get_native_id())
        seen.append((raise_thread_priority(), before))

    thread = threading.Thread(target=body)
    thread.start()
    thread.join()
    ((after, before),) = seen
    assert after in (None, before)  # None where threads have no niceness of their own


def test_a_thread_takes_the_variable_when_it_asks(monkeypatch: pytest.MonkeyPatch) -> None:
    """Read when the thread asks (not at import): a raise to a niceness above this process's is always
    allowed, so this holds without root."""
    own = os.getpriority(os.PRIO_PROCESS, 0)
    target = min(own + 3, 19)
    monkeypatch.setenv(DEVICE_NICE_ENV, str(target))
    seen: list[int | None] = []
    thread = threading.Thread(target=lambda: seen.append(raise_thread_priority()))
    thread.start()
    thread.join()
    assert seen[0] in (None, target)
    assert os.getpriority(os.PRIO_PROCESS, 0) == own
