"""`unit-collect bench science`: the UniT paper's protocol on simulated data (docs/science.md).

``scales`` says what runs at each scale, ``bench`` runs it (data, training subprocesses, reconstruction
scores), ``report`` writes the table, the targets and the figures.
"""
