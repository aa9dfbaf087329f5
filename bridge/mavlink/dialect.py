"""The generated pymavlink module of ``bridge/mavlink/thex.xml`` (built lazily, cached, never checked in).

The XML includes ``common.xml``; mavgen resolves includes relative to the XML's folder, so the
dialect and pymavlink's own message definitions are copied side by side into a cache folder
(``$THEX_SITL_CACHE`` or ``$XDG_CACHE_HOME/thex-sitl`` or ``~/.cache/thex-sitl``) and the
module is generated there once per (XML content, pymavlink version). Concurrent first imports
are safe: each process writes to a temporary name and renames atomically.
"""

from __future__ import annotations

import contextlib
import hashlib
import importlib.util
import io
import os
import shutil
import tempfile
from pathlib import Path
from types import ModuleType

os.environ["MAVLINK20"] = "1"

XML_PATH = Path(__file__).with_name("thex.xml")
ESC_XML_PATH = Path(__file__).with_name("esc_status.xml")
_EMPTY_XML = '<?xml version="1.0"?>\n<mavlink><messages></messages></mavlink>\n'

_INCLUDES = ("common.xml", "standard.xml", "minimal.xml")
_module: ModuleType | None = None


def cache_dir() -> Path:
    env = os.environ.get("THEX_SITL_CACHE")
    if env:
        return Path(env)
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "thex-sitl"


def _pymavlink_xml_dir() -> Path:
    import pymavlink

    return Path(pymavlink.__file__).parent / "dialects" / "v20"


def _key() -> str:
    import pymavlink

    h = hashlib.sha256(XML_PATH.read_bytes() + ESC_XML_PATH.read_bytes())
    for name in _INCLUDES:
        p = _pymavlink_xml_dir() / name
        if p.exists():
            h.update(p.read_bytes())
    h.update(str(getattr(pymavlink, "__version__", "")).encode())
    return h.hexdigest()[:16]


def generate(out_py: Path) -> Path:
    """Run mavgen on ``thex.xml`` (MAVLink 2, Python 3) and write the module to ``out_py``."""
    from pymavlink.generator import mavgen

    out_py.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=out_py.parent) as tmp:
        t = Path(tmp)
        shutil.copy(XML_PATH, t / "thex.xml")
        for name in _INCLUDES:
            src = _pymavlink_xml_dir() / name
            if src.exists():
                shutil.copy(src, t / name)
        common = (t / "common.xml").read_text()
        if 'name="ESC_STATUS"' in common:  # newer common.xml: use its definition
            (t / "esc_status.xml").write_text(_EMPTY_XML)
        else:
            shutil.copy(ESC_XML_PATH, t / "esc_status.xml")
        opts = mavgen.Opts(str(t / "thex_gen.py"), wire_protocol="2.0", language="Python3", validate=False)
        with contextlib.redirect_stdout(io.StringIO()):  # mavgen chats on stdout
            ok = mavgen.mavgen(opts, [str(t / "thex.xml")])
        if not ok:
            raise RuntimeError("mavgen failed on bridge/mavlink/thex.xml")
        tmp_out = out_py.with_name(f".{out_py.name}.{os.getpid()}")
        shutil.copy(t / "thex_gen.py", tmp_out)
        os.replace(tmp_out, out_py)  # atomic: concurrent generators agree on the content
    return out_py


def load() -> ModuleType:
    """The dialect module (``MAVLink`` class, ``MAVLink_*_message`` classes, enums)."""
    global _module
    if _module is not None:
        return _module
    path = cache_dir() / f"thex_{_key()}.py"
    if not path.exists():
        generate(path)
    spec = importlib.util.spec_from_file_location("thex_mavlink_dialect", path)
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    _module = mod
    return mod
