"""Zenoh access control: a peer outside the ACL cannot publish FT samples the controller accepts.

The controller-side subscriber (:class:`bridge.zenoh.ft.FtSubscriber`) runs the shipped example
``bridge/zenoh/zenoh_deployment.json5`` with only its listen endpoint (loopback, a free port) and its
user/password dictionary path replaced: user/password authentication on every session plus an
ACL (default deny) that lets only user ``ft_node`` put on ``rt/thex/ft/**``. Publishers are the
real :class:`bridge.zenoh.ft.FtPublisher` built from ``zenoh_deployment_ft_node.json5`` with
the endpoint (and credentials) replaced. On loopback the subject that identifies a peer is its
authenticated username (every peer shares the ``lo`` interface, so ``interfaces`` cannot tell
them apart). A control run without the ACL shows that the denied peer's samples *would* arrive.
"""

from __future__ import annotations

import socket
import time
from pathlib import Path
from typing import Any

import pytest

from bridge.mavlink.link import free_port
from bridge.zenoh import ft as zenoh_ft

pytestmark = pytest.mark.zenoh

BRIDGE = Path(zenoh_ft.__file__).parent
GOOD = (1.0, 2.0, 3.0, 0.1, 0.2, 0.3)


def _controller_config(tmp_path: Path, port: int, acl: bool) -> str:
    import zenoh

    users = tmp_path / "users.txt"
    users.write_text("ft_node:ft-secret\nguest:guest-secret\n")
    cfg = zenoh.Config.from_file(str(BRIDGE / "zenoh_deployment.json5"))
    cfg.insert_json5("listen/endpoints", f'["tcp/127.0.0.1:{port}"]')
    cfg.insert_json5("transport/auth/usrpwd/dictionary_file", f'"{users}"')
    if not acl:
        cfg.insert_json5("access_control/enabled", "false")
    path = tmp_path / f"controller_{'acl' if acl else 'open'}.json"
    path.write_text(str(cfg))  # the config as JSON (what Config.from_file reads back)
    return str(path)


def _publisher_config(tmp_path: Path, port: int, name: str, cred: tuple[str, str] | None) -> str:
    import zenoh

    # no credentials: the plain loopback peer config (no transport/auth block at all)
    base = "zenoh_loopback.json5" if cred is None else "zenoh_deployment_ft_node.json5"
    cfg = zenoh.Config.from_file(str(BRIDGE / base))
    cfg.insert_json5("connect/endpoints", f'["tcp/127.0.0.1:{port}"]')
    if cred is not None:
        cfg.insert_json5("transport/auth/usrpwd", f'{{"user": "{cred[0]}", "password": "{cred[1]}"}}')
    path = tmp_path / f"pub_{name}.json"
    path.write_text(str(cfg))
    return str(path)


def _drain(sub: zenoh_ft.FtSubscriber) -> list[tuple[float, ...]]:
    out = []
    while not sub.queue.empty():
        out.append(tuple(sub.queue.get_nowait()[1]))
    return out


_CLOCK = [100.0]  # sample times keep increasing across calls (the subscriber refuses stale ones)


def _deliver(
    sub: zenoh_ft.FtSubscriber,
    pub: zenoh_ft.FtPublisher,
    ft: tuple[float, ...],
    n: int = 40,
    settle_s: float = 0.3,
) -> int:
    """Publish ``n`` samples of value ``ft`` over ~0.4 s; how many of them the subscriber got."""
    for _ in range(n):
        _CLOCK[0] += 1e-3
        pub.publish(_CLOCK[0], ft)
        time.sleep(0.01)
    time.sleep(settle_s)
    return sum(1 for x in _drain(sub) if x == ft)


def _session_peers(pub: zenoh_ft.FtPublisher) -> int:
    return len(list(pub.session.info.peers_zid()))


def _wait_peer(pub: zenoh_ft.FtPublisher, timeout_s: float = 3.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if _session_peers(pub):
            return True
        time.sleep(0.05)
    return False


def _wait(cond: Any, timeout_s: float = 3.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(0.05)
    return bool(cond())


ROGUES: dict[str, tuple[str, str] | None] = {
    "authenticated_user_outside_acl": ("guest", "guest-secret"),
    "wrong_password": ("ft_node", "not-the-secret"),
    "no_credentials": None,
}


@pytest.mark.slow
def test_peer_outside_acl_cannot_publish_ft_samples_the_controller_accepts(tmp_path: Path) -> None:
    port = free_port(socket.SOCK_STREAM)
    sub = zenoh_ft.FtSubscriber(_controller_config(tmp_path, port, acl=True))
    pubs: list[Any] = []
    try:
        legit = zenoh_ft.FtPublisher(_publisher_config(tmp_path, port, "ft_node", ("ft_node", "ft-secret")))
        pubs.append(legit)
        assert _wait_peer(legit)
        # the legitimate FT node authenticates and its samples arrive (after the subscriber's
        # declaration has propagated: poll, bounded)
        deadline = time.monotonic() + 5.0
        got = 0
        while got == 0 and time.monotonic() < deadline:
            got = _deliver(sub, legit, GOOD, n=5, settle_s=0.1)
        assert got > 0
        assert _deliver(sub, legit, GOOD) == 40
        legit_zid = str(legit.session.zid())
        # the FT node's liveliness token passes the ACL: the controller knows its one publisher
        assert _wait(lambda: legit_zid in sub.announced)
        assert sub.publishers() == [legit_zid] and sub.take_warnings() == []
        for i, (name, cred) in enumerate(ROGUES.items()):
            rogue = zenoh_ft.FtPublisher(_publisher_config(tmp_path, port, name, cred))
            pubs.append(rogue)
            bad = (99.0 + i,) * 6
            connected = _wait_peer(rogue, 1.5)
            # an authenticated guest gets a session but the ACL drops its puts; bad or missing
            # credentials get no session at all
            assert connected is (name == "authenticated_user_outside_acl"), name
            assert _deliver(sub, rogue, bad) == 0, name
            # while the rogue is connected, the legitimate stream is unaffected
            assert _deliver(sub, legit, GOOD) == 40, name
            # and the ACL also drops the rogue's token: still one publisher, no warning
            assert sub.publishers() == [legit_zid] and sub.take_warnings() == [], name
        assert sum(sub.gate.counters()["rejected"].values()) == 0
    finally:
        for p in pubs:
            p.close()
        sub.close()


@pytest.mark.slow
def test_control_without_acl_the_guest_would_get_through(tmp_path: Path) -> None:
    """Same listener, access_control disabled: the authenticated guest's samples arrive, so the
    test above passes because of the ACL, not because the guest's samples cannot arrive."""
    port = free_port(socket.SOCK_STREAM)
    sub = zenoh_ft.FtSubscriber(_controller_config(tmp_path, port, acl=False))
    pubs: list[Any] = []
    try:
        guest = zenoh_ft.FtPublisher(_publisher_config(tmp_path, port, "guest", ("guest", "guest-secret")))
        pubs.append(guest)
        assert _wait_peer(guest)
        deadline = time.monotonic() + 5.0
        got = 0
        bad = (99.0,) * 6
        while got == 0 and time.monotonic() < deadline:
            got = _deliver(sub, guest, bad, n=5, settle_s=0.1)
        assert got > 0
        guest_zid = str(guest.session.zid())
        assert _wait(lambda: guest_zid in sub.announced)
        # still, without credentials there is no session (authentication alone refuses it)
        anon = zenoh_ft.FtPublisher(_publisher_config(tmp_path, port, "anon", None))
        pubs.append(anon)
        assert not _wait_peer(anon, 1.0)
    finally:
        for p in pubs:
            p.close()
        sub.close()
