"""Faults a hostile user can cause, each with the behaviour the issue asks for: weight files
that run code, caches reused for other data, silent drops, bad config values, damaged
checkpoints, kills during checkpointing, full disks and unusable folders.

The data-format cases are in ``test_faults_data.py`` and the API cases (``align``,
``Introspector.load``) in ``test_faults_api.py``.
"""

import errno
import json
import os
import pickle
import signal
import subprocess
import sys
import time
from pathlib import Path

import jax
import numpy as np
import pytest

from introspect_jax import cli
from introspect_jax.artifacts import (
    ArtifactError,
    FolderError,
    UnsafePickleError,
    ensure_writable_dir,
    load_data_pickle,
)
from introspect_jax.configs import ConfigError
from introspect_jax.data.flow_store import ExtractConfig, extract_flow_store
from introspect_jax.data.formats import SequenceWriter
from introspect_jax.data.sequence import InMemorySequence, sequence_identity
from introspect_jax.introspection import dataset as D
from introspect_jax.models import alexnet as A
from introspect_jax.models import weights as W
from introspect_jax.perception.interface import PerceptionOutput
from introspect_jax.runs import introspection
from introspect_jax.train.loop import LoopConfig
from introspect_jax.train.optim import OptimConfig

TESTS = Path(__file__).parent
ROOT = TESTS.parent


# ---------------------------------------------------------------------------------------------
# 1. Weight files that run code when they are loaded.


class _Evil:
    """Unpickling it runs a shell command that creates a marker file."""

    marker = ""

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def _evil_files(tmp_path):
    _Evil.marker = str(tmp_path / "PWNED")
    arrays = [np.zeros((11, 11, 3, 4), np.float32), np.zeros(4, np.float32)]
    npy = tmp_path / "bvlc_alexnet.npy"
    np.save(npy, {"conv1": arrays, "conv2": [_Evil(), arrays[1]]}, allow_pickle=True)
    raw = tmp_path / "raw_pickle.npy"  # a bare pickle, which np.load(allow_pickle) also ran
    raw.write_bytes(pickle.dumps({"conv1": _Evil()}, protocol=2))
    return npy, raw


@pytest.mark.parametrize("which", [0, 1])
def test_malicious_weight_pickle_is_refused_and_runs_nothing(tmp_path, which):
    path = _evil_files(tmp_path)[which]
    with pytest.raises(UnsafePickleError, match=rf"{path.name}.*refused to load posix\.system"):
        load_data_pickle(path)
    with pytest.raises(W.WeightFileError, match=rf"{path.name}.*posix\.system"):
        W.load_imagenet_weights(path, "caffe")
    assert not (tmp_path / "PWNED").exists(), "the pickle's command ran"


@pytest.mark.parametrize(
    "script, flag",
    [("train_two_stack", ["--set", "spatial_weights={}"]), ("train_introspection", ["--imagenet-weights", "{}"])],
)  # fmt: skip
def test_malicious_weights_through_the_scripts_run_nothing(tmp_path, script, flag):
    from test_experiments import _load

    npy, _ = _evil_files(tmp_path)
    mod = _load(script)
    argv = ["--config", "smoke", "--workdir", str(tmp_path / "run"), "--no-progress"]
    argv += [f.format(npy) for f in flag]
    if script == "train_introspection":
        argv += ["--data-root", str(tmp_path / "data"), "--no-temporal-weights"]
    with pytest.raises(W.WeightFileError, match=r"bvlc_alexnet\.npy.*posix\.system"):
        mod.main(argv)
    assert not (tmp_path / "PWNED").exists()
    assert not (tmp_path / "data").exists()  # refused before the data stages


def test_a_reconstruct_of_another_class_is_refused(tmp_path):
    class Sneaky:
        def __reduce__(self):
            return (np._core.multiarray._reconstruct, (_Evil, (0,), b"b"))

    p = tmp_path / "w.pkl"
    p.write_bytes(pickle.dumps(Sneaky()))
    with pytest.raises(UnsafePickleError, match="_Evil"):
        load_data_pickle(p)


class _ForgedDtype:
    """numpy.dtype("O8") given a state whose flags say "no objects" (a review's bypass)."""

    def __reduce__(self):
        return (np.dtype, ("O8", False, True), (3, "|", None, None, None, -1, -1, 0))


class _ForgedStruct:
    def __reduce__(self):
        fields = {"a": (np.dtype("O"), 0)}
        return (np.dtype, ("V8", False, True), (3, "|", None, ("a",), fields, 8, 1, 0))


class _PointerArray:
    """An object array whose pointers are the file's bytes: a crash or worse when read."""

    def __init__(self, dtype, via_reconstruct=False):
        self.dtype, self.via = dtype, via_reconstruct

    def __reduce__(self):
        if self.via:
            return (np._core.multiarray._reconstruct, (np.ndarray, (1,), self.dtype, b"A" * 8))
        return (np.ndarray, ((1,), self.dtype, b"A" * 8))


_LOAD_ONE = """
import sys
from introspect_jax.artifacts import UnsafePickleError, load_data_pickle
try:
    load_data_pickle(sys.argv[1])
except UnsafePickleError as e:
    print("REFUSED", e)
"""


@pytest.mark.parametrize(
    "payload",
    [
        _PointerArray(_ForgedDtype()),
        _PointerArray(_ForgedStruct()),
        _PointerArray(np.dtype("O")),
        _PointerArray(np.dtype("O"), via_reconstruct=True),
    ],
    ids=["forged_flags", "forged_struct", "object_buffer", "reconstruct_buffer"],
)
def test_forged_arrays_are_refused_without_touching_memory(tmp_path, payload):
    """In a subprocess, so that a crash fails the test instead of the test run."""
    path = tmp_path / "w.pkl"
    path.write_bytes(pickle.dumps({"conv1": [payload, payload]}, protocol=3))
    r = subprocess.run(
        [sys.executable, "-c", _LOAD_ONE, str(path)], capture_output=True, text=True, timeout=60
    )
    assert r.returncode == 0, f"the loader crashed (rc {r.returncode}): {r.stderr[-500:]}"
    assert r.stdout.startswith("REFUSED") and "w.pkl" in r.stdout, r.stdout + r.stderr


def _caffe_layout(tmp_path):
    cfg = A.StackConfig(layout="caffe", width=0.25, fc_dim=32)
    abstract = A.abstract_stack_params(cfg, 3, 67)
    rng = np.random.default_rng(0)
    return cfg, {
        n: [
            rng.standard_normal(abstract[n][k].shape).astype(np.float32) for k in ("kernel", "bias")
        ]
        for n in A.CONV_NAMES
    }


@pytest.mark.parametrize("form", ["npy", "python2_npy", "bare_pickle"])
def test_the_real_bvlc_alexnet_layout_still_loads(tmp_path, form):
    """A pickled dict of [W, b] float32 arrays: np.save's .npy (Python 3), the Caffe
    conversion's Python 2 .npy (an npy header, then a protocol-2 pickle naming
    numpy.core.multiarray), and a bare pickle."""
    cfg, data = _caffe_layout(tmp_path)
    path = tmp_path / "bvlc_alexnet.npy"
    if form == "npy":
        np.save(path, data, allow_pickle=True)
    else:
        blob = pickle.dumps(np.array(data, dtype=object), protocol=2)
        blob = blob.replace(b"numpy._core.multiarray", b"numpy.core.multiarray")
        assert b"numpy.core.multiarray" in blob
        if form == "python2_npy":
            header = np.lib.format.header_data_from_array_1_0(np.array(data, dtype=object))
            with open(path, "wb") as f:
                np.lib.format.write_array_header_1_0(f, header)
                f.write(blob)
        else:
            path.write_bytes(blob)
    got = W.load_imagenet_weights(path, "caffe", config=cfg, image_size=67)
    for n in A.CONV_NAMES:
        np.testing.assert_array_equal(got[n]["kernel"], data[n][0])
        np.testing.assert_array_equal(got[n]["bias"], data[n][1])


def test_an_npz_with_object_arrays_is_refused(tmp_path):
    p = tmp_path / "alexnet.npz"
    np.savez(p, **{"features.0.weight": np.array([_Evil()], dtype=object)})
    with pytest.raises(W.WeightFileError, match="alexnet.npz"):
        W.load_imagenet_weights(p, "torchvision")
    assert not (tmp_path / "PWNED").exists()


# ---------------------------------------------------------------------------------------------
# 2. Caches keyed by the data, not by its name.


def _seq(name, seed, n=4, h=24, w=32):
    rng = np.random.default_rng(seed)
    frames = rng.random((n, h, w, 3)).astype(np.float32)
    depth = (1.0 + 4.0 * rng.random((n, h, w))).astype(np.float32)
    return InMemorySequence(
        name=name,
        K=np.array([[30.0, 0, w / 2], [0, 30.0, h / 2], [0, 0, 1]]),
        image_size=(w, h),
        fps=20.0,
        timestamps=np.arange(n) / 20.0,
        poses=np.tile(np.eye(4), (n, 1, 1)),
        frames=frames,
        depths=depth,
        stereo_depths=depth,
    )


def test_sequence_identity_follows_the_content_not_the_name():
    a, b = _seq("a", 0), _seq("b", 0)
    assert sequence_identity(a) == sequence_identity(b)
    c = _seq("a", 0)
    c.frames = c.frames.copy()
    c.frames[len(c.frames) // 2, 3, 4, 0] += 0.25  # one pixel of the middle frame
    d = _seq("a", 0)
    d.poses = d.poses.copy()
    d.poses[1, 0, 3] = 0.5
    ids = {sequence_identity(s) for s in (a, c, d)}
    assert len(ids) == 3


class _CountingPerception:
    """A stand-in for the VO whose depth is the sequence's own, scaled: counts its runs."""

    runs: list = []

    def run(self, seq, progress=False):
        _CountingPerception.runs.append(seq.name)
        idepth = np.stack([1.0 / seq.depth(i) for i in range(len(seq))]).astype(np.float32)
        return PerceptionOutput(1.1 * idepth, np.full_like(idepth, 1e-3), 0.01)


def test_target_cache_is_recomputed_for_other_data_under_the_same_name(tmp_path, monkeypatch):
    monkeypatch.setattr(D, "make_perception", lambda name, **kw: _CountingPerception())
    cfg = D.IntrospectionDataConfig(systems=("vo",), min_pixels=1)
    _CountingPerception.runs = []
    first = D.build_targets([_seq("s0", 0)], [_seq("s1", 1)], tmp_path, cfg, progress=False)
    assert sorted(_CountingPerception.runs) == ["s0", "s1"]
    _CountingPerception.runs = []
    D.build_targets([_seq("s0", 0)], [_seq("s1", 1)], tmp_path, cfg, progress=False)
    assert _CountingPerception.runs == []  # the same data: reused
    other = _seq("s0", 7)  # the same name, other data
    got = D.build_targets([other], [_seq("s1", 1)], tmp_path, cfg, progress=False)
    assert _CountingPerception.runs == ["s0"]
    fresh = D.build_targets([other], [_seq("s1", 1)], tmp_path / "fresh", cfg, progress=False)
    for k in ("failure", "error"):
        np.testing.assert_array_equal(got["vo"]["s0"][k], fresh["vo"]["s0"][k])
    assert not np.array_equal(got["vo"]["s0"]["error"], first["vo"]["s0"]["error"])


def test_flow_store_is_redone_for_other_data_or_settings(tmp_path, capsys):
    cfg = ExtractConfig(method="dis", workers=0, fmt="png")
    out = tmp_path / "store"
    rep = extract_flow_store([_seq("v", 0)], out, cfg, progress=False)
    assert rep.done == ["v"]
    first = (out / "v" / "flow_x_00001.png").read_bytes()
    assert extract_flow_store([_seq("v", 0)], out, cfg, progress=False).skipped == ["v"]
    rep = extract_flow_store([_seq("v", 5)], out, cfg, progress=False)  # same name
    assert rep.done == ["v"] and "made from other data" in capsys.readouterr().err
    assert (out / "v" / "flow_x_00001.png").read_bytes() != first
    rep = extract_flow_store([_seq("v", 5)], out, cfg.replace(bound=10.0), progress=False)
    assert rep.done == ["v"] and "other settings (bound)" in capsys.readouterr().err
    # What does not change the flow does not redo it.
    rep = extract_flow_store([_seq("v", 5)], out, cfg.replace(bound=10.0, batch_size=3))
    assert rep.skipped == ["v"]


def test_video_identity_follows_the_bytes_not_the_name_or_time(tmp_path):
    from introspect_jax.data.flow_store import video_identity

    rng = np.random.default_rng(0)
    data = rng.integers(0, 256, 100_000, dtype=np.uint8).tobytes()
    a, b, c = tmp_path / "a.avi", tmp_path / "b.avi", tmp_path / "c.avi"
    a.write_bytes(data)
    b.write_bytes(data)  # a copy, written later
    c.write_bytes(data[:50] + b"x" + data[51:])  # one byte of the header changed
    assert video_identity(a) == video_identity(b) != video_identity(c)
    assert video_identity(tmp_path / "missing.avi") == "missing"


def test_world_dataset_rewrites_sequences_written_with_other_settings(tmp_path, capsys):
    from introspect_jax.data.formats import read_sequence
    from introspect_jax.world.dataset import DatasetConfig, write_dataset

    cfg = DatasetConfig(
        num_sequences=1, num_frames=2, image_size=(32, 24), stereo=False, effects=False, batch=2
    )
    write_dataset(tmp_path, cfg, progress=False)
    name = json.loads((tmp_path / "dataset.json").read_text())["sequences"][0]["name"]
    plain = read_sequence(tmp_path / name).rgb(1)
    assert write_dataset(tmp_path, cfg, progress=False)["skipped"] == 1
    info = write_dataset(tmp_path, cfg.replace(effects=True), progress=False)
    assert info["skipped"] == 0 and "written with other effects" in capsys.readouterr().err
    meta = json.loads((tmp_path / name / "meta.json").read_text())
    assert meta["dataset_settings"]["effects"]["auto_exposure"] is True
    assert not np.array_equal(read_sequence(tmp_path / name).rgb(1), plain)


def test_builtin_actions_do_not_reuse_clips_of_an_unfinished_run_with_another_config(tmp_path):
    from introspect_jax.data import builtin_actions as B

    cfg = B.BuiltinActionsConfig(
        frames=3, width=32, height=24, ucf_groups=1, hmdb_clips_per_class=1
    )
    clip = tmp_path / "UCF-101" / "x.avi"
    clip.parent.mkdir(parents=True)
    clip.write_bytes(b"from another config")
    (tmp_path / (B.MARKER + ".writing")).write_text(json.dumps({"frames": 99}))
    B.write_builtin_actions(tmp_path, cfg, progress=False)
    assert not clip.exists()


# ---------------------------------------------------------------------------------------------
# 3. Loud failures: broken sequences, unusable folders, full disks, damaged checkpoints.


def _write_good_sequence(root, n=3, h=12, w=16):
    wr = SequenceWriter(root, K=np.array([[20.0, 0, 8], [0, 20.0, 6], [0, 0, 1]]),
                        image_size=(w, h), baseline=None, fps=10.0)  # fmt: skip
    rng = np.random.default_rng(0)
    for i in range(n):
        wr.add(i, rng.random((h, w, 3)).astype(np.float32))
    wr.close(np.arange(n) / 10.0, np.tile(np.eye(4), (n, 1, 1)), {})


def test_a_broken_training_sequence_stops_the_script_naming_it(tmp_path, capsys):
    from test_experiments import _load

    parent = tmp_path / "seqs"
    _write_good_sequence(parent / "good")
    _write_good_sequence(parent / "nan_pose")
    gt = parent / "nan_pose" / "groundtruth.txt"
    lines = gt.read_text().splitlines()
    lines[-1] = " ".join(lines[-1].split()[:1] + ["nan"] * 7)
    gt.write_text("\n".join(lines) + "\n")
    mod = _load("train_introspection")
    argv = ["--config", "smoke", "--workdir", str(tmp_path / "run"), "--no-progress"]
    argv += ["--no-temporal-weights", "--train", str(parent), "--val", str(parent / "good")]
    argv += ["--test", str(parent / "good")]
    with pytest.raises(SystemExit):
        mod.main(argv)
    err = capsys.readouterr().err
    assert "nan_pose" in err and "groundtruth.txt" in err
    assert not (tmp_path / "run" / "cache").exists()  # nothing started


def test_workdir_that_is_a_file_gives_one_line(tmp_path, capsys):
    from test_experiments import _load

    afile = tmp_path / "file"
    afile.write_text("x")
    mod = _load("train_two_stack")
    for workdir in (afile, afile / "deeper" / "sub"):
        with pytest.raises(SystemExit) as e:
            mod.main(["--config", "smoke", "--workdir", str(workdir), "--no-progress"])
        msg = str(e.value)
        assert f"--workdir {workdir}" in msg and f"{afile} is a file" in msg.replace(
            "exists and is a file", f"{afile} is a file"
        )
        assert "\n" not in msg
    with pytest.raises(FolderError, match="not a folder"):
        ensure_writable_dir(afile)


def test_a_read_only_workdir_gives_one_line(tmp_path, monkeypatch):
    """As root (CI) chmod does not stop a write, so the file system's answer is simulated."""
    from introspect_jax import artifacts

    def read_only(path, *args, **kwargs):
        raise OSError(errno.EROFS, "Read-only file system", str(path))

    monkeypatch.setattr(artifacts, "open", read_only, raising=False)
    with pytest.raises(FolderError) as e:
        ensure_writable_dir(tmp_path / "run", "--workdir")
    assert (
        str(e.value) == f"--workdir {tmp_path / 'run'}: cannot write there (Read-only file system)"
    )


def test_a_full_disk_is_one_line_naming_the_file(capsys):
    def main():
        try:
            raise OSError(errno.ENOSPC, "No space left on device", "/runs/x/ckpt/4/state")
        except OSError as e:
            raise RuntimeError("orbax: 1,300 lines of traceback") from e

    assert cli.main_guard(main, quiet_shutdown=False) == 1
    err = capsys.readouterr().err.strip()
    assert err == "error: /runs/x/ckpt/4/state: No space left on device (errno 28)"

    def other():
        raise KeyError("not a storage error")

    with pytest.raises(KeyError):
        cli.main_guard(other)


def test_orbax_full_disk_message_is_one_line_naming_the_file(capsys):
    """What orbax (tensorstore) raised on a full tmpfs here, ENOSPC only in its text."""
    msg = (
        'RESOURCE_EXHAUSTED: Error writing local file "/w/run/ckpt/3.orbax-checkpoint-tmp/'
        'state/_sharding": Failed to write 15531 bytes to file 12: No space left on device '
        "[os_error_code='28']"
    )

    def main():
        raise ValueError(msg)

    assert cli.main_guard(main, quiet_shutdown=False) == 1
    err = capsys.readouterr().err.strip()
    assert err == (
        "error: /w/run/ckpt/3.orbax-checkpoint-tmp/state/_sharding: No space left on device "
        "(errno 28)"
    )


def test_a_checkpoint_that_cannot_fit_stops_before_writing(tmp_path, monkeypatch):
    import shutil as sh

    from introspect_jax.train import checkpoint as C

    _linear_run(tmp_path, 2)
    real = sh.disk_usage
    monkeypatch.setattr(C.shutil, "disk_usage", lambda p: real(p)._replace(free=1000))
    with pytest.raises(FolderError, match=r"ckpt: no space left on device .* step 2 is intact"):
        _linear_run(tmp_path, 4)
    monkeypatch.setattr(C.shutil, "disk_usage", real)
    assert sorted(p.name for p in (tmp_path / "ckpt").iterdir()) == ["2"]


def _linear_run(workdir, total, ckpt_every=2):
    from test_train import _run

    return _run(workdir, total, ckpt_every=ckpt_every)


def test_a_damaged_latest_checkpoint_falls_back_to_the_previous(tmp_path):
    full = _linear_run(tmp_path / "full", 6)
    part = tmp_path / "part"
    _linear_run(part, 4)
    for f in (part / "ckpt" / "4").rglob("*"):
        if f.is_file():
            f.write_bytes(b"\0garbage")
    with pytest.warns(UserWarning, match=r"ckpt/4.*resuming from step 2"):
        resumed = _linear_run(part, 6)
    assert (part / "ckpt" / "4.damaged").is_dir()
    assert int(resumed.step) == 6
    for a, b in zip(jax.tree.leaves(full), jax.tree.leaves(resumed), strict=True):
        np.testing.assert_array_equal(a, b)  # the same steps on the same batches


def test_a_checkpoint_of_other_training_data_is_not_resumed(tmp_path):
    import optax
    from test_train import _linear_problem

    from introspect_jax.train.checkpoint import CheckpointMismatchError
    from introspect_jax.train.loop import train_loop

    init_fn, loss_fn, batches = _linear_problem()
    loop = LoopConfig(total_steps=2, batch_size=8, log_every=1, eval_every=0, checkpoint_every=2)

    def run(identity, steps):
        return train_loop(workdir=tmp_path, loop=loop.replace(total_steps=steps), init_fn=init_fn,
                          loss_fn=loss_fn, optimizer=optax.sgd(0.1), batches=batches,
                          progress=False, data_identity=identity)  # fmt: skip

    run({"train": {"s0": "aaaa"}}, 2)
    assert int(run({"train": {"s0": "aaaa"}}, 3).step) == 3  # the same data resumes
    with pytest.raises(CheckpointMismatchError, match=r"'data_identity' differs(.|\n)*bbbb"):
        run({"train": {"s0": "bbbb"}}, 4)


def test_metrics_jsonl_logs_each_step_once_after_a_resume(tmp_path):
    import shutil

    _linear_run(tmp_path, 4)
    shutil.rmtree(tmp_path / "ckpt" / "4")  # killed after logging step 4, before its checkpoint
    with open(tmp_path / "metrics.jsonl", "a") as f:
        f.write('{"step": 5, "prefix": "tr')  # and half-way through a line
    _linear_run(tmp_path, 6)
    recs = [json.loads(x) for x in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    steps = [r["step"] for r in recs if r["prefix"] == "train"]
    assert steps == [1, 2, 3, 4, 5, 6]


_KILL_SCRIPT = """
import sys
sys.path.insert(0, {tests!r})
import conftest  # noqa: F401 - the same devices and flags as the test session
from test_train import _run
_run({workdir!r}, 100000, ckpt_every=1)
"""


def test_kill_9_during_checkpointing_then_resume_gives_the_same_parameters(tmp_path):
    """Checkpoints every step, killed with SIGKILL while orbax's temporary folder of a step is
    on disk (after three finished steps); the resumed run ends where an uninterrupted one
    does."""
    work = tmp_path / "killed"
    script = tmp_path / "train.py"
    script.write_text(_KILL_SCRIPT.format(tests=str(TESTS), workdir=str(work)))
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    proc = subprocess.Popen([sys.executable, str(script)], env=env, cwd=str(ROOT))
    deadline = time.monotonic() + 120
    try:
        saving = False
        while time.monotonic() < deadline and proc.poll() is None:
            ckpt = work / "ckpt"
            names = [p.name for p in ckpt.iterdir()] if ckpt.is_dir() else []
            done = [n for n in names if n.isdigit()]
            saving = any("orbax-checkpoint-tmp" in n for n in names)
            if len(done) >= 3 and saving:  # a step being written: kill now
                break
            time.sleep(0.002)
        assert proc.poll() is None, "the training process ended before it was killed"
        os.kill(proc.pid, signal.SIGKILL)
        assert saving, "no checkpoint was being written when the process was killed"
    finally:
        proc.wait(30)
    steps = sorted(int(p.name) for p in (work / "ckpt").iterdir() if p.name.isdigit())
    assert len(steps) >= 3
    total = steps[-1] + 3
    resumed = _linear_run(work, total, ckpt_every=1)
    full = _linear_run(tmp_path / "full", total, ckpt_every=1)
    assert int(resumed.step) == total
    for a, b in zip(jax.tree.leaves(full), jax.tree.leaves(resumed), strict=True):
        np.testing.assert_array_equal(a, b)


# ---------------------------------------------------------------------------------------------
# 4. Validated configs: before any work starts, naming the field.


@pytest.mark.parametrize(
    "script, setting, message",
    [
        ("train_introspection", "loop.total_steps=-1", r"LoopConfig\.total_steps: must be >= 1"),
        ("pretrain_flow", "loop.total_steps=-5", r"LoopConfig\.total_steps: must be >= 1"),
        ("train_introspection", "loop.batch_size=abc", r"LoopConfig\.batch_size: expected int"),
        ("train_introspection", "loop.batch_size=2.5", r"batch_size: expected int, got 2\.5"),
        ("train_introspection", "optim.learning_rate=abc", r"learning_rate: expected float"),
        ("pretrain_flow", "loop.batch_size=0", r"batch_size: must be >= 1"),
        ("train_two_stack", "optim.momentum=true", r"momentum: expected float, got True"),
    ],
)
def test_bad_config_values_stop_before_any_work(tmp_path, script, setting, message):
    from test_experiments import _load

    mod = _load(script)
    work = tmp_path / "run"
    argv = ["--config", "smoke", "--workdir", str(work), "--set", setting, "--no-progress"]
    if script != "train_two_stack":
        argv += ["--data-root", str(tmp_path / "data")]
    with pytest.raises(SystemExit, match=message):
        mod.main(argv)
    assert not work.exists() and not (tmp_path / "data").exists()


def test_configs_check_types_and_ranges_when_built():
    with pytest.raises(ConfigError, match=r"LoopConfig\.total_steps: must be >= 1, got 0"):
        LoopConfig(total_steps=0)
    with pytest.raises(ConfigError, match=r"OptimConfig\.learning_rate: expected float"):
        OptimConfig(learning_rate="0.1")
    with pytest.raises(ConfigError, match=r"LoopConfig\.seed: expected int"):
        LoopConfig.from_json('{"seed": 1.5}')
    with pytest.raises(ConfigError, match="nan"):
        OptimConfig(learning_rate=float("nan"))
    with pytest.raises(ConfigError, match=r"ExtractConfig\.size: must be >= 1"):
        ExtractConfig(size=(0, 5))
    assert OptimConfig(learning_rate=1).learning_rate == 1  # an int is a float


def test_configs_convert_what_is_lossless_and_keep_documented_zeros():
    from introspect_jax.models.alexnet import TwoStackConfig
    from introspect_jax.perception.depth_cnn import DepthCNNConfig

    assert DepthCNNConfig(internal_size=[80, 60]).internal_size == (80, 60)  # a list
    steps = LoopConfig(total_steps=np.int64(5)).total_steps
    assert steps == 5 and type(steps) is int  # JSON-able
    assert type(OptimConfig(learning_rate=np.float32(0.5)).learning_rate) is float
    assert TwoStackConfig(num_classes=0).num_classes == 0  # 0 = no head (documented)
    with pytest.raises(ConfigError, match=r"expected tuple\[int, int\], got \(80,\)"):
        DepthCNNConfig(internal_size=(80,))


def test_pretraining_checkpoints_are_keyed_by_the_split():
    from introspect_jax.runs.pretrain import _split_identity

    a = {"ucf101": ([("a/v1.avi", 0)], [("a/v2.avi", 0)], ["a"])}
    b = {"ucf101": ([("a/v2.avi", 0)], [("a/v1.avi", 0)], ["a"])}  # train and test swapped
    assert _split_identity(a) == _split_identity(a) != _split_identity(b)


def test_only_storage_errors_become_one_line():
    from introspect_jax.artifacts import storage_error

    try:
        try:
            raise PermissionError(errno.EACCES, "Permission denied", "/run/ckpt")
        except PermissionError:
            raise ValueError("a bug while handling it") from None
    except ValueError as e:
        assert storage_error(e) is None  # the context was suppressed: not about storage
    assert storage_error(PermissionError(errno.EACCES, "Permission denied")) is None  # no file
    assert storage_error(PermissionError(errno.EACCES, "Permission denied", "/x")) is not None


def test_batch_size_is_checked_before_the_data_stages(tmp_path):
    """Two host devices (conftest): a global batch of 3 does not split over them."""
    assert jax.device_count() == 2
    cfg = introspection.preset("smoke")
    cfg = cfg.replace(loop=cfg.loop.replace(batch_size=3))
    with pytest.raises(ValueError, match=r"loop\.batch_size=3 is not divisible by 2 devices"):
        introspection.run(cfg, tmp_path / "run", data_dir=tmp_path / "forest", progress=False)
    assert not (tmp_path / "forest").exists()


def test_unreadable_pickle_names_the_file(tmp_path):
    p = tmp_path / "trunc.npy"
    np.save(p, {"conv1": [np.ones(3)]}, allow_pickle=True)
    p.write_bytes(p.read_bytes()[:-20])
    with pytest.raises(ArtifactError, match="trunc.npy"):
        load_data_pickle(p)
