"""The dashboard's static files (plain HTML/JS/CSS, no build step). Served by unit_collect.app.service."""

from pathlib import Path

STATIC_DIR = Path(__file__).parent / "static"
