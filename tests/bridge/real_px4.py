"""Running a real PX4 SITL binary for the tests of ``test_real_px4.py`` (never built here).

``THEX_PX4_BIN`` names the ``px4`` binary of a PX4 build (``build/px4_sitl_<cfg>/bin/px4``) that
contains the airframe ``10090_none_thex`` (sitl_models/px4/README.md) and, for the Zenoh paths,
the Zenoh module with the fixed subscriber. Each instance runs in its own working directory (its
rootfs: parameters, logs, ``zenoh/`` configuration), started as PX4's own scripts do::

    PX4_SIM_MODEL=none_thex PX4_SIM_HOST_ADDR=127.0.0.1 px4 -d -i N -w WORKDIR \\
        -s etc/init.d-posix/rcS <build>/etc

Ports of instance N (PX4's defaults): simulator TCP 4560+N (PX4 connects), MAVLink API link
PX4 14580+N → 14540+N, GCS link 18570+N → 14550. The Zenoh bridge reads ``WORKDIR/zenoh``.
"""

from __future__ import annotations

import os
import subprocess
import time
from pathlib import Path

from bridge.px4.setup import install

ROOT = Path(__file__).resolve().parents[2]
PX4_ENV = "THEX_PX4_BIN"


def px4_binary() -> Path | None:
    path = os.environ.get(PX4_ENV)
    return Path(path) if path else None


class Px4Instance:
    def __init__(
        self,
        workdir: Path,
        instance: int = 0,
        zenoh_locator: str | None = None,
        params: dict[str, str] | None = None,
    ) -> None:
        binary = px4_binary()
        assert binary is not None, f"{PX4_ENV} is not set"
        self.binary = binary
        self.build = binary.parent.parent
        self.workdir = workdir
        self.instance = instance
        self.sim_port = 4560 + instance
        self.api_port = 14540 + instance
        self.gcs_port = 14550
        workdir.mkdir(parents=True, exist_ok=True)
        # what sitl_models/px4/README.md tells a user: thex-sitl px4-setup BUILD --rootfs WORKDIR
        self.setup = install(
            self.build, workdir if zenoh_locator is not None else None, locator=zenoh_locator
        )
        self.generation = self.setup.generation
        env = dict(os.environ)
        for k in ("PX4_SIMULATOR", "PX4_SIM_HOSTNAME", "PX4_SYS_AUTOSTART"):
            env.pop(k, None)
        env.update(PX4_SIM_MODEL="none_thex", PX4_SIM_HOST_ADDR="127.0.0.1")
        for k, v in (params or {}).items():
            env[f"PX4_PARAM_{k}"] = v
        if zenoh_locator is not None:
            env["PX4_PARAM_ZENOH_ENABLE"] = "1"
        self.log_path = workdir / "px4.log"
        self.log = open(self.log_path, "w")  # closed in stop()
        self.proc = subprocess.Popen(
            [
                str(binary),
                "-d",
                "-i",
                str(instance),
                "-w",
                str(workdir),
                "-s",
                "etc/init.d-posix/rcS",
                str(self.build / "etc"),
            ],
            cwd=workdir,
            env=env,
            stdout=self.log,
            stderr=subprocess.STDOUT,
        )

    def client(self, *args: str, timeout_s: float = 10.0) -> str:
        """A PX4 shell command through the module client (``px4-<module> --instance N``)."""
        exe = self.binary.parent / f"px4-{args[0]}"
        out = subprocess.run(
            [str(exe), "--instance", str(self.instance), *args[1:]],
            cwd=self.workdir,
            capture_output=True,
            text=True,
            timeout=timeout_s,
        )
        return out.stdout + out.stderr

    def start_zenoh(self, timeout_s: float = 60.0) -> str:
        """``zenoh start`` once PX4 has booted, on 2025-07 (its posix rcS does not start it for
        ZENOH_ENABLE=1; v1.17's does)."""
        assert self.wait_log("Startup script returned", timeout_s), self.log_text()[-2000:]
        if self.generation != "2025-07":
            return ""
        return self.client("zenoh", "start")

    def log_text(self) -> str:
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
