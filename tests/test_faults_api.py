"""Bad input at public entry points (issue 16, "API cases"): direct alignment refuses 8-bit or
0-255 images, a non-rigid or non-finite ``T_init`` and images too small for its pyramid with an
error naming the argument, keeps ``T_init`` on degenerate input (also under ``jit``), and the
online introspector refuses parameters that do not fit its config, naming the file and leaf."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from introspect_jax.artifacts import ArtifactError
from introspect_jax.vo import AlignConfig, align, align_batch
from introspect_jax.vo import synthetic as syn

# Small enough to compile in seconds: 32x24 images, two levels. Every eager test below calls
# align with (image, idepth, image, K, T_init) of these shapes and this config: one compile.
CFG = AlignConfig(num_levels=2, iterations=(6, 6), points_per_level=400)
SIZE = (32, 24)


@pytest.fixture(scope="module")
def pair():
    T = syn.se3_matrix([0.002, 0.004, 0.0], [0.02, 0.0, 0.05])
    p = syn.make_pair(T, size=SIZE)
    d = p["depth_ref"]
    p["idepth_ref"] = np.where(d > 0, 1.0 / np.maximum(d, 1e-6), 0.0).astype(np.float32)
    return p


def _T0():
    T0 = np.eye(4, dtype=np.float32)
    T0[0, 3] = 0.01
    return T0


def _args(p):
    return p["image_ref"], p["idepth_ref"], p["image_cur"], p["K"]


# -- case 1: image dtype and range ---------------------------------------------------------------


def test_align_refuses_integer_images(pair):
    ref, d, cur, K = _args(pair)
    u8 = np.round(ref * 255).astype(np.uint8)
    with pytest.raises(TypeError, match=r"image_ref.*uint8.*float32 in \[0, 1\]"):
        align(u8, d, cur, K, config=CFG)
    with pytest.raises(TypeError, match=r"images_cur.*uint8.*float32 in \[0, 1\]"):
        align_batch(ref[None], d[None], u8[None], K, config=CFG)


def test_align_refuses_images_outside_unit_range_eagerly(pair):
    ref, d, cur, K = _args(pair)
    with pytest.raises(ValueError, match=r"image_cur.*\[0, 1\]"):
        align(ref, d, cur * 255.0, K, config=CFG)
    with pytest.raises(ValueError, match=r"image_ref.*\[0, 1\]"):
        align(ref - 0.5, d, cur, K, config=CFG)
    with pytest.raises(ValueError, match=r"images_ref.*\[0, 1\]"):
        align_batch(ref[None] * 255.0, d[None], cur[None], K, config=CFG)


# -- case 2: T_init and K ------------------------------------------------------------------------


def test_align_refuses_a_bad_T_init_or_K_eagerly(pair):
    ref, d, cur, K = _args(pair)
    nan = np.full((4, 4), np.nan, np.float32)
    scaled = np.diag([2.0, 2.0, 2.0, 1.0]).astype(np.float32)  # not a rotation
    mirror = np.diag([-1.0, 1.0, 1.0, 1.0]).astype(np.float32)  # orthonormal, det -1
    last = np.eye(4, dtype=np.float32)
    last[3, 0] = 0.5
    for bad, why in ((nan, "NaN"), (scaled, "rotation"), (mirror, "rotation"), (last, "row")):
        with pytest.raises(ValueError, match=f"T_init.*{why}"):
            align(ref, d, cur, K, T_init=bad, config=CFG)
    with pytest.raises(ValueError, match="T_init.*NaN"):
        align_batch(ref[None], d[None], cur[None], K, T_init=nan[None], config=CFG)
    with pytest.raises(ValueError, match="K.*NaN"):
        align_batch(ref[None], d[None], cur[None], np.full((3, 3), np.nan), config=CFG)


def test_bad_T_init_under_jit_is_kept_and_not_converged(pair):
    ref, d, cur, K = _args(pair)
    f = jax.jit(lambda a, b, c, T: align(a, b, c, K, T_init=T, config=CFG))
    nan = np.full((4, 4), np.nan, np.float32)
    r = f(ref, d, cur, nan)
    assert not bool(r.converged) and int(r.iterations) == 0
    assert np.all(np.isnan(np.asarray(r.T_cur_ref)))  # T_init as given: the NaN stays visible
    for name in ("cost", "good_ratio", "good_area", "usage"):
        assert np.isfinite(float(getattr(r, name))), name
    scaled = np.diag([2.0, 2.0, 2.0, 1.0]).astype(np.float32)
    r = f(ref, d, cur, scaled)
    assert not bool(r.converged) and int(r.iterations) == 0
    np.testing.assert_array_equal(np.asarray(r.T_cur_ref), scaled)
    # The value checks are eager-only: under jit a 0-255 image is not refused (documented).
    f(ref, d, cur * 255.0, _T0())


# -- case 3: images too small, degenerate input --------------------------------------------------


def test_image_too_small_for_the_pyramid_raises_naming_the_minimum():
    rng = np.random.default_rng(0)
    img = rng.uniform(0.1, 0.9, (8, 8)).astype(np.float32)
    d = np.full((8, 8), 0.5, np.float32)
    K = syn.default_K(8, 8)
    # Default config (4 levels, quality on level 1): the 8x8 image used to come back with the
    # pose moved by metres; its level 1 is 4x4, with no pixel inside the 2-pixel border.
    with pytest.raises(ValueError, match=r"8x8.*too small.*16x16"):
        align(img, d, img[::-1], K)
    # A static shape check: raised under jit as well.
    with pytest.raises(ValueError, match=r"8x8.*too small"):
        jax.jit(lambda a, b: align(a, d, b, K))(img, img[::-1])
    with pytest.raises(ValueError, match=r"8x8.*too small"):
        align_batch(img[None], d[None], img[None], K)


def test_too_few_points_keeps_T_init(pair):
    ref, d, cur, K = _args(pair)
    patch = np.zeros_like(d)
    patch[8:13, 10:16] = d[8:13, 10:16]  # ~30 usable points, fewer than min_points = 50
    T0 = _T0()
    r = align(ref, patch, cur, K, T_init=T0, config=CFG)
    assert int(r.num_points) < CFG.min_points and not bool(r.converged)
    # The pose stays T_init (re-normalised through a quaternion: a few eps).
    np.testing.assert_allclose(np.asarray(r.T_cur_ref), T0, atol=1e-6)
    for f in r._fields:
        assert np.all(np.isfinite(np.asarray(getattr(r, f), np.float64))), f


def test_not_converged_with_enough_points_keeps_the_estimate(pair):
    ref, d, cur, K = _args(pair)
    T0 = _T0()
    good = align(ref, d, cur, K, T_init=T0, config=CFG)
    # The same alignment, judged with an unreachable good-area threshold: not converged, but
    # the pose is the LM's estimate (not T_init), for the caller to use or not.
    strict = align(ref, d, cur, K, T_init=T0, config=CFG.replace(min_good_area=1.0))
    assert bool(good.converged) and not bool(strict.converged)
    assert int(strict.iterations) > 0
    np.testing.assert_allclose(np.asarray(strict.T_cur_ref), np.asarray(good.T_cur_ref), atol=0)
    assert np.abs(np.asarray(strict.T_cur_ref) - T0).max() > 1e-3


# -- case 4: Introspector.load checks the parameter shapes against the config ---------------------


def _tiny_introspection_config(feature_dim=16, flow_length=2):
    from introspect_jax.introspection.config import IntrospectionConfig
    from introspect_jax.introspection.dataset import IntrospectionDataConfig
    from introspect_jax.models.alexnet import TwoStackConfig, tiny_stack

    s = tiny_stack()
    data = IntrospectionDataConfig(
        systems=("vo",), flow_size=(40, 30), flow_length=flow_length, image_size=67
    )
    model = TwoStackConfig(s, s, 67, flow_length, feature_dim, num_classes=3)
    return IntrospectionConfig(data=data, model=model)


def _save_tiny_introspector(workdir, cfg, reg_dim=None):
    from introspect_jax.introspection.online import save_introspector
    from introspect_jax.models import regressor as hinge
    from introspect_jax.models.alexnet import TwoStackAlexNet

    S, L = cfg.model.image_size, cfg.model.flow_length
    init = lambda k: TwoStackAlexNet(cfg.model).init(  # noqa: E731
        k, jnp.zeros((1, S, S, 3)), jnp.zeros((1, S, S, 2 * L))
    )["params"]
    shapes = jax.eval_shape(init, jax.random.key(0))
    net = jax.tree.map(lambda s: np.zeros(s.shape, s.dtype), shapes)  # no compute, no training
    dim = cfg.model.feature_dim if reg_dim is None else reg_dim
    reg = hinge.from_params({"w": np.zeros(dim, np.float32), "b": np.float32(0.0)})
    return save_introspector(workdir, net, {"vo": reg}, cfg)


def test_introspector_load_refuses_parameters_of_another_config(tmp_path):
    from introspect_jax.introspection.online import INTROSPECTOR_META, Introspector

    cfg = _tiny_introspection_config()
    _save_tiny_introspector(tmp_path / "ok", cfg)
    intro = Introspector.load(tmp_path / "ok")
    assert intro.config == cfg

    # The parameters of one config, the json of another (fc8 width 16 -> 24).
    pfile = _save_tiny_introspector(tmp_path / "mixed", cfg)
    other = _tiny_introspection_config(feature_dim=24)
    (tmp_path / "mixed" / INTROSPECTOR_META).write_text(json.dumps(other.to_dict()))
    with pytest.raises(ArtifactError, match=r"introspector\.msgpack.*fc8.*\(16,\).*\(24,\)") as e:
        Introspector.load(tmp_path / "mixed")
    assert str(pfile) in str(e.value)

    # Another flow length: the temporal stack's first convolution differs.
    _save_tiny_introspector(tmp_path / "flows", cfg)
    other = _tiny_introspection_config(flow_length=3)
    (tmp_path / "flows" / INTROSPECTOR_META).write_text(json.dumps(other.to_dict()))
    with pytest.raises(ArtifactError, match=r"temporal.*conv1.*saved .* expected"):
        Introspector.load(tmp_path / "flows")

    # A regressor of the wrong feature dimension.
    _save_tiny_introspector(tmp_path / "reg", cfg, reg_dim=7)
    with pytest.raises(ArtifactError, match=r"regressors/vo.*w.*\(7,\).*\(16,\)"):
        Introspector.load(tmp_path / "reg")
