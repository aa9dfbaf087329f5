"""Reading the project's TOML files (vehicle, task, campaign) with one set of clear errors."""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Any


def read_toml(path: str | Path, what: str, error: type[Exception]) -> dict[str, Any]:
    """The parsed document; ``error("<path>: <what> not found" / "not valid TOML: ...")``."""
    p = Path(path)
    try:
        with p.open("rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError as exc:
        raise error(f"{p}: {what} not found") from exc
    except IsADirectoryError as exc:
        raise error(f"{p}: is a directory, not a {what}") from exc
    except tomllib.TOMLDecodeError as exc:
        raise error(f"{p}: not valid TOML: {exc}") from exc
