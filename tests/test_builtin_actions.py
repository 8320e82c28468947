"""The built-in action dataset: official layouts, readable splits, class-specific motion, resume."""

import numpy as np
import pytest

from introspect_jax.data import builtin_actions as B
from introspect_jax.data.hmdb51 import load_hmdb51_split
from introspect_jax.data.splits import resolve_video
from introspect_jax.data.ucf101 import load_ucf101_split
from introspect_jax.data.video import read_video
from introspect_jax.flow.classic import dis_flow

CFG = B.BuiltinActionsConfig(frames=6, width=64, height=48, ucf_groups=21, hmdb_clips_per_class=10)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("actions")
    return root, B.write_builtin_actions(root, CFG, progress=False)


def test_layout_and_splits_read_by_the_official_readers(dataset):
    root, paths = dataset
    assert (paths["ucf101_splits"] / "classInd.txt").read_bytes().startswith(b"1 PanLeft\r\n")
    for k in (1, 2, 3):
        train, test, names = load_ucf101_split(
            paths["ucf101_splits"], k, video_root=paths["ucf101_videos"]
        )
        assert names == list(B.UCF_CLASSES)
        assert len(test) == 7 * len(names) and len(train) == 14 * len(names)
        groups = {int(r.split("_g")[1][:2]) for r, _ in test}
        assert groups == set(range(7 * (k - 1) + 1, 7 * k + 1))
        htrain, htest, hnames = load_hmdb51_split(
            paths["hmdb51_splits"], k, video_root=paths["hmdb51_videos"]
        )
        assert hnames == sorted(B.HMDB_CLASSES)
        assert len(htrain) == 7 * len(hnames) and len(htest) == 2 * len(hnames)  # one tag-0
    rel = load_ucf101_split(paths["ucf101_splits"], 1)[0][0][0]
    clip = read_video(resolve_video(str(paths["ucf101_videos"]), rel))
    assert clip.shape == (CFG.frames, CFG.height, CFG.width, 3)


@pytest.mark.parametrize(
    "name,axis,sign",
    [("PanRight", 0, 1), ("PanLeft", 0, -1), ("TiltDown", 1, 1), ("TiltUp", 1, -1)],
)
def test_actor_moves_as_its_class_says_relative_to_the_drifting_scene(name, axis, sign):
    cfg = B.BuiltinActionsConfig(frames=6, width=128, height=96)
    clip, masks = B.make_clip(name, np.random.default_rng(3), cfg, with_masks=True)
    grey = [np.asarray(f.mean(-1), np.uint8) for f in clip]
    flow = dis_flow(grey[2], grey[3])
    inner = masks[2] & masks[3]
    outer = ~(masks[2] | masks[3])
    rel = np.median(flow[inner], axis=0) - np.median(flow[outer], axis=0)
    # DIS flow on uint8 frames, not a rounding bound: the actor moves ~3 px along its axis and
    # ~0.05 px across it; 1 px / 0.75 px thresholds leave room for other OpenCV builds of DIS.
    assert sign * rel[axis] > 1.0
    assert abs(rel[1 - axis]) < 0.75
    assert np.abs(np.median(flow[outer], axis=0)).max() <= cfg.camera_drift + 0.5


def test_written_clip_is_the_generated_one(dataset):
    _, paths = dataset
    clip = read_video(paths["ucf101_videos"] / "ZoomIn" / "v_ZoomIn_g01_c01.avi", as_uint8=True)
    ref = B.make_clip("ZoomIn", np.random.default_rng((CFG.seed, 0, 4, 1, 1)), CFG)
    assert clip.shape == ref.shape
    # XVID is lossy: ~4.6 grey levels mean error on these small textured frames; 12 allows
    # other encoder builds and still fails on a wrong or shifted clip (tens of levels).
    assert np.abs(clip.astype(np.float32) - ref).mean() < 12.0


def test_rewrite_is_a_no_op_and_other_config_is_refused(dataset):
    root, paths = dataset
    clip = paths["ucf101_videos"] / "ZoomIn" / "v_ZoomIn_g03_c01.avi"
    mtime = clip.stat().st_mtime_ns
    assert B.write_builtin_actions(root, CFG, progress=False) == paths
    assert clip.stat().st_mtime_ns == mtime
    with pytest.raises(ValueError, match="another config"):
        B.write_builtin_actions(root, CFG.replace(frames=7), progress=False)


def test_resume_completes_a_partial_dataset(tmp_path):
    cfg = CFG.replace(ucf_groups=21, hmdb_clips_per_class=3)
    paths = B.write_builtin_actions(tmp_path, cfg, progress=False)
    victim = paths["hmdb51_videos"] / "orbit" / "orbit_001.avi"
    victim.unlink()
    (tmp_path / B.MARKER).unlink()  # as if killed before the end
    B.write_builtin_actions(tmp_path, cfg, progress=False)
    assert victim.exists() and (tmp_path / B.MARKER).exists()
