"""Video decoding helpers and the flow extractor: store layout, failures by name, resume."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from introspect_jax.data.flow_store import ExtractConfig, demo_sequences, extract_flow_store
from introspect_jax.data.video import VideoError, list_videos, read_video, video_info, write_video
from introspect_jax.flow import codec
from introspect_jax.flow.tv_l1 import TVL1Config

REPO = Path(__file__).resolve().parents[1]
SMALL = TVL1Config(nscales=2, warps=3, iterations=10)
W, H = 64, 48


def moving_clip(n, dx=2, dy=1, seed=0):
    """uint8 RGB (n, H, W, 3): a smooth texture translating by (dx, dy) px per frame."""
    rng = np.random.default_rng(seed)
    big = cv2.resize(
        rng.random((12, 14, 3)).astype(np.float32),
        (W + 4 * n, H + 4 * n),
        interpolation=cv2.INTER_CUBIC,
    )
    big = np.clip(big, 0, 1)
    m = 2 * n
    frames = [big[m - dy * t : m - dy * t + H, m - dx * t : m - dx * t + W] for t in range(n)]
    return (np.stack(frames) * 255).round().astype(np.uint8)


def make_videos(root: Path, lengths=(6, 6)):
    paths = []
    for i, n in enumerate(lengths):
        p = root / f"class_{i}" / f"v_{i}.avi"
        p.parent.mkdir(parents=True, exist_ok=True)
        write_video(p, moving_clip(n, seed=i), fps=25)
        paths.append(p)
    bad = root / "class_z" / "broken.avi"
    bad.parent.mkdir(parents=True, exist_ok=True)
    bad.write_bytes(b"RIFF" + os.urandom(2000))
    return paths, bad


def test_read_video_and_errors(tmp_path):
    (p,), bad = make_videos(tmp_path, lengths=(5,))
    rgb = read_video(p)
    assert rgb.shape == (5, H, W, 3) and rgb.dtype == np.float32
    assert 0.0 <= rgb.min() and rgb.max() <= 1.0
    src = moving_clip(5, seed=0).astype(np.float32) / 255
    err = np.abs(rgb - src).mean()  # MJPG is lossy (and subsamples colour)
    # Codec loss, not rounding: 0.037 here (BGR order: 0.20); 0.06 leaves room for other
    # MJPG encoder builds.
    assert err < 0.06 and err < np.abs(rgb[..., ::-1] - src).mean()  # RGB, not BGR
    grey = read_video(p, grey=True, as_uint8=True, max_frames=3)
    assert grey.shape == (3, H, W) and grey.dtype == np.uint8
    assert read_video(p, size=(32, 24)).shape == (5, 24, 32, 3)
    info = video_info(p)
    assert (info.width, info.height, info.frames) == (W, H, 5)
    assert list_videos(tmp_path) == sorted([p, bad])
    with pytest.raises(VideoError, match="broken.avi"):
        read_video(bad)
    with pytest.raises(VideoError, match="nothing.avi does not exist"):
        read_video(tmp_path / "nothing.avi")
    with pytest.raises(VideoError, match="not_here"):
        list_videos(tmp_path / "not_here")


def test_extract_store_reports_corrupt_video_and_skips_done(tmp_path, capsys):
    paths, bad = make_videos(tmp_path / "videos")
    out = tmp_path / "store"
    cfg = ExtractConfig(tvl1=SMALL, batch_size=4, workers=1, fmt="png")
    report = extract_flow_store(tmp_path / "videos", out, cfg, progress=False)
    assert sorted(report.done) == ["class_0/v_0", "class_1/v_1"]
    assert list(report.failed) == ["class_z/broken"]
    assert "broken.avi" in report.failed["class_z/broken"]
    assert "broken.avi" in report.summary()
    failures = json.loads((out / "failures.json").read_text())
    assert failures[0]["video"] == "class_z/broken" and "broken.avi" in failures[0]["error"]
    flows = codec.read_video_flows(out / "class_0" / "v_0")
    assert flows.shape == (5, H, W, 2)
    inner = flows[:, 6:-6, 6:-6]
    assert np.linalg.norm(inner - np.array([2.0, 1.0]), axis=-1).mean() < 0.5
    meta = codec.read_marker(out / "class_1" / "v_1")
    assert meta["method"] == "tvl1" and meta["num_flows"] == 5
    # A second run skips what is complete and reports the corrupt video again.
    mtime = (out / "class_0" / "v_0" / "flow_x_00001.png").stat().st_mtime_ns
    again = extract_flow_store(tmp_path / "videos", out, cfg, progress=False)
    assert sorted(again.skipped) == ["class_0/v_0", "class_1/v_1"] and not again.done
    assert list(again.failed) == ["class_z/broken"]
    assert (out / "class_0" / "v_0" / "flow_x_00001.png").stat().st_mtime_ns == mtime


def test_markers_from_before_the_new_tvl1_fields_keep_their_meaning(tmp_path):
    from introspect_jax.data.flow_store import _stale

    def marker(cfg, drop=()):
        d = cfg.to_dict()
        for k in drop:
            del d["tvl1"][k]
        folder = tmp_path / "v"
        folder.mkdir(exist_ok=True)
        codec.mark_complete(
            folder, num_flows=0, height=H, width=W, bound=20.0, fmt="png", source_id="s", config=d
        )
        return folder

    old_fields = ("gradient", "derivative", "finest_level", "warm_dual")
    pipeline = ExtractConfig()  # the pipelines' default: the IPOL scheme of record
    assert pipeline.tvl1 == TVL1Config.ipol()
    # A marker written before the fields existed, by the same settings: still current.
    assert _stale(marker(pipeline, old_fields), "s", pipeline) is None
    # ... and one written before warm_dual alone (its default, False, is the scheme then).
    assert _stale(marker(pipeline, ("warm_dual",)), "s", pipeline) is None
    # The same marker against the library's newer default scheme: made otherwise, redone.
    mixed = ExtractConfig(tvl1=TVL1Config.ipol().replace(gradient="mixed", derivative=5))
    assert "tvl1" in _stale(marker(pipeline, old_fields), "s", mixed)
    assert _stale(marker(mixed), "s", mixed) is None


def test_extract_sequences_in_process(tmp_path):
    seqs = demo_sequences(num=2, frames=3, size=(48, 32))
    short = demo_sequences(num=1, frames=1, size=(48, 32))[0]
    short.name = "short_one"
    cfg = ExtractConfig(method="dis", workers=0)
    report = extract_flow_store([*seqs, short], tmp_path, cfg, progress=False)
    assert sorted(report.done) == ["demo_000", "demo_001"]
    assert list(report.failed) == ["short_one"]
    assert "short_one" in report.failed["short_one"] and "2 frames" in report.failed["short_one"]
    assert codec.read_video_flows(tmp_path / "demo_000").shape == (2, 32, 48, 2)


def _cli(args, **kw):
    env = dict(os.environ, PYTHONPATH=str(REPO), XLA_FLAGS="")
    return subprocess.Popen(
        [sys.executable, str(REPO / "experiments" / "extract_flow.py"), *args],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        **kw,
    )


@pytest.mark.slow
def test_cli_resumes_after_kill(tmp_path):
    (short, long_), bad = make_videos(tmp_path / "videos", lengths=(4, 80))
    out = tmp_path / "store"
    args = [
        "--input",
        str(tmp_path / "videos"),
        "--workdir",
        str(out),
        "--set",
        "batch_size=1",
        "--set",
        "workers=1",
        "--no-progress",
        "--set",
        "tvl1.nscales=2",
        "--set",
        "tvl1.warps=3",
        "--set",
        "tvl1.iterations=10",
    ]
    done0 = out / "class_0" / "v_0"
    part1 = out / "class_1" / "v_1"
    proc = _cli(args)
    deadline = time.time() + 120
    while time.time() < deadline and proc.poll() is None:
        if codec.is_complete(done0) and (part1 / "flow_x_00002.jpg").exists():
            break
        time.sleep(0.005)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert codec.is_complete(done0), "the first video should have been finished"
    killed_mid_way = not codec.is_complete(part1)
    print("killed mid-way:", killed_mid_way, len(list(part1.glob("flow_x_*"))))
    stamps = {p.name: p.stat().st_mtime_ns for p in done0.iterdir()}

    proc = _cli(args)
    text, _ = proc.communicate(timeout=300)
    assert proc.returncode == 1, text  # one video failed
    assert "class_z/broken" in text and "broken.avi" in text
    assert "1 done, 1 already complete, 1 failed" in text or (
        not killed_mid_way and "0 done, 2 already complete, 1 failed" in text
    ), text
    assert {p.name: p.stat().st_mtime_ns for p in done0.iterdir()} == stamps  # not redone
    assert codec.is_complete(part1)
    assert codec.read_marker(part1)["num_flows"] == 79
    assert len(list(part1.glob("flow_x_*.jpg"))) == 79


def _load_cli():
    import importlib.util

    spec = importlib.util.spec_from_file_location(
        "extract_flow_cli", REPO / "experiments" / "extract_flow.py"
    )
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_cli_on_sequences_on_disk(tmp_path, capsys):
    from introspect_jax.data.formats import write_sequence

    for seq in demo_sequences(num=2, frames=3, size=(48, 32)):
        seq.poses = np.tile(np.eye(4), (len(seq), 1, 1))
        write_sequence(seq, tmp_path / "seqs" / seq.name)
    out = tmp_path / "store"
    cli = _load_cli()
    args = ["--sequences", str(tmp_path / "seqs"), "--workdir", str(out), "--set", "method=dis"]
    assert cli.main([*args, "--set", "workers=0", "--no-progress"]) == 0
    assert "2 done, 0 already complete, 0 failed" in capsys.readouterr().out
    assert codec.read_video_flows(out / "demo_001").shape == (2, 32, 48, 2)
    with pytest.raises(SystemExit):
        cli.main(["--sequences", str(tmp_path / "store"), "--workdir", str(out)])
    assert "neither a sequence" in capsys.readouterr().err
