"""Semantic fuzz, the long run: ≥ 10⁴ well-formed hostile frames per receiver (hypothesis, the
strategies of tests/bridge/hostile_frames.py) at the plant's GCS link and at the controller's
autopilot link, during a lockstep SITL flight paced to real time on loopback.

Prints the frames sent by kind, the plant's refusals by reason, both exit codes, and whether
the flight's metrics equal the undisturbed run (the in-process codec loop of the same seed).

    python benchmarks/semantic_fuzz.py [--frames 10000] [--duration 150]
"""

from __future__ import annotations

import argparse
import json
import socket
import subprocess
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "tests" / "bridge")]

from bridge_helpers import TIMING_METRICS, cli, env, wait_event  # noqa: E402
from hostile_frames import GCS, PLANT, controller_frame, plant_frame  # noqa: E402
from hypothesis import HealthCheck, Phase, given, settings  # noqa: E402

from bridge.loop import run_wire  # noqa: E402
from bridge.mavlink import dialect  # noqa: E402
from bridge.mavlink.link import free_port  # noqa: E402
from bridge.mavlink.record import read_events  # noqa: E402
from thex_sitl.sim.spec import RunSpec  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=10_000, help="per receiver")
    ap.add_argument("--duration", type=float, default=150.0, help="simulated (= wall) seconds")
    ap.add_argument("--task", default="unconstrained")
    a = ap.parse_args()
    spec = RunSpec(task=a.task, level="jerk", duration_s=a.duration, seed=2)
    tmp = Path(tempfile.mkdtemp(prefix="semantic_fuzz_"))
    p1, p2, p3, p4 = (free_port() for _ in range(4))
    kw = {"env": env(), "cwd": ROOT, "text": True, "stdout": subprocess.PIPE, "stderr": subprocess.STDOUT}
    plant = subprocess.Popen(
        cli(
            "plant",
            "--link",
            f"udp:127.0.0.1:{p1}:{p2}",
            "--link",
            f"udp:127.0.0.1:{p3}:{p4}",
            "--quiet",
            "--task",
            a.task,
            "--seed",
            "2",
            "--exit-after-flight",
            "--real-time",
            "--events",
            str(tmp / "plant.events.jsonl"),
        ),
        **kw,
    )
    ctrl = subprocess.Popen(
        cli(
            "controller",
            "--connect",
            f"udp:127.0.0.1:{p2}",
            "--quiet",
            "--task",
            a.task,
            "--seed",
            "2",
            "--duration",
            str(a.duration),
            "--no-plots",
            "--out",
            str(tmp),
        ),
        **kw,
    )
    ev_path = tmp / "plant.events.jsonl"
    if wait_event(ev_path, "arm", 120.0, armed=True) is None:
        print("the flight did not start")
        return 1
    d = dialect.load()
    mav = {"gcs": d.MAVLink(None, *GCS), "plant": d.MAVLink(None, *PLANT), "foreign": d.MAVLink(None, *GCS)}
    to_plant = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    to_plant.bind(("127.0.0.1", p4))
    to_ctrl = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    to_ctrl.bind(("127.0.0.1", 0))
    for s in (to_plant, to_ctrl):
        s.setblocking(False)
    sent: Counter[str] = Counter()
    ended_early = []

    def drain() -> None:
        for s in (to_plant, to_ctrl):
            try:
                while True:
                    s.recv(65536)
            except BlockingIOError:
                pass

    def out(sock: socket.socket, port: int, m: object, msg: object) -> None:
        try:
            sock.sendto(bytes(msg.pack(m)), ("127.0.0.1", port))  # type: ignore[attr-defined]
        except BlockingIOError:
            time.sleep(0.001)
        drain()
        time.sleep(0.0005)

    common = settings(
        max_examples=a.frames,
        deadline=None,
        database=None,
        phases=[Phase.generate],
        suppress_health_check=list(HealthCheck),
    )

    @common
    @given(frame=plant_frame(d))
    def fuzz_plant(frame: tuple[str, object]) -> None:
        if plant.poll() is not None or ctrl.poll() is not None:
            ended_early.append("plant fuzz")
            return
        out(to_plant, p3, mav["gcs"], frame[1])
        sent["plant " + frame[0]] += 1

    @common
    @given(frame=controller_frame(d))
    def fuzz_controller(frame: tuple[tuple[int, int], str, object]) -> None:
        if plant.poll() is not None or ctrl.poll() is not None:
            ended_early.append("controller fuzz")
            return
        ids, kind, msg = frame
        out(to_ctrl, p2, mav["plant" if ids == PLANT else "foreign"], msg)
        sent["controller " + kind] += 1

    t0 = time.monotonic()
    fuzz_plant()
    t1 = time.monotonic()
    fuzz_controller()
    t2 = time.monotonic()
    c_out, _ = ctrl.communicate(timeout=a.duration + 300)
    p_out, _ = plant.communicate(timeout=30)
    ev = read_events(ev_path)
    stats = ev[-1] if ev and ev[-1]["ev"] == "stats" else {}
    from_gcs = [e for e in ev if e["ev"] == "reject" and e.get("src") == list(GCS)]
    n_plant = sum(v for k, v in sent.items() if k.startswith("plant "))
    n_ctrl = sum(v for k, v in sent.items() if k.startswith("controller "))
    print(f"plant: {n_plant} frames in {t1 - t0:.1f} s; controller: {n_ctrl} in {t2 - t1:.1f} s")
    print("sent by kind:", json.dumps(dict(sorted(sent.items()))))
    print("plant refusals by reason:", json.dumps(dict(Counter(e["reason"] for e in from_gcs))))
    if stats:
        gcs_rx = stats["links"][1]["rx_msgs"]
        print(
            f"plant GCS link: {gcs_rx} frames received, {len(from_gcs)} refused "
            f"({'every one' if gcs_rx == len(from_gcs) else 'NOT every one'}); "
            f"STATUSTEXTs dropped by the rate limit {stats.get('refusal_texts_dropped')}"
        )
    print(
        f"exit codes: controller {ctrl.returncode}, plant {plant.returncode}; "
        f"tracebacks: {('Traceback' in c_out + p_out)}"
    )
    if ended_early:
        print(f"the flight ended before the fuzz ({ended_early[0]}): raise --duration")
    got = json.loads((tmp / "metrics.json").read_text())["metrics"] if (tmp / "metrics.json").exists() else {}
    ref = run_wire(spec, codec=True).metrics.to_dict()
    diff = [
        k
        for k, v in ref.items()
        if k not in TIMING_METRICS
        and (
            k not in got
            or (got[k] != v and not (isinstance(v, float) and abs(got[k] - v) <= 1e-9 * max(abs(v), 1e-300)))
        )
    ]
    print(
        "flight metrics equal to the undisturbed run:",
        "yes" if got and not diff else f"NO ({diff or 'no metrics'})",
    )
    print(f"records in {tmp}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
