import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from registration import se3

vec3 = st.lists(st.floats(-3.0, 3.0), min_size=3, max_size=3).map(np.array)
trans = st.lists(st.floats(-1000.0, 1000.0), min_size=3, max_size=3).map(np.array)


def random_T(seed):
    rng = np.random.default_rng(seed)
    return se3.make_T(se3.random_rotation_uniform(rng), rng.uniform(-500, 500, 3))


@given(st.integers(0, 10_000))
def test_invert_compose_identity(seed):
    T = random_T(seed)
    assert np.allclose(se3.compose(T, se3.invert(T)), np.eye(4), atol=1e-9)
    assert np.allclose(se3.invert(se3.invert(T)), T, atol=1e-9)


@given(st.integers(0, 10_000), st.integers(0, 10_000))
def test_compose_matches_apply(seed_a, seed_b):
    T_a_b, T_b_c = random_T(seed_a), random_T(seed_b)
    p = np.random.default_rng(seed_a).normal(size=(10, 3)) * 100
    assert np.allclose(se3.apply(se3.compose(T_a_b, T_b_c), p), se3.apply(T_a_b, se3.apply(T_b_c, p)))


@settings(max_examples=200)
@given(vec3, trans)
def test_exp_log_round_trip(omega, v):
    theta = np.linalg.norm(omega)
    if theta > np.pi - 1e-3:  # log is defined on [0, pi)
        omega = omega / theta * (np.pi - 1e-3)
    xi = np.concatenate([omega, v])
    T = se3.exp_se3(xi)
    assert se3.is_rigid(T)
    # Relative to the twist's size: within 1e-3 rad of pi the log's translation loses ~1/(pi - theta) of double
    # precision (hypothesis found 1.3e-6 mm off at 1000 mm, 1.3e-9 relative).
    assert np.linalg.norm(se3.log_se3(T) - xi) <= 1e-8 * (1.0 + np.linalg.norm(xi))


def test_log_near_pi_and_zero():
    for angle in (np.pi - 1e-7, np.pi, 1e-9, 0.0):
        axis = np.array([1.0, -2.0, 0.5]) / np.linalg.norm([1.0, -2.0, 0.5])
        R = se3.exp_so3(axis * angle)
        assert np.allclose(se3.exp_so3(se3.log_so3(R)), R, atol=1e-6)


@given(st.integers(0, 10_000))
def test_geodesic_error_is_angle_of_relative_rotation(seed):
    rng = np.random.default_rng(seed)
    R = se3.random_rotation_uniform(rng)
    angle = rng.uniform(0, 179)
    R2 = R @ se3.rotation_about_axis(se3.random_unit_vector(rng), angle)
    assert abs(se3.geodesic_rotation_error_deg(R, R2) - angle) < 1e-6


@given(st.floats(0, 89), st.floats(-89, 89), st.floats(-179, 179))
def test_euler_zyx_round_trip(z, y, x):
    R = se3.matrix_from_euler_zyx(z, y, x)
    assert np.allclose(se3.euler_zyx_from_matrix(R), [z, y, x], atol=1e-6)


def test_euler_convention_is_dcp():
    # DCP builds R_ab = Rx @ Ry @ Rz and reports euler 'zyx' as [z, y, x].
    R = se3.rot_x(30) @ se3.rot_y(20) @ se3.rot_z(10)
    assert np.allclose(se3.euler_zyx_from_matrix(R), [10, 20, 30])


def test_random_rotation_per_axis_bounds():
    rng = np.random.default_rng(0)
    eulers = np.array([se3.euler_zyx_from_matrix(se3.random_rotation_per_axis(rng, 60.0)) for _ in range(500)])
    assert eulers.min() >= -1e-9 and eulers.max() <= 60 + 1e-9
    assert eulers.max() > 55  # it does reach the range


def test_random_rotation_uniform_is_uniform():
    rng = np.random.default_rng(1)
    angles = np.array([se3.rotation_angle_deg(se3.random_rotation_uniform(rng)) for _ in range(4000)])
    # Haar measure: the angle density is (1 - cos t) / pi; its mean is pi/2 + 2/pi rad = 126.5 deg.
    assert abs(np.mean(angles) - np.degrees(np.pi / 2 + 2 / np.pi)) < 2.0
    assert (angles > 170).any()


def test_quaternion_round_trip():
    rng = np.random.default_rng(2)
    for _ in range(100):
        R = se3.random_rotation_uniform(rng)
        assert np.allclose(se3.quaternion_to_matrix(se3.matrix_to_quaternion(R)), R, atol=1e-9)


def test_interpolate_is_rigid_and_hits_endpoints():
    T_a, T_b = random_T(3), random_T(4)
    assert np.allclose(se3.interpolate(T_a, T_b, 0.0), T_a, atol=1e-9)
    assert np.allclose(se3.interpolate(T_a, T_b, 1.0), T_b, atol=1e-9)
    mid = se3.interpolate(T_a, T_b, 0.5)
    assert se3.is_rigid(mid)
    half = se3.geodesic_rotation_error_deg(T_a[:3, :3], T_b[:3, :3]) / 2
    assert abs(se3.geodesic_rotation_error_deg(T_a[:3, :3], mid[:3, :3]) - half) < 1e-6


def test_list_round_trip_and_shape_check():
    T = random_T(5)
    assert np.array_equal(se3.from_list(se3.as_list(T)), T)
    try:
        se3.from_list([[1, 0, 0], [0, 1, 0]])
    except ValueError as e:
        assert "4x4" in str(e)
    else:
        raise AssertionError("expected a ValueError")
