"""``thex-sitl px4-setup``: our airframe and Zenoh files into a user's PX4 build, no rebuild.

PX4's SITL boot script finds an airframe file dropped into the *build's*
``etc/init.d-posix/airframes/`` ("found model autostart file as SYS_AUTOSTART=10090"), so a
built PX4 needs no change of its source tree. The Zenoh CSVs go into the instance's working
directory (its rootfs: ``<workdir>/zenoh/``), one set per generation of PX4's Zenoh module
(:mod:`bridge.px4.zenoh_keys`), which is told from the binary: a v1.17+ build declares
rmw_zenoh liveliness tokens (``@ros2_lv/``) and carries type hashes (``RIHS01_``).
Nothing of PX4 is built or changed here beyond copying these files.
"""

from __future__ import annotations

import shlex
import shutil
from dataclasses import dataclass
from pathlib import Path

from bridge.px4.airframe import AIRFRAME_NAME, OUT_DIR, ZENOH_GENERATIONS

MARKERS = (b"@ros2_lv/", b"RIHS01_")


class SetupError(ValueError):
    """The PX4 build is not one this can set up; the message says what is missing."""


def build_of(path: str | Path) -> Path:
    """The build directory (``build/px4_sitl_<cfg>``) of a build dir or its ``bin/px4``."""
    p = Path(path).resolve()
    build = p.parent.parent if p.is_file() else p
    if not (build / "bin" / "px4").is_file() or not (build / "etc" / "init.d-posix").is_dir():
        raise SetupError(
            f"{path}: not a PX4 SITL build (no bin/px4 and etc/init.d-posix there; "
            "give build/px4_sitl_zenoh or its bin/px4)"
        )
    return build


def zenoh_generation(build: Path) -> str:
    """'v1.17' when the binary speaks rmw_zenoh (tokens, type hashes), else '2025-07'."""
    data = (build / "bin" / "px4").read_bytes()
    return "v1.17" if all(m in data for m in MARKERS) else "2025-07"


def has_zenoh(build: Path) -> bool:
    return (build / "bin" / "px4-zenoh").exists()


@dataclass(frozen=True)
class Setup:
    build: Path
    generation: str
    airframe: Path
    rootfs: Path | None

    def px4_command(self, instance: int = 0, zenoh: bool = True) -> str:
        """PX4's SITL start, absolute paths (PX4 resolves ``-s`` against the rootfs)."""
        rootfs = self.rootfs or Path("WORKDIR")
        env = "PX4_SIM_MODEL=none_thex PX4_SIM_HOST_ADDR=127.0.0.1"
        if zenoh:
            env += " PX4_PARAM_ZENOH_ENABLE=1"
        return (
            f"{env} {shlex.quote(str(self.build / 'bin' / 'px4'))} -d -i {instance} -w "
            f"{shlex.quote(str(rootfs))} -s etc/init.d-posix/rcS "
            f"{shlex.quote(str(self.build / 'etc'))}"
        )


def install(
    build_path: str | Path,
    rootfs: str | Path | None = None,
    generation: str | None = None,
    locator: str | None = None,
) -> Setup:
    """Copy the airframe into the build, and the generation's CSVs (+ net.txt with
    ``locator``) into ``rootfs/zenoh/``."""
    build = build_of(build_path)
    gen = generation or zenoh_generation(build)
    if gen not in ZENOH_GENERATIONS:
        raise SetupError(f"--generation: one of {', '.join(ZENOH_GENERATIONS)}; got {gen!r}")
    dest = build / "etc" / "init.d-posix" / "airframes" / AIRFRAME_NAME
    shutil.copy(OUT_DIR / AIRFRAME_NAME, dest)
    root: Path | None = None
    if rootfs is not None:
        root = Path(rootfs).resolve()
        z = root / "zenoh"
        z.mkdir(parents=True, exist_ok=True)
        for name in ("pub.csv", "sub.csv", "net.txt"):
            shutil.copy(OUT_DIR / f"zenoh-{gen}" / name, z / name)
        if locator is not None:
            (z / "net.txt").write_text(f"client;{locator}\n")
    return Setup(build, gen, dest, root)


def main(build: str, rootfs: str | None, generation: str | None, locator: str | None) -> int:
    try:
        s = install(build, rootfs, generation, locator)
    except (SetupError, OSError) as exc:
        print(f"thex-sitl px4-setup: error: {exc}", flush=True)
        return 2
    zenoh = has_zenoh(s.build)
    print(f"PX4 build {s.build}: Zenoh module {'generation ' + s.generation if zenoh else 'absent'}")
    print(f"airframe  {s.airframe}")
    if s.rootfs is not None:
        print(
            f"zenoh     {s.rootfs / 'zenoh'}/{{pub.csv,sub.csv,net.txt}} "
            f"(sitl_models/px4/zenoh-{s.generation})"
        )
    print("start PX4 (after px4-sim, and the controller first for the Zenoh chain):")
    print(f"  {s.px4_command(zenoh=zenoh)}")
    if zenoh and s.generation == "2025-07":
        print("then, once it has booted (its posix rcS does not start zenoh):")
        print(f"  {shlex.quote(str(s.build / 'bin' / 'px4-zenoh'))} --instance 0 start")
    return 0
