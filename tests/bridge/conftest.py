"""Fixture ``procs``: processes started by a test are always terminated (then killed)."""

from __future__ import annotations

from collections.abc import Iterator

import pytest
from bridge_helpers import Procs


@pytest.fixture
def procs() -> Iterator[Procs]:
    ps = Procs()
    try:
        yield ps
    finally:
        ps.kill_all()
