"""Container entry point: run the command as the user who owns the checkout, so the results
written to the bind-mounted ``out/`` folder belong to that user whatever their uid.

``docker-compose.yml`` mounts the checkout's ``out/`` at ``/out`` and the compose file itself,
read-only, at ``$THEX_OWNER_REF``. Started as root (the image's default user), this entry point

1. picks the user: ``$THEX_UID[:$THEX_GID]`` when set, else the owner of ``$THEX_OWNER_REF``
   (the host user who cloned the checkout; under a rootless engine that user is root in the
   container and nothing changes), else the image's ``thex`` user (uid 1000);
2. hands the results folders to that user: ``/out`` itself when the engine created it (a fresh
   checkout has no ``out/``, so Docker creates it owned by root) and every root-owned entry under
   ``$THEX_OUT`` (left by an older image that wrote as root);
3. drops root (group 0 among the supplementary groups, gid, uid; groups added by the engine
   for a device stay) and executes the command.

Started as any other user (``docker run --user``, compose ``user:``, an engine that picks the
uid), it executes the command unchanged.

Before that, a ``thex-sitl plant|controller`` whose ``THEX_LEVEL`` or ``THEX_TASK`` is not one
it can fly stops with one line naming the variable (not the parser's usage text, once per
service). With ``THEX_FOLLOW=HOST`` (MAVProxy's service) the command runs as a child that ends,
exit 0, once HOST (the plant's service name) has stopped resolving on the compose network for
``THEX_FOLLOW_GRACE_S`` (3 s): the plant's end ends it, so a plain ``docker compose up`` ends
after the flight, and its own end never ends the others.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

IMAGE_UID = 1000  # the image's `thex` user (Dockerfile)


def target_ids(env: dict[str, str] | None = None) -> tuple[int, int]:
    """The (uid, gid) the command runs as; see the module docstring."""
    env = dict(os.environ) if env is None else env
    uid_s, gid_s = env.get("THEX_UID", ""), env.get("THEX_GID", "")
    if uid_s:
        uid = int(uid_s)
        return uid, int(gid_s) if gid_s else uid
    ref = env.get("THEX_OWNER_REF", "")
    if ref and os.path.exists(ref):
        st = os.stat(ref)
        return st.st_uid, int(gid_s) if gid_s else st.st_gid
    return IMAGE_UID, int(gid_s) if gid_s else IMAGE_UID


def hand_over(out_root: Path, out_dir: Path | None, uid: int, gid: int) -> list[Path]:
    """Give ``out_root`` (if root-owned) and every root-owned entry of ``out_dir`` to uid:gid;
    create ``out_dir`` for them. Returns the paths whose owner changed."""
    changed: list[Path] = []
    if uid == 0:
        return changed

    def own(p: Path) -> None:
        st = p.lstat()
        if st.st_uid == 0 and not p.is_symlink():
            os.chown(p, uid, gid)
            changed.append(p)

    if out_root.is_dir():
        own(out_root)
    if out_dir is not None and (out_dir == out_root or out_root in out_dir.parents):
        out_dir.mkdir(parents=True, exist_ok=True)
        for p in [out_dir, *out_dir.parents]:
            if p == out_root:
                break
            own(p)
        for dirpath, dirnames, filenames in os.walk(out_dir):
            for name in dirnames + filenames:
                own(Path(dirpath) / name)
    return changed


LEVELS = ("acc", "jerk")


def check_run_env(args: list[str], env: dict[str, str] | None = None) -> str | None:
    """The one-line error for a bad THEX_LEVEL / THEX_TASK of ``thex-sitl plant|controller``
    (None: fine, or another command)."""
    env = dict(os.environ) if env is None else env
    if len(args) < 2 or Path(args[0]).name != "thex-sitl" or args[1] not in ("plant", "controller"):
        return None
    level = env.get("THEX_LEVEL", "")
    if level and level not in LEVELS and "--level" not in args:
        return f"THEX_LEVEL={level!r}: the control level must be one of {', '.join(LEVELS)}"
    task = env.get("THEX_TASK", "")
    if task and "--task" not in args:
        from thex_sitl.sim.task import TaskError, load_task

        try:
            load_task(task)
        except TaskError as exc:
            return f"THEX_TASK={task!r}: {exc}"
    return None


def follow(args: list[str], host: str, grace_s: float) -> int:
    """Run ``args`` until it exits or ``host`` stops resolving for ``grace_s`` (after it did
    resolve once, or never within 30 s): then end it and return 0."""
    import signal
    import socket
    import subprocess
    import time

    child = subprocess.Popen(args)

    def forward(signum: int, _: object) -> None:
        child.send_signal(signum)

    signal.signal(signal.SIGTERM, forward)
    signal.signal(signal.SIGINT, forward)
    t0 = time.monotonic()
    seen, t_gone = False, None
    while child.poll() is None:
        try:
            socket.getaddrinfo(host, None)
            seen, t_gone = True, None
        except OSError:
            now = time.monotonic()
            t_gone = t_gone or now
            if (seen and now - t_gone >= grace_s) or (not seen and now - t0 > 30.0):
                print(f"thex-sitl entrypoint: {host} has gone: stopping {args[0]}", flush=True)
                child.terminate()
                try:
                    child.wait(timeout=10)
                except subprocess.TimeoutExpired:
                    child.kill()
                    child.wait()
                return 0
        time.sleep(0.5)
    return child.returncode


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    if not args:
        args = ["thex-sitl", "--help"]
    problem = check_run_env(args)
    if problem is not None:
        print(f"thex-sitl: error: {problem}", file=sys.stderr, flush=True)
        return 2
    if os.geteuid() == 0:
        uid, gid = target_ids()
        out = os.environ.get("THEX_OUT", "")
        hand_over(Path(os.environ.get("THEX_OUT_ROOT", "/out")), Path(out) if out else None, uid, gid)
        if uid != 0:
            # root's own group goes; groups the engine added (`group_add: [dialout]`, `docker
            # run --group-add`, for a serial device) stay
            os.setgroups(sorted({g for g in os.getgroups() if g != 0}))
            os.setgid(gid)
            os.setuid(uid)
            if not os.access(os.environ.get("HOME", "/"), os.W_OK):
                os.environ["HOME"] = "/tmp"  # root's home is not theirs; matplotlib, MAVProxy
    host = os.environ.get("THEX_FOLLOW", "")
    if host:
        return follow(args, host, float(os.environ.get("THEX_FOLLOW_GRACE_S", "3")))
    try:
        os.execvp(args[0], args)
    except OSError as exc:
        print(f"thex-sitl entrypoint: cannot run {args[0]!r}: {exc}", file=sys.stderr)
        return 127
    return 0  # not reached


if __name__ == "__main__":
    sys.exit(main())
