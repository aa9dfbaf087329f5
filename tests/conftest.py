"""Session set-up shared by every test directory."""

from __future__ import annotations

import pytest


def pytest_sessionstart(session: pytest.Session) -> None:
    # Compile (new machine) or load every numba kernel once, before any test spawns plant or
    # controller processes: they then load the cache instead of compiling on their clock.
    from thex_sitl.warmup import warm_up

    warm_up()
