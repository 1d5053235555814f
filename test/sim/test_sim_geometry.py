"""Quaternion helpers against independent computations."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from dreamx_phi_ros.sim import geometry as geo

quats = st.lists(st.floats(-1, 1), min_size=4, max_size=4).filter(
    lambda v: float(np.linalg.norm(v)) > 0.1).map(lambda v: geo.quat_normalise(np.array(v)))


@given(quats)
@settings(max_examples=50, deadline=None)
def test_matrix_round_trip(q: np.ndarray) -> None:
    r = geo.quat_to_matrix(q)
    assert np.allclose(r @ r.T, np.eye(3), atol=1e-12)
    back = geo.matrix_to_quat(r)
    assert np.allclose(back, q, atol=1e-9) or np.allclose(back, -q, atol=1e-9)  # q ~ -q


@given(quats, quats)
@settings(max_examples=50, deadline=None)
def test_product_matches_matrices(a: np.ndarray, b: np.ndarray) -> None:
    assert np.allclose(geo.quat_to_matrix(geo.quat_mul(a, b)),
                       geo.quat_to_matrix(a) @ geo.quat_to_matrix(b), atol=1e-9)


def test_slerp_endpoints_and_midpoint() -> None:
    a = np.array([1.0, 0, 0, 0])
    b = geo.quat_from_axis_angle((0, 0, 1), 90)
    assert np.allclose(geo.slerp(a, b, 0.0), a)
    assert np.allclose(geo.slerp(a, b, 1.0), b)
    assert np.allclose(geo.slerp(a, b, 0.5), geo.quat_from_axis_angle((0, 0, 1), 45))


def test_inverse_composes_to_identity() -> None:
    p, q = np.array([0.1, -0.2, 0.3]), geo.quat_from_axis_angle((1, 2, 3), 40)
    ip, iq = geo.inverse(p, q)
    cp, cq = geo.compose(p, q, ip, iq)
    assert np.allclose(cp, 0, atol=1e-12)
    assert np.allclose(cq, [1, 0, 0, 0], atol=1e-12)
