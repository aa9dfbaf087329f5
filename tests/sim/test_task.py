"""Task files: the shipped tasks load and mean what they say; bad files give clear errors."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from sitl_models import data_path
from thex_sitl.model.environment import ContactType
from thex_sitl.model.params import default_vehicle
from thex_sitl.model.so3 import quat_to_rot, rpy_to_rot
from thex_sitl.model.wrench import G_v, gravity_wrench, wrench_map
from thex_sitl.sim.task import ContactDetection, Task, TaskError, load_task

SHIPPED = ["unconstrained", "constrained", "push-and-slide"]


def _tip_W(p_W: np.ndarray, R: np.ndarray) -> np.ndarray:
    return p_W + R @ default_vehicle().p_ee_B_m


def _grid(task: Task, dt: float = 0.01) -> np.ndarray:
    return np.arange(0.0, task.duration_s + 1e-9, dt)


@pytest.mark.parametrize("name", [*SHIPPED, "push_and_slide"])
def test_shipped_tasks_load_by_name(name: str) -> None:
    task = load_task(name)
    assert task.duration_s > 0
    assert task.control_rate_hz == 1000.0
    assert task.n_steps == round(task.duration_s * 1000)
    assert task.reference().t_end_s <= task.duration_s


def test_load_by_path_equals_load_by_name() -> None:
    a = load_task("constrained")
    b = load_task(data_path("tasks", "constrained.toml"))
    np.testing.assert_array_equal(a.waypoint_p_W, b.waypoint_p_W)
    np.testing.assert_array_equal(a.waypoint_wrench_C, b.waypoint_wrench_C)


@pytest.mark.parametrize("name", SHIPPED)
def test_reference_hits_the_file_waypoints(name: str) -> None:
    task = load_task(name)
    ref = task.reference()
    for k, t in enumerate(task.waypoint_t_s):
        r = ref.at(float(t))
        np.testing.assert_allclose(r.p_W, task.waypoint_p_W[k], atol=1e-12)
        np.testing.assert_allclose(r.R_WB_ref, rpy_to_rot(task.waypoint_rpy_rad[k]), atol=1e-12)
        np.testing.assert_allclose(r.wrench_C, task.waypoint_wrench_C[k], atol=1e-12)


@pytest.mark.parametrize("name", SHIPPED)
def test_starts_hovering_at_the_first_waypoint(name: str) -> None:
    task = load_task(name)
    np.testing.assert_allclose(task.p0_W, [0.0, 0.0, 1.0])
    np.testing.assert_allclose(task.R0_WB, np.eye(3), atol=1e-15)
    np.testing.assert_allclose(task.reference().at(0.0).p_W, task.p0_W)
    vehicle = default_vehicle()
    s = task.initial_state(vehicle)
    np.testing.assert_array_equal(s.v_W, 0.0)
    np.testing.assert_array_equal(s.w_B, 0.0)
    # Hover: the rotors' wrench cancels gravity exactly at the initial attitude.
    R = quat_to_rot(s.q_WB)
    w_rot = G_v(wrench_map(vehicle), R) @ s.omega_rad_s**2
    np.testing.assert_allclose(w_rot + gravity_wrench(vehicle.mass_kg), 0.0, atol=1e-9)
    assert np.all(s.omega_rad_s >= vehicle.omega_min_rad_s)


@pytest.mark.parametrize("name", ["constrained", "push-and-slide"])
def test_wall_geometry_tip_touches_when_com_at_one_metre(name: str) -> None:
    wall = load_task(name).wall
    assert wall is not None
    np.testing.assert_allclose(wall.R_WC, np.eye(3), atol=1e-15)
    np.testing.assert_allclose(wall.normal_W, [1.0, 0.0, 0.0], atol=1e-15)
    level = np.eye(3)
    assert wall.penetration_m(_tip_W(np.array([1.0, 0.3, 1.2]), level)) == pytest.approx(0.0)
    assert wall.penetration_m(_tip_W(np.array([0.98, 0.0, 1.0]), level)) == pytest.approx(-0.02)
    assert (wall.stiffness_N_m, wall.damping_N_s_m) == (1.0e4, 150.0)
    assert (wall.viscous_friction_N_s_m, wall.coulomb_mu) == (2.0, 0.0)


@pytest.mark.slow
@pytest.mark.parametrize("name", ["constrained", "push-and-slide"])
def test_force_only_with_tip_on_the_wall_and_contact_made_then_broken(name: str) -> None:
    task = load_task(name)
    assert task.wall is not None
    assert task.contact.contact_type is ContactType.NORMAL
    assert (task.contact.f_min_N, task.contact.mu_s, task.contact.cone_sides) == (0.5, 0.5, 8)
    ref = task.reference()
    pen, force, flags = [], [], []
    for t in _grid(task):
        r = ref.at(float(t))
        pen.append(task.wall.penetration_m(_tip_W(r.p_W, r.R_WB_ref)))
        force.append(r.wrench_C[0])
        flags.append(r.contact)
    pen_a, force_a = np.array(pen), np.array(force)
    # The approach reference ends 2 cm behind the surface (the tip presses on the wall), never more.
    assert np.max(pen_a) == pytest.approx(0.02, abs=1e-12)
    assert np.all(pen_a[force_a > 0] >= 0.02 - 1e-12)  # force only while pressed onto the wall
    assert np.max(force_a) == pytest.approx(2.5)
    # Contact is wanted in one interval, preceded and followed by free flight, away from the wall.
    changes = np.flatnonzero(np.diff(np.array(flags, dtype=int)))
    assert len(changes) == 2 and not flags[0] and not flags[-1]
    assert pen_a[-1] < -0.1
    assert pen_a[0] == pytest.approx(-1.0)


def test_push_and_slide_slides_half_a_metre_while_pushing() -> None:
    task = load_task("push-and-slide")
    ref = task.reference()
    ys = np.array([ref.at(float(t)).p_W[1] for t in _grid(task)])
    f = np.array([ref.at(float(t)).wrench_C[0] for t in _grid(task)])
    moving = np.abs(np.gradient(ys)) > 1e-9
    assert np.ptp(ys) == pytest.approx(0.5)
    assert np.all(f[moving] == pytest.approx(2.5))


def test_unconstrained_exercises_every_axis_without_a_wall() -> None:
    task = load_task("unconstrained")
    assert task.wall is None
    ref = task.reference()
    refs = [ref.at(float(t)) for t in _grid(task)]
    p = np.array([r.p_W for r in refs])
    assert np.all(np.ptp(p, axis=0) >= 0.4)
    assert np.all(np.ptp(np.degrees(task.waypoint_rpy_rad), axis=0) >= 8.0)
    assert not any(r.contact for r in refs)
    assert all(np.all(r.wrench_C == 0.0) for r in refs)


def test_contact_detection_hysteresis() -> None:
    det = load_task("constrained").detection
    assert det.f_off_N < det.f_on_N
    d = ContactDetection(f_on_N=1.0, f_off_N=0.3)
    seq = [0.0, 0.9, 1.1, 0.5, 0.31, 0.29, 0.9, 1.2]
    state, out = False, []
    for f in seq:
        state = d.update(state, f)
        out.append(state)
    assert out == [False, False, True, True, True, False, False, True]


# ---------------------------------------------------------------------------------------------
# Bad input


def _write_variant(tmp_path: Path, old: str, new: str, base: str = "constrained.toml") -> Path:
    text = data_path("tasks", base).read_text()
    assert old in text, old
    path = tmp_path / "bad.toml"
    path.write_text(text.replace(old, new, 1))
    return path


@pytest.mark.parametrize(
    ("old", "new", "fragments"),
    [
        ("duration_s = 10.0", "", ["missing key 'duration_s'"]),
        ("duration_s = 10.0", "duration_s = -1.0", ["'duration_s' must be > 0"]),
        ("duration_s = 10.0", "duration_s = nan", ["'duration_s' must be finite"]),
        ("duration_s = 10.0", 'duration_s = "ten"', ["'duration_s' must be a number", "str"]),
        ("stiffness_N_m = 1.0e4", "stiffness_N_m = true", ["[wall]", "'stiffness_N_m'"]),
        ("point_W_m = [1.60, 0.0, 0.0]", "point_W_m = [1.6, 0.0]", ["[wall]", "'point_W_m'"]),
        ("t_s = 3.5", "t_s = 0.5", ["#2", "'t_s'", "increase strictly"]),
        ("t_s = 3.5", "t_s = 1.0", ["#2", "'t_s'", "increase strictly"]),
        ("t_s = 9.5", "t_s = 12.0", ["'t_s'", "after 'duration_s'"]),
        ('type = "normal"', 'type = "sticky"', ["'type'", "sticky", "full", "point", "normal"]),
        (
            "rpy_deg = [0.0, 0.0, 0.0]\n\n[wall]",
            "rpy_deg = [0.0, nan, 0.0]\n\n[wall]",
            ["[initial]", "'rpy_deg[1]' must be finite"],
        ),
        ("detect_off_N = 0.3", "detect_off_N = 2.0", ["[contact]", "'detect_off_N'"]),
        ("cone_sides = 8", "cone_sides = 2", ["[contact]", "cone_sides"]),
        ("cone_sides = 8", "cone_sides = 8.5", ["[contact]", "'cone_sides' must be an integer"]),
        ("mu_s = 0.5 ", "mu_s = 0.0 ", ["[contact]", "'mu_s' must be > 0"]),
        ("coulomb_mu = 0.0", "coulomb_mu = 0.0\ncolumb = 1", ["unknown key", "'columb'"]),
        ("force_C_N = [2.5, 0.0, 0.0]", "force_C_N = [-2.5, 0.0, 0.0]", ["'force_C_N'"]),
        ("force_C_N = [2.5, 0.0, 0.0]", "force_N = [2.5, 0.0, 0.0]", ["unknown key", "force_N"]),
        ("position_W_m = [0.98, 0.00, 1.00]", "", ["#2", "missing key 'position_W_m'"]),
    ],
)
def test_bad_task_files_name_the_file_and_key(
    tmp_path: Path, old: str, new: str, fragments: list[str]
) -> None:
    path = _write_variant(tmp_path, old, new)
    with pytest.raises(TaskError) as err:
        load_task(path)
    msg = str(err.value)
    assert str(path) in msg
    for frag in fragments:
        assert frag in msg, (frag, msg)


def test_missing_contact_table_with_a_wall(tmp_path: Path) -> None:
    text = data_path("tasks", "constrained.toml").read_text()
    start, end = text.index("[contact]"), text.index("[[waypoint]]")
    path = tmp_path / "nocontact.toml"
    path.write_text(text[:start] + text[end:])
    with pytest.raises(TaskError, match=r"missing table '\[contact\]'"):
        load_task(path)


def test_force_without_a_wall_is_rejected(tmp_path: Path) -> None:
    path = _write_variant(
        tmp_path,
        "rpy_deg = [4.0, -4.0, 15.0]",
        "rpy_deg = [4.0, -4.0, 15.0]\nforce_C_N = [5.0, 0.0, 0.0]",
        base="unconstrained.toml",
    )
    with pytest.raises(TaskError, match="needs a \\[wall\\]"):
        load_task(path)


def test_half_turn_between_waypoints_is_rejected(tmp_path: Path) -> None:
    path = _write_variant(
        tmp_path,
        "rpy_deg = [4.0, -4.0, 15.0]",
        "rpy_deg = [0.0, 0.0, 195.0]",
        base="unconstrained.toml",
    )
    with pytest.raises(TaskError, match="180 deg"):
        load_task(path)


def test_unknown_task_name_lists_valid_names() -> None:
    with pytest.raises(TaskError) as err:
        load_task("hover-and-wave")
    msg = str(err.value)
    for name in ("'hover-and-wave'", "unconstrained", "constrained", "push-and-slide"):
        assert name in msg


def test_missing_file_and_invalid_toml(tmp_path: Path) -> None:
    missing = tmp_path / "nope.toml"
    with pytest.raises(TaskError, match="not found"):
        load_task(missing)
    broken = tmp_path / "broken.toml"
    broken.write_text("duration_s = = 3\n")
    with pytest.raises(TaskError, match="not valid TOML") as err:
        load_task(broken)
    assert str(broken) in str(err.value)
    assert issubclass(TaskError, ValueError)


def test_contact_windows_from_the_file(tmp_path: Path) -> None:
    path = _write_variant(tmp_path, "windows_s = [[3.8, 8.5]]", "windows_s = [[4.0, 4.5]]")
    task = load_task(path)
    assert task.contact_windows_s == ((4.0, 4.5),)
    ref = task.reference()
    assert ref.at(4.2).contact and not ref.at(3.9).contact
    assert load_task("constrained").reference().at(4.2).contact  # its window starts at 3.8 s
    assert not load_task("constrained").reference().at(3.7).contact
    bad = _write_variant(tmp_path, "windows_s = [[3.8, 8.5]]", "windows_s = [[4.5, 4.0]]")
    with pytest.raises(TaskError, match=r"'windows_s\[0\]'"):
        load_task(bad)


def test_shipped_tasks_are_reachable_and_the_stated_maximum_is_the_bound():
    """check_reachable passes the shipped tasks; for a push beyond reach it states the largest
    push, at which the static allocation (G_v ω² = [m g e_z; 0] + J_fullᵀ w) puts a rotor exactly
    on the margin of the speed box, and a push 0.1 % below it is accepted."""
    import re
    import tomllib

    from thex_sitl.model.allocation import margin_box, static_rhs
    from thex_sitl.model.wrench import G_v, wrench_map
    from thex_sitl.sim.task import check_reachable, parse_task

    def _doc(name):
        with data_path("tasks", name).open("rb") as fh:
            return tomllib.load(fh)

    p = default_vehicle()
    for name in ("unconstrained", "constrained", "push-and-slide"):
        check_reachable(load_task(name), p)
    doc = _doc("push_and_slide.toml")
    doc["wall"]["rpy_WC_deg"] = [0.0, 5.0, 0.0]  # wall pitched 5°: the normal tilts down
    for wp in doc["waypoint"]:
        if "force_C_N" in wp:
            wp["force_C_N"] = [3.5, 0.0, 0.0]
    task = parse_task(doc, source="pitched.toml")
    with pytest.raises(TaskError, match=r"pitched.toml \[\[waypoint\]\] #4: 'force_C_N'") as exc:
        check_reachable(task, p)
    f_max = float(re.search(r"push at most ([0-9.]+) N", str(exc.value)).group(1))
    R_WC = task.wall.R_WC
    w = np.array([f_max, 0, 0, 0, 0, 0])
    w2 = np.linalg.solve(G_v(wrench_map(p), np.eye(3)), static_rhs(p.mass_kg, np.eye(3), p.p_ee_B_m, R_WC, w))
    lo, hi = margin_box(p.omega_min_rad_s**2, p.omega_max_rad_s**2)
    assert min(w2.min() - lo, hi - w2.max()) == pytest.approx(0.0, abs=2e-3 * (hi - lo))
    for wp in doc["waypoint"]:
        if "force_C_N" in wp:
            wp["force_C_N"] = [0.999 * f_max, 0.0, 0.0]
    check_reachable(parse_task(doc, source="pitched.toml"), p)
