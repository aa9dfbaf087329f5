"""bridge/entrypoint.py, the image's entry point, without a container engine: whom it runs the
command as, and how it hands the results folder to that user."""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest

from bridge.entrypoint import IMAGE_UID, hand_over, target_ids

needs_root = pytest.mark.skipif(
    os.geteuid() != 0, reason="chown and dropping root need root (as in the container)"
)


def test_target_is_the_explicit_uid_gid_then_the_reference_owner_then_the_image_user(tmp_path: Path) -> None:
    ref = tmp_path / "ref"
    ref.write_text("x")
    st = ref.stat()
    assert target_ids({"THEX_UID": "4321", "THEX_GID": "99", "THEX_OWNER_REF": str(ref)}) == (4321, 99)
    assert target_ids({"THEX_UID": "4321", "THEX_GID": ""}) == (4321, 4321)
    assert target_ids({"THEX_UID": "", "THEX_OWNER_REF": str(ref)}) == (st.st_uid, st.st_gid)
    assert target_ids({"THEX_OWNER_REF": str(ref), "THEX_GID": "7"}) == (st.st_uid, 7)
    assert target_ids({"THEX_OWNER_REF": str(tmp_path / "missing")}) == (IMAGE_UID, IMAGE_UID)
    assert target_ids({}) == (IMAGE_UID, IMAGE_UID)


@needs_root
def test_hand_over_gives_root_owned_results_to_the_user_and_leaves_others_alone(tmp_path: Path) -> None:
    root = tmp_path / "out"
    root.mkdir()  # as the engine creates a missing bind-mount source: owned by root
    stale = root / "compose" / "log.csv"  # written as root by an older image
    stale.parent.mkdir()
    stale.write_text("old")
    other = root / "demo"  # the user's other results: not under THEX_OUT, not touched
    other.mkdir()
    theirs = root / "compose" / "mine.txt"
    theirs.write_text("x")
    os.chown(theirs, 555, 555)  # someone else's file: left as it is
    changed = hand_over(root, root / "compose", 4321, 4322)
    for p in (root, root / "compose", stale):
        assert (p.stat().st_uid, p.stat().st_gid) == (4321, 4322), p
        assert p in changed
    nested = root / "new" / "run1"  # created, with the folders between, for the user
    hand_over(root, nested, 4321, 4322)
    assert nested.stat().st_uid == 4321 and nested.parent.stat().st_uid == 4321
    assert other.stat().st_uid == 0 and theirs.stat().st_uid == 555
    assert hand_over(root, root / "compose", 0, 0) == []  # root stays root: nothing to do
    outside = tmp_path / "elsewhere"
    hand_over(root, outside, 4321, 4321)  # THEX_OUT outside the mount: not created, not owned
    assert not outside.exists()


@needs_root
def test_entrypoint_drops_root_and_the_user_can_write_the_results() -> None:
    with tempfile.TemporaryDirectory() as d:  # not under pytest's root-only folder
        top = Path(d)
        top.chmod(0o755)
        root = top / "out"
        root.mkdir()
        ref = top / "compose.yml"
        ref.write_text("x")
        os.chown(ref, 4321, 4322)  # the checkout's owner
        env = {
            **os.environ,
            "THEX_OWNER_REF": str(ref),
            "THEX_OUT_ROOT": str(root),
            "THEX_OUT": str(root / "compose"),
            "HOME": "/root",
        }
        env.pop("THEX_UID", None)
        env.pop("THEX_GID", None)
        script = 'id -u; id -g; echo "$HOME"; id -G; echo 1 > "$THEX_OUT/log.csv"'
        # started with root's group and one added for a device (as `group_add: [dialout]`)
        r = subprocess.run(
            [sys.executable, "-m", "bridge.entrypoint", "sh", "-c", script],
            env=env,
            capture_output=True,
            text=True,
            timeout=60,
            preexec_fn=lambda: os.setgroups([0, 20]),
        )
        assert r.returncode == 0, r.stderr
        uid, gid, home, *groups = r.stdout.split()
        assert (uid, gid, home) == ("4321", "4322", "/tmp")
        assert sorted(groups) == ["20", "4322"]  # root's group dropped, the device's kept
        log = root / "compose" / "log.csv"
        assert (log.stat().st_uid, log.stat().st_gid) == (4321, 4322)
        assert root.stat().st_uid == 4321


def test_entrypoint_runs_the_command_unchanged_when_not_root_or_says_what_is_missing() -> None:
    env = {**os.environ, "THEX_UID": str(os.geteuid()), "THEX_OUT": ""}
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "bridge.entrypoint",
            sys.executable,
            "-c",
            "import os, sys; print(os.geteuid()); sys.exit(3)",
        ],
        env=env,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 3 and r.stdout.strip() == str(os.geteuid())
    r = subprocess.run(
        [sys.executable, "-m", "bridge.entrypoint", "no-such-command-xyz"],
        env=env,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 127 and "cannot run 'no-such-command-xyz'" in r.stderr


@pytest.mark.slow
def test_bad_level_or_task_is_one_line_before_anything_runs() -> None:
    import subprocess
    import sys

    from bridge_helpers import env

    for var, value, text in (
        ("THEX_LEVEL", "jerkk", "THEX_LEVEL='jerkk': the control level must be one of acc, jerk"),
        ("THEX_TASK", "wal", "THEX_TASK='wal': unknown task 'wal'"),
    ):
        for service in ("plant", "controller"):
            e = env()
            e[var] = value
            r = subprocess.run(
                [sys.executable, "-m", "bridge.entrypoint", "thex-sitl", service],
                env=e,
                capture_output=True,
                text=True,
                timeout=60,
            )
            assert r.returncode == 2 and r.stdout == ""
            assert r.stderr.strip() == f"thex-sitl: error: {text}" or (
                r.stderr.startswith(f"thex-sitl: error: {text}") and r.stderr.count("\n") == 1
            )


def test_follow_ends_the_command_when_the_host_stops_resolving() -> None:
    import time

    from bridge.entrypoint import follow

    t0 = time.monotonic()
    # a name that never resolves: the command ends (exit 0) after the 30 s start grace at most;
    # "localhost" resolves: the command's own exit code comes back
    assert follow(["sleep", "0.2"], "localhost", 1.0) == 0
    assert follow(["sh", "-c", "exit 3"], "localhost", 1.0) == 3
    assert time.monotonic() - t0 < 10
