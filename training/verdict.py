"""Is a trained model better than a baseline? The verdict every head job and pretraining run writes.

A summary.json carries ``final`` (the model's metrics), ``baseline`` (the same metrics of the baseline:
a constant pose, the majority class, the mean frame) and ``verdict``::

    {"text": "better than the constant baseline by 62 % on rot_mae_rad (0.271 vs 0.715)",
     "better_than_baseline": true, "baseline": "constant", "margin": 0.05,
     "metrics": {"rot_mae_rad": {"model": 0.271, "baseline": 0.715, "better_by": 0.62, "better": true}}}

A model counts as better on a metric only when it beats the baseline by at least ``margin`` (5 %) of
the baseline's value (a few per cent are within seed-to-seed noise of the small runs measured in
docs/science.md); ``better_than_baseline`` needs every headline metric better. Torch-free.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Literal

from pydantic import BaseModel, Field

#: Relative improvement over the baseline below which a metric counts as "no better".
MARGIN = 0.05

Mode = Literal["min", "max"]


class MetricVerdict(BaseModel):
    """One metric against its baseline."""

    model: float
    baseline: float
    better_by: float = Field(description="Relative improvement over the baseline (0.62 = 62 % better).")
    better: bool


class Verdict(BaseModel):
    """The verdict of a run (the dashboard reads ``text`` and ``better_than_baseline``)."""

    text: str
    better_than_baseline: bool
    baseline: str = Field(description="What the baseline is: constant, majority class, mean frame.")
    margin: float
    metrics: dict[str, MetricVerdict]


def improvement(model: float, baseline: float, mode: Mode) -> float:
    """Relative improvement of ``model`` over ``baseline`` (positive = better) for a metric to minimise
    (``"min"``) or maximise (``"max"``)."""
    if not (math.isfinite(model) and math.isfinite(baseline)):
        return -math.inf
    if mode == "min":
        return (baseline - model) / baseline if baseline > 0 else (0.0 if model <= baseline else -math.inf)
    return (model - baseline) / baseline if baseline > 0 else (math.inf if model > baseline else 0.0)


def judge(
    final: Mapping[str, float],
    baseline: Mapping[str, float],
    keys: Sequence[str],
    *,
    modes: Mapping[str, Mode] | None = None,
    baseline_name: str = "constant",
    margin: float = MARGIN,
) -> Verdict:
    """The verdict of ``final`` against ``baseline`` on the headline ``keys`` (those both have; each
    minimised unless ``modes`` says ``"max"``)."""
    modes = modes or {}
    rows: dict[str, MetricVerdict] = {}
    for key in keys:
        if key not in final or key not in baseline:
            continue
        gain = improvement(float(final[key]), float(baseline[key]), modes.get(key, "min"))
        rows[key] = MetricVerdict(
            model=float(final[key]), baseline=float(baseline[key]), better_by=gain, better=gain >= margin
        )
    if not rows:
        return Verdict(
            text=f"no {baseline_name} baseline to compare with",
            better_than_baseline=False,
            baseline=baseline_name,
            margin=margin,
            metrics={},
        )
    good = [
        f"{k} ({r.model:.4g} vs {r.baseline:.4g}, {r.better_by:+.0%})" for k, r in rows.items() if r.better
    ]
    bad = [f"{k} ({r.model:.4g} vs {r.baseline:.4g})" for k, r in rows.items() if not r.better]
    everything = not bad
    if everything:
        low = min(r.better_by for r in rows.values())
        text = f"better than the {baseline_name} baseline by {low:.0%} or more: " + "; ".join(good)
    else:
        text = f"no better than a {baseline_name} predictor on " + "; ".join(bad)
        if good:
            text += "; better on " + "; ".join(good)
    return Verdict(
        text=text, better_than_baseline=everything, baseline=baseline_name, margin=margin, metrics=rows
    )
