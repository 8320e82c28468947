"""The conventions training and inference share, one function each (issue 15): against OpenCV
and NumPy references, eagerly, under jit and under vmap; and the layer contract."""

import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from introspect_jax import artifacts, parallel
from introspect_jax.flow import codec
from introspect_jax.geometry.depth import safe_inverse
from introspect_jax.image import area_matrices, resize_area, rgb_to_grey

REPO = Path(__file__).resolve().parents[1]

# (src (w, h), dst (w, h)): both axes shrunk (integer and fractional factors), one enlarged,
# both enlarged, unchanged.
SIZES = [
    ((160, 120), (80, 60)),
    ((160, 120), (115, 115)),
    ((96, 72), (67, 67)),
    ((80, 60), (67, 67)),
    ((40, 30), (67, 67)),
    ((33, 21), (33, 21)),
]


def test_lint_imports_keeps_the_layer_contract():
    """A new import against the layers (or a cycle between siblings) fails the suite."""
    exe = shutil.which("lint-imports") or str(Path(sys.executable).with_name("lint-imports"))
    out = subprocess.run([exe], cwd=REPO, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stdout + out.stderr
    assert "Contracts: 2 kept, 0 broken." in out.stdout


@pytest.mark.parametrize(("src", "dst"), SIZES)
def test_resize_area_jax_equals_opencv(src, dst):
    rng = np.random.default_rng(0)
    img = rng.random((src[1], src[0], 3)).astype(np.float32)
    ref = cv2.resize(img, dst, interpolation=cv2.INTER_AREA)
    assert resize_area(img, dst).shape == ref.shape == (dst[1], dst[0], 3)
    np.testing.assert_array_equal(resize_area(img, dst), ref)  # NumPy: OpenCV itself
    # Float32 sums of at most ~2 x 2 / scale^-1 terms in another order: a few ulp of [0, 1].
    ours = np.asarray(resize_area(jnp.asarray(img), dst))
    np.testing.assert_allclose(ours, ref, atol=2e-6, rtol=0)
    jitted = jax.jit(lambda x: resize_area(x, dst))(jnp.asarray(img))
    np.testing.assert_allclose(np.asarray(jitted), ref, atol=2e-6, rtol=0)
    batch = rng.random((2, src[1], src[0])).astype(np.float32)
    vm = jax.vmap(lambda x: resize_area(x, dst))(jnp.asarray(batch))
    for k in range(2):
        r = cv2.resize(batch[k], dst, interpolation=cv2.INTER_AREA)
        np.testing.assert_allclose(np.asarray(vm[k]), r, atol=2e-6, rtol=0)


@pytest.mark.parametrize(("src", "dst"), SIZES)
def test_resize_area_of_levels_is_opencv_uint8_within_one_level(src, dst):
    """The flow stack: OpenCV resizes stored uint8 levels (rounding, fixed point when an axis
    is enlarged), the online path the same levels as float and rounds: one level at most."""
    rng = np.random.default_rng(1)
    q = rng.integers(0, 256, (src[1], src[0], 6), dtype=np.uint8)
    ref = resize_area(q, dst)  # cv2, four channels at a time
    assert ref.dtype == np.uint8 and ref.shape == (dst[1], dst[0], 6)
    ours = np.round(np.asarray(resize_area(jnp.asarray(q, jnp.float32), dst)))
    assert np.abs(ours - ref.astype(np.float64)).max() <= 1


def test_area_matrices_are_averages():
    wy, wx = area_matrices((160, 120), (115, 115))
    np.testing.assert_allclose(wy.sum(1), 1.0, atol=1e-6)
    np.testing.assert_allclose(wx.sum(1), 1.0, atol=1e-6)
    with pytest.raises(ValueError, match="sizes"):
        area_matrices((0, 4), (2, 2))


def test_rgb_to_grey_numpy_jax_and_opencv_agree():
    rng = np.random.default_rng(2)
    rgb = rng.random((4, 9, 7, 3)).astype(np.float32)
    ref = cv2.cvtColor(rgb[0], cv2.COLOR_RGB2GRAY)
    np.testing.assert_allclose(rgb_to_grey(rgb[0]), ref, atol=1e-6)
    assert isinstance(rgb_to_grey(rgb), np.ndarray) and rgb_to_grey(rgb).dtype == np.float32
    # The same three products; XLA may fuse them into FMAs: two roundings of a value <= 1 apart.
    tol = 2 * np.finfo(np.float32).eps
    jitted = jax.jit(rgb_to_grey)(jnp.asarray(rgb))
    np.testing.assert_allclose(np.asarray(jitted), rgb_to_grey(rgb), atol=tol, rtol=0)
    mapped = jax.vmap(rgb_to_grey)(jnp.asarray(rgb))
    np.testing.assert_allclose(np.asarray(mapped), rgb_to_grey(rgb), atol=tol, rtol=0)


def test_flow_levels_numpy_and_jax_are_one_quantisation():
    rng = np.random.default_rng(3)
    flow = rng.uniform(-30, 30, (5, 6, 2)).astype(np.float32)
    q = codec.quantise(flow)
    assert q.dtype == np.uint8
    np.testing.assert_array_equal(codec.to_levels(flow), q.astype(np.float32))
    np.testing.assert_array_equal(np.asarray(jax.jit(codec.to_levels)(jnp.asarray(flow))), q)
    back = codec.dequantise(q)
    np.testing.assert_array_equal(np.asarray(codec.dequantise(jnp.asarray(q))), back)
    inside = np.abs(flow) <= codec.DEFAULT_BOUND
    step = codec.quantisation_step()
    assert np.abs(back - flow)[inside].max() <= step / 2 + 1e-5
    np.testing.assert_array_equal(back[~inside], np.sign(flow[~inside]) * codec.DEFAULT_BOUND)


def test_safe_inverse_numpy_jax_and_its_gradient():
    d = np.array([0.0, 2.0, np.inf, -1.0, np.nan, 0.5], np.float32)
    want = np.array([0.0, 0.5, 0.0, 0.0, 0.0, 2.0], np.float32)
    np.testing.assert_array_equal(safe_inverse(d), want)
    np.testing.assert_array_equal(np.asarray(jax.jit(safe_inverse)(jnp.asarray(d))), want)
    g = jax.grad(lambda x: safe_inverse(x).sum())(jnp.asarray(d))
    assert np.all(np.isfinite(np.asarray(g)))
    np.testing.assert_array_equal(safe_inverse(d, d > 1.0), [0, 0.5, 0, 0, 0, 0])


def test_pad_batch_repeats_the_last_row():
    x = {"a": np.arange(6).reshape(3, 2), "b": np.ones((3,), np.float32)}
    out = parallel.pad_batch(x, 5)
    np.testing.assert_array_equal(out["a"], [[0, 1], [2, 3], [4, 5], [4, 5], [4, 5]])
    assert out["b"].shape == (5,)
    assert parallel.pad_batch(x, 3)["a"] is x["a"]
    with pytest.raises(ValueError, match="cannot be padded"):
        parallel.pad_batch(x, 2)


def test_artifact_files_round_trip_and_name_the_file(tmp_path):
    tree = {"w": jnp.arange(3.0), "name": "clip", "nested": {"b": np.zeros((2, 2), np.int32)}}
    path = artifacts.save_artifact(
        tmp_path / "a", tree, {"k": 1}, params_file="p.msgpack", meta_file="p.json"
    )
    assert path == tmp_path / "a" / "p.msgpack" and not list((tmp_path / "a").glob("*.tmp"))
    got, meta, pfile = artifacts.load_artifact(
        tmp_path / "a", params_file="p.msgpack", meta_file="p.json"
    )
    assert meta == {"k": 1} and pfile == path and got["name"] == "clip"
    np.testing.assert_array_equal(got["w"], [0, 1, 2])
    got2, _, _ = artifacts.load_artifact(path, params_file="p.msgpack", meta_file="p.json")
    np.testing.assert_array_equal(got2["nested"]["b"], np.zeros((2, 2)))
    with pytest.raises(FileNotFoundError, match=r"nowhere.*p\.json.*does not exist \(run X\)"):
        artifacts.load_artifact(
            tmp_path / "nowhere", params_file="p.msgpack", meta_file="p.json", written_by="run X"
        )
    path.write_bytes(b"\x00 not msgpack")
    with pytest.raises(artifacts.ArtifactError, match=r"p\.msgpack: unreadable"):
        artifacts.load_artifact(tmp_path / "a", params_file="p.msgpack", meta_file="p.json")
    (tmp_path / "a" / "p.json").write_text("[1, 2]")
    with pytest.raises(artifacts.ArtifactError, match=r"p\.json: expected a JSON object"):
        artifacts.read_meta(tmp_path / "a" / "p.json")


def test_every_artifact_error_is_one_type():
    from introspect_jax.models.weights import WeightFileError
    from introspect_jax.perception import PerceptionFileError

    assert issubclass(WeightFileError, artifacts.ArtifactError)
    assert issubclass(PerceptionFileError, artifacts.ArtifactError)
    assert issubclass(artifacts.MissingArtifactError, FileNotFoundError)


def test_training_pipeline_and_online_introspector_make_the_same_network_inputs(tmp_path):
    """The same frames through the dataset's reader (flow store on disk, OpenCV area resizes,
    uint8) and through ``Introspector`` (one jitted step, TV-L1 on the device): the same
    frame and flow-stack levels, within one quantisation level (the uint8 rounding inside
    OpenCV's resize against rounding after it; TV-L1 batched against single, which can move a
    flow across a level boundary only where it sits within float error of one)."""
    from introspect_jax.data.flow_store import demo_sequences
    from introspect_jax.introspection import dataset as D
    from introspect_jax.introspection.online import Introspector
    from introspect_jax.models import regressor as hinge
    from introspect_jax.runs import introspection

    cfg = introspection.preset("smoke")
    cfg = cfg.replace(data=cfg.data.replace(extract=D.ExtractConfig(workers=0, fmt="png")))
    cfg = cfg.replace(model=cfg.model.replace(num_classes=len(cfg.data.systems) * cfg.num_bins))
    (seq,) = demo_sequences(num=1, frames=5, size=(96, 72))
    D.extract_flows([seq], tmp_path / "store", cfg.data, progress=False)
    reader = D.FrameReader(
        [seq], tmp_path / "store", D.frame_refs([seq]), np.zeros((len(seq), 3)), cfg.data
    )
    regs = {
        s: hinge.from_params({"w": jnp.zeros(8), "b": jnp.float32(0.5)}) for s in cfg.data.systems
    }
    intro = Introspector({}, regs, cfg)  # the network is not run: its inputs are compared
    step = jax.jit(intro.network_inputs)
    state = intro.initial_state()
    for t in range(len(seq)):
        state, online = step(state, jnp.asarray(seq.rgb(t)))
        train = reader(t)
        assert online["frame"].shape == train["frame"].shape
        assert online["flow"].shape == train["flow"].shape
        assert np.abs(np.asarray(online["frame"]) - train["frame"]).max() <= 1
        if t >= 1:  # frame 0 has no flow yet online (a zero stack), the store repeats flow 1
            diff = np.abs(np.asarray(online["flow"]) - train["flow"].astype(np.float32))
            assert diff.max() <= 1, (t, diff.max())
