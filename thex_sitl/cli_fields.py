"""Command-line options declared once, as dataclass fields.

A field declared with :func:`option` is at the same time a field of its options dataclass (the
value a node, a simulator or a command runs with) and an ``argparse`` option: its flags, help,
help group, type, choices and, with ``env``, the ``THEX_<NAME>`` environment variable that
``docker-compose.yml`` configures the services with. :func:`add_options` adds a dataclass's
options to a parser; :func:`options_from` builds the dataclass from the parsed namespace. The
field's default is the option's default; a field without one is a required option.

Low in the layering (it imports nothing of the project), so the core's commands and the
bridge's declare their options the same way."""

from __future__ import annotations

import argparse
import dataclasses
import os
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any, TypeVar

T = TypeVar("T")

_KEY = "thex_sitl.cli_fields"  # the field metadata key that holds a field's CliOption


class Group:
    """Titles of the ``--help`` sections, one per concern, listed in this order in every
    command's ``--help``."""

    TASK = "task"  # what is flown: task, level, seed, duration, rate, noise
    VEHICLE = "vehicle"  # which vehicle, plant and motor model, FT sensor errors
    CONTROLLER = "controller"  # solver, gains file, FT compensation
    LINK = "link"  # MAVLink connection, peers, signing
    FT = "FT sensor"  # where the FT samples go / come from, Zenoh topic
    PX4 = "PX4"  # PX4's uORB over Zenoh, its clock and frames
    SIMULATOR = "simulator"  # a flight stack's simulator side: address, ground, spawn, sensors
    TIMING = "timing"  # clocks, pacing, time-outs, stop conditions
    SAFETY = "safety"  # what refuses to fly or flies nothing
    OUTPUT = "output"  # logs, plots, records, verbosity
    PROCESS = "process"  # the process itself: CPU pinning, workers


@dataclass(frozen=True)
class CliOption:
    """The argparse side of a field: ``flags`` (none: a positional named after the field), the
    help group, the ``THEX_<env>`` default, ``inverted`` (a ``store_true`` flag that turns the
    field off: ``--no-plots`` sets ``plots = False``) and the rest of ``add_argument``'s
    keywords."""

    flags: tuple[str, ...]
    help: str | None
    group: str | None
    env: str | None
    inverted: bool
    kwargs: Mapping[str, Any]


def option(
    *flags: str,
    help: str | None = None,
    group: str | None = None,
    env: str | None = None,
    inverted: bool = False,
    default: Any = dataclasses.MISSING,
    default_factory: Callable[[], Any] | Any = dataclasses.MISSING,
    **argparse_kwargs: Any,
) -> Any:
    """A dataclass field that is also a command-line option (see the module's docstring).

    ``argparse_kwargs``: ``type``, ``choices``, ``metavar``, ``action``, ``nargs``, ``const``.
    ``env="link"`` takes the default from ``THEX_LINK`` when it is set and not empty (a string,
    parsed by ``type`` as argparse parses a string default; ``1``/``0`` for a ``store_true``)."""
    if argparse_kwargs.get("action") == "store_true" and default is dataclasses.MISSING:
        default = False  # a flag: off unless given
    meta = {_KEY: CliOption(flags, help, group, env, inverted, argparse_kwargs)}
    return field(default=default, default_factory=default_factory, metadata=meta)


def cli_fields(cls: type) -> list[dataclasses.Field[Any]]:
    """The fields of the dataclass ``cls`` that are command-line options, in declaration order."""
    return [f for f in dataclasses.fields(cls) if _KEY in f.metadata]


def env_value(name: str) -> str | None:
    """``THEX_<NAME>``, None when unset or empty (compose passes ``${THEX_X:-}`` through empty)."""
    return os.environ.get(f"THEX_{name.upper()}") or None


GROUP_ORDER = [v for k, v in vars(Group).items() if not k.startswith("_")]


def _group(parser: argparse.ArgumentParser, title: str | None) -> Any:
    if title is None:
        return parser
    for g in parser._action_groups:  # argparse keeps its groups here; reused across dataclasses
        if g.title == title:
            return g
    return parser.add_argument_group(title)


def _open_groups(parser: argparse.ArgumentParser, titles: set[str]) -> None:
    """Create the help groups of ``titles`` in Group's order (then any other, by name)."""
    rank = {t: i for i, t in enumerate(GROUP_ORDER)}
    for title in sorted(titles, key=lambda t: (rank.get(t, len(rank)), t)):
        _group(parser, title)


def _field_default(f: dataclasses.Field[Any]) -> Any:
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    return dataclasses.MISSING


def add_options(
    parser: argparse.ArgumentParser,
    *classes: type,
    use_env: bool = True,
    defaults: Mapping[str, Any] | None = None,
) -> None:
    """Add the option fields of each dataclass of ``classes`` to ``parser``, in their help groups.

    ``defaults``: this command's defaults instead of the fields' (``px4-sim``'s rate is PX4's
    250 Hz IMU rate); an environment variable still wins. ``use_env=False``: no ``THEX_*``
    defaults (``simulate``, as before the environment configured the services)."""
    defaults = dict(defaults or {})
    _open_groups(parser, {f.metadata[_KEY].group for c in classes for f in cli_fields(c)} - {None})
    for cls in classes:
        for f in cli_fields(cls):
            opt: CliOption = f.metadata[_KEY]
            kwargs = dict(opt.kwargs)
            default = defaults.pop(f.name, _field_default(f))
            if opt.inverted:
                kwargs["action"] = "store_true"
                default = not default
            env = env_value(opt.env) if use_env and opt.env else None
            if env is not None:
                default = bool(int(env)) if kwargs.get("action") == "store_true" else env
            if opt.flags:
                if default is dataclasses.MISSING:
                    kwargs["required"] = True
                else:
                    kwargs["default"] = default
                if not opt.inverted:  # an inverted flag keeps its own dest (no_plots)
                    kwargs["dest"] = f.name
                    takes_value = kwargs.get("action") in (None, "store", "append")
                    if takes_value and "choices" not in kwargs and _flag_dest(opt.flags) != f.name:
                        # --help names the value after the flag (--connect CONNECT), not the field
                        kwargs.setdefault("metavar", _flag_dest(opt.flags).upper())
                names: tuple[str, ...] = opt.flags
            else:  # a positional
                names = (f.name,)
                if default is not dataclasses.MISSING:
                    kwargs.update(default=default, nargs=kwargs.get("nargs", "?"))
            _group(parser, opt.group).add_argument(*names, help=opt.help, **kwargs)
    if defaults:
        raise TypeError(f"defaults for options that none of the dataclasses declares: {sorted(defaults)}")


def _flag_dest(flags: tuple[str, ...]) -> str:
    """The dest argparse would give these flags: the first long one's name (``--no-plots``:
    ``no_plots``)."""
    long = [x for x in flags if x.startswith("--")] or list(flags)
    return long[0].lstrip("-").replace("-", "_")


def _dest(f: dataclasses.Field[Any]) -> str:
    opt: CliOption = f.metadata[_KEY]
    return _flag_dest(opt.flags) if opt.inverted else f.name


def options_from(cls: type[T], args: argparse.Namespace, **others: Any) -> T:
    """The dataclass ``cls`` from the parsed ``args``: each option field's value, plus ``others``
    (the fields that are no option, or values the command worked out itself)."""
    values = {}
    for f in cli_fields(cls):
        if f.name in others:
            continue
        value = getattr(args, _dest(f))
        values[f.name] = not value if f.metadata[_KEY].inverted else value
    return cls(**values, **others)
