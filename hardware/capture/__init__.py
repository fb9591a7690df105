"""Capture in a process of its own: a shared-memory frame ring (:mod:`~hardware.capture.ring`), the
capture process (:mod:`~hardware.capture.worker`) and the sensor that reads from it
(:class:`~hardware.capture.process.ProcessSensor`). See docs/recording.md, "Capture processes"."""

from __future__ import annotations

from hardware.capture.process import ProcessSensor
from hardware.capture.ring import FrameRing

__all__ = ["FrameRing", "ProcessSensor"]
