"""Loud failures of the data readers (issue 16, "the data cases"): broken sequences, guessed
intrinsics, bad K and frame sizes, TUM clocks and ground truth, incomplete or overlapping action
splits. Each case raises an error naming the file (and line) instead of going on quietly.

Fixtures are tiny (8x6 frames, 2-3 frames, a handful of split lines); nothing is compiled.
"""

import json

import cv2
import numpy as np
import pytest

from introspect_jax.data import formats as F
from introspect_jax.data.hmdb51 import load_hmdb51_split
from introspect_jax.data.sequence import InMemorySequence
from introspect_jax.data.splits import SplitFileError
from introspect_jax.data.ucf101 import load_ucf101_split

W, H = 8, 6
K_TINY = [[10.0, 0.0, 3.5], [0.0, 10.0, 2.5], [0.0, 0.0, 1.0]]


def _ours(root, n=2):
    """A tiny sequence in our format (rgb, depth and stereo depth, 8x6 px) written to ``root``."""
    rng = np.random.default_rng(0)
    seq = InMemorySequence(
        name="tiny",
        K=np.array(K_TINY),
        image_size=(W, H),
        fps=10.0,
        timestamps=np.arange(n) / 10.0,
        poses=np.tile(np.eye(4), (n, 1, 1)),
        baseline=0.1,
        frames=rng.uniform(0, 1, (n, H, W, 3)).astype(np.float32),
        depths=np.full((n, H, W), 2.0, np.float32),
        stereo_depths=np.full((n, H, W), 2.0, np.float32),
    )
    return F.write_sequence(seq, root)


def _nan_pose(root):
    """Our sequence whose second pose line holds a NaN."""
    _ours(root)
    gt = root / "groundtruth.txt"
    lines = gt.read_text().splitlines()
    lines[2] = "0.1 nan 0 0 0 0 0 1"
    gt.write_text("\n".join(lines) + "\n")
    return root


def _tum(root, n=3, depth_offset=0.005, gt_offset=0.0, groundtruth=True):
    """A tiny TUM RGB-D folder: colour at 30 Hz, depth ``depth_offset`` s later, ground truth at
    100 Hz shifted by ``gt_offset`` s."""
    (root / "rgb").mkdir(parents=True)
    (root / "depth").mkdir()
    t0 = 1305031102.175304
    rgb_t = t0 + np.arange(n) / 30.0
    lr, ld = ["# timestamp filename"], ["# timestamp filename"]
    for t in rgb_t:
        cv2.imwrite(str(root / "rgb" / f"{t:.6f}.png"), np.zeros((H, W, 3), np.uint8))
        td = t + depth_offset
        cv2.imwrite(str(root / "depth" / f"{td:.6f}.png"), np.full((H, W), 5000, np.uint16))
        lr.append(f"{t:.6f} rgb/{t:.6f}.png")
        ld.append(f"{td:.6f} depth/{td:.6f}.png")
    (root / "rgb.txt").write_text("\n".join(lr) + "\n")
    (root / "depth.txt").write_text("\n".join(ld) + "\n")
    if groundtruth:
        gt_t = t0 - 0.05 + gt_offset + np.arange(20) / 100.0
        (root / "groundtruth.txt").write_text("".join(f"{t:.4f} 0 0 0 0 0 0 1\n" for t in gt_t))
    return root


# ----------------------------------------------------------------------------- open_sequences


def test_open_sequences_parent_with_broken_sequences_raises_one_error_listing_each(tmp_path):
    parent = tmp_path / "parent"
    _ours(parent / "a_good")
    _nan_pose(parent / "b_nan_pose")
    _ours(parent / "c_bad_json")
    (parent / "c_bad_json" / "calibration.json").write_text('{"K": ')
    with pytest.raises(ValueError) as info:
        F.open_sequences([parent])
    msg = str(info.value)
    assert "b_nan_pose" in msg and "groundtruth.txt:3: non-finite" in msg
    assert "c_bad_json" in msg and "calibration.json:1: invalid JSON" in msg
    assert "a_good" not in msg
    assert isinstance(info.value, F.SequenceOpenError)
    assert [p.name for p, _ in info.value.failures] == ["b_nan_pose", "c_bad_json"]


def test_open_sequences_named_sequence_folder_raises_its_own_error(tmp_path):
    with pytest.raises(ValueError, match=r"groundtruth\.txt:3: non-finite"):
        F.open_sequences([_nan_pose(tmp_path / "seq")])


def test_open_sequences_skip_bad_reports_each_on_stderr(tmp_path, capsys):
    parent = tmp_path / "parent"
    _ours(parent / "a_good")
    _nan_pose(parent / "b_nan_pose")
    (parent / "notes").mkdir()  # no marker of any format: ignored, not reported
    (parent / "notes" / "readme.txt").write_text("hi")
    seqs = F.open_sequences([parent], skip_bad=True)
    assert [s.name for s in seqs] == ["a_good"]
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 1 and err[0].startswith(f"skipped {parent / 'b_nan_pose'}: ")
    assert "groundtruth.txt:3: non-finite" in err[0]
    assert [p.name for p, _ in seqs.skipped] == ["b_nan_pose"]
    # Everything broken: nothing to return, so it still raises.
    with pytest.raises(F.SequenceOpenError, match="b_nan_pose"):
        F.open_sequences([parent / "b_nan_pose"], skip_bad=True)


def test_open_sequences_names_missing_and_empty_paths(tmp_path):
    (tmp_path / "empty" / "sub").mkdir(parents=True)
    with pytest.raises(FileNotFoundError, match="empty"):
        F.open_sequences([tmp_path / "empty"])
    with pytest.raises(FileNotFoundError, match="nope"):
        F.open_sequences([tmp_path / "nope"])


# ----------------------------------------------------------------------------- intrinsics


def test_tum_folder_without_camera_name_or_intrinsics_raises(tmp_path):
    root = _tum(tmp_path / "my_recording")
    with pytest.raises(ValueError, match=r"my_recording.*intrinsics="):
        F.open_sequence(root)
    assert F.TumSequence(root, intrinsics="freiburg2").K[0, 0] == 520.9
    assert F.TumSequence(root, intrinsics=(1.0, 2.0, 3.0, 4.0)).K[1, 1] == 2.0
    np.testing.assert_array_equal(F.TumSequence(root, K=K_TINY).K, K_TINY)
    named = _tum(tmp_path / "rgbd_dataset_freiburg3_walk")
    assert F.open_sequence(named).K[0, 0] == 535.4


def test_our_folder_without_calibration_json_is_not_opened_as_tum(tmp_path):
    root = _ours(tmp_path / "seq_freiburg1")  # even a freiburg name does not make it TUM
    (root / "calibration.json").unlink()
    with pytest.raises(FileNotFoundError, match=r"calibration\.json"):
        F.open_sequence(root)


# ----------------------------------------------------------------------------- K, frame sizes


@pytest.mark.parametrize(
    "entry,value,match",
    [
        ((0, 0), float("nan"), "non-finite"),
        ((1, 2), float("inf"), "non-finite"),
        ((0, 0), 0.0, "focal"),
        ((1, 1), -5.0, "focal"),
    ],
)
def test_calibration_K_is_validated_when_opened(tmp_path, entry, value, match):
    root = _ours(tmp_path / "s")
    cpath = root / "calibration.json"
    calib = json.loads(cpath.read_text())
    calib["K"][entry[0]][entry[1]] = value
    cpath.write_text(json.dumps(calib))  # json writes NaN / Infinity, and reads them back
    with pytest.raises(ValueError, match=rf"calibration\.json: K .*{match}"):
        F.read_sequence(root)


@pytest.mark.parametrize("stream", ["rgb", "depth", "stereo_depth"])
def test_frame_of_wrong_size_names_the_png_and_both_sizes(tmp_path, stream):
    root = _ours(tmp_path / "s")
    seq = F.read_sequence(root)
    png = root / stream / "000001.png"
    img = cv2.imread(str(png), cv2.IMREAD_UNCHANGED)
    cv2.imwrite(str(png), cv2.resize(img, (W + 2, H), interpolation=cv2.INTER_NEAREST))
    with pytest.raises(ValueError, match=rf"{stream}/000001\.png: .*10x6.*8x6"):
        getattr(seq, stream)(1)
    getattr(seq, stream)(0)  # the right size still reads


def test_tum_frame_of_wrong_size_names_the_png(tmp_path):
    root = _tum(tmp_path / "rgbd_dataset_freiburg1_xyz")
    seq = F.TumSequence(root)
    d = sorted((root / "depth").glob("*.png"))[2]
    cv2.imwrite(str(d), np.zeros((H + 1, W), np.uint16))
    with pytest.raises(ValueError, match=rf"{d.name}: .*8x7.*8x6"):
        seq.depth(2)


# ----------------------------------------------------------------------------- TUM clocks, truth


def test_tum_nothing_associates_names_depth_txt_and_the_offsets(tmp_path):
    root = _tum(tmp_path / "rgbd_dataset_freiburg1_xyz", depth_offset=10.0)
    with pytest.raises(ValueError, match=r"depth\.txt: .*10\.0"):
        F.TumSequence(root)


def test_tum_without_groundtruth_needs_an_explicit_opt_out(tmp_path):
    root = _tum(tmp_path / "rgbd_dataset_freiburg1_xyz", groundtruth=False)
    with pytest.raises(FileNotFoundError, match=r"groundtruth\.txt.*require_groundtruth=False"):
        F.open_sequence(root)
    seq = F.TumSequence(root, require_groundtruth=False)
    assert len(seq) == 3 and np.isnan(seq.poses).all()


def test_tum_groundtruth_overlapping_no_frame_raises(tmp_path):
    root = _tum(tmp_path / "rgbd_dataset_freiburg1_xyz", gt_offset=100.0)
    with pytest.raises(ValueError, match=r"groundtruth\.txt: .*no rgb\.txt frame"):
        F.TumSequence(root)


def test_kitti_without_poses_file_needs_an_explicit_opt_out(tmp_path):
    d = tmp_path / "sequences" / "03"
    (d / "image_0").mkdir(parents=True)
    P = "10 0 3.5 0 0 10 2.5 0 0 0 1 0"
    (d / "calib.txt").write_text("".join(f"P{k}: {P}\n" for k in range(4)))
    (d / "times.txt").write_text("0.0\n0.1\n")
    for i in range(2):
        cv2.imwrite(str(d / "image_0" / f"{i:06d}.png"), np.zeros((H, W), np.uint8))
    with pytest.raises(FileNotFoundError, match=r"poses/03\.txt.*require_groundtruth=False"):
        F.KittiSequence(tmp_path, "03")
    assert np.isnan(F.KittiSequence(tmp_path, "03", require_groundtruth=False).poses).all()


# ----------------------------------------------------------------------------- action splits


def _crlf(path, lines):
    path.write_bytes(("\r\n".join(lines) + "\r\n").encode())


def _hmdb(tmp_path, classes=("wave", "brush_hair", "kick_ball")):
    d = tmp_path / "testTrainMulti_7030_splits"
    d.mkdir()
    for cls in classes:
        for s in (1, 2, 3):
            _crlf(d / f"{cls}_test_split{s}.txt", [f"{cls}_a.avi 1", f"{cls}_b.avi 2"])
    return d


def test_hmdb51_missing_split_file_of_one_class_is_named(tmp_path):
    d = _hmdb(tmp_path, ("zz_a", "zz_b", "zz_c"))
    (d / "zz_b_test_split2.txt").unlink()
    with pytest.raises(SplitFileError, match=r"zz_b_test_split2\.txt"):
        load_hmdb51_split(d, 2)
    assert len(load_hmdb51_split(d, 1)[2]) == 3  # split 1 is complete


def test_hmdb51_class_count_is_checked(tmp_path):
    d = _hmdb(tmp_path)  # official class names, but 3 of them: not the full HMDB-51
    with pytest.raises(SplitFileError, match=r"51 classes.*cartwheel_test_split1\.txt"):
        load_hmdb51_split(d, 1)
    assert len(load_hmdb51_split(d, 1, num_classes=3)[2]) == 3
    with pytest.raises(SplitFileError, match=r"4 classes"):
        load_hmdb51_split(d, 1, num_classes=4)
    names = ["brush_hair", "kick_ball", "wave", "walk"]
    with pytest.raises(SplitFileError, match=r"walk_test_split1\.txt"):
        load_hmdb51_split(d, 1, classes=names)


def test_hmdb51_video_in_train_and_test(tmp_path):
    d = _hmdb(tmp_path, ("zz_a", "zz_b"))
    _crlf(d / "zz_a_test_split1.txt", ["zz_a_a.avi 1", "zz_a_b.avi 2", "zz_a_a.avi 2"])
    with pytest.raises(
        SplitFileError, match=r"zz_a/zz_a_a\.avi.*zz_a_test_split1\.txt:1.*zz_a_test_split1\.txt:3"
    ):
        load_hmdb51_split(d, 1)


def _ucf(tmp_path, classes=("ApplyEyeMakeup", "YoYo", "Zumba")):
    ann = tmp_path / "ucfTrainTestlist"
    ann.mkdir()
    _crlf(ann / "classInd.txt", [f"{i + 1} {c}" for i, c in enumerate(classes)])
    _crlf(ann / "trainlist01.txt", ["ApplyEyeMakeup/v_a_g08.avi 1", "YoYo/v_y_g08.avi 2"])
    _crlf(ann / "testlist01.txt", ["ApplyEyeMakeup/v_a_g01.avi", "YoYo/v_y_g01.avi"])
    return ann


def test_ucf101_duplicate_class_names_classind_line(tmp_path):
    ann = _ucf(tmp_path, ("ApplyEyeMakeup", "YoYo", "ApplyEyeMakeup"))
    with pytest.raises(SplitFileError, match=r"classInd\.txt:3: .*'ApplyEyeMakeup'.*line 1"):
        load_ucf101_split(ann, 1)
    _crlf(ann / "classInd.txt", ["1 ApplyEyeMakeup", "1 YoYo"])
    with pytest.raises(SplitFileError, match=r"classInd\.txt:2: class index 1 .*line 1"):
        load_ucf101_split(ann, 1)


def test_ucf101_video_in_train_and_test(tmp_path):
    ann = _ucf(tmp_path)
    _crlf(ann / "testlist01.txt", ["ApplyEyeMakeup/v_a_g01.avi", "YoYo/v_y_g08.avi"])
    with pytest.raises(
        SplitFileError, match=r"YoYo/v_y_g08\.avi.*trainlist01\.txt:2.*testlist01\.txt:2"
    ):
        load_ucf101_split(ann, 1)
