"""UCF-101 / HMDB-51 split readers on fixtures in the official formats (CRLF, casing, tags)."""

import pytest

from introspect_jax.data.hmdb51 import load_hmdb51_split
from introspect_jax.data.splits import SplitFileError, resolve_video
from introspect_jax.data.ucf101 import load_ucf101_split

UCF_CLASSES = ["ApplyEyeMakeup", "HandstandPushups", "YoYo"]


def _crlf(path, lines):
    path.write_bytes(("\r\n".join(lines) + "\r\n").encode())


def _ucf_fixture(tmp_path):
    ann = tmp_path / "ucfTrainTestlist"
    ann.mkdir()
    _crlf(ann / "classInd.txt", [f"{i + 1} {c}" for i, c in enumerate(UCF_CLASSES)])
    train = [
        "ApplyEyeMakeup/v_ApplyEyeMakeup_g08_c01.avi 1",
        "HandstandPushups/v_HandStandPushups_g08_c01.avi 2",
        "YoYo/v_YoYo_g08_c02.avi 3",
    ]
    test = [
        "ApplyEyeMakeup/v_ApplyEyeMakeup_g01_c01.avi",
        "HandstandPushups/v_HandStandPushups_g01_c03.avi",
    ]
    for s in (1, 2, 3):
        _crlf(ann / f"trainlist0{s}.txt", train)
        _crlf(ann / f"testlist0{s}.txt", test)
    return ann


def test_ucf101_official_format(tmp_path):
    ann = _ucf_fixture(tmp_path)
    train, test, names = load_ucf101_split(ann, 1)
    assert names == UCF_CLASSES
    assert train == [
        ("ApplyEyeMakeup/v_ApplyEyeMakeup_g08_c01.avi", 0),
        ("HandstandPushups/v_HandStandPushups_g08_c01.avi", 1),
        ("YoYo/v_YoYo_g08_c02.avi", 2),
    ]
    assert test[1] == ("HandstandPushups/v_HandStandPushups_g01_c03.avi", 1)
    assert all("\r" not in r for r, _ in train + test)


def test_ucf101_missing_videos_reported_and_casing_resolved(tmp_path, capsys):
    ann = _ucf_fixture(tmp_path)
    root = tmp_path / "UCF-101"
    (root / "HandstandPushups").mkdir(parents=True)
    (root / "ApplyEyeMakeup").mkdir()
    # On disk the folder is HandstandPushups/, the file v_HandStandPushups_...: as in the release.
    (root / "HandstandPushups" / "v_HandStandPushups_g08_c01.avi").write_bytes(b"x")
    (root / "ApplyEyeMakeup" / "v_ApplyEyeMakeup_g08_c01.avi").write_bytes(b"x")
    with pytest.warns(UserWarning, match=r"1 of 3 listed videos are missing.*v_YoYo_g08_c02"):
        train, _, _ = load_ucf101_split(ann, 2, video_root=root)
    assert [r for r, _ in train] == [
        "ApplyEyeMakeup/v_ApplyEyeMakeup_g08_c01.avi",
        "HandstandPushups/v_HandStandPushups_g08_c01.avi",
    ]
    assert "1 listed videos missing" in capsys.readouterr().out
    # A differently-cased list entry still finds the file.
    assert resolve_video(str(root), "handstandpushups/V_HANDSTANDPUSHUPS_g08_c01.avi")


@pytest.mark.parametrize(
    "file,lines,match",
    [
        (
            "classInd.txt",
            ["1 ApplyEyeMakeup", "3 YoYo"],
            r"classInd.txt:2: class index 3 out of order",
        ),
        (
            "trainlist01.txt",
            ["ApplyEyeMakeup/v_a.avi 2"],
            r"trainlist01.txt:1: label 2 does not match",
        ),
        ("trainlist01.txt", ["ApplyEyeMakeup/v_a.avi"], r"trainlist01.txt:1: malformed line"),
        ("trainlist01.txt", ["Nope/v_a.avi 1"], r"trainlist01.txt:1: unknown class folder 'Nope'"),
        ("testlist01.txt", ["YoYo/v_a.avi", "YoYo/v_b.mp4"], r"testlist01.txt:2: expected"),
        ("trainlist01.txt", ["ApplyEyeMakeup/v_a.avi one"], r"trainlist01.txt:1: label 'one'"),
    ],
)
def test_ucf101_malformed_files_name_file_and_line(tmp_path, file, lines, match):
    ann = _ucf_fixture(tmp_path)
    _crlf(ann / file, lines)
    with pytest.raises(SplitFileError, match=match):
        load_ucf101_split(ann, 1)


def test_ucf101_missing_file_and_bad_split(tmp_path):
    ann = _ucf_fixture(tmp_path)
    (ann / "testlist03.txt").unlink()
    with pytest.raises(SplitFileError, match="split file not found: .*testlist03.txt"):
        load_ucf101_split(ann, 3)
    with pytest.raises(ValueError, match="split must be 1, 2 or 3"):
        load_ucf101_split(ann, 4)


def _hmdb_fixture(tmp_path):
    d = tmp_path / "testTrainMulti_7030_splits"
    d.mkdir()
    for cls in ("wave", "brush_hair", "kick_ball"):  # written out of alphabetical order
        for s in (1, 2, 3):
            _crlf(
                d / f"{cls}_test_split{s}.txt",
                [
                    f"{cls}_a_{s}.avi 1",
                    f"{cls}_b_{s}.avi 2",
                    f"{cls}_c_{s}.avi 0",
                ],
            )
    return d


def test_hmdb51_tags_and_alphabetical_classes(tmp_path):
    d = _hmdb_fixture(tmp_path)
    # Three of HMDB-51's class names: a subset, so the count is given (51 by default).
    train, test, names = load_hmdb51_split(d, 2, num_classes=3)
    assert names == ["brush_hair", "kick_ball", "wave"]
    assert train == [
        ("brush_hair/brush_hair_a_2.avi", 0),
        ("kick_ball/kick_ball_a_2.avi", 1),
        ("wave/wave_a_2.avi", 2),
    ]
    assert [r for r, _ in test] == [
        "brush_hair/brush_hair_b_2.avi",
        "kick_ball/kick_ball_b_2.avi",
        "wave/wave_b_2.avi",
    ]
    assert not any("_c_" in r for r, _ in train + test)  # tag 0: unused


def test_hmdb51_malformed(tmp_path):
    d = _hmdb_fixture(tmp_path)
    _crlf(d / "wave_test_split1.txt", ["wave_a.avi 1", "wave_b.avi 7"])
    with pytest.raises(SplitFileError, match=r"wave_test_split1.txt:2: tag '7'"):
        load_hmdb51_split(d, 1, num_classes=3)
    _crlf(d / "wave_test_split1.txt", ["wave_a.avi"])
    with pytest.raises(SplitFileError, match=r"wave_test_split1.txt:1: expected"):
        load_hmdb51_split(d, 1, num_classes=3)
    with pytest.raises(SplitFileError, match="no '\\*_test_split1.txt' files"):
        load_hmdb51_split(tmp_path, 1)
    with pytest.raises(SplitFileError, match="not found"):
        load_hmdb51_split(tmp_path / "nope", 1)
