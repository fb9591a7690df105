"""The foundation: conventions, pose maths, the episode store, splits, the loader and time alignment.

Nothing here imports the devices (``hardware``), the learning code (``training``) or the application
(``unit_collect.app``); those layers build on this one (docs/architecture.md).
"""
