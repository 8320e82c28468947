"""Readers and writers of sequence formats: ours (round trip), TUM RGB-D, KITTI odometry."""

import json

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from introspect_jax.data import formats as F
from introspect_jax.data.sequence import InMemorySequence, Sequence


def _poses(n, rng):
    R = Rotation.random(n, random_state=rng.integers(1 << 31)).as_matrix()
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, :3, :3] = R
    T[:, :3, 3] = rng.normal(0, 3, (n, 3))
    return T


def test_quaternions_match_scipy():
    rng = np.random.default_rng(0)
    R = Rotation.random(50, random_state=1)
    q = R.as_quat()  # scipy: (x, y, z, w)
    # float64 on unit quaternions, both ways (and through the non-trace branch): ~1e-15.
    np.testing.assert_allclose(F.quat_to_rot(q), R.as_matrix(), atol=1e-12)
    q2 = F.rot_to_quat(R.as_matrix())
    q_ref = q * np.where(q[:, 3:] < 0, -1, 1)
    np.testing.assert_allclose(q2, q_ref, atol=1e-9)
    # near-180-degree rotations (the non-trace branch)
    R180 = Rotation.from_rotvec(rng.normal(size=(20, 3)) * 0 + [[np.pi - 1e-3, 0.2, 0.0]] * 20)
    np.testing.assert_allclose(
        F.quat_to_rot(F.rot_to_quat(R180.as_matrix())), R180.as_matrix(), atol=1e-9
    )


def _synthetic(n=5, size=(40, 30), seed=0):
    rng = np.random.default_rng(seed)
    w, h = size
    frames = rng.integers(0, 256, (n, h, w, 3)).astype(np.float32) / 255.0
    depth = rng.uniform(0.3, 20.0, (n, h, w)).astype(np.float32)
    depth[:, :3] = 0.0  # invalid rows
    sd = depth * rng.uniform(0.9, 1.1, depth.shape).astype(np.float32)
    K = np.array([[50.0, 0, 19.5], [0, 50.0, 14.5], [0, 0, 1]])
    return InMemorySequence(
        name="synthetic",
        K=K,
        image_size=size,
        fps=20.0,
        timestamps=np.arange(n) / 20.0,
        poses=_poses(n, rng),
        baseline=0.12,
        frames=frames,
        depths=depth,
        stereo_depths=sd,
        meta={"seed": seed, "segments": ["cruise"] * n},
    )


def test_our_format_round_trip(tmp_path):
    seq = _synthetic()
    root = F.write_sequence(seq, tmp_path / "seq_a")
    assert F.is_complete(root)
    back = F.read_sequence(root)
    assert isinstance(back, Sequence)
    assert back.name == "seq_a" and len(back) == len(seq)
    np.testing.assert_array_equal(back.K, seq.K)  # JSON keeps float64 values exactly
    assert back.image_size == seq.image_size and back.fps == 20.0 and back.baseline == 0.12
    # Text files: timestamps with 6 decimals (<= 5e-7 off), poses with 9 (translations
    # <= 5e-10 off, quaternion components too: rotation entries <~ 4e-9).
    np.testing.assert_allclose(back.timestamps, seq.timestamps, atol=1e-6)
    np.testing.assert_allclose(back.poses, seq.poses, atol=1e-7)
    assert back.meta == seq.meta
    for i in range(len(seq)):
        np.testing.assert_array_equal(back.rgb(i), seq.rgb(i))  # 8-bit frames: exact
        # The same 8-bit values through the float32 grey formula: a few ulp at most.
        np.testing.assert_allclose(back.grey(i), seq.grey(i), atol=1e-6)
        d, ref = back.depth(i), seq.depth(i)
        in_range = ref <= 65535 / 5000
        # round(d * 5000) in float64: half a step (1e-4 m); read back as float32 q / 5000:
        # + half an ulp of depths <= 13.1 m (4.8e-7).
        np.testing.assert_allclose(d[in_range], ref[in_range], atol=0.5 / 5000 + 1e-6)
        assert np.all(d[~in_range] == 0)  # beyond 13.1 m: not representable, stored invalid
        sref = seq.stereo_depth(i)
        ok = sref <= 65535 / 5000
        np.testing.assert_allclose(back.stereo_depth(i)[ok], sref[ok], atol=0.5 / 5000 + 1e-6)
    assert back.right(0) is None and back.surface(0) is None
    with pytest.raises(IndexError):
        back.rgb(len(seq))
    # The depth PNGs are TUM's: uint16, factor 5000.
    raw = cv2.imread(str(root / "depth" / "000001.png"), cv2.IMREAD_UNCHANGED)
    assert raw.dtype == np.uint16
    assert raw[10, 5] == round(float(seq.depths[1, 10, 5]) * 5000) or seq.depths[1, 10, 5] > 13.1
    # The TUM reader reads our format too (rgb.txt / depth.txt / groundtruth.txt).
    tum = F.TumSequence(root, K=seq.K)
    np.testing.assert_allclose(tum.poses, seq.poses, atol=1e-7)  # 9 decimals, as above
    np.testing.assert_array_equal(tum.rgb(2), seq.rgb(2))


def test_simulated_sequence_round_trip(tmp_path):
    from introspect_jax.world import simulate_sequence

    seq = simulate_sequence(seed=5, num_frames=4, image_size=(96, 72))
    back = F.open_sequence(F.write_sequence(seq, tmp_path / "sim"))
    assert isinstance(back, F.OurSequence)
    # 8-bit frames and integer surface classes: exact.
    np.testing.assert_array_equal(back.rgb(3), seq.rgb(3))
    np.testing.assert_array_equal(back.right(3), seq.right(3))
    np.testing.assert_array_equal(back.surface(3), seq.surface(3))
    assert back.meta["segments"] == seq.meta["segments"]
    assert back.meta["forest"] == seq.meta["forest"]
    calib = json.loads((tmp_path / "sim" / "calibration.json").read_text())
    assert calib["depth_factor"] == 5000 and calib["baseline"] == pytest.approx(0.12)  # JSON


def test_our_format_errors_name_the_file(tmp_path):
    root = F.write_sequence(_synthetic(n=3), tmp_path / "s")
    seq = F.read_sequence(root)
    # truncated PNG
    png = root / "rgb" / "000001.png"
    png.write_bytes(png.read_bytes()[:-40])
    with pytest.raises(ValueError, match=r"000001\.png.*truncated"):
        seq.rgb(1)
    # missing PNG
    (root / "depth" / "000002.png").unlink()
    with pytest.raises(FileNotFoundError, match=r"depth/000002\.png"):
        seq.depth(2)
    # corrupt PNG with a valid ending
    bad = root / "stereo_depth" / "000000.png"
    bad.write_bytes(b"\x89PNG\r\n\x1a\n" + b"\x00" * 50 + b"IEND\xaeB`\x82")
    with pytest.raises(ValueError, match="corrupt PNG"):
        seq.stereo_depth(0)
    # malformed pose line
    gt = root / "groundtruth.txt"
    lines = gt.read_text().splitlines()
    lines[2] = "0.05 1.0 2.0 3.0 0 0 0"
    gt.write_text("\n".join(lines) + "\n")
    with pytest.raises(ValueError, match=r"groundtruth\.txt:3: expected 8 numbers"):
        F.read_sequence(root)
    lines[2] = "0.05 1.0 2.0 abc 0 0 0 1"
    gt.write_text("\n".join(lines) + "\n")
    with pytest.raises(ValueError, match=r"groundtruth\.txt:3: not a number"):
        F.read_sequence(root)
    lines[2] = "0.05 1.0 2.0 3.0 0 0 0 0"
    gt.write_text("\n".join(lines) + "\n")
    with pytest.raises(ValueError, match=r"groundtruth\.txt:3: quaternion norm"):
        F.read_sequence(root)
    # broken calibration
    (root / "calibration.json").write_text('{"K": [[1, 0, 0]], ')
    with pytest.raises(ValueError, match=r"calibration\.json:1: invalid JSON"):
        F.read_sequence(root)
    (root / "calibration.json").unlink()
    with pytest.raises(FileNotFoundError, match=r"calibration\.json"):
        F.read_sequence(root)
    with pytest.raises(FileNotFoundError, match="nope"):
        F.read_sequence(tmp_path / "nope")
    with pytest.raises(ValueError, match="NaN"):
        F.depth_to_png(np.full((2, 2), np.nan))


def test_writer_marks_completion_last(tmp_path):
    seq = _synthetic(n=2)
    wr = F.SequenceWriter(
        tmp_path / "w", K=seq.K, image_size=seq.image_size, baseline=0.1, fps=20.0
    )
    wr.add(0, seq.rgb(0), depth=seq.depth(0))
    assert not F.is_complete(tmp_path / "w")
    with pytest.raises(ValueError, match="out of order"):
        wr.add(5, seq.rgb(1))
    with pytest.raises(ValueError, match="does not match image_size"):
        wr.add(1, np.zeros((3, 3, 3), np.uint8))
    wr.add(1, seq.rgb(1), depth=seq.depth(1))
    wr.close(seq.timestamps, seq.poses, {"ok": True})
    assert F.is_complete(tmp_path / "w")


# ----------------------------------------------------------------------------- TUM


def _write_tum(root, n=6):
    """A fixture in the exact TUM RGB-D layout: colour at 30 Hz, depth offset by 5 ms, ground
    truth at 100 Hz starting before the first frame, comment headers as TUM ships them."""
    rng = np.random.default_rng(1)
    (root / "rgb").mkdir(parents=True)
    (root / "depth").mkdir()
    t0 = 1305031102.175304
    rgb_t = t0 + np.arange(n) / 30.0
    depth_t = rgb_t + 0.005
    lines_rgb = [
        "# color images",
        "# file: 'rgbd_dataset_freiburg1_xyz.bag'",
        "# timestamp filename",
    ]
    lines_d = ["# depth maps", "# file: 'rgbd_dataset_freiburg1_xyz.bag'", "# timestamp filename"]
    imgs, depths = [], []
    for t, td in zip(rgb_t, depth_t, strict=True):
        img = rng.integers(0, 256, (48, 64, 3), np.uint8)
        d = rng.integers(0, 60000, (48, 64)).astype(np.uint16)
        cv2.imwrite(str(root / "rgb" / f"{t:.6f}.png"), img[..., ::-1])
        cv2.imwrite(str(root / "depth" / f"{td:.6f}.png"), d)
        lines_rgb.append(f"{t:.6f} rgb/{t:.6f}.png")
        lines_d.append(f"{td:.6f} depth/{td:.6f}.png")
        imgs.append(img)
        depths.append(d)
    (root / "rgb.txt").write_text("\n".join(lines_rgb) + "\n")
    (root / "depth.txt").write_text("\n".join(lines_d) + "\n")
    gt_t = t0 - 0.05 + np.arange(40) / 100.0
    rot = Rotation.from_rotvec(np.outer(np.arange(40) / 100.0, [0.1, 0.5, -0.2]))
    pos = np.stack([gt_t - t0, 0.5 * (gt_t - t0), np.full(40, 1.5)], -1)
    q = rot.as_quat()
    gl = [
        "# ground truth trajectory",
        "# file: 'rgbd_dataset_freiburg1_xyz.bag'",
        "# timestamp tx ty tz qx qy qz qw",
    ]
    gl += [
        f"{t:.4f} {p[0]:.4f} {p[1]:.4f} {p[2]:.4f} {a:.4f} {b:.4f} {c:.4f} {d:.4f}"
        for t, p, (a, b, c, d) in zip(gt_t, pos, q, strict=True)
    ]
    (root / "groundtruth.txt").write_text("\n".join(gl) + "\n")
    return rgb_t, imgs, depths, (gt_t, pos, rot)


def test_tum_reader(tmp_path):
    root = tmp_path / "rgbd_dataset_freiburg1_xyz"
    rgb_t, imgs, depths, (gt_t, pos, rot) = _write_tum(root)
    seq = F.open_sequence(root)
    assert isinstance(seq, F.TumSequence) and isinstance(seq, Sequence)
    assert len(seq) == 6 and seq.image_size == (64, 48) and seq.baseline is None
    np.testing.assert_allclose(seq.K[0, 0], 517.3)  # freiburg1 intrinsics
    # Median of differences of 6-decimal timestamps (each <= 5e-7 s + 1.2e-7 s float64 ulp
    # at 1.3e9 s off) over 1/30 s: <= 4e-5 relative.
    assert seq.fps == pytest.approx(30.0, rel=1e-3)
    # The reader divides the same integers by 255 / 5000 in float32: IEEE division, exact.
    np.testing.assert_array_equal(seq.rgb(2), imgs[2].astype(np.float32) / 255.0)
    np.testing.assert_allclose(seq.depth(2), depths[2].astype(np.float32) / 5000.0, rtol=1e-6)
    assert seq.stereo_depth(0) is None
    # poses interpolated at the colour timestamps, against scipy's Slerp on the same samples
    from scipy.spatial.transform import Slerp

    gt_t = np.round(gt_t, 4)  # as written in the file
    sl = Slerp(gt_t, Rotation.from_quat(np.round(rot.as_quat(), 4)))
    # Both normalise the same 4-decimal quaternions and slerp in float64 (~1e-15); the reader
    # interpolates at the file's 6-decimal colour timestamps, the references at rgb_t: <= 5e-7
    # s + float64 ulps at 1.3e9 s (~3.6e-7 s) apart, times 0.55 rad/s and <= 1.12 m/s: < 1e-6.
    for i, t in enumerate(rgb_t):
        np.testing.assert_allclose(seq.poses[i, :3, :3], sl([t]).as_matrix()[0], atol=1e-6)
        p_ref = [np.interp(t, gt_t, np.round(pos[:, k], 4)) for k in range(3)]
        np.testing.assert_allclose(seq.poses[i, :3, 3], p_ref, atol=1e-6)
    # a window no depth frame falls in (all 5 ms off): the clocks disagree, loud
    with pytest.raises(ValueError, match=r"depth\.txt: no depth frame lies within max_dt"):
        F.TumSequence(root, max_dt=0.001)
    # a colour frame without depth within max_dt gets None (the others keep theirs)
    d = (root / "depth.txt").read_text().splitlines()
    t, name = d[3].split()
    d[3] = f"{float(t) - 0.035:.6f} {name}"  # frame 0's depth 30 ms before it
    (root / "depth.txt").write_text("\n".join(d) + "\n")
    seq2 = F.TumSequence(root)
    assert seq2.depth(0) is None and seq2.depth(1) is not None


def test_tum_reader_errors(tmp_path):
    root = tmp_path / "rgbd_dataset_freiburg2_desk"
    _write_tum(root)
    lines = (root / "rgb.txt").read_text().splitlines()
    lines[4] = "1305031102.21 rgb/a.png extra"
    (root / "rgb.txt").write_text("\n".join(lines) + "\n")
    with pytest.raises(ValueError, match=r"rgb\.txt:5: expected 'timestamp filename'"):
        F.TumSequence(root)
    lines[4] = lines[3]
    (root / "rgb.txt").write_text("\n".join(lines) + "\n")
    g = (root / "groundtruth.txt").read_text().splitlines()
    g[7] = g[7] + " 9"
    (root / "groundtruth.txt").write_text("\n".join(g) + "\n")
    with pytest.raises(ValueError, match=r"groundtruth\.txt:8: expected 8 numbers"):
        F.TumSequence(root)
    with pytest.raises(FileNotFoundError, match="not a known sequence format"):
        F.open_sequence(tmp_path)


# ----------------------------------------------------------------------------- KITTI


def _write_kitti(root, n=4):
    """A fixture in the exact KITTI odometry layout (sequence 03 calibration values)."""
    rng = np.random.default_rng(2)
    d = root / "sequences" / "03"
    f, cx, cy = 721.5377, 609.5593, 172.854
    P0 = [f, 0, cx, 0, 0, f, cy, 0, 0, 0, 1, 0]
    P1 = [f, 0, cx, -387.5744, 0, f, cy, 0, 0, 0, 1, 0]
    P2 = [f, 0, cx, 44.85728, 0, f, cy, 0.2163791, 0, 0, 1, 0.002745884]
    P3 = [f, 0, cx, -337.2877, 0, f, cy, 2.369057, 0, 0, 1, 0.004915215]
    d.mkdir(parents=True)
    (d / "calib.txt").write_text(
        "".join(
            f"{k}: " + " ".join(f"{v:.12e}" for v in P) + "\n"
            for k, P in (("P0", P0), ("P1", P1), ("P2", P2), ("P3", P3))
        )
        + "Tr: "
        + " ".join(["1.0", "0", "0", "0", "0", "1.0", "0", "0", "0", "0", "1.0", "0"])
        + "\n"
    )
    (d / "times.txt").write_text("".join(f"{i * 0.1036:.6e}\n" for i in range(n)))
    # Textured left image, right image = left shifted by 20 px (disparity 20).
    tex = cv2.resize(
        rng.integers(0, 256, (30, 140), np.uint8), (560, 120), interpolation=cv2.INTER_NEAREST
    )
    for cam in ("image_0", "image_1", "image_2", "image_3"):
        (d / cam).mkdir()
    for i in range(n):
        left, right = tex[:, 20:520], tex[:, 0:500]
        left, right = tex[:, :500], tex[:, 20:520]
        cv2.imwrite(str(d / "image_0" / f"{i:06d}.png"), left)
        cv2.imwrite(str(d / "image_1" / f"{i:06d}.png"), right)
        cv2.imwrite(str(d / "image_2" / f"{i:06d}.png"), np.stack([left, right, left], -1))
        cv2.imwrite(str(d / "image_3" / f"{i:06d}.png"), np.stack([right, left, right], -1))
    T = _poses(n, rng)
    (root / "poses").mkdir()
    (root / "poses" / "03.txt").write_text(
        "".join(" ".join(f"{v:.6e}" for v in M[:3].ravel()) + "\n" for M in T)
    )
    return T, (P0, P1, P2, P3), tex


def test_kitti_reader(tmp_path):
    T, (P0, P1, P2, P3), tex = _write_kitti(tmp_path)
    grey = F.open_sequence(tmp_path, sequence=3)
    assert isinstance(grey, F.KittiSequence) and isinstance(grey, Sequence)
    assert len(grey) == 4 and grey.image_size == (500, 120) and grey.name == "kitti_03"
    # calib.txt holds 13 significant digits: these values parse back exactly.
    np.testing.assert_allclose(grey.K, np.array(P0).reshape(3, 4)[:, :3])
    assert grey.baseline == pytest.approx(387.5744 / 721.5377)  # 0.537 m
    # Poses written with "%.6e": 7 significant digits, <= 5e-7 relative of entries <~ 10.
    np.testing.assert_allclose(grey.poses, T, atol=1e-5)
    img = grey.rgb(1)
    assert img.shape == (120, 500, 3) and np.all(img[..., 0] == img[..., 2])
    np.testing.assert_allclose(grey.grey(1), tex[:, :500] / 255.0, atol=1e-6)  # float32 / 255
    np.testing.assert_allclose(grey.timestamps[1], 0.1036)  # "1.036000e-01" parses exactly
    assert grey.depth(0) is None
    sd = grey.stereo_depth(0)
    valid = sd[:, 100:] > 0
    assert valid.mean() > 0.8
    # Stereo matching, not rounding: the 20 px shift is exact (median exact here); 2% is
    # 0.4 px of disparity, room for other OpenCV matcher builds.
    np.testing.assert_allclose(
        np.median(sd[:, 100:][valid]), 721.5377 * grey.baseline / 20.0, rtol=0.02
    )
    colour = F.KittiSequence(tmp_path, "03", color=True)
    b23 = (44.85728 + 337.2877) / 721.5377
    assert colour.baseline == pytest.approx(b23)
    t2 = np.linalg.solve(colour.K, np.array(P2).reshape(3, 4)[:, 3])
    # camera 2 sits at -t2 in camera-0 coordinates (poses "%.6e" as above: <= 5e-6)
    np.testing.assert_allclose(
        colour.poses[:, :3, 3], T[:, :3, 3] + (T[:, :3, :3] @ -t2), atol=1e-5
    )
    rgb = colour.rgb(0)
    np.testing.assert_allclose(rgb[..., 0], tex[:, :500] / 255.0, atol=1e-6)  # float32 / 255


def test_kitti_reader_errors(tmp_path):
    _write_kitti(tmp_path)
    d = tmp_path / "sequences" / "03"
    lines = (d / "calib.txt").read_text().splitlines()
    lines[1] = "P1: 1 2 3"
    (d / "calib.txt").write_text("\n".join(lines) + "\n")
    with pytest.raises(ValueError, match=r"calib\.txt:2: expected 12 numbers"):
        F.KittiSequence(tmp_path, "03")
    _write_kitti(tmp_path / "b")
    p = tmp_path / "b" / "poses" / "03.txt"
    pl = p.read_text().splitlines()
    pl[2] = pl[2].replace("e", "x", 1)
    p.write_text("\n".join(pl) + "\n")
    with pytest.raises(ValueError, match=r"03\.txt:3: not a number"):
        F.KittiSequence(tmp_path / "b", "03")
    _write_kitti(tmp_path / "c")
    png = tmp_path / "c" / "sequences" / "03" / "image_0" / "000002.png"
    png.write_bytes(png.read_bytes()[: len(png.read_bytes()) // 2])
    seq = F.KittiSequence(tmp_path / "c", "03")
    with pytest.raises(ValueError, match=r"image_0/000002\.png: truncated"):
        seq.grey(2)
    with pytest.raises(FileNotFoundError, match=r"sequences/07"):
        F.KittiSequence(tmp_path / "c", "07")
