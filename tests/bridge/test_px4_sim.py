"""``px4-sim`` against a stand-in PX4 written to simulator_mavlink's protocol: a TCP client that
sends HEARTBEAT and SET_MESSAGE_INTERVAL(115, 5000 µs), then answers HIL_SENSOR with
HIL_ACTUATOR_CONTROLS (time_usec = PX4's clock = the sensor's time, lockstep flag) — every
sample, or, like a real PX4 whose rate loop is capped (IMU_GYRO_RATEMAX 400 Hz), only the samples
its rate loop runs on (docs/facts.md §11)."""

from __future__ import annotations

import itertools
import math
import select
import socket
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pytest
from bridge_helpers import Procs, cli

from bridge.mavlink import codec as C
from bridge.mavlink import dialect
from bridge.mavlink.link import free_port
from bridge.px4 import simulator as S
from bridge.px4.sensor_models import STALE_REPEAT_COUNT
from thex_sitl.sim.spec import RunSpec

DT_US = 1000  # the tasks run at 1 kHz


@dataclass
class StandIn:
    port: int
    u: list[float]
    mode: int = 1 | 128  # custom | armed
    flags: int = 1  # lockstep
    delay_every: int = 0  # hold back every n-th answer for delay_s
    delay_s: float = 0.03
    sensors: list[Any] = field(default_factory=list)
    others: list[Any] = field(default_factory=list)
    early: list[Any] = field(default_factory=list)  # HIL_SENSOR while an answer was held back
    before_hb: int = 0
    rate_loop_hz: float | None = None  # answer only samples >= 1/rate_loop_hz after the last answer

    def run(self, n: int, timeout_s: float = 20.0) -> None:
        d = dialect.load()
        mav = d.MAVLink(None, 1, 1)
        mav.robust_parsing = True
        deadline = time.monotonic() + 5.0
        while True:
            try:
                s = socket.create_connection(("127.0.0.1", self.port), timeout=1.0)
                break
            except OSError:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.02)
        s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        # PX4 connects, then its sender thread sends a HEARTBEAT: nothing may arrive before it
        r, _, _ = select.select([s], [], [], 0.3)
        self.before_hb = len(mav.parse_buffer(s.recv(65536)) or []) if r else 0
        # one write: were the interval request a segment of its own, a loaded machine could let
        # the simulator stream its first sample (without HIL_STATE_QUATERNION) in between
        s.sendall(
            d.MAVLink_heartbeat_message(2, 12, 0, 0, 0, 3).pack(mav)
            + d.MAVLink_command_long_message(0, 0, 511, 0, 115, 5000, 0, 0, 0, 0, 0).pack(mav)
        )
        end = time.monotonic() + timeout_s
        try:
            while len(self.sensors) < n and time.monotonic() < end:
                data = s.recv(65536)
                if not data:
                    break
                for m in mav.parse_buffer(data) or []:
                    if m.get_type() != "HIL_SENSOR":
                        self.others.append(m)
                        continue
                    self.sensors.append(m)
                    k = len(self.sensors)
                    if self.delay_every and k % self.delay_every == 0:
                        r, _, _ = select.select([s], [], [], self.delay_s)
                        if r:  # anything sent before our answer must not be a HIL_SENSOR
                            for e in mav.parse_buffer(s.recv(65536)) or []:
                                (self.early if e.get_type() == "HIL_SENSOR" else self.others).append(e)
                    if len(self.sensors) >= n:
                        continue  # keep the rest of this buffer (GPS/state of the last sample)
                    if self.rate_loop_hz is not None:
                        if m.time_usec - self.t_answer < 1e6 / self.rate_loop_hz - 1:
                            continue  # PX4's rate loop did not run on this sample: no answer
                        self.t_answer = m.time_usec
                    s.sendall(
                        d.MAVLink_hil_actuator_controls_message(
                            m.time_usec, [*self.u, *[0.0] * (16 - len(self.u))], self.mode, self.flags
                        ).pack(mav)
                    )
        finally:
            s.close()

    t_answer: int = -(10**9)

    def of(self, name: str) -> list[Any]:
        return [m for m in self.others if m.get_type() == name]


@pytest.fixture
def make_sim() -> Iterator[Any]:
    started: list[tuple[S.Px4Simulator, threading.Thread]] = []

    def make(task: str = "unconstrained", **kw: Any) -> S.Px4Simulator:
        port = free_port(socket.SOCK_STREAM)
        kw.setdefault("hil_noise", None)  # exact values; the noise has tests of its own
        opts = S.Px4SimOptions(port=port, ft="none", boot_period_s=0.5, quiet=True, **kw)
        sim = S.Px4Simulator(RunSpec(task=task), opts)
        th = threading.Thread(target=sim.run, daemon=True)
        th.start()
        started.append((sim, th))
        return sim

    yield make
    for sim, th in started:
        sim.running = False
        th.join(timeout=5)


def hover_u(sim: S.Px4Simulator) -> list[float]:
    return [float(w) / sim.omega_max for w in sim.sim.plant.state.omega_rad_s]


@pytest.mark.mavlink
def test_fields_units_and_groups(make_sim: Any) -> None:
    sim = make_sim()
    p0 = sim.sim.plant.state.p_W.copy()
    px4 = StandIn(sim.opts.port, hover_u(sim))
    px4.run(201)
    assert px4.before_hb == 0  # the simulator waits for PX4's first message
    sens = px4.sensors
    assert len(sens) == 201
    for k, m in enumerate(sens):
        assert m.id == 0 and m.time_usec == k * DT_US
        assert m.fields_updated & 0x3F == 0x3F  # accel 0x7 | gyro 0x38 every sample
        assert bool(m.fields_updated & 0x1C0) == (k % 10 == 0)  # mag 100 Hz, whole group
        assert m.fields_updated & 0x1C0 in (0, 0x1C0)
        assert m.fields_updated & 0x1A00 in (0, 0x1A00) and bool(m.fields_updated & 0x1A00) == (
            k % 20 == 0
        )  # baro 50 Hz: abs_pressure 0x200 | pressure_alt 0x800 | temp 0x1000
        # hover, level: specific force −g along body z (FRD), no rotation
        assert (m.xacc, m.yacc, m.zacc) == pytest.approx((0.0, 0.0, -9.81), abs=1e-4)
        assert (m.xgyro, m.ygyro, m.zgyro) == pytest.approx((0.0, 0.0, 0.0), abs=1e-6)
    m0 = sens[0]
    assert (m0.xmag, m0.ymag, m0.zmag) == pytest.approx(sim.opts.mag_ned_gauss, abs=1e-6)
    alt = sim.opts.home[2] + p0[2]  # W is z-up: altitude AMSL = home + z_W
    assert m0.abs_pressure == pytest.approx(1013.25 * (1 - 2.25577e-5 * alt) ** 5.25588, rel=1e-6)
    assert 900.0 < m0.abs_pressure < 1013.25  # hPa, not Pa
    assert m0.pressure_alt == pytest.approx(alt, abs=1e-3)
    assert m0.temperature == pytest.approx(15.0 - 0.0065 * alt, abs=1e-4)
    gps = px4.of("HIL_GPS")
    assert [g.time_usec for g in gps] == [0, 100_000, 200_000]  # 10 Hz
    g = gps[0]
    assert (g.fix_type, g.satellites_visible) == (3, 10) and 0 < g.eph < 100 and 0 < g.epv < 100
    assert g.lat == round(sim.opts.home[0] * 1e7) and g.lon == round(sim.opts.home[1] * 1e7)
    assert g.alt == round(alt * 1000) and (g.vn, g.ve, g.vd, g.vel) == (0, 0, 0, 0)
    st = px4.of("HIL_STATE_QUATERNION")  # requested at 5000 µs
    assert [s.time_usec for s in st] == list(range(0, 200_001, 5000))
    assert list(st[0].attitude_quaternion) == pytest.approx([1, 0, 0, 0])
    assert st[0].zacc == pytest.approx(-1000 * 9.81 / 9.80665, abs=1)  # mG, specific force FRD


@pytest.mark.mavlink
def test_lockstep_one_step_per_answer(make_sim: Any) -> None:
    sim = make_sim()
    px4 = StandIn(sim.opts.port, hover_u(sim), delay_every=25)
    px4.run(151)
    times = [m.time_usec for m in px4.sensors]
    assert np.all(np.diff(times) == DT_US)  # +dt per HIL_ACTUATOR_CONTROLS, exactly
    assert px4.early == []  # no HIL_SENSOR before the previous one was answered
    time.sleep(0.1)
    st = sim.stats
    assert st.lockstep is True and st.steps == st.actuators_received == 150
    assert st.sensors_sent == 151


@pytest.mark.mavlink
def test_hover_equilibrium_and_climb(make_sim: Any) -> None:
    sim = make_sim()
    p0 = sim.sim.plant.state.p_W.copy()
    u = hover_u(sim)
    StandIn(sim.opts.port, u).run(301)
    time.sleep(0.1)
    assert np.abs(sim.sim.plant.state.p_W - p0).max() < 1e-6  # float32 u: ~1e-8 m
    sim2 = make_sim()
    px4 = StandIn(sim2.opts.port, [1.05 * x for x in u])  # 10 % more thrust: climbs ~0.49 m/s²
    px4.run(501)
    time.sleep(0.1)
    dz = sim2.sim.plant.state.p_W[2] - p0[2]
    a_expect = 9.81 * (1.05**2 - 1.0)
    assert dz == pytest.approx(0.5 * a_expect * 0.5**2, rel=0.02)
    baro = [m for m in px4.sensors if m.fields_updated & 0x1A00]
    assert baro[-1].abs_pressure < baro[0].abs_pressure  # climbing: pressure falls
    assert baro[-1].pressure_alt - baro[0].pressure_alt == pytest.approx(dz, rel=0.05)
    vd = [g.vd for g in px4.of("HIL_GPS")]
    assert vd[0] == 0 and vd[-1] == pytest.approx(-100 * a_expect * 0.5, rel=0.05)  # cm/s at 0.5 s


@pytest.mark.mavlink
def test_disarmed_plant_is_frozen_while_time_runs(make_sim: Any) -> None:
    sim = make_sim()
    p0 = sim.sim.plant.state.p_W.copy()
    px4 = StandIn(sim.opts.port, [0.0] * 6, mode=1)  # not armed: motors off
    px4.run(101)
    assert px4.sensors[-1].time_usec == 100 * DT_US
    time.sleep(0.1)
    assert sim.stats.steps == 0 and np.array_equal(sim.sim.plant.state.p_W, p0)


def longest_repeat(values: list[Any]) -> int:
    """PX4 DataValidator's count: the longest run of exactly equal consecutive values."""
    best = run = 1
    for a, b in itertools.pairwise(values):
        run = run + 1 if a == b else 1
        best = max(best, run)
    return best


def sensor_groups(sens: list[Any]) -> dict[str, list[Any]]:
    return {
        "accel": [(m.xacc, m.yacc, m.zacc) for m in sens],
        "gyro": [(m.xgyro, m.ygyro, m.zgyro) for m in sens],
        "mag": [(m.xmag, m.ymag, m.zmag) for m in sens if m.fields_updated & 0x1C0],
        "baro": [m.abs_pressure for m in sens if m.fields_updated & 0x1A00],
    }


@pytest.mark.mavlink
def test_noise_free_sensors_go_stale_in_px4(make_sim: Any) -> None:
    """The failure a real PX4 showed: disarmed, the plant is frozen and noise-free sensors repeat
    exactly, which PX4's DataValidator flags STALE after 100 samples (then it will not arm)."""
    sim = make_sim()
    px4 = StandIn(sim.opts.port, [0.0] * 6, mode=1)
    px4.run(2001)  # 2 s: 200 mag, 100 baro samples
    groups = sensor_groups(px4.sensors)
    assert all(longest_repeat(v) >= STALE_REPEAT_COUNT for v in groups.values())


@pytest.mark.mavlink
def test_default_hil_noise_keeps_px4_sensors_alive(make_sim: Any) -> None:
    assert S.Px4SimOptions().hil_noise == S.HilNoise()  # on by default
    noise = S.HilNoise()
    sim = make_sim(hil_noise=noise)
    meas0 = sim.sim.meas
    px4 = StandIn(sim.opts.port, [0.0] * 6, mode=1)
    px4.run(2001)
    groups = sensor_groups(px4.sensors)
    assert all(longest_repeat(v) < 3 for v in groups.values())  # nothing PX4 would call stale
    acc = np.array(groups["accel"]) - np.array([0.0, 0.0, -9.81])
    gyro, mag = np.array(groups["gyro"]), np.array(groups["mag"]) - np.array(sim.opts.mag_ned_gauss)
    alt = np.array([m.pressure_alt for m in px4.sensors if m.fields_updated & 0x1A00])
    for got, sigma in (
        (acc, noise.accel_m_s2),
        (gyro, noise.gyro_rad_s),
        (mag, noise.mag_gauss),
        (alt - alt.mean(), noise.baro_alt_m),
    ):
        assert np.std(got) == pytest.approx(sigma, rel=0.2)  # float32 fields, ≥ 100 samples
    # what the controller sees (the core's measurement, thesis noise conditions) is untouched
    assert np.array_equal(sim.sim.meas.accel_B, meas0.accel_B)


@pytest.mark.mavlink
def test_same_seed_same_hil_noise(make_sim: Any) -> None:
    runs = []
    for seed in (5, 5, 6):
        port = free_port(socket.SOCK_STREAM)
        sim = S.Px4Simulator(
            RunSpec(task="unconstrained", seed=seed), S.Px4SimOptions(port=port, ft="none", quiet=True)
        )
        try:
            xacc = C.HOT_INDEX["HIL_SENSOR"]["xacc"]  # hot-path items: (name, wire values)
            runs.append([v[xacc] for name, v in sim.sensor_messages() if name == "HIL_SENSOR"])
        finally:
            sim.close()
    assert runs[0] == runs[1] and runs[0] != runs[2]


@pytest.mark.slow
@pytest.mark.mavlink
def test_no_deadlock_when_px4_skips_answers(make_sim: Any) -> None:
    """At the tasks' 1 kHz a real PX4 answers only the samples its 400 Hz rate loop runs on;
    px4-sim steps on after ``answer_timeout_s`` instead of waiting forever. At 250 Hz (the
    default) every sample is answered."""
    sim = make_sim(answer_timeout_s=0.02)  # 1 kHz (the task's rate)
    px4 = StandIn(sim.opts.port, hover_u(sim), rate_loop_hz=400.0)
    px4.run(120, timeout_s=20)
    assert len(px4.sensors) == 120
    assert np.all(np.diff([m.time_usec for m in px4.sensors]) == DT_US)
    assert sim.stats.skipped_answers > 40  # 3 of 5 samples unanswered
    sim250 = make_sim(rate_hz=250.0)
    px4 = StandIn(sim250.opts.port, hover_u(sim250), rate_loop_hz=400.0)
    px4.run(120)
    assert np.all(np.diff([m.time_usec for m in px4.sensors]) == 4000)
    assert sim250.stats.skipped_answers == 0


def test_pure_models() -> None:
    assert S.isa_pressure_hpa(0.0) == 1013.25
    assert S.isa_pressure_hpa(1000.0) == pytest.approx(898.75, abs=0.05)  # ISA table
    assert S.isa_temperature_c(1000.0) == pytest.approx(8.5)
    lat, lon, alt = S.geodetic((45.0, 10.0, 100.0), (111.32, 78.71, -5.0))
    assert lat - 45.0 == pytest.approx(1e-3, rel=2e-3)  # ~111.3 km per degree
    assert lon - 10.0 == pytest.approx(1e-3, rel=2e-3) and alt == 105.0
    c, s = math.cos(0.3), math.sin(0.3)  # yaw 0.6 rad in NED
    b = S.mag_body_frd((c, 0.0, 0.0, s), (0.2, 0.0, 0.4))
    assert b == pytest.approx((0.2 * math.cos(0.6), -0.2 * math.sin(0.6), 0.4))


@pytest.mark.mavlink
@pytest.mark.zenoh
@pytest.mark.slow
def test_px4_sim_process_with_ft_over_zenoh(procs: Procs, monkeypatch: pytest.MonkeyPatch) -> None:
    from bridge.zenoh import ft as zenoh_ft

    port, zport = free_port(socket.SOCK_STREAM), free_port(socket.SOCK_STREAM)
    monkeypatch.setenv("THEX_ZENOH_PORT", str(zport))  # Procs passes os.environ on
    plant = procs.start(
        cli(
            "px4-sim",
            "--task",
            "push-and-slide",
            "--port",
            str(port),
            "--max-steps",
            "199",
            "--boot-period",
            "0.5",
            "--keep-listening",
            "--quiet",
        )
    )
    deadline = time.monotonic() + 30
    while True:  # listening (the probe's disconnect is tolerated by --keep-listening)
        try:
            socket.create_connection(("127.0.0.1", port), timeout=0.5).close()
            break
        except OSError:
            assert time.monotonic() < deadline and plant.poll() is None
            time.sleep(0.1)
    sub = zenoh_ft.FtSubscriber()  # the FT publisher is up before the TCP listener
    try:
        time.sleep(0.5)
        px4 = StandIn(port, [0.5] * 6)
        px4.run(200, timeout_s=30)
        out, _ = plant.communicate(timeout=20)
        assert plant.returncode == 0, out
        assert len(px4.sensors) == 200
        # px4-sim's default rate is PX4's 250 Hz IMU rate, not the task's 1 kHz
        assert [m.time_usec for m in px4.sensors] == [k * 4000 for k in range(200)]
        time.sleep(0.2)
        got = []
        while not sub.queue.empty():
            got.append(sub.queue.get())
    finally:
        sub.close()
    assert len(got) >= 150  # one FT sample per HIL_SENSOR (Zenoh may drop the first few)
    assert all(t % 4000 == 0 for t, _ in got) and len(got[0][1]) == 6
    assert [t for t, _ in got] == sorted(t for t, _ in got)


@pytest.mark.mavlink
def test_mocap_sends_the_delayed_true_pose_as_vision_odometry(make_sim: Any) -> None:
    """--mocap: ODOMETRY (estimator VISION, local NED / body FRD) at its rate, after the
    HIL_SENSOR of the same time, carrying the true pose of ``delay_s`` before, σ² on the
    covariance diagonal; what PX4's simulator_mavlink turns into vehicle_visual_odometry."""
    from bridge.px4.sensor_models import MocapModel

    sim = make_sim(mocap=MocapModel(rate_hz=100.0, pos_m=0.0, att_rad=0.0, delay_s=0.02))
    px4 = StandIn(sim.opts.port, [1.05 * x for x in hover_u(sim)])  # climbing
    px4.run(301)
    odo, truth = px4.of("ODOMETRY"), {s.time_usec: s for s in px4.of("HIL_STATE_QUATERNION")}
    assert [o.time_usec for o in odo] == list(range(0, 300_001, 10_000))  # 100 Hz
    home_mm = round(sim.opts.home[2] * 1000)
    for o in odo[3:]:
        assert (o.frame_id, o.child_frame_id, o.estimator_type, o.quality) == (1, 12, 2, 100)
        past = truth[o.time_usec - 20_000]  # 20 ms before: the delay
        assert -o.z == pytest.approx((past.alt - home_mm) / 1000, abs=1.5e-3)  # NED down vs mm
        assert list(o.q) == pytest.approx(list(past.attitude_quaternion), abs=1e-6)
        assert math.isnan(o.vx) and math.isnan(o.rollspeed)  # not measured: PX4 ignores NaN
        assert o.pose_covariance[0] == o.pose_covariance[20] == 0.0
    assert -odo[-1].z > -odo[3].z + 0.01  # it climbed, and the mocap saw it


@pytest.mark.mavlink
def test_mocap_noise_is_seeded_and_of_its_sigma() -> None:
    from bridge.px4.sensor_models import MocapModel

    def xs(seed: int) -> list[float]:
        port = free_port(socket.SOCK_STREAM)
        sim = S.Px4Simulator(
            RunSpec(task="unconstrained", seed=seed),
            S.Px4SimOptions(port=port, ft="none", quiet=True, mocap=MocapModel()),
        )
        try:
            out = []
            for _ in range(2000):
                out += [
                    v[C.HOT_INDEX["ODOMETRY"]["x"]] for name, v in sim.sensor_messages() if name == "ODOMETRY"
                ]
                sim.k += sim.periods["mocap"]
            return out
        finally:
            sim.close()

    a, b, c = xs(4), xs(4), xs(5)
    assert a == b and a != c
    assert np.std(a) == pytest.approx(MocapModel().pos_m, rel=0.1)
    with pytest.raises(ValueError, match="RATE,POS,ATT"):
        MocapModel.parse("100,0.001")
    assert MocapModel.parse("50,0.001,0.01,0.005") == MocapModel(50.0, 0.001, 0.01, 0.005)
    assert MocapModel(delay_s=0.012).ekf2_params()["EKF2_EV_DELAY"] == "12"


def test_the_documented_mocap_parameters_are_the_ones_px4_sim_prints() -> None:
    import re
    from pathlib import Path

    from bridge.px4.sensor_models import MocapModel

    readme = (Path(__file__).parents[2] / "sitl_models" / "px4" / "README.md").read_text()
    documented = dict(re.findall(r"PX4_PARAM_(EKF2_\w+)=([\d.]+)", readme))
    assert documented == MocapModel().ekf2_params()


@pytest.mark.mavlink
def test_spawned_on_the_ground_it_rests_there_until_px4_lifts_it(make_sim: Any) -> None:
    """``--spawn ground``: the vehicle stands on the floor under the task's start, under physics
    from boot: disarmed it stays there (accelerometer: 1 g up, as PX4's land detector expects),
    armed with PX4's idle it does not fall through, and with full thrust it leaves the floor."""
    sim = make_sim(spawn="ground", exit_on_disconnect=False)
    z_rest = sim.sim.plant.resting_height_m()
    assert sim.sim.plant.state.p_W[2] == pytest.approx(z_rest)
    px4 = StandIn(sim.opts.port, [0.0] * 6, mode=1)  # disarmed: motors off
    px4.run(200)
    st = sim.sim.plant.state
    assert sim.stats.steps > 150  # the disarmed plant steps (no stand)
    assert st.p_W[2] == pytest.approx(z_rest, abs=2e-4) and np.abs(st.v_W).max() < 1e-3
    a = px4.sensors[-1]
    assert (a.xacc, a.yacc, a.zacc) == pytest.approx((0.0, 0.0, -9.81), abs=0.02)  # FRD, 1 g up
    idle = StandIn(sim.opts.port, [0.05] * 6, mode=129)  # armed, PX4's idle outputs
    idle.run(200)
    assert sim.sim.plant.state.p_W[2] > z_rest - 1e-3  # on the floor, not through it
    full = StandIn(sim.opts.port, [0.9] * 6, mode=129)
    full.run(100)
    assert sim.sim.plant.state.p_W[2] > z_rest + 0.05  # lifted off


def test_the_ground_must_be_below_the_task_start() -> None:
    with pytest.raises(ValueError, match="above the task's start"):
        S.Px4Simulator(
            RunSpec(task="unconstrained"), S.Px4SimOptions(port=free_port(socket.SOCK_STREAM), ground_z_m=1.5)
        )
    with pytest.raises(ValueError, match="needs a ground"):
        S.Px4Simulator(
            RunSpec(task="unconstrained"),
            S.Px4SimOptions(port=free_port(socket.SOCK_STREAM), ground_z_m=None, spawn="ground"),
        )
