"""The application: the recorder, the job queue, the web service and the ``unit-collect`` command.

It is the only layer that may import both the devices (``hardware``) and the learning code
(``training``); nothing below imports it (docs/architecture.md).
"""
