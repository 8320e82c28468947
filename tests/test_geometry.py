"""Geometry: SO(3)/SE(3) in float64 (group axioms, exp/log, Jacobians, NaN-free gradients at
theta = 0 and pi), the pinhole camera, bilinear sampling against cv2.remap, the pyramid."""

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from introspect_jax import geometry as geo


@pytest.fixture
def x64():
    """float64 for this test only (other modules share the process)."""
    with jax.enable_x64(True):
        yield


def _rand_twist(rng, shape, rot_scale=1.0):
    v = rng.normal(size=shape + (3,))
    w = rng.normal(size=shape + (3,))
    w = (
        w
        / np.linalg.norm(w, axis=-1, keepdims=True)
        * rng.uniform(0, np.pi * rot_scale, shape)[..., None]
    )
    return np.concatenate([v, w], -1)


@pytest.mark.parametrize("shape", [(), (5,), (2, 3)])
def test_exp_log_roundtrip_and_axioms(x64, shape):
    rng = np.random.default_rng(0)
    xi = jnp.asarray(_rand_twist(rng, shape, rot_scale=0.95))
    T = geo.exp(xi)
    assert T.dtype == jnp.float64 and T.shape == shape + (4, 4)
    # float64 round-off (eps 2.2e-16) on entries ~3, log amplifying it by 1/sin(theta) <= 7
    # (theta <= 0.95 pi): ~1e-14; the atols below leave margin and would catch any real bug.
    np.testing.assert_allclose(geo.exp(geo.log(T)), T, atol=1e-10)
    np.testing.assert_allclose(geo.log(T), xi, atol=1e-9)
    I = np.broadcast_to(np.eye(4), T.shape)
    np.testing.assert_allclose(geo.compose(T, geo.inverse(T)), I, atol=1e-12)
    np.testing.assert_allclose(geo.compose(geo.inverse(T), T), I, atol=1e-12)
    np.testing.assert_allclose(geo.inverse(T), np.linalg.inv(np.asarray(T)), atol=1e-10)
    # Associativity and identity.
    T2 = geo.exp(jnp.asarray(_rand_twist(rng, shape)))
    T3 = geo.exp(jnp.asarray(_rand_twist(rng, shape)))
    np.testing.assert_allclose(
        geo.compose(geo.compose(T, T2), T3), geo.compose(T, geo.compose(T2, T3)), atol=1e-12
    )
    # exp(0) is I exactly, so the product only multiplies by 1 and 0: exact.
    np.testing.assert_allclose(geo.compose(T, geo.exp(jnp.zeros(shape + (6,)))), T, atol=1e-14)
    R = np.asarray(T)[..., :3, :3]
    np.testing.assert_allclose(
        np.swapaxes(R, -1, -2) @ R, np.broadcast_to(np.eye(3), R.shape), atol=1e-12
    )
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-12)


def test_rotation_matches_scipy(x64):
    rng = np.random.default_rng(1)
    w = _rand_twist(rng, (20,))[:, 3:]
    R_ref = Rotation.from_rotvec(w).as_matrix()
    T = geo.exp(jnp.concatenate([jnp.zeros((20, 3)), jnp.asarray(w)], -1))
    # float64, entries <= 1: scipy and ours agree to a few eps (~1e-15).
    np.testing.assert_allclose(T[:, :3, :3], R_ref, atol=1e-12)
    # The angle is atan2 on the quaternion (no arccos), well conditioned on [0, pi]: ~1e-15.
    np.testing.assert_allclose(geo.rotation_angle(T), np.linalg.norm(w, axis=-1), atol=1e-12)
    # SO3 straight from jaxlie, same tangent convention.
    np.testing.assert_allclose(geo.SO3.exp(jnp.asarray(w)).as_matrix(), R_ref, atol=1e-12)


def test_apply_and_adjoint(x64):
    rng = np.random.default_rng(2)
    T = geo.exp(jnp.asarray(_rand_twist(rng, ())))
    p = rng.normal(size=(7, 3))
    ref = (np.asarray(T) @ np.concatenate([p, np.ones((7, 1))], -1).T).T[:, :3]
    # float64 3-term dot products of values ~3: a few 1e-16.
    np.testing.assert_allclose(geo.apply(T, jnp.asarray(p)), ref, atol=1e-12)
    np.testing.assert_allclose(
        geo.apply(T, jnp.asarray(p)),
        jax.vmap(geo.SE3.from_matrix(T).apply)(jnp.asarray(p)),
        atol=1e-12,
    )
    # Definition of the adjoint: T exp(xi) T^-1 = exp(Ad(T) xi).
    xi = jnp.asarray(_rand_twist(rng, (), rot_scale=0.3))
    lhs = geo.compose(geo.compose(T, geo.exp(xi)), geo.inverse(T))
    rhs = geo.exp(geo.adjoint(T) @ xi)
    # float64: two exps and three 4x4 products of entries ~3: ~1e-14.
    np.testing.assert_allclose(lhs, rhs, atol=1e-10)
    np.testing.assert_allclose(geo.adjoint(T), geo.SE3.from_matrix(T).adjoint(), atol=1e-12)
    np.testing.assert_allclose(  # small integers: exact
        geo.hat(jnp.array([1.0, 2.0, 3.0])) @ jnp.array([4.0, 5.0, 6.0]),
        np.cross([1, 2, 3], [4, 5, 6]),
    )


def _fd_jac(f, x, eps=1e-6):
    x = np.asarray(x, np.float64)
    f = jax.jit(f)
    cols = []
    for i in range(x.size):
        d = np.zeros_like(x)
        d.flat[i] = eps
        cols.append(
            (np.asarray(f(jnp.asarray(x + d))) - np.asarray(f(jnp.asarray(x - d)))) / (2 * eps)
        )
    return np.stack(cols, -1)


@pytest.mark.parametrize("theta", [1e-9, 2.0, np.pi - 1e-3])
def test_jacobians_vs_finite_differences(x64, theta):
    rng = np.random.default_rng(3)
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    xi = np.concatenate([rng.normal(size=3), axis * theta])
    J = jax.jit(jax.jacfwd(geo.exp))(jnp.asarray(xi))
    # Central differences, step 1e-6 in float64: round-off eps * |f| / h ~ 1e-9, truncation
    # h^2 |f'''| / 6 ~ 1e-12; atol 1e-6 (1e-5 for log, whose derivatives are larger) has margin.
    np.testing.assert_allclose(J, _fd_jac(geo.exp, xi), atol=1e-6)
    T = np.asarray(geo.exp(jnp.asarray(xi)))
    # log, as a function of the matrix entries, against finite differences of the same.
    f = lambda m: geo.log(jnp.reshape(m, (4, 4)))
    if theta < np.pi - 1e-2:
        Jl = jax.jit(jax.jacfwd(f))(jnp.asarray(T.reshape(-1)))
        np.testing.assert_allclose(Jl, _fd_jac(f, T.reshape(-1)), atol=1e-5)
    # apply w.r.t. the point (= R) and w.r.t. a left perturbation (= [I, -hat(p')]).
    p = rng.normal(size=3)
    g = lambda d: geo.apply(geo.compose(geo.exp(d), jnp.asarray(T)), jnp.asarray(p))
    Jd = jax.jit(jax.jacfwd(g))(jnp.zeros(6))
    pp = np.asarray(geo.apply(jnp.asarray(T), jnp.asarray(p)))
    np.testing.assert_allclose(  # analytic vs analytic, float64: ~1e-15
        Jd, np.concatenate([np.eye(3), -np.asarray(geo.hat(jnp.asarray(pp)))], 1), atol=1e-10
    )
    np.testing.assert_allclose(Jd, _fd_jac(g, np.zeros(6)), atol=1e-6)


@pytest.mark.parametrize("theta", [0.0, np.pi])
def test_no_nan_gradients_at_zero_and_pi(x64, theta):
    def terms(x):
        T = geo.exp(x)
        return jnp.stack(
            [
                jnp.sum(T),
                jnp.sum(geo.log(T)),
                jnp.sum(geo.SO3.exp(x[3:]).log()),
                geo.rotation_angle(T),
            ]
        )

    jac = jax.jit(jax.jacrev(terms))
    jlog = jax.jit(jax.jacfwd(geo.log))
    for axis in (np.array([1.0, 0, 0]), np.array([0, 0.6, 0.8])):
        xi = jnp.asarray(np.concatenate([[0.1, -0.2, 0.3], axis * theta]))
        g = np.asarray(jac(xi))
        assert np.all(np.isfinite(g)), (theta, g)
        assert np.all(np.isfinite(np.asarray(jlog(geo.exp(xi)))))
    # exp(log(T)) == T at exactly pi.
    T = geo.exp(jnp.asarray([0.0, 0.0, 0.0, 0.0, 0.0, np.pi]))
    # float64; the axis sign is ambiguous at pi but either one gives the same matrix: ~1e-16.
    np.testing.assert_allclose(geo.exp(geo.log(T)), T, atol=1e-12)


def test_shape_errors():
    with pytest.raises(ValueError, match="twist"):
        geo.exp(jnp.zeros(5))
    with pytest.raises(ValueError, match="T_a_b"):
        geo.inverse(jnp.zeros((3, 3)))
    with pytest.raises(ValueError, match="p_b"):
        geo.apply(jnp.eye(4), jnp.zeros(2))
    with pytest.raises(ValueError, match="K"):
        geo.project(jnp.eye(4), jnp.zeros(3))


def test_camera_project_unproject_and_pyramid(x64):
    K = np.array([[200.0, 0.0, 159.5], [0.0, 210.0, 119.5], [0.0, 0.0, 1.0]])
    rng = np.random.default_rng(4)
    p = np.concatenate([rng.uniform(-2, 2, (50, 2)), rng.uniform(0.5, 10, (50, 1))], -1)
    uv, ok = geo.project(jnp.asarray(K), jnp.asarray(p))
    ref, _ = cv2.projectPoints(p, np.zeros(3), np.zeros(3), K, None)
    # Both in float64, uv < 1000 px: ~1e-13 (unproject: ~1e-14 of depths <= 10).
    np.testing.assert_allclose(uv, ref[:, 0], atol=1e-9)
    assert bool(jnp.all(ok))
    np.testing.assert_allclose(
        geo.unproject(jnp.asarray(K), uv, jnp.asarray(p[:, 2])), p, atol=1e-10
    )
    _, ok = geo.project(jnp.asarray(K), jnp.asarray([[0.0, 0.0, -1.0]]))
    assert not bool(ok[0])
    # Pyramid: a point projected with K_l lands where the block average puts it.
    K1 = np.asarray(geo.scale_intrinsics(jnp.asarray(K), 1))
    # Halving and +-0.5 are exact in binary, so both are exact (default rtol 1e-7).
    np.testing.assert_allclose(K1, [[100, 0, 79.5], [0, 105, 59.5], [0, 0, 1]])
    K2 = np.asarray(geo.scale_intrinsics(jnp.asarray(K), 2))
    np.testing.assert_allclose(K2, np.asarray(geo.scale_intrinsics(jnp.asarray(K1), 1)))
    # A linear ramp image: its 2x2 average at coarse pixel (u, v) equals the fine ramp at the
    # coarse pixel's centre in fine coordinates, 2u + 0.5.
    v, u = np.mgrid[0:8, 0:12].astype(np.float64)
    img = 3 * u + 5 * v
    small = np.asarray(geo.downsample2(jnp.asarray(img)))
    vc, uc = np.mgrid[0:4, 0:6].astype(np.float64)
    # Sums of 4 integers, divided by 4: exact.
    np.testing.assert_allclose(small, 3 * (2 * uc + 0.5) + 5 * (2 * vc + 0.5))
    g = np.asarray(geo.pixel_grid(3, 4))
    assert g.shape == (3, 4, 2) and tuple(g[2, 1]) == (1.0, 2.0)


def test_bilinear_matches_remap_eager_jit_vmap():
    rng = np.random.default_rng(5)
    img = rng.random((30, 40)).astype(np.float32)
    uv = np.stack([rng.uniform(-2, 41, 500), rng.uniform(-2, 31, 500)], -1).astype(np.float32)
    vals, valid = geo.bilinear_sample(jnp.asarray(img), jnp.asarray(uv))
    ref = cv2.remap(
        img, uv[None, :, 0], uv[None, :, 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT
    )[0]
    inside = (uv[:, 0] >= 0) & (uv[:, 0] <= 39) & (uv[:, 1] >= 0) & (uv[:, 1] <= 29)
    # The same float32 coordinates against the same bounds: exact.
    np.testing.assert_array_equal(np.asarray(valid), inside)
    # OpenCV < 4.11 rounds the float map to 1/32 px (5-bit weights): <= 1/64 px per axis, times
    # gradients <= 1 of this [0, 1) image on 2 axes: <= 1/32 (newer OpenCV: float32, ~1e-7).
    np.testing.assert_allclose(np.asarray(vals)[inside], ref[inside], atol=1 / 32)
    assert np.all(np.asarray(vals)[~inside] == 0)

    # Against a float64 numpy loop (same cell and fractions, exact in float32).
    def ref_loop(u, v):
        j, i = int(np.floor(u)), int(np.floor(v))
        j, i = min(j, 38), min(i, 28)
        a, b = u - j, v - i
        return (
            img[i, j] * (1 - a) * (1 - b)
            + img[i, j + 1] * a * (1 - b)
            + img[i + 1, j] * (1 - a) * b
            + img[i + 1, j + 1] * a * b
        )

    loop = np.array(
        [ref_loop(*x) if m else 0.0 for x, m in zip(uv.astype(np.float64), inside, strict=True)]
    )
    # float32 weights and a 4-term sum of values < 1: ~10 roundings of <= eps (~1e-6).
    np.testing.assert_allclose(np.asarray(vals), loop, atol=1e-5)
    # jit/vmap may fuse into FMAs in another order: a few ulp of values < 1 (~3e-7).
    jv, _ = jax.jit(geo.bilinear_sample)(jnp.asarray(img), jnp.asarray(uv))
    np.testing.assert_allclose(np.asarray(jv), np.asarray(vals), atol=1e-6)
    batch = jnp.stack([jnp.asarray(img), jnp.asarray(img[::-1].copy())])
    bv, _ = jax.vmap(geo.bilinear_sample, in_axes=(0, None))(batch, jnp.asarray(uv))
    np.testing.assert_allclose(np.asarray(bv[0]), np.asarray(vals), atol=1e-6)
    # Multi-channel, NaN coordinates are invalid and finite, border margin.
    img3 = np.stack([img, 2 * img], -1)
    v3, m3 = geo.bilinear_sample(
        jnp.asarray(img3), jnp.asarray([[np.nan, 3.0], [5.5, 5.5]]), border=1.0
    )
    assert v3.shape == (2, 2) and not bool(m3[0]) and bool(m3[1])
    assert np.all(np.isfinite(np.asarray(v3)))
    np.testing.assert_allclose(v3[1, 1], 2 * v3[1, 0], rtol=1e-6)  # x2 is exact: ~0
    with pytest.raises(ValueError, match="uv"):
        geo.bilinear_sample(jnp.asarray(img), jnp.zeros((3, 3)))
