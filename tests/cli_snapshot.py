"""Every option of every ``thex-sitl`` subcommand as plain data: flags, dest, default, type,
choices, nargs, action, ...

``python tests/cli_snapshot.py FILE`` writes the snapshot that ``tests/test_cli_options.py``
compares the parser with (``tests/data/cli_options_before.json``: the parser before its options
were declared once, as dataclass fields). Taken without any ``THEX_*`` variable set: those are
defaults of their own (``docker-compose.yml``)."""

from __future__ import annotations

import argparse
import json
import os
import sys
from typing import Any


def _plain(value: Any) -> Any:
    """``value`` as JSON: tuples as lists, anything else that is not JSON as its repr."""
    if value is None or isinstance(value, bool | int | float | str):
        return value
    if isinstance(value, list | tuple):
        return [_plain(v) for v in value]
    return repr(value)


def _type_name(action: argparse.Action) -> str | None:
    t = action.type
    return None if t is None else getattr(t, "__name__", type(t).__name__)


def effective_default(action: argparse.Action) -> Any:
    """The value the namespace holds when the option is not given: argparse runs a string
    default through the option's type."""
    d = action.default
    if isinstance(d, str) and callable(action.type):
        try:
            return action.type(d)
        except (argparse.ArgumentTypeError, TypeError, ValueError):
            return d
    return d


def describe(action: argparse.Action) -> dict[str, Any]:
    return {
        "flags": list(action.option_strings),
        "dest": action.dest,
        "default": _plain(action.default),
        "effective_default": _plain(effective_default(action)),
        "type": _type_name(action),
        "choices": _plain(list(action.choices) if action.choices is not None else None),
        "nargs": _plain(action.nargs),
        "const": _plain(action.const),
        "action": type(action).__name__,
        "required": bool(action.required),
        "metavar": _plain(action.metavar),
    }


def subcommands(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            return dict(action.choices)
    return {}


def snapshot() -> dict[str, list[dict[str, Any]]]:
    """{subcommand: [option, ...]} of ``thex-sitl``'s parser (help actions left out)."""
    from thex_sitl.cli import build_parser

    return {
        name: [describe(a) for a in sub._actions if not isinstance(a, argparse._HelpAction)]
        for name, sub in sorted(subcommands(build_parser()).items())
    }


def main(path: str) -> int:
    leaked = sorted(k for k in os.environ if k.startswith("THEX_"))
    if leaked:
        print(f"unset {', '.join(leaked)} first: they are defaults of their own", file=sys.stderr)
        return 2
    with open(path, "w") as fh:
        json.dump(snapshot(), fh, indent=1, sort_keys=True)
        fh.write("\n")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1]))
