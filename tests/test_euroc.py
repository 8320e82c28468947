"""EuRoC MAV / ASL reader (introspect_jax.data.formats.euroc): the shared real fragment
(rectification, SGBM stereo depth, baseline) and small synthetic folders written here (frame
matching, CSV variants, bad sensor.yaml, malformed lines, ground truth)."""

from pathlib import Path

import cv2
import numpy as np
import pytest

from introspect_jax.data.formats import (
    SEQUENCE_MARKERS,
    EurocSequence,
    is_sequence_folder,
    open_sequence,
    open_sequences,
)
from introspect_jax.data.formats.euroc import read_euroc_sensor
from introspect_jax.data.sequence import Sequence

SHARED = Path(__file__).parents[1].parent / "shared" / "data"
FRAGMENT = SHARED / "euroc_v1_01_micro"


# ----------------------------------------------------------------------------- real fragment


@pytest.fixture(scope="module")
def real():
    if not (FRAGMENT / "mav0" / "cam0" / "data.csv").is_file():
        pytest.skip(f"{FRAGMENT}: shared EuRoC fragment not present")
    return EurocSequence(FRAGMENT)


def _sift_dy(left: np.ndarray, right: np.ndarray) -> np.ndarray:
    """|dy| of SIFT matches (cross-checked, plausible disparity) between two images."""
    sift = cv2.SIFT_create(600)
    k1, d1 = sift.detectAndCompute(left, None)
    k2, d2 = sift.detectAndCompute(right, None)
    m = cv2.BFMatcher(cv2.NORM_L2, crossCheck=True).match(d1, d2)
    p = np.array([k1[a.queryIdx].pt for a in m])
    q = np.array([k2[a.trainIdx].pt for a in m])
    dx, dy = p[:, 0] - q[:, 0], p[:, 1] - q[:, 1]
    ok = (dx > -1) & (dx < 150) & (np.abs(dy) < 20)
    assert ok.sum() > 100, f"only {ok.sum()} plausible SIFT matches"
    return np.abs(dy[ok])


def test_real_fragment_basics(real):
    assert isinstance(real, Sequence)
    assert len(real) == 40 and real.num_dropped == 0
    assert real.name == "euroc_v1_01_micro"
    assert real.image_size == (752, 480) and real.fps == 20.0
    t = real.timestamps
    assert t.dtype == np.float64 and np.all(np.diff(t) > 0)
    assert np.allclose(np.diff(t), 0.05, atol=2e-3)  # 20 Hz
    assert real.K.shape == (3, 3) and np.all(np.isfinite(real.K))
    assert real.K[0, 0] == pytest.approx(real.K[1, 1])  # stereoRectify: one focal length
    assert real.baseline == pytest.approx(0.110, abs=0.003)  # EuRoC: about 0.11 m (0.1101)
    assert real.poses.shape == (40, 4, 4) and np.isnan(real.poses).all()  # no ground truth
    assert real.depth(0) is None
    rgb, g = real.rgb(3), real.grey(3)
    assert rgb.shape == (480, 752, 3) and rgb.dtype == np.float32
    assert 0.0 <= rgb.min() and rgb.max() <= 1.0
    assert np.array_equal(rgb[..., 0], g) and np.array_equal(rgb[..., 2], g)
    assert real.right(3).shape == (480, 752, 3) and real.right_grey(3).dtype == np.float32
    with pytest.raises(IndexError):
        real.rgb(40)
    # the folder itself is found and opened by the format detection, from root or mav0
    assert is_sequence_folder(FRAGMENT) and is_sequence_folder(FRAGMENT / "mav0")
    assert "mav0" in SEQUENCE_MARKERS
    assert isinstance(open_sequence(FRAGMENT), EurocSequence)
    assert len(open_sequence(FRAGMENT / "mav0")) == 40
    assert [len(s) for s in open_sequences([FRAGMENT])] == [40]


def test_real_rectified_pair_is_row_aligned(real):
    # Measured: median |dy| about 0.13 px rectified, about 12.8 px on the raw pair.
    for i in (0, 39):
        left, right = real.rectified_pair(i)
        med = float(np.median(_sift_dy(left, right)))
        assert med < 0.5, f"frame {i}: rectified median |dy| {med:.3f} px"
    raw = float(np.median(_sift_dy(real._raw(0, 0), real._raw(1, 0))))
    assert raw > 5.0, f"raw pair median |dy| {raw:.2f} px: the check would not see misalignment"


def test_real_stereo_depth_valid_on_texture(real):
    # Measured: about 94 % of the textured central pixels get a depth.
    for i in (0, 20):
        d = real.stereo_depth(i)
        assert d.shape == (480, 752) and d.dtype == np.float32
        assert np.all(np.isfinite(d)) and d.min() >= 0.0
        left = real.rectified_pair(i)[0]
        g = np.hypot(cv2.Sobel(left, cv2.CV_32F, 1, 0), cv2.Sobel(left, cv2.CV_32F, 0, 1))
        region = np.zeros(left.shape, bool)
        region[16:-16, 160:-16] = True  # SGBM's left band: 144 disparities at 752 px
        tex = region & (g > 50)
        frac = float((d[tex] > 0).mean())
        assert tex.sum() > 10000 and frac > 0.8, f"frame {i}: {frac:.1%} valid"
        valid = d[d > 0]
        assert 0.3 < np.median(valid) < 15.0  # a Vicon room (V1_01) a few metres across


# ----------------------------------------------------------------------------- fixtures

W, H = 64, 48
CAM = {"intrinsics": [50.0, 51.0, 31.5, 23.5], "dist": [-0.05, 0.01, 0.001, -0.0005]}


def _rot(axis: str, a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    i, j = {"x": (1, 2), "y": (0, 2), "z": (0, 1)}[axis]
    R = np.eye(3)
    R[i, i] = R[j, j] = c
    R[i, j], R[j, i] = -s, s
    return R


def _T(R, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


T_BS0 = _T(_rot("z", np.pi / 2) @ _rot("x", 0.03), [0.01, -0.06, 0.02])
T_C0_C1 = _T(_rot("y", 0.02) @ _rot("z", 0.01), [0.1, 0.002, -0.001])  # cam1 ~0.1 m right
T_BS1 = T_BS0 @ T_C0_C1


def _yaml(T_BS, *, drop: str | None = None, **override) -> str:
    fields = {
        "sensor_type": "camera",
        "rate_hz": "20",
        "resolution": f"[{W}, {H}]",
        "camera_model": "pinhole",
        "intrinsics": "[" + ", ".join(map(str, CAM["intrinsics"])) + "] #fu, fv, cu, cv",
        "distortion_model": "radial-tangential",
        "distortion_coefficients": "[" + ", ".join(map(str, CAM["dist"])) + "]",
    }
    fields.update(override)
    lines = ["%YAML:1.0", "# test sensor"]
    if drop != "T_BS":
        data = ", ".join(repr(float(v)) for v in np.asarray(T_BS).ravel())
        lines += ["T_BS:", "  cols: 4", "  rows: 4", f"  data: [{data}]"]
    lines += [f"{k}: {v}" for k, v in fields.items() if k != drop]
    return "\n".join(lines) + "\n"


def _write(root: Path, n=3, *, missing_right=(), crlf=False, extra=False, gt=None):
    """A tiny mav0 with n random-texture frames 50 ms apart (first at t0_ns)."""
    rng = np.random.default_rng(0)
    t0 = 1_403_715_273_262_142_976
    ts = [t0 + k * 50_000_000 for k in range(n)]
    for cam, T_BS in (("cam0", T_BS0), ("cam1", T_BS1)):
        d = root / "mav0" / cam
        (d / "data").mkdir(parents=True)
        (d / "sensor.yaml").write_text(_yaml(T_BS))
        rows = ["#timestamp [ns],filename" + (",exposure" if extra else "")]
        for k, t in enumerate(ts):
            if cam == "cam1" and k in missing_right:
                continue
            cv2.imwrite(str(d / "data" / f"{t}.png"), rng.integers(0, 256, (H, W), np.uint8))
            rows.append(f"{t},{t}.png" + (f",{k * 7},x" if extra else ""))
        nl = "\r\n" if crlf else "\n"
        with open(d / "data.csv", "w", newline="") as f:
            f.write(nl.join(rows) + nl)
    if gt is not None:
        g = root / "mav0" / "state_groundtruth_estimate0"
        g.mkdir()
        head = "#timestamp, p_RS_R_x [m], p_RS_R_y [m], p_RS_R_z [m], q_RS_w [], q_RS_x [], "
        head += "q_RS_y [], q_RS_z [], v_RS_R_x [m s^-1]\n"
        body = "".join(f"{t},{x},{y},{z},1,0,0,0,0.5\n" for t, (x, y, z) in gt(ts))
        (g / "data.csv").write_text(head + body)
    return ts


def test_synthetic_sequence_and_mav0_root(tmp_path):
    ts = _write(tmp_path)
    for root in (tmp_path, tmp_path / "mav0"):
        s = EurocSequence(root)
        assert len(s) == 3 and s.num_dropped == 0 and s.image_size == (W, H)
        assert np.allclose(s.timestamps, np.asarray(ts) * 1e-9)
        assert s.rgb(2).shape == (H, W, 3) and s.stereo_depth(0).shape == (H, W)
        assert s.baseline == pytest.approx(np.linalg.norm(T_C0_C1[:3, 3]), rel=1e-6)
    assert s.name == tmp_path.name
    # the rectified left camera: rotation only, the rectified right one sits on its x axis
    np.testing.assert_allclose(s.R1 @ s.R1.T, np.eye(3), atol=1e-9)


def test_missing_right_frame_is_dropped_and_counted(tmp_path):
    ts = _write(tmp_path, n=4, missing_right=(1,))
    s = EurocSequence(tmp_path)
    assert len(s) == 3 and s.num_dropped == 1
    np.testing.assert_allclose(s.dropped_timestamps, [ts[1] * 1e-9])
    np.testing.assert_allclose(s.timestamps, np.asarray([ts[0], ts[2], ts[3]]) * 1e-9)
    np.testing.assert_allclose(s.right_timestamps, s.timestamps)
    assert s._files[1][1].name == f"{ts[2]}.png"  # paired with its own right frame


def test_right_frame_offset_within_and_beyond_max_dt(tmp_path):
    _write(tmp_path, n=3)
    csv = tmp_path / "mav0" / "cam1" / "data.csv"
    lines = csv.read_text().splitlines()
    t = int(lines[2].split(",")[0])  # frame 1's right image, 3 ms late (file name unchanged)
    lines[2] = f"{t + 3_000_000},{t}.png"
    csv.write_text("\n".join(lines) + "\n")
    assert EurocSequence(tmp_path).num_dropped == 0  # default max_dt 5 ms
    s = EurocSequence(tmp_path, max_dt=0.001)
    assert s.num_dropped == 1 and len(s) == 2


def test_crlf_and_extra_columns(tmp_path):
    ts = _write(tmp_path, crlf=True, extra=True)
    assert b"\r\n" in (tmp_path / "mav0" / "cam0" / "data.csv").read_bytes()
    s = EurocSequence(tmp_path)
    assert len(s) == 3 and np.allclose(s.timestamps, np.asarray(ts) * 1e-9)
    assert s.grey(1).shape == (H, W)


def test_malformed_csv_line_names_file_and_line(tmp_path):
    _write(tmp_path)
    csv = tmp_path / "mav0" / "cam0" / "data.csv"
    lines = csv.read_text().splitlines()
    lines[2] = "12x34,foo.png"
    csv.write_text("\n".join(lines) + "\n")
    with pytest.raises(ValueError, match=rf"{csv}:3: bad timestamp"):
        EurocSequence(tmp_path)
    lines[2] = "1234"
    csv.write_text("\n".join(lines) + "\n")
    with pytest.raises(ValueError, match=rf"{csv}:3: expected at least 2"):
        EurocSequence(tmp_path)


@pytest.mark.parametrize(
    "drop, override, key",
    [
        ("intrinsics", {}, "intrinsics"),
        ("T_BS", {}, "T_BS"),
        ("rate_hz", {}, "rate_hz"),
        (None, {"intrinsics": "[50, 51, 31.5]"}, "intrinsics"),
        (None, {"distortion_coefficients": "[0.1, .nan, 0, 0]"}, "distortion_coefficients"),
        (None, {"resolution": "[64, abc]"}, "resolution"),
        (None, {"distortion_model": "equidistant"}, "distortion_model"),
    ],
)
def test_bad_sensor_yaml_names_file_and_key(tmp_path, drop, override, key):
    _write(tmp_path)
    path = tmp_path / "mav0" / "cam0" / "sensor.yaml"
    path.write_text(_yaml(T_BS0, drop=drop, **override))
    with pytest.raises(ValueError, match=rf"{path}: .*'{key}'"):
        EurocSequence(tmp_path)


def test_bad_T_BS_and_unreadable_yaml(tmp_path):
    _write(tmp_path)
    path = tmp_path / "mav0" / "cam1" / "sensor.yaml"
    path.write_text(_yaml(2.0 * T_BS1))
    with pytest.raises(ValueError, match=rf"{path}: key 'T_BS' is not a rigid"):
        EurocSequence(tmp_path)
    path.write_text("%YAML:1.0\nintrinsics: [1, 2\nfoo: : ]\n")
    with pytest.raises(ValueError, match=rf"{path}"):
        read_euroc_sensor(path)


def test_groundtruth_poses_of_the_rectified_left_camera(tmp_path):
    # Body at x = 0, (skip), 2 m: frame 1's position is interpolated, identity rotation.
    def gt(ts):
        return [(ts[0], (0.0, 0.0, 0.0)), (ts[2], (2.0, 0.0, 0.0)), (ts[3], (3.0, 1.0, 0.5))]

    _write(tmp_path, n=5, gt=gt)
    s = EurocSequence(tmp_path, require_groundtruth=True)
    # independent rectification from the values written above
    K = np.array([[50.0, 0, 31.5], [0, 51.0, 23.5], [0, 0, 1]])
    T_c1_c0 = np.linalg.inv(T_C0_C1)
    R1 = cv2.stereoRectify(
        K, np.array(CAM["dist"]), K, np.array(CAM["dist"]), (W, H),
        T_c1_c0[:3, :3], T_c1_c0[:3, 3:], flags=cv2.CALIB_ZERO_DISPARITY, alpha=0,
    )[0]  # fmt: skip
    T_cam0_rect = _T(R1.T, np.zeros(3))
    for i, p in ((0, [0, 0, 0]), (1, [1, 0, 0]), (2, [2, 0, 0]), (3, [3, 1, 0.5])):
        want = _T(np.eye(3), p) @ T_BS0 @ T_cam0_rect
        np.testing.assert_allclose(s.poses[i], want, atol=1e-9)
    assert np.isnan(s.poses[4]).all()  # after the ground truth ends
    # the rectified camera's z axis (world) is the raw cam0's rotated by R1^T, not the raw one
    assert not np.allclose(s.poses[0][:3, :3], T_BS0[:3, :3], atol=1e-4)


def test_missing_groundtruth(tmp_path):
    _write(tmp_path)
    assert np.isnan(EurocSequence(tmp_path).poses).all()
    gpath = tmp_path / "mav0" / "state_groundtruth_estimate0" / "data.csv"
    with pytest.raises(FileNotFoundError, match=str(gpath)):
        EurocSequence(tmp_path, require_groundtruth=True)
    with pytest.raises(FileNotFoundError, match="mav0"):
        EurocSequence(tmp_path / "nothing")


def test_malformed_groundtruth_line(tmp_path):
    _write(tmp_path, gt=lambda ts: [(t, (0.0, 0.0, 0.0)) for t in ts])
    g = tmp_path / "mav0" / "state_groundtruth_estimate0" / "data.csv"
    lines = g.read_text().splitlines()
    lines[2] = lines[2].replace(",1,0,0,0,", ",1,0,0,")  # 7 numbers before the extra column
    lines[2] = ",".join(lines[2].split(",")[:7])
    g.write_text("\n".join(lines) + "\n")
    with pytest.raises(ValueError, match=rf"{g}:3: expected at least 8"):
        EurocSequence(tmp_path)
