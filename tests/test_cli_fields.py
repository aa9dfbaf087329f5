"""Options declared once, as dataclass fields (thex_sitl/cli_fields.py): the parser, the options
value and the grouped ``--help`` all come from the declaration; ``THEX_<NAME>`` defaults (the
compose file's) still reach every service."""

from __future__ import annotations

import argparse
import os
from dataclasses import dataclass, field

import pytest

from thex_sitl.cli_fields import Group, add_options, option, options_from


@pytest.fixture(autouse=True)
def _no_thex_env(monkeypatch: pytest.MonkeyPatch) -> None:
    for name in [k for k in os.environ if k.startswith("THEX_")]:
        monkeypatch.delenv(name)


@dataclass
class Example:
    path: str = option(help="a positional")
    url: str = option("--connect", group=Group.LINK, help="required: the field has no default")
    rate_hz: float = option("--rate", type=float, default=250.0, env="rate", group=Group.TIMING)
    plots: bool = option("--no-plots", inverted=True, default=True, group=Group.OUTPUT)
    verbose: bool = option("--verbose", action="store_true", env="verbose", group=Group.OUTPUT)
    links: list[str] | None = option("--link", action="append", default=None, group=Group.LINK)
    internal: int = 7  # not an option
    cache: dict[str, int] = field(default_factory=dict)


def _parse(argv: list[str], **kw: object) -> argparse.Namespace:
    p = argparse.ArgumentParser()
    add_options(p, Example, **kw)  # type: ignore[arg-type]
    return p.parse_args(argv)


def test_the_dataclass_comes_back_from_the_command_line() -> None:
    args = _parse(
        ["in.toml", "--connect", "udp:x:1", "--rate", "100", "--no-plots", "--link", "a", "--link", "b"]
    )
    o = options_from(Example, args, internal=3)
    assert o == Example("in.toml", "udp:x:1", 100.0, False, False, ["a", "b"], 3)
    o = options_from(Example, _parse(["in.toml", "--connect", "u"]))
    assert (o.rate_hz, o.plots, o.verbose, o.links, o.internal) == (250.0, True, False, None, 7)


def test_a_field_without_default_is_a_required_option() -> None:
    with pytest.raises(SystemExit):
        _parse(["in.toml"])


def test_the_environment_gives_defaults_the_command_line_overrides(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("THEX_RATE", "500")
    monkeypatch.setenv("THEX_VERBOSE", "1")
    assert options_from(Example, _parse(["x", "--connect", "u"])).rate_hz == 500.0  # parsed by type
    assert options_from(Example, _parse(["x", "--connect", "u"])).verbose is True
    assert options_from(Example, _parse(["x", "--connect", "u", "--rate", "50"])).rate_hz == 50.0
    assert options_from(Example, _parse(["x", "--connect", "u"], use_env=False)).rate_hz == 250.0
    monkeypatch.setenv("THEX_RATE", "")  # compose's ${THEX_RATE:-}: unset
    assert options_from(Example, _parse(["x", "--connect", "u"])).rate_hz == 250.0


def test_a_command_default_replaces_the_field_s() -> None:
    assert (
        options_from(Example, _parse(["x", "--connect", "u"], defaults={"rate_hz": 1000.0})).rate_hz == 1000.0
    )
    with pytest.raises(TypeError, match="rate"):
        _parse(["x", "--connect", "u"], defaults={"rate": 1.0})  # a field name, not a flag


def test_help_shows_the_groups() -> None:
    p = argparse.ArgumentParser()
    add_options(p, Example)
    text = p.format_help()
    assert all(f"\n{title}:\n" in text for title in ("link", "timing", "output"))


def _subparsers() -> dict[str, argparse.ArgumentParser]:
    from thex_sitl.cli import build_parser

    sub = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    return dict(sub.choices)


def test_every_option_of_every_subcommand_is_in_a_help_group() -> None:
    ungrouped = [
        f"{name} {' '.join(a.option_strings)}"
        for name, p in _subparsers().items()
        for g in p._action_groups
        if g.title == "options"
        for a in g._group_actions
        if not isinstance(a, argparse._HelpAction)
    ]
    assert ungrouped == []
    text = _subparsers()["controller"].format_help()
    assert all(
        f"\n{t}:\n" in text for t in ("task", "link", "FT sensor", "PX4", "timing", "safety", "output")
    )


def test_the_compose_file_s_environment_reaches_each_service(monkeypatch: pytest.MonkeyPatch) -> None:
    from bridge.cli_options import CpuOptions
    from bridge.controller.node import ControllerOptions
    from bridge.plant.node import PlantOptions
    from bridge.px4.simulator import Px4SimOptions
    from thex_sitl.cli import build_parser
    from thex_sitl.run_options import RunOptions

    for name, value in {
        "CONNECT": "udpout:127.0.0.1:14580",
        "TASK": "unconstrained",
        "LEVEL": "acc",
        "SEED": "3",
        "NOISE": "ft",
        "DURATION": "",  # docker-compose.yml passes it empty: the task's
        "CPU": "none",
        "EXIT_AFTER_FLIGHT": "1",
        "CLOCK": "realtime",
        "OUT": "/out/compose",
        "PX4_DOMAIN": "5",
        "GROUND": "none",
        "HIL_NOISE": "off",
    }.items():
        monkeypatch.setenv(f"THEX_{name}", value)
    args = build_parser().parse_args(["controller"])
    run, ctrl = options_from(RunOptions, args), options_from(ControllerOptions, args)
    assert (run.task, run.level, run.seed, run.noise, run.duration) == ("unconstrained", "acc", 3, "ft", None)
    assert (ctrl.url, ctrl.out, ctrl.px4_domain, options_from(CpuOptions, args).cpu) == (
        "udpout:127.0.0.1:14580",
        "/out/compose",
        5,
        "none",
    )
    plant = options_from(PlantOptions, build_parser().parse_args(["plant"]))
    assert (plant.exit_after_flight, plant.clock) == (True, "realtime")
    sim = options_from(Px4SimOptions, build_parser().parse_args(["px4-sim"]))
    assert (sim.ground_z_m, sim.hil_noise) == (None, None)
    # simulate is no service: the environment does not steer it
    assert build_parser().parse_args(["simulate"]).task == "push-and-slide"


def test_plant_links_come_from_the_command_line_else_the_environment(monkeypatch: pytest.MonkeyPatch) -> None:
    from bridge.plant.node import PX4_LINKS

    seen = []

    def fake_main(spec: object, opts: object) -> int:
        seen.append(opts.links)  # type: ignore[attr-defined]
        return 0

    monkeypatch.setattr("bridge.plant.node.main", fake_main)
    from thex_sitl.cli import main

    assert main(["plant"]) == 0
    monkeypatch.setenv("THEX_LINK", "udp:127.0.0.1:1:2,udp:127.0.0.1:3:4")
    assert main(["plant"]) == 0
    assert main(["plant", "--link", "udp:127.0.0.1:5:6"]) == 0
    assert seen == [list(PX4_LINKS), ["udp:127.0.0.1:1:2", "udp:127.0.0.1:3:4"], ["udp:127.0.0.1:5:6"]]


def test_only_the_user_s_errors_are_one_line(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    """A bad file or value of the user's: one line, exit status 2; a ValueError from anywhere
    else is a bug, and its traceback is what shows it."""
    from thex_sitl.cli import main
    from thex_sitl.errors import InputError, UserError

    def raising(exc: Exception) -> object:
        def cmd(spec: object, opts: object) -> int:
            raise exc

        return cmd

    monkeypatch.setattr("bridge.controller.node.main", raising(InputError("v.toml: 'mass_kg' = 7")))
    assert main(["controller"]) == 2
    assert capsys.readouterr().err == "thex-sitl: error: v.toml: 'mass_kg' = 7\n"
    monkeypatch.setattr("bridge.controller.node.main", raising(UserError("--real-time paces ...")))
    assert main(["controller"]) == 2
    assert capsys.readouterr().err == "thex-sitl: --real-time paces ...\n"
    monkeypatch.setattr("bridge.controller.node.main", raising(ValueError("a bug deep in the code")))
    with pytest.raises(ValueError, match="a bug deep in the code"):
        main(["controller"])


def test_a_missing_optional_extra_is_one_line_any_other_import_a_traceback(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    from thex_sitl.cli import main

    def missing(module: str) -> object:
        def cmd(spec: object, opts: object) -> int:
            raise ModuleNotFoundError(f"No module named '{module}'", name=module)

        return cmd

    monkeypatch.setattr("bridge.controller.node.main", missing("zenoh"))
    assert main(["controller"]) == 2
    assert capsys.readouterr().err == "thex-sitl: No module named 'zenoh' (pip install 'thex-sitl[zenoh]')\n"
    monkeypatch.setattr("bridge.controller.node.main", missing("thex_sitl.no_such_module"))
    with pytest.raises(ModuleNotFoundError):
        main(["controller"])
