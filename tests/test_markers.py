"""The markers of what a test needs (README, "Tests") agree with pyproject.toml and the tests:
every marker registered is used and every one used is registered (also in modules skipped at
import, which --strict-markers never sees), one marker per optional extra, and a test that
imports an extra's module is marked with that extra (or its module skipped without it)."""

from __future__ import annotations

import ast
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
TESTS = ROOT / "tests"
BUILTIN = {"parametrize", "skip", "skipif", "xfail", "usefixtures", "filterwarnings"}


def _pyproject() -> dict:
    return tomllib.loads((ROOT / "pyproject.toml").read_text())


def _registered() -> set[str]:
    lines = _pyproject()["tool"]["pytest"]["ini_options"]["markers"]
    return {line.split(":", 1)[0].split("(", 1)[0].strip() for line in lines}


def _extras_of_conftest() -> dict[str, tuple[str, ...]]:
    tree = ast.parse((TESTS / "conftest.py").read_text())
    for node in tree.body:
        if isinstance(node, ast.AnnAssign) and getattr(node.target, "id", None) == "EXTRAS":
            assert node.value is not None
            return ast.literal_eval(node.value)
    raise AssertionError("tests/conftest.py defines no EXTRAS")


def _marks(node: ast.AST) -> set[str]:
    """Names X of every ``pytest.mark.X`` written inside ``node``."""
    out = set()
    for n in ast.walk(node):
        if (
            isinstance(n, ast.Attribute)
            and isinstance(n.value, ast.Attribute)
            and n.value.attr == "mark"
            and isinstance(n.value.value, ast.Name)
            and n.value.value.id == "pytest"
        ):
            out.add(n.attr)
    return out


def _imported(node: ast.AST) -> set[str]:
    """Top-level names of the modules imported anywhere inside ``node``."""
    out = set()
    for n in ast.walk(node):
        if isinstance(n, ast.Import):
            out |= {a.name.split(".")[0] for a in n.names}
        elif isinstance(n, ast.ImportFrom) and n.module and n.level == 0:
            out.add(n.module.split(".")[0])
    return out


def _importorskipped(tree: ast.Module) -> set[str]:
    """Modules named by a module-level ``pytest.importorskip("m", ...)``."""
    out = set()
    for n in tree.body:
        call = n.value if isinstance(n, ast.Expr | ast.Assign) else None
        if (
            isinstance(call, ast.Call)
            and isinstance(call.func, ast.Attribute)
            and call.func.attr == "importorskip"
            and call.args
            and isinstance(call.args[0], ast.Constant)
        ):
            out.add(str(call.args[0].value).split(".")[0])
    return out


def _test_files() -> list[Path]:
    return sorted(p for p in TESTS.rglob("*.py") if p.name != "conftest.py")


def test_markers_used_are_the_markers_registered() -> None:
    used = set()
    for path in _test_files():
        used |= _marks(ast.parse(path.read_text(), str(path)))
    used -= BUILTIN
    registered = _registered()
    assert used - registered == set(), "used but not in pyproject's markers"
    assert registered - used == set(), "registered but no test uses it"


def test_one_marker_per_optional_extra() -> None:
    extras = _extras_of_conftest()
    optional = _pyproject()["project"]["optional-dependencies"]
    assert set(extras) == set(optional) - {"test", "all"}
    assert set(extras) <= _registered()
    (everything,) = optional["all"]
    assert everything == f"thex-sitl[{','.join(extras)}]"


def test_a_test_importing_an_extra_is_marked_with_it() -> None:
    extra_of = {m: extra for extra, mods in _extras_of_conftest().items() for m in mods}

    def top_level(tree: ast.Module) -> set[str]:
        return {m for n in tree.body if isinstance(n, ast.Import | ast.ImportFrom) for m in _imported(n)}

    # helpers next to the tests (ardupilot_client.py, ...): what they import on being imported
    helpers = {
        p.stem: top_level(ast.parse(p.read_text(), str(p)))
        for p in _test_files()
        if not p.name.startswith("test_")
    }
    unmarked = []
    for path in _test_files():
        if not path.name.startswith("test_"):
            continue
        tree = ast.parse(path.read_text(), str(path))
        module_marks = set()
        for n in tree.body:
            if isinstance(n, ast.Assign) and any(getattr(t, "id", None) == "pytestmark" for t in n.targets):
                module_marks |= _marks(n)
        guarded = _importorskipped(tree)
        for m in guarded & set(extra_of):
            if extra_of[m] not in module_marks:
                unmarked.append(f"{path.name}: importorskip {m}, no pytestmark {extra_of[m]}")
        top = top_level(tree)
        top |= {m for h in top & set(helpers) for m in helpers[h]}
        for m in top & set(extra_of):
            if m not in guarded:
                unmarked.append(f"{path.name}: imports {m} at module level, no importorskip")
        for n in ast.walk(tree):
            if isinstance(n, ast.FunctionDef) and n.name.startswith("test_"):
                marks = module_marks | {m for d in n.decorator_list for m in _marks(d)}
                for m in _imported(n) & set(extra_of):
                    if extra_of[m] not in marks and m not in guarded:
                        unmarked.append(f"{path.name}::{n.name}: imports {m}, not marked {extra_of[m]}")
    assert not unmarked, "\n".join(unmarked)
