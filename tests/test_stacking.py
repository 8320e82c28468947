"""Flow and trajectory stacking against NumPy references; flips, crops, mean subtraction."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.ndimage

from introspect_jax.flow import stacking as st


def random_flows(l=4, h=12, w=15, seed=0):
    return np.random.default_rng(seed).normal(0, 2, (l, h, w, 2)).astype(np.float32)


def test_stack_flows_matches_numpy_loop_and_channel_order():
    flows = random_flows()
    ref = np.zeros((12, 15, 8), np.float32)
    for k in range(4):
        ref[..., 2 * k] = flows[k, ..., 0]  # dx of flow k
        ref[..., 2 * k + 1] = flows[k, ..., 1]  # dy of flow k
    for fn in (st.stack_flows, jax.jit(st.stack_flows)):
        # Stacking only moves values (no arithmetic): exact, here and below.
        np.testing.assert_array_equal(np.asarray(fn(flows)), ref)
    np.testing.assert_array_equal(np.asarray(st.unstack_flows(ref)), flows)
    batch = np.stack([flows, flows[::-1]])
    np.testing.assert_array_equal(
        np.asarray(jax.vmap(st.stack_flows)(batch))[1], np.asarray(st.stack_flows(flows[::-1]))
    )


def _numpy_trajectory_stack(flows):
    """Reference: follow every pixel with scipy's bilinear sampling (border clamped)."""
    l, h, w, _ = flows.shape
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float64)
    out = np.zeros((h, w, 2 * l))
    for k in range(l):
        coords = [np.clip(ys, 0, h - 1), np.clip(xs, 0, w - 1)]
        d = [
            scipy.ndimage.map_coordinates(
                flows[k, ..., c].astype(np.float64), coords, order=1, mode="nearest"
            )
            for c in (0, 1)
        ]
        out[..., 2 * k], out[..., 2 * k + 1] = d
        xs, ys = xs + d[0], ys + d[1]
    return out


def test_trajectory_stack_matches_numpy_reference():
    flows = random_flows(seed=1)
    ref = _numpy_trajectory_stack(flows)
    # float32 positions (~1e-6 px rounding per step) are amplified by this random field's
    # gradients (up to ~10 / px) along 4 steps: emulating +-1 ulp per step and value in the
    # float64 reference moves it by <= 3e-4 (300 draws; 4e-5 measured here): 1e-3.
    for fn in (st.trajectory_stack, jax.jit(st.trajectory_stack)):
        np.testing.assert_allclose(np.asarray(fn(flows)), ref, atol=1e-3)
    got = jax.vmap(st.trajectory_stack)(np.stack([flows, flows * 0.5]))
    np.testing.assert_allclose(np.asarray(got[0]), ref, atol=1e-3)


def test_trajectory_stack_on_known_motion():
    # Flow k is a field that depends on x: d_k(x, y) = (a_k + b x, 0). Following a point from
    # x0: x_{k+1} = x_k + a_k + b x_k, so the trajectory stack samples a_k + b x_k, while plain
    # stacking samples a_k + b x0 at the fixed pixel.
    h, w, b = 8, 64, 0.02
    a = np.array([1.0, 2.0, 1.5])
    xs = np.arange(w, dtype=np.float32)
    flows = np.zeros((3, h, w, 2), np.float32)
    for k in range(3):
        flows[k, ..., 0] = a[k] + b * xs
    traj = np.asarray(st.trajectory_stack(flows))
    x0 = 10.0
    x = x0
    for k in range(3):
        expect = a[k] + b * x
        # A gentle field (gradient 0.02): float32 rounding, a few ulp of values ~2 (~1e-6).
        np.testing.assert_allclose(traj[3, int(x0), 2 * k], expect, atol=1e-5)
        np.testing.assert_allclose(traj[3, int(x0), 2 * k + 1], 0.0, atol=1e-6)
        x = x + expect
    plain = np.asarray(st.stack_flows(flows))
    assert abs(plain[3, 10, 4] - traj[3, 10, 4]) > 0.05  # they differ for k > 0 (by 0.068)
    # A uniform translation gives the same stack either way.
    flows_t = np.broadcast_to(np.array([1.3, -0.4], np.float32), (3, h, w, 2))
    # Bilinear weights of a constant sum to 1 within ~2 ulp: ~3e-7 of 1.3.
    np.testing.assert_allclose(
        np.asarray(st.trajectory_stack(flows_t)), np.asarray(st.stack_flows(flows_t)), atol=1e-6
    )


def test_subtract_mean_displacement():
    stack = np.asarray(st.stack_flows(random_flows(seed=2))) + np.arange(8, dtype=np.float32)
    out = np.asarray(jax.jit(st.subtract_mean_displacement)(stack))
    # float32 means of 180 values up to ~13: with one accumulator the partial sums reach
    # ~1300 and their roundings walk to ~2e-6 (std) in the mean; numpy's pairwise mean is
    # closer. 3e-5 (x2 for the doubled stack) is ~15 std.
    np.testing.assert_allclose(out.mean(axis=(0, 1)), 0.0, atol=3e-5)
    np.testing.assert_allclose(out, stack - stack.mean(axis=(0, 1), keepdims=True), atol=3e-5)
    batched = np.asarray(st.subtract_mean_displacement(np.stack([stack, 2 * stack])))
    np.testing.assert_allclose(batched[1], 2 * out, atol=6e-5)


def test_flip_negates_x_and_twice_is_identity():
    stack = np.asarray(st.stack_flows(random_flows(seed=3)))
    f = np.asarray(jax.jit(st.flip_horizontal)(stack))
    # Reversal and negation are exact in floating point (crops below: indexing, exact too).
    np.testing.assert_array_equal(f[..., 0::2], -stack[:, ::-1, 0::2])
    np.testing.assert_array_equal(f[..., 1::2], stack[:, ::-1, 1::2])
    np.testing.assert_array_equal(np.asarray(st.flip_horizontal(f)), stack)
    batch = np.stack([stack, stack])
    np.testing.assert_array_equal(np.asarray(st.flip_horizontal(st.flip_horizontal(batch))), batch)
    with pytest.raises(ValueError, match="even number"):
        st.flip_horizontal(np.zeros((4, 4, 3)))
    # Physical check: a rightward translation flipped is a leftward translation.
    right = np.broadcast_to(np.array([2.0, 0.5], np.float32), (5, 6, 2))
    np.testing.assert_allclose(np.asarray(st.flip_horizontal(right))[0, 0], [-2.0, 0.5])  # exact


def test_random_flip_is_one_of_the_two():
    stack = np.asarray(st.stack_flows(random_flows(seed=4)))
    seen = set()
    for i in range(8):
        out = np.asarray(jax.jit(st.random_flip)(jax.random.key(i), stack))
        if np.array_equal(out, stack):
            seen.add("same")
        else:
            np.testing.assert_array_equal(out, np.asarray(st.flip_horizontal(stack)))
            seen.add("flipped")
    assert seen == {"same", "flipped"}


def test_crops():
    x = np.arange(10 * 14 * 4, dtype=np.float32).reshape(10, 14, 4)
    c = np.asarray(st.center_crop(x, (6, 8)))
    np.testing.assert_array_equal(c, x[2:8, 3:11])
    seen = set()
    fn = jax.jit(st.random_crop, static_argnums=2)
    for i in range(20):
        r = np.asarray(fn(jax.random.key(i), x, (6, 8)))
        top, left = np.argwhere(x[..., 0] == r[0, 0, 0])[0]
        np.testing.assert_array_equal(r, x[top : top + 6, left : left + 8])
        seen.add((int(top), int(left)))
    assert len(seen) > 5 and all(0 <= t <= 4 and 0 <= l <= 6 for t, l in seen)
    batched = jax.vmap(lambda k: st.random_crop(k, x, (6, 8)))(
        jax.random.split(jax.random.key(0), 3)
    )
    assert batched.shape == (3, 6, 8, 4)
    tc = np.asarray(st.ten_crops(x, (6, 8)))
    assert tc.shape == (10, 6, 8, 4)
    np.testing.assert_array_equal(tc[0], x[:6, :8])
    np.testing.assert_array_equal(tc[3], x[4:, 6:])
    np.testing.assert_array_equal(tc[4], c)
    np.testing.assert_array_equal(tc[5], np.asarray(st.flip_horizontal(x[:6, :8])))
    with pytest.raises(ValueError, match="does not fit"):
        st.center_crop(x, (11, 8))


def test_bad_shapes():
    with pytest.raises(ValueError, match=r"\(L, H, W, 2\)"):
        st.stack_flows(jnp.zeros((3, 4, 2)))
    with pytest.raises(ValueError, match=r"\(L, H, W, 2\)"):
        st.trajectory_stack(jnp.zeros((3, 4, 5, 3)))
