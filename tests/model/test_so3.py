import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from thex_sitl.model.so3 import (
    expm_so3,
    hat,
    log_so3,
    quat_derivative,
    quat_mul,
    quat_to_rot,
    rot_to_quat,
    rot_to_rpy,
    rpy_to_rot,
    vee,
    vmap,
)

vec3 = st.lists(st.floats(-3.0, 3.0), min_size=3, max_size=3).map(np.array)


@given(vec3, vec3)
def test_hat_is_cross_product_and_vee_inverts_it(a, b):
    np.testing.assert_allclose(hat(a) @ b, np.cross(a, b), atol=1e-12)
    np.testing.assert_allclose(vee(hat(a)), a, atol=1e-12)


@given(vec3)
def test_exp_log_round_trip_and_quaternion_round_trip(phi):
    if np.linalg.norm(phi) > np.pi - 1e-3:
        phi = phi / np.linalg.norm(phi) * (np.pi - 1e-3)
    R = expm_so3(phi)
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(log_so3(R), phi, atol=1e-8)
    np.testing.assert_allclose(quat_to_rot(rot_to_quat(R)), R, atol=1e-12)


@settings(max_examples=50)
@given(vec3)
def test_rpy_round_trip(rpy):
    rpy = np.clip(rpy, [-3, -1.5, -3], [3, 1.5, 3])
    np.testing.assert_allclose(rot_to_rpy(rpy_to_rot(rpy)), rpy, atol=1e-9)


def test_quaternion_product_matches_rotation_product():
    rng = np.random.default_rng(1)
    for _ in range(20):
        a, b = rng.normal(size=4), rng.normal(size=4)
        a, b = a / np.linalg.norm(a), b / np.linalg.norm(b)
        np.testing.assert_allclose(quat_to_rot(quat_mul(a, b)), quat_to_rot(a) @ quat_to_rot(b), atol=1e-12)


def test_quaternion_derivative_matches_rdot_equals_r_hat_w():
    rng = np.random.default_rng(2)
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    w = rng.normal(size=3)
    h = 1e-6
    qd = quat_derivative(q, w)
    Rdot_fd = (quat_to_rot(q + h * qd) - quat_to_rot(q - h * qd)) / (2 * h)
    np.testing.assert_allclose(Rdot_fd, quat_to_rot(q) @ hat(w), atol=1e-8)


def test_vmap_is_small_angle_log_and_points_towards_reference():
    rng = np.random.default_rng(3)
    R = expm_so3(rng.normal(size=3))
    err = 1e-4 * rng.normal(size=3)
    R_ref = R @ expm_so3(err)
    np.testing.assert_allclose(vmap(R_ref, R), err, rtol=1e-6, atol=1e-12)
    np.testing.assert_allclose(vmap(R, R), 0.0, atol=1e-15)
