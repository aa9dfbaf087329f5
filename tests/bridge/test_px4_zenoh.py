"""Real Zenoh sessions on loopback (UDP, as PX4 should use): the controller's PX4 sink/source,
byte for byte, the controller-node dispatch, and a short closed loop through a stand-in PX4."""

from __future__ import annotations

import math
import queue
import socket
import struct
import time
from typing import Any

import numpy as np
import pytest

from bridge.loop import ControllerSide, SimSide
from bridge.mavlink import codec as C
from bridge.mavlink.link import free_port
from bridge.px4 import cdr
from bridge.px4 import payloads as P
from bridge.px4 import zenoh_px4 as Z
from thex_sitl.sim.runner import run
from thex_sitl.sim.spec import RunSpec


def _locator() -> str:
    return f"udp/127.0.0.1:{free_port(socket.SOCK_DGRAM)}"


def _collect(session: Any, key: str) -> queue.Queue[bytes]:
    q: queue.Queue[bytes] = queue.Queue()
    session.declare_subscriber(key, lambda s: q.put(bytes(s.payload.to_bytes())))
    return q


@pytest.mark.zenoh
def test_sink_bytes_on_the_wire() -> None:
    loc = _locator()
    ctrl = Z.open_session(loc, "listen")
    px4 = Z.open_session(loc, "connect")  # PX4's zenoh-pico is the client
    try:
        qm, qo = _collect(px4, "rt/fmu/in/actuator_motors"), _collect(px4, "rt/fmu/in/offboard_control_mode")
        sink = Z.Px4MotorSink(ctrl, 700.0)
        time.sleep(0.5)
        omega = [350.0, 700.0, 0.0, 1400.0, 70.0, 7.0]
        sink.send(omega, 123_456)
        m, o = qm.get(timeout=5), qo.get(timeout=5)
        u = [0.5, 1.0, 0.0, 1.0, 0.1, 0.01]
        want = bytearray(4 + 68)
        want[:4] = b"\x00\x01\x00\x00"
        struct.pack_into("<QQH", want, 4, 123_456, 123_456, 0)
        struct.pack_into("<12f", want, 4 + 20, *u, *[math.nan] * 6)
        assert m == bytes(want)
        assert o == b"\x00\x01\x00\x00" + struct.pack("<Q", 123_456) + bytes(6) + b"\x01"
    finally:
        ctrl.close()
        px4.close()


@pytest.mark.zenoh
def test_controller_node_dispatch() -> None:
    from bridge.controller.node import ControllerNode, ControllerOptions

    loc = _locator()
    spec = RunSpec(task="unconstrained")
    opts = ControllerOptions(
        url=f"udp:127.0.0.1:{free_port()}",
        commands="px4-zenoh",
        telemetry="px4-zenoh",
        px4_locator=loc,
        quiet=True,
        px4_keys="plain",  # a setpoint goes out before PX4 has shown its scheme
    )
    node = ControllerNode(spec, opts)
    px4 = Z.open_session(loc, "connect")
    try:
        qm = _collect(px4, "rt/fmu/in/actuator_motors")
        qt = _collect(px4, "rt/fmu/in/vehicle_thrust_setpoint")
        pub_imu = px4.declare_publisher("rt/fmu/out/sensor_combined")
        pub_odo = px4.declare_publisher("rt/fmu/out/vehicle_odometry")
        time.sleep(0.5)
        wmax = node.side.params.omega_max_rad_s
        node.plant.send_setpoint(None, np.full(6, 0.25 * wmax), 1, 42)
        got = cdr.ACTUATOR_MOTORS.decode(qm.get(timeout=5))
        assert got["control"][:6] == pytest.approx([0.25] * 6) and node.plant.ep.stats.tx_msgs == 0
        # the land detector's input: collective −mean(u) along body z (no landing in flight)
        assert cdr.VEHICLE_THRUST_SETPOINT.decode(qt.get(timeout=5))["xyz"] == pytest.approx(
            (0.0, 0.0, -0.25)
        )
        # PX4 telemetry → the node's measurement (core frames), commanded ω as speeds
        pub_odo.put(P.encode_odometry(9000, (1.0, 2.0, 3.0), (0.1, 0.0, 0.0), (1, 0, 0, 0), (0, 0, 0)))
        time.sleep(0.05)
        pub_imu.put(P.encode_sensor_combined(10_000, (0.0, 0.0, 9.81), (0.0, 0.1, 0.0)))
        assert node.plant.wait_sample(-1, 5.0)
        meas = node.plant.tel.measurement()
        # PX4's local frame starts at the task's start position (0, 0, 1): W = local + origin;
        # the odometry of 1 ms before the IMU sample is carried forward at v (hovering: a = 0)
        assert meas.t_s == pytest.approx(0.01)
        assert meas.p_W == pytest.approx([1.0 + 0.1 * 0.001, 2.0, 4.0], abs=1e-7)
        assert meas.v_W == pytest.approx([0.1, 0, 0], abs=1e-7)
        assert meas.gyro_B == pytest.approx([0, 0.1, 0]) and meas.accel_B[2] == pytest.approx(9.81)
        assert meas.omega_rad_s == pytest.approx([0.25 * wmax] * 6)
    finally:
        node.plant.close()
        px4.close()


@pytest.mark.mavlink
@pytest.mark.zenoh
@pytest.mark.slow
def test_closed_loop_through_a_standin_px4() -> None:
    """Controller → actuator_motors over Zenoh → stand-in PX4 (u → ω, core plant) →
    vehicle_odometry + sensor_combined over Zenoh → controller, lockstep, 0.4 s at 1 kHz."""
    spec = RunSpec(task="unconstrained", duration_s=0.4, seed=1)
    loc = _locator()
    side = ControllerSide(spec)
    p = side.params
    io = Z.Px4Io(p.omega_max_rad_s, np.zeros(6), True, True, loc)
    px4 = Z.open_session(loc, "connect")
    sim = SimSide(spec)
    try:
        io.omega_last = list(sim.plant.state.omega_rad_s)
        cmds = _collect(px4, "rt/fmu/in/actuator_motors")
        pub_imu = px4.declare_publisher("rt/fmu/out/sensor_combined")
        pub_att = px4.declare_publisher("rt/fmu/out/vehicle_attitude")
        pub_odo = px4.declare_publisher("rt/fmu/out/vehicle_odometry")
        time.sleep(0.5)

        def publish() -> None:  # PX4's order per IMU sample: sensors, EKF2 attitude, odometry
            m, st = sim.meas, sim.plant.state
            t = C.usec(m.t_s)
            pub_imu.put(P.encode_sensor_combined(t, m.accel_B, m.gyro_B, 1000))
            pub_att.put(
                cdr.VEHICLE_ATTITUDE.encode(
                    {"timestamp": t, "timestamp_sample": t, "q": C.q_wb_to_ned_frd(m.q_WB)}
                )
            )
            pub_odo.put(P.encode_odometry(t, m.p_W, m.v_W, m.q_WB, st.w_B))

        tel = C.Telemetry()

        def sample(after: int) -> Any:
            deadline = time.monotonic() + 5
            while not (io.pump(tel) and tel.imu_usec > after):
                assert time.monotonic() < deadline, "telemetry lost"
                time.sleep(0.0001)
            return tel.measurement(use_ft=False)

        # EKF2 had an estimate before the first IMU sample of the flight (the node waits for one)
        m0 = sim.meas
        io.odoms.append(
            P.OdomSample(-1, tuple(m0.p_W), tuple(m0.v_W), tuple(m0.q_WB), tuple(sim.plant.state.w_B))
        )
        publish()
        meas = sample(-1)
        side.reset(meas)
        for k in range(side.n):
            cmd = side.step(k, meas, None)
            io.send(cmd.omega_rad_s, C.usec(meas.t_s))
            m = cdr.ACTUATOR_MOTORS.decode(cmds.get(timeout=5))
            sim.step(P.omega_from_controls(m["control"], p.omega_min_rad_s, p.omega_max_rad_s))
            publish()
            meas = sample(C.usec(meas.t_s))
        res = side.result()
    finally:
        io.close()
        px4.close()
    ref = run(spec)
    assert res.log.t_s[-1] == pytest.approx(ref.log.t_s[-1])
    # same controller, same plant; the float32 wire and the sample rule differ: the odometry of
    # a sample is the previous one (EKF2 may publish t_k's after the controller has answered)
    assert res.log.p_W == pytest.approx(ref.log.p_W, abs=1e-4)
    assert res.log.omega_cmd == pytest.approx(ref.log.omega_cmd, rel=1e-3, abs=0.5)
    assert io.superseded == 0 and io.attitude_late == 0


@pytest.mark.zenoh
def test_an_attitude_one_sample_behind_completes_the_sample_carried_forward() -> None:
    """A real PX4 v1.17 whose EKF2 fell one sample behind (its log: vehicle_attitude published at
    t with timestamp_sample t - 4 ms) publishes t's attitude only after the next HIL_SENSOR, which
    in a lockstep chain waits for our answer to t: the sample completes with the attitude PX4
    published at t, carried forward with the gyro, instead of waiting for one that cannot come.
    The attitude of the sample's own time is preferred when it is there."""
    from thex_sitl.control.supervisor_overrides import integrate_quat

    io = Z.Px4Io(1000.0, np.zeros(6), False, True, _locator())
    try:
        q0 = (1.0, 0.0, 0.0, 0.0)
        gyro = (0.0, 0.0, 0.5)  # rad/s yaw: 2 mrad over the 4 ms
        io.source.queue.put(("vehicle_attitude", P.AttitudeSample(4000, 8000, q0)))
        io.source.queue.put(("sensor_combined", P.ImuSample(8000, (0.0, 0.0, 9.81), gyro)))
        period = io.take()
        assert period is not None, "waited for an attitude EKF2 publishes only after our answer"
        assert (io.attitude_behind, io.attitude_late) == (1, 0)
        carried = integrate_quat(np.array(q0), np.array(gyro), 0.004)
        assert period.q_att_WB == pytest.approx(tuple(carried), abs=1e-12)
        assert carried[3] == pytest.approx(math.sin(0.001), rel=1e-6)  # half of 2 mrad

        q1 = (0.0, 1.0, 0.0, 0.0)
        io.source.queue.put(("vehicle_attitude", P.AttitudeSample(8000, 12000, q0)))
        io.source.queue.put(("vehicle_attitude", P.AttitudeSample(12000, 12000, q1)))
        io.source.queue.put(("sensor_combined", P.ImuSample(12000, (0.0, 0.0, 9.81), gyro)))
        period = io.take()
        assert period is not None and period.q_att_WB == q1 and io.attitude_behind == 1
    finally:
        io.close()


def test_odometry_is_carried_forward_to_the_imu_sample_exactly_under_constant_acceleration() -> None:
    """EKF2's odometry is 4-8 ms older than the IMU sample it completes: position and velocity
    are propagated with the IMU's specific force (exact for constant acceleration)."""
    import numpy as np

    from bridge.px4.payloads import OdomSample
    from bridge.px4.zenoh_px4 import propagate_odometry
    from thex_sitl.model.allocation import GRAVITY_M_S2
    from thex_sitl.model.so3 import quat_to_rot, rot_to_quat, rpy_to_rot

    q = rot_to_quat(rpy_to_rot(np.array([0.2, -0.1, 0.7])))
    a_W = np.array([0.3, -0.5, 0.2])  # the body's acceleration, W
    f_B = quat_to_rot(q).T @ (a_W - np.array([0.0, 0.0, -GRAVITY_M_S2]))  # what the IMU reads
    p0, v0, dt = np.array([1.0, 2.0, 3.0]), np.array([0.1, -0.2, 0.05]), 0.008
    odom = OdomSample(1_000_000, tuple(p0), tuple(v0), tuple(q), (0.0, 0.0, 0.0))  # type: ignore[arg-type]
    p, v = propagate_odometry(odom, 1_008_000, f_B, q)
    assert np.allclose(p, p0 + v0 * dt + 0.5 * a_W * dt**2, atol=1e-12)
    assert np.allclose(v, v0 + a_W * dt, atol=1e-12)
    # hovering (specific force = −g in W): the position moves with the velocity only
    p, v = propagate_odometry(odom, 1_008_000, quat_to_rot(q).T @ np.array([0, 0, GRAVITY_M_S2]), q)
    assert np.allclose(p, p0 + v0 * dt, atol=1e-12) and np.allclose(v, v0, atol=1e-12)
    assert propagate_odometry(odom, 1_000_000, f_B, q) == (odom.p_W, odom.v_W)  # no gap, no change


@pytest.mark.zenoh
def test_a_client_session_waits_for_its_router() -> None:
    """--px4-zenoh router: the controller is a client of a Zenoh router; one started beside it
    that is not listening yet (seconds, on a loaded machine) is waited for, not refused
    (zenoh's default for a client: "Unable to connect", at once)."""
    import threading

    import zenoh

    loc = _locator()
    routers: list[Any] = []

    def late_router() -> None:
        time.sleep(1.0)
        cfg = zenoh.Config()
        cfg.insert_json5("mode", '"router"')
        cfg.insert_json5("listen/endpoints", f'["{loc}"]')
        cfg.insert_json5("scouting/multicast/enabled", "false")
        routers.append(zenoh.open(cfg))

    t = threading.Thread(target=late_router, daemon=True)
    t.start()
    try:
        session = Z.open_session(loc, "client")
        session.close()
    finally:
        t.join(timeout=10)
        for r in routers:
            r.close()
    assert routers, "the router never came up"
