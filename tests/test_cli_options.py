"""Nothing of the command line lost: every option of every ``thex-sitl`` subcommand in
``tests/data/cli_options_before.json`` (the parser before the options were declared once, as
dataclass fields; written by ``tests/cli_snapshot.py``) is still there, with the same flags,
default, choices, nargs and action. Options may be added and help texts reworded."""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path
from typing import Any

import pytest
from cli_snapshot import _plain, describe, subcommands

BEFORE = json.loads((Path(__file__).parent / "data" / "cli_options_before.json").read_text())
COMPARED = ("flags", "choices", "nargs", "const", "action", "required")


@pytest.fixture(autouse=True)
def _no_thex_env(monkeypatch: pytest.MonkeyPatch) -> None:
    for name in [k for k in os.environ if k.startswith("THEX_")]:  # defaults of their own
        monkeypatch.delenv(name)


def _parsers() -> dict[str, argparse.ArgumentParser]:
    from thex_sitl.cli import build_parser

    return subcommands(build_parser())


def _key(option: dict[str, Any]) -> str:
    return " ".join(option["flags"]) or option["dest"]  # a positional by its name


def _same_default(old: dict[str, Any], action: argparse.Action, new: dict[str, Any]) -> bool:
    if old["effective_default"] == new["effective_default"]:
        return True
    # a string default that the option now parses itself, as argparse does a string default
    # ("--home 47.39,8.54,488" now a tuple of floats): the old text, parsed now, is the new default
    if isinstance(old["default"], str) and callable(action.type):
        try:
            return _plain(action.type(old["default"])) == new["effective_default"]
        except (argparse.ArgumentTypeError, TypeError, ValueError):
            return False
    return False


@pytest.mark.parametrize("command", sorted(BEFORE))
def test_every_option_of_the_snapshot_is_still_there(command: str) -> None:
    parsers = _parsers()
    assert command in parsers, f"subcommand {command} lost"
    actions = {
        _key(describe(a)): a for a in parsers[command]._actions if not isinstance(a, argparse._HelpAction)
    }
    problems = []
    for old in BEFORE[command]:
        key = _key(old)
        if key not in actions:
            problems.append(f"{key}: lost")
            continue
        action = actions[key]
        new = describe(action)
        problems += [f"{key}: {k} {old[k]!r} -> {new[k]!r}" for k in COMPARED if old[k] != new[k]]
        if not _same_default(old, action, new):
            problems.append(f"{key}: default {old['effective_default']!r} -> {new['effective_default']!r}")
    assert problems == []


def test_the_snapshot_covers_every_subcommand() -> None:
    assert set(BEFORE) <= set(_parsers())
    assert sum(len(v) for v in BEFORE.values()) == 225  # the options before (positionals included)
