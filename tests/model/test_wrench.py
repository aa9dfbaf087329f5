import numpy as np

from thex_sitl.model.params import default_vehicle
from thex_sitl.model.so3 import expm_so3, hat
from thex_sitl.model.wrench import (
    G_v,
    G_v_dot,
    coriolis_wrench,
    coriolis_wrench_dot,
    gravity_wrench,
    hover_omega2,
    rotor_geometry,
    wrench_map,
)

P = default_vehicle()


def test_wrench_map_full_rank_and_condition_as_reference():
    G = wrench_map(P)
    assert np.linalg.matrix_rank(G) == 6
    assert 6.0 < np.linalg.cond(G) < 10.0  # docs/facts.md §3: about 8


def test_rotor_geometry_tilts_alternate_and_arms_have_length():
    pos, axes = rotor_geometry(P)
    np.testing.assert_allclose(np.linalg.norm(pos, axis=1), 0.39)
    np.testing.assert_allclose(axes[:, 2], np.cos(np.radians(20.0)))
    # Alternating tilt: the tangential components alternate in sign.
    tang = [np.cross([0, 0, 1], pos[i] / 0.39) @ axes[i] for i in range(6)]
    assert all(np.sign(tang[i]) == -np.sign(tang[i + 1]) for i in range(5))


def test_hover_speeds_balance_gravity_at_about_372_rad_s():
    w2 = hover_omega2(P)
    np.testing.assert_allclose(np.sqrt(w2), 372.5, atol=0.5)
    total = G_v(wrench_map(P), np.eye(3)) @ w2 + gravity_wrench(P.mass_kg)
    np.testing.assert_allclose(total, 0.0, atol=1e-10)


def test_G_v_dot_matches_finite_difference():
    rng = np.random.default_rng(0)
    G = wrench_map(P)
    R0 = expm_so3(rng.normal(size=3))
    w = rng.normal(size=3)
    h = 1e-6
    fd = (G_v(G, R0 @ expm_so3(w * h)) - G_v(G, R0 @ expm_so3(-w * h))) / (2 * h)
    np.testing.assert_allclose(G_v_dot(G, R0, w), fd, atol=1e-9)


def test_coriolis_derivative_matches_finite_difference():
    rng = np.random.default_rng(1)
    I = P.inertia_kg_m2
    w, wd = rng.normal(size=3), rng.normal(size=3)
    h = 1e-6
    fd = (coriolis_wrench(I, w + h * wd) - coriolis_wrench(I, w - h * wd)) / (2 * h)
    np.testing.assert_allclose(coriolis_wrench_dot(I, w, wd), fd, atol=1e-8)
    # Gyroscopic torque does no work.
    assert abs(coriolis_wrench(I, w)[3:] @ w) < 1e-12
    assert np.allclose(hat(w) @ w, 0)
