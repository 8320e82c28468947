"""Flow store codec: quantisation round trip, dense_flow names, .flo vs OpenCV, cache folders."""

import json

import cv2
import numpy as np
import pytest

from introspect_jax.flow import codec


def smooth_flow(h=24, w=32, seed=0, scale=12.0):
    rng = np.random.default_rng(seed)
    base = rng.normal(0, scale, (h // 4, w // 4, 2)).astype(np.float32)
    return cv2.resize(base, (w, h), interpolation=cv2.INTER_CUBIC)


def test_quantise_round_trip_within_half_a_step():
    flow = np.random.default_rng(0).uniform(-25, 25, (20, 30, 2)).astype(np.float32)
    step = codec.quantisation_step(20.0)
    assert step == pytest.approx(40 / 255)  # the same float64 formula: rel 1e-6 is ample
    back = codec.dequantise(codec.quantise(flow, 20.0), 20.0)
    clipped = np.clip(flow, -20, 20)
    # Half a step, plus float32 rounding of the level (~255 eps) and of values <= 20 (~1e-6).
    assert np.abs(back - clipped).max() <= step / 2 + 1e-5
    assert codec.quantise(np.array([-20.0, 0.0, 20.0, 100.0]), 20.0).tolist() == [0, 128, 255, 255]
    with pytest.raises(ValueError, match="NaN"):
        codec.quantise(np.array([np.nan]))


@pytest.mark.parametrize("fmt,levels", [("png", 0.5), ("jpg", 2.0)])
def test_image_round_trip(tmp_path, fmt, levels):
    # PNG is lossless: within half a step. JPEG (quality 95) on a flow as smooth as real ones
    # (variation over ~8 px): within 2 steps, within half a step on average.
    rng = np.random.default_rng(0)
    flow = cv2.resize(
        rng.normal(0, 6, (3, 4, 2)).astype(np.float32), (32, 24), interpolation=cv2.INTER_CUBIC
    )
    px, py = codec.write_flow_images(tmp_path, 1, flow, fmt=fmt)
    assert (px.name, py.name) == (f"flow_x_00001.{fmt}", f"flow_y_00001.{fmt}")
    back = codec.read_flow_images(tmp_path, 1, fmt=fmt)
    assert back.shape == flow.shape and back.dtype == np.float32
    err = np.abs(back - np.clip(flow, -20, 20))
    # + 1e-5: float32 rounding of the levels and of values <= 20, as above.
    assert err.max() <= levels * codec.quantisation_step() + 1e-5
    if fmt == "jpg":
        assert err.mean() <= 0.5 * codec.quantisation_step()


def test_names_and_reader_errors(tmp_path):
    assert codec.flow_image_names(12) == ("flow_x_00012.jpg", "flow_y_00012.jpg")
    with pytest.raises(ValueError, match="1-based"):
        codec.flow_image_names(0)
    with pytest.raises(codec.FlowStoreError, match="flow_x_00003.jpg does not exist"):
        codec.read_flow_images(tmp_path, 3)
    (tmp_path / "flow_x_00001.jpg").write_bytes(b"not a jpeg")
    (tmp_path / "flow_y_00001.jpg").write_bytes(b"not a jpeg")
    with pytest.raises(codec.FlowStoreError, match="flow_x_00001.jpg is not a readable"):
        codec.read_flow_images(tmp_path, 1)


def test_flo_round_trip_and_opencv_compatibility(tmp_path):
    flow = smooth_flow(seed=1)
    ours = tmp_path / "a.flo"
    codec.write_flo(ours, flow)
    # .flo stores the float32 values themselves: bit-identical.
    np.testing.assert_array_equal(codec.read_flo(ours), flow)
    np.testing.assert_array_equal(cv2.readOpticalFlow(str(ours)), flow)
    theirs = tmp_path / "b.flo"
    assert cv2.writeOpticalFlow(str(theirs), flow)
    np.testing.assert_array_equal(codec.read_flo(theirs), flow)
    assert ours.read_bytes() == theirs.read_bytes()


def test_flo_errors(tmp_path):
    bad = tmp_path / "bad.flo"
    bad.write_bytes(b"XIEH" + b"\0" * 20)
    with pytest.raises(codec.FlowStoreError, match="bad.flo: bad magic"):
        codec.read_flo(bad)
    trunc = tmp_path / "trunc.flo"
    codec.write_flo(trunc, smooth_flow())
    trunc.write_bytes(trunc.read_bytes()[:-10])
    with pytest.raises(codec.FlowStoreError, match="trunc.flo.*truncated"):
        codec.read_flo(trunc)
    with pytest.raises(codec.FlowStoreError, match="missing.flo does not exist"):
        codec.read_flo(tmp_path / "missing.flo")


def test_cache_folder_marker(tmp_path):
    folder = tmp_path / "Class" / "v_video"
    codec.begin_video(folder)
    flows = [smooth_flow(seed=s) for s in range(3)]
    for i, f in enumerate(flows, 1):
        codec.write_flow_images(folder, i, f, fmt="png")
    assert not codec.is_complete(folder)
    with pytest.raises(codec.FlowStoreError, match="incomplete"):
        codec.read_video_flows(folder)
    codec.mark_complete(folder, num_flows=3, height=24, width=32, bound=20.0, fmt="png")
    assert codec.is_complete(folder)
    meta = json.loads((folder / codec.MARKER).read_text())
    assert meta["num_flows"] == 3
    back = codec.read_video_flows(folder)
    assert back.shape == (3, 24, 32, 2)
    # PNG is lossless: half a step, plus float32 rounding (see the round-trip test above).
    assert (
        np.abs(back - np.clip(np.stack(flows), -20, 20)).max()
        <= codec.quantisation_step() / 2 + 1e-5
    )
    # A half-written folder is emptied when it is begun again.
    codec.begin_video(folder)
    assert list(folder.iterdir()) == []
    # The marker refuses to mark a folder whose files are missing.
    with pytest.raises(codec.FlowStoreError, match="was not written"):
        codec.mark_complete(folder, num_flows=2, height=24, width=32, bound=20.0, fmt="png")
    (folder / codec.MARKER).write_text("{broken")
    assert not codec.is_complete(folder)
