"""UniT Collect: capture, store, split and train on GelSight Mini tactile data for UniT."""

__version__ = "0.1.0"
