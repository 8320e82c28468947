"""The simulator's stereo ground truth has no blind band (issue 17): SGBM on a widened pair.

SGBM leaves the leftmost D columns (its disparity range) unmatched; the simulator renders the
right view D columns wider to the left (the left view the 2 columns SGBM reads there), matches
the widened pair and crops back. The stored camera frames do not change.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.ndimage

from introspect_jax.data.stereo import (
    LEFT_CONTEXT_PX,
    StereoConfig,
    num_disparities,
    sgbm_depth,
    sgbm_disparity,
)
from introspect_jax.world import EffectsConfig, simulate_sequence
from introspect_jax.world import effects as fx
from introspect_jax.world.render import extension_intrinsics, intrinsics
from introspect_jax.world.simulate import extension_camera

W, H = 160, 120
D = 32  # num_disparities at 160 px
FLIGHTS = (("summer", 0), ("high_density", 1))


def _texture(shape, seed):
    """A smooth random RGB texture in [0, 1] (blurred noise: SGBM has something to match)."""
    noise = np.random.default_rng(seed).uniform(0.0, 1.0, shape + (3,))
    tex = scipy.ndimage.gaussian_filter(noise, (1.2, 1.2, 0))
    return ((tex - tex.min()) / (tex.max() - tex.min())).astype(np.float32)


def _widened_pair(shift, pad, seed=0):
    """A left image (H, W + pad) and the right one (H, W + pad), right = left moved ``shift``
    px to the left (disparity ``shift`` everywhere); the camera's columns are the last W."""
    tex = _texture((H, W + pad + shift), seed)
    return tex[:, : W + pad], tex[:, shift:]


def test_num_disparities_is_that_of_the_camera_width():
    assert num_disparities(StereoConfig(), 160) == 32
    assert num_disparities(StereoConfig(), 320) == 64
    assert num_disparities(StereoConfig(num_disparities=48), 160) == 48


def test_pad_left_matches_every_column_of_a_shifted_texture():
    shift, fx_px, b = 6, 200.0, 0.1
    left_w, right_w = _widened_pair(shift, D)
    left, right = left_w[:, D:], right_w[:, D:]
    old = sgbm_depth(left, right, fx_px, b)
    new = sgbm_depth(left_w, right_w, fx_px, b, pad_left=D)
    assert old.shape == new.shape == (H, W)
    assert not np.any(old[:, :D] > 0)  # the blind band of an unwidened pair
    band = new[:, :D]
    assert np.mean(band > 0) > 0.9
    np.testing.assert_allclose(np.median(band[band > 0]), fx_px * b / shift, rtol=0.02)
    # Elsewhere the widened pair gives what the camera pair gives (up to SGBM's path start).
    both = (old[:, D:] > 0) & (new[:, D:] > 0)
    assert np.mean(np.isclose(old[:, D:][both], new[:, D:][both], rtol=1e-3)) > 0.95


def test_left_view_needs_only_its_context_columns():
    """SGBM reads only LEFT_CONTEXT_PX columns of the left extension (the installed OpenCV)."""
    left_w, right_w = _widened_pair(5, D, seed=1)
    full = sgbm_disparity(left_w, right_w, pad_left=D)
    k = LEFT_CONTEXT_PX
    np.testing.assert_array_equal(sgbm_disparity(left_w[:, D - k :], right_w, pad_left=D), full)
    # Nothing rendered (the first column repeated): only the first columns may differ.
    none = sgbm_disparity(left_w[:, D:], right_w, pad_left=D)
    assert np.mean(none[:, 16:] != full[:, 16:]) < 0.02


def test_pad_left_is_checked():
    left_w, right_w = _widened_pair(4, D)
    with pytest.raises(ValueError, match="disparity range searched"):
        sgbm_depth(left_w[:, 16:], right_w[:, 16:], 200.0, 0.1, pad_left=16)
    with pytest.raises(ValueError, match="differ in shape"):
        sgbm_depth(np.pad(left_w, ((0, 0), (1, 0), (0, 0))), right_w, 200.0, 0.1, pad_left=D)


def test_extension_continues_the_camera_image():
    """A wider sensor behind the same lens: with the camera's veil and vignetting normaliser the
    widened image's camera columns are the camera image, and its first D columns are what
    ``extension_camera`` gives the extension."""
    K = intrinsics((W, H), 66.0)
    K_ext = extension_intrinsics(K, D)
    assert K_ext[0, 2] == K[0, 2] + D and np.array_equal(np.delete(K_ext, 2, 1), np.delete(K, 2, 1))
    rad = jnp.asarray(_texture((H, W + D), 2)) * 0.5
    rad = rad.at[20:24, D + 100 : D + 104].set(40.0)  # a sun in the camera's view: glare
    dep = jnp.full((H, W + D), 4.0)
    cfg = EffectsConfig(noise=False, glare_strength=2.0, vignetting_strength=0.4)
    om, vel, key = jnp.array([0.0, 0.8, 0.0]), jnp.array([0.0, 0.0, 1.5]), jax.random.key(0)
    cam = fx.camera_image(rad[:, D:], dep[:, D:], K, 1.3, om, vel, key, cfg, 5)
    veil = fx.glare_veil(rad[:, D:], cfg.glare_strength, cfg.glare_threshold)
    c2 = fx.vignetting_corner2(H, W, K)
    wide = fx.camera_image(rad, dep, K_ext, 1.3, om, vel, key, cfg, 5, veil=veil, corner2=c2)
    # Motion blur reads real pixels left of the frame now: compare away from the seam.
    np.testing.assert_allclose(np.asarray(wide[:, D + 8 :]), np.asarray(cam[:, 8:]), atol=2e-6)
    vm = fx.vignetting_map(H, W + D, K_ext, 0.4, corner2=c2)
    np.testing.assert_allclose(np.asarray(vm[:, D:]), np.asarray(fx.vignetting_map(H, W, K, 0.4)))
    fn = extension_camera(cfg, W)
    b = lambda x: jnp.asarray(x)[None]
    ext = fn(b(rad[:, :D]), b(dep[:, :D]), b(rad[:, D:]), b(dep[:, D:]), jnp.asarray(K_ext),
             b(1.3), b(om), b(vel), key[None], jnp.int32(5))[0]  # fmt: skip
    np.testing.assert_allclose(np.asarray(ext), np.asarray(wide[:, :D]), atol=2e-6)


@pytest.fixture(scope="module")
def flights():
    return {
        f: simulate_sequence(seed=s, num_frames=5, image_size=(W, H), forest=f) for f, s in FLIGHTS
    }


def _bands(seq):
    """(valid fraction, median |stereo - exact| / exact) of the left D columns and the rest,
    over surface pixels whose disparity SGBM can find (0.5 px to D - 1 px)."""
    d, sd = seq.depths, seq.stereo_depths
    fxb = seq.K[0, 0] * seq.baseline
    surface = (d > 0) & (d * (D - 1) >= fxb) & (d * 0.5 <= fxb)
    out = []
    for cols in (np.arange(W) < D, np.arange(W) >= D):
        m = surface & cols
        v = m & (sd > 0)
        out.append((v.sum() / m.sum(), np.median(np.abs(sd[v] - d[v]) / d[v]), v.sum()))
    return out


def test_left_band_has_stereo_depth(flights):
    for name, seq in flights.items():
        assert num_disparities(StereoConfig(), W) == D
        (band, _, _), (rest, _, _) = _bands(seq)
        assert band >= 0.8 * rest, (name, band, rest)
        # Before: SGBM on the stored (camera) pair is blind there.
        old = sgbm_depth(seq.rgb(0), seq.right(0), float(seq.K[0, 0]), seq.baseline)
        assert not np.any(old[:, :D] > 0)


def test_left_band_stereo_depth_is_as_accurate_as_the_rest(flights):
    """The rest of the image has a median relative error of 0.11-0.26 on these flights at
    160x120 with the default effects (0.17 pooled here); the band lies at the image's edge,
    where the untouched right edge has 1.0-1.8x the centre's error: 1.5x the rest's median."""
    band = [b for s in flights.values() for b in [_bands(s)]]
    err = lambda i: np.average([b[i][1] for b in band], weights=[b[i][2] for b in band])
    assert err(0) <= 1.5 * err(1), (err(0), err(1))
    assert err(1) < 0.25


def test_camera_frames_do_not_depend_on_stereo(flights):
    seq = flights["summer"]
    mono = simulate_sequence(seed=0, num_frames=5, image_size=(W, H), forest="summer", stereo=False)
    np.testing.assert_array_equal(seq.frames, mono.frames)
    np.testing.assert_array_equal(seq.right_frames, mono.right_frames)
    np.testing.assert_array_equal(seq.depths, mono.depths)
    np.testing.assert_array_equal(seq.surfaces, mono.surfaces)


def test_clean_pair_is_widened_too():
    seq = simulate_sequence(
        seed=2,
        num_frames=3,
        image_size=(W, H),
        forest="summer",
        stereo=StereoConfig(use_clean_images=True),
    )
    (band, _, _), (rest, _, _) = _bands(seq)
    assert band >= 0.8 * rest
