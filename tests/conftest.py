"""Session set-up shared by every test directory, and the markers of what a test needs.

A test that needs an optional extra (pyproject ``[project.optional-dependencies]``) is marked
with the extra's name (``@pytest.mark.zenoh``) and skipped, saying which extra to install, where
that extra is not installed; a test module that cannot even be imported without one starts with
``pytest.importorskip(module, reason=...)`` giving the same reason. The markers of the tiers and
of the real stacks (``slow``, ``px4``, ``ardupilot``, ``docker``): pyproject.toml.
"""

from __future__ import annotations

import importlib.util

import pytest

# Each optional extra and the modules it installs that the tests (or the processes they start)
# import. tests/test_markers.py checks this against pyproject.toml.
EXTRAS: dict[str, tuple[str, ...]] = {
    "mavlink": ("pymavlink",),
    "zenoh": ("zenoh",),
    "mavsdk": ("mavsdk",),
    "jsbsim": ("jsbsim",),
    "dask": ("distributed",),
}


def missing_extra(extra: str) -> str | None:
    """Why a test marked ``extra`` cannot run here, or None when the extra is installed."""
    missing = [m for m in EXTRAS[extra] if importlib.util.find_spec(m) is None]
    if not missing:
        return None
    return f"needs the {extra} extra (pip install -e '.[{extra}]'): no module {', '.join(missing)}"


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    why = {extra: missing_extra(extra) for extra in EXTRAS}
    for item in items:
        for extra, reason in why.items():
            if reason is not None and item.get_closest_marker(extra) is not None:
                item.add_marker(pytest.mark.skip(reason=reason))


def pytest_sessionstart(session: pytest.Session) -> None:
    # Compile (new machine) or load every numba kernel once, before any test spawns plant or
    # controller processes: they then load the cache instead of compiling on their clock.
    from thex_sitl.warmup import warm_up

    warm_up()
