"""Running a real ArduPilot SITL (ArduCopter) for the tests of ``test_ardupilot_real.py`` (never
built here; docs/ardupilot.md says how to build one).

``THEX_ARDUPILOT_BIN`` names the ``arducopter`` binary of an ArduPilot SITL build
(``<ArduPilot>/build/sitl/bin/arducopter``). Each instance runs in its own working directory
(ArduPilot keeps its parameters in ``eeprom.bin`` and reads Lua from ``scripts/`` there), started
as a user would::

    arducopter --model JSON --speedup S --home LAT,LON,ALT,HDG -I 0 \\
        --defaults <ArduPilot>/Tools/autotest/default_params/copter.parm,thex.parm

with ``sitl_models/ardupilot/thex.parm`` and ``scripts/thex_6dof.lua`` + ``thex_offboard.lua``
copied in. ArduPilot's MAVLink is SERIAL0 on TCP 5760 (it waits there for a client before it
boots its vehicle code); its physics goes to UDP 9002 (``thex-sitl ardupilot-sim``).
``serials`` sets its ports as ``--serialN`` does (``{0: "udpclient:127.0.0.1:PORT"}``: SERIAL0
sends to that UDP port and it boots without waiting; ``{2: "uart:/dev/pts/N:921600"}``: SERIAL2
on a serial device, as a companion computer's link).
"""

from __future__ import annotations

import os
import shutil
import subprocess
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
ARDUPILOT_ENV = "THEX_ARDUPILOT_BIN"
MODELS = ROOT / "sitl_models" / "ardupilot"
HOME = "47.397742,8.545594,488.0,0"  # lat, lon, alt AMSL (= z_W 0, the floor), heading


def ardupilot_binary() -> Path | None:
    path = os.environ.get(ARDUPILOT_ENV)
    return Path(path) if path else None


def copter_defaults(binary: Path) -> Path | None:
    """ArduPilot's own SITL defaults next to the build (``Tools/autotest/default_params``)."""
    for up in binary.parents:
        cand = up / "Tools" / "autotest" / "default_params" / "copter.parm"
        if cand.exists():
            return cand
    return None


class ArduPilotInstance:
    def __init__(
        self,
        workdir: Path,
        speedup: float = 1.0,
        offboard: bool = True,
        extra_params: dict[str, float] | None = None,
        serials: dict[int, str] | None = None,
    ) -> None:
        binary = ardupilot_binary()
        assert binary is not None, f"{ARDUPILOT_ENV} is not set"
        self.workdir = workdir
        (workdir / "scripts").mkdir(parents=True, exist_ok=True)
        shutil.copy(MODELS / "scripts" / "thex_6dof.lua", workdir / "scripts")
        if offboard:
            shutil.copy(MODELS / "scripts" / "thex_offboard.lua", workdir / "scripts")
        parm = workdir / "thex.parm"
        text = (MODELS / "thex.parm").read_text()
        for k, v in (extra_params or {}).items():
            text += f"{k} {v}\n"
        parm.write_text(text)
        defaults = [str(p) for p in (copter_defaults(binary), parm) if p is not None]
        self.log_path = workdir / "ardupilot.log"
        self.log = open(self.log_path, "w")  # closed in stop()
        self.proc = subprocess.Popen(
            [
                str(binary),
                "--model",
                "JSON",
                "--speedup",
                f"{speedup:g}",
                "--defaults",
                ",".join(defaults),
                "--home",
                HOME,
                "-I",
                "0",
                *(a for n, dev in sorted((serials or {}).items()) for a in (f"--serial{n}", dev)),
            ],
            cwd=workdir,
            stdout=self.log,
            stderr=subprocess.STDOUT,
        )

    def log_text(self) -> str:
        if not self.log.closed:
            self.log.flush()
        return self.log_path.read_text(errors="replace")

    def wait_log(self, text: str, timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if text in self.log_text():
                return True
            if self.proc.poll() is not None:
                return False
            time.sleep(0.1)
        return False

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self.log.close()
