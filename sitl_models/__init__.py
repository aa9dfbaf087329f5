"""Data files of thex-sitl (vehicle parameters, tasks, campaigns), found through importlib."""

from importlib.resources import files
from pathlib import Path


def data_path(*parts: str) -> Path:
    """Path of a shipped data file, e.g. ``data_path("tasks", "constrained.toml")``."""
    return Path(str(files(__name__).joinpath(*parts)))
