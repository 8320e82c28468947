"""Data parallelism: the sharded step equals one device's, two processes equal one process.

Two CPU devices come from conftest (``--xla_force_host_platform_device_count=2``). The
multi-process cases launch ``tests/parallel_worker.py`` twice on localhost with
``jax.distributed.initialize`` (gloo CPU collectives), one CPU device each, under a timeout so
that a hang fails the test instead of blocking it.
"""

import argparse
import json
import os
import shutil
import socket
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import parallel_worker as worker
import pytest

from introspect_jax import parallel
from introspect_jax.cli import init_distributed
from introspect_jax.data.loader import StepExamples, step_batches
from introspect_jax.models.alexnet import MultiHeadTemporal
from introspect_jax.runs import pretrain
from introspect_jax.train import (
    Checkpointer,
    LoopConfig,
    MetricsWriter,
    OptimConfig,
    TrainState,
    make_optimizer,
    make_train_step,
    train_loop,
)

REPO = Path(__file__).resolve().parents[1]
WORKER = Path(__file__).with_name("parallel_worker.py")
TIMEOUT_S = 150


# ---------------------------------------------------------------------------------------------
# One process, two devices.


def test_sharded_step_equals_single_device_step_and_compiles_once():
    assert jax.device_count() == 2
    cfg = pretrain.preset("smoke")
    model = MultiHeadTemporal(cfg.model.replace(heads=(("ucf101", 5), ("hmdb51", 3))))
    S, L = cfg.model.image_size, cfg.model.flow_length
    params = jax.device_get(
        model.init(jax.random.PRNGKey(0), jnp.zeros((1, S, S, 2 * L)))["params"]
    )
    # SGD, not the preset's Adam: Adam divides by the gradient's running size, so a rounding
    # difference in a gradient that is ~0 becomes a full-size step of either sign. SGD carries
    # the gradient's error into the parameters linearly (see the comparison below).
    opt = make_optimizer(
        OptimConfig(name="sgd", learning_rate=1e-3, weight_decay=0.0, schedule="constant")
    )
    loss_fn = pretrain.make_loss_fn(model, cfg.bound)  # dropout on: the masks must agree too
    rng = np.random.default_rng(0)
    batches = [
        {
            "flow": rng.integers(0, 256, (4, S, S, 2 * L), dtype=np.uint8),
            "label": rng.integers(0, 3, 4).astype(np.int32),
            "head": np.array([0, 0, 1, 1], np.int32),
        }
        for _ in range(3)
    ]
    key = jax.random.PRNGKey(1)
    one = jax.devices()[:1]
    single = make_train_step(loss_fn, opt)
    s1 = jax.device_put(TrainState.create(params, opt), one[0])
    mesh = parallel.data_mesh()
    sharded = make_train_step(loss_fn, opt, mesh=mesh)
    s2 = parallel.shard_state(TrainState.create(params, opt), mesh)
    for batch in batches:
        s1, m1 = single(s1, batch, key)
        g = parallel.host_batch_to_global(batch, mesh, 4)
        assert g["flow"].sharding.spec == parallel.batch_sharding(mesh).spec
        assert [s.data.shape[0] for s in g["flow"].addressable_shards] == [2, 2]
        s2, m2 = sharded(s2, g, key)
        np.testing.assert_allclose(float(m2["loss"]), float(m1["loss"]), rtol=1e-5)
        np.testing.assert_allclose(float(m2["accuracy"]), float(m1["accuracy"]))
    assert sharded._cache_size() == 1  # compiled once, for all steps
    assert int(s2.step) == 3
    leaf = s2.params["temporal"]["conv1"]["kernel"]
    assert leaf.sharding.is_fully_replicated and len(leaf.sharding.device_set) == 2
    # The sharded gradient sums the 4 examples' terms in another order (two partial sums and an
    # all-reduce): its float32 error is a few eps of the gradient's scale, so after 3 steps
    # each parameter may differ by ~1e-6 of its leaf's total update (measured <= 2.5e-6 with
    # 3 seeds; 3e-5 allowed), plus a few ulp of the parameter itself from the update's rounding.
    eps = np.finfo(np.float32).eps
    for p0, a, b in zip(
        jax.tree.leaves(params), jax.tree.leaves(s1.params), jax.tree.leaves(s2.params), strict=True
    ):
        a, b = np.asarray(a), np.asarray(b)
        scale = np.abs(a - np.asarray(p0)).max()
        np.testing.assert_allclose(b, a, rtol=8 * eps, atol=3e-5 * scale)
    for a, b in zip(jax.tree.leaves(s1.opt_state), jax.tree.leaves(s2.opt_state), strict=True):
        a, b = np.asarray(a), np.asarray(b)  # momentum = a sum of the same gradients
        np.testing.assert_allclose(b, a, rtol=8 * eps, atol=3e-5 * np.abs(a).max())


def test_batch_size_must_divide_by_the_devices(tmp_path):
    with pytest.raises(ValueError, match=r"loop.batch_size=3 is not divisible by 2 devices"):
        train_loop(
            workdir=tmp_path,
            loop=LoopConfig(total_steps=1, batch_size=3),
            init_fn=worker.init_fn,
            loss_fn=worker.loss_fn,
            optimizer=worker.optimizer(),
            batches=lambda s: iter(()),
            progress=False,
        )
    assert parallel.local_batch_size(8) == 8
    with pytest.raises(ValueError, match=r"eval_batch=5 is not divisible by 2 devices"):
        parallel.local_batch_size(5, what="eval_batch")
    mesh = parallel.data_mesh()
    with pytest.raises(ValueError, match=r"batch leaf \['y'\] has leading size 3.*feeds 4"):
        parallel.host_batch_to_global({"x": np.zeros((4, 2)), "y": np.zeros(3)}, mesh, 4)


@pytest.mark.parametrize("n,count", [(10, 1), (10, 3), (2, 4), (0, 2)])
def test_process_share_partitions_the_items(n, count):
    items = [f"v{i}" for i in range(n)]
    shares = [parallel.process_share(items, p, count) for p in range(count)]
    assert sorted(sum(shares, [])) == sorted(items)  # every item exactly once
    assert max(map(len, shares)) - min(map(len, shares)) <= 1  # balanced
    assert shares == [parallel.process_share(items, p, count) for p in range(count)]
    assert [parallel.process_share(n, p, count) for p in range(count)] == [
        [int(v[1:]) for v in s] for s in shares
    ]
    assert parallel.process_share(items) == items  # this process: the only one
    with pytest.raises(ValueError, match="process_index=3 is not in 0 .. 2"):
        parallel.process_share(items, 3, 3)


def test_each_process_reads_its_rows_of_the_same_global_batch():
    rows = parallel.batch_rows(4)
    np.testing.assert_array_equal(rows, np.arange(4))  # one process: all rows
    assert [StepExamples(4, [2, 3])(j) for j in range(4)] == [2, 3, 6, 7]
    fn = lambda i: {"i": np.int64(i)}  # noqa: E731
    kw = dict(start_step=1, total_steps=3, global_batch=4, workers=0)
    whole = [b["i"] for b in step_batches(fn, **kw)]
    halves = [
        [b["i"] for b in step_batches(fn, rows=r, **kw)] for r in ([0, 1], [2, 3])
    ]  # what processes 0 and 1 of two read
    for s, full in enumerate(whole):
        np.testing.assert_array_equal(np.concatenate([halves[0][s], halves[1][s]]), full)
    np.testing.assert_array_equal(whole[0], [4, 5, 6, 7])  # step 1 = examples 4..7


def test_initialize_is_a_no_op_for_one_process_and_names_what_is_missing(monkeypatch):
    for var in (*parallel.SLURM_STEP_VARS, "JAX_COORDINATOR_ADDRESS", "JAX_NUM_PROCESSES"):
        monkeypatch.delenv(var, raising=False)
    monkeypatch.delenv("JAX_PROCESS_ID", raising=False)
    assert parallel.initialize() is False
    assert parallel.initialize("localhost:1", num_processes=1, process_id=0) is False
    with pytest.raises(ValueError, match=r"missing: --coordinator-address / JAX_COORD.*--proc"):
        parallel.initialize(num_processes=2)
    monkeypatch.setenv("JAX_NUM_PROCESSES", "two")
    with pytest.raises(ValueError, match="JAX_NUM_PROCESSES='two' is not an integer"):
        parallel.initialize()
    monkeypatch.setenv("JAX_NUM_PROCESSES", "2")
    with pytest.raises(ValueError, match="process_id=2 is not in 0 .. num_processes - 1 = 1"):
        parallel.initialize("localhost:1", process_id=2)
    args = argparse.Namespace(coordinator_address=None, num_processes=2, process_id=0)
    with pytest.raises(SystemExit, match="missing: --coordinator-address"):
        init_distributed(args)  # the scripts' flags
    assert parallel.gather_objects({"a": (1, 2)}) == [{"a": [1, 2]}]
    assert parallel.is_main_process()
    parallel.barrier("nothing to wait for")


def test_a_disabled_metrics_writer_writes_nothing(tmp_path):
    w = MetricsWriter(tmp_path / "run", total_steps=2, progress=False, enabled=False)
    assert w.write(1, {"loss": jnp.float32(0.5)}) == {"loss": 0.5}
    w.advance(1)
    w.close()
    assert not (tmp_path / "run").exists()


# ---------------------------------------------------------------------------------------------
# Two processes on localhost.


def test_importing_the_entry_points_does_no_jax_work():
    """``jax.distributed.initialize`` must come before any JAX computation, so importing the
    scripts and the library may not start the backend (a module-level ``jnp`` constant did)."""
    code = (
        "import importlib.util, sys\n"
        "import pathlib\n"
        "for path in sorted(pathlib.Path(sys.argv[1]).glob('*.py')):\n"
        "    spec = importlib.util.spec_from_file_location(path.stem, path)\n"
        "    spec.loader.exec_module(importlib.util.module_from_spec(spec))\n"
        "from jax._src import xla_bridge\n"
        "print('initialised', xla_bridge.backends_are_initialized())\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code, str(REPO / "experiments")],
        capture_output=True,
        text=True,
        timeout=TIMEOUT_S,
        env={**os.environ, "PYTHONPATH": str(REPO)},
    )
    assert out.returncode == 0, out.stderr
    assert "initialised False" in out.stdout, out.stdout + out.stderr


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("localhost", 0))
        return s.getsockname()[1]


def _launch(tmp_path: Path, args: list[str], *, n: int = 2) -> list[dict]:
    """Runs ``n`` worker processes joined by ``jax.distributed``; their RESULT records."""
    env = {
        k: v
        for k, v in os.environ.items()
        if not k.startswith(("JAX_COORDINATOR", "JAX_NUM_PROCESSES", "JAX_PROCESS_ID", "SLURM_"))
    }
    env.update(
        XLA_FLAGS="--xla_force_host_platform_device_count=1",
        JAX_PLATFORMS="cpu",
        PYTHONPATH=os.pathsep.join([str(REPO), env.get("PYTHONPATH", "")]),
    )
    port = _free_port()
    procs, logs = [], []
    for i in range(n):
        log = tmp_path / f"process_{i}_{port}.log"
        logs.append(log)
        cmd = [sys.executable, str(WORKER), *map(str, args)]
        cmd += ["--coordinator-address", f"localhost:{port}", "--num-processes", str(n)]
        cmd += ["--process-id", str(i)]
        with open(log, "w") as f:
            procs.append(subprocess.Popen(cmd, env=env, stdout=f, stderr=subprocess.STDOUT))
    try:
        for p in procs:
            p.wait(timeout=TIMEOUT_S)
    except subprocess.TimeoutExpired:
        for p in procs:
            p.kill()
            p.wait()
        pytest.fail(
            f"processes did not finish in {TIMEOUT_S} s:\n"
            + "\n".join(f"--- {log.name}\n{log.read_text()[-3000:]}" for log in logs)
        )
    results = []
    for i, (p, log) in enumerate(zip(procs, logs, strict=True)):
        text = log.read_text()
        assert p.returncode == 0, f"process {i} exited with {p.returncode}:\n{text[-5000:]}"
        results += [json.loads(x[7:]) for x in text.splitlines() if x.startswith("RESULT ")]
    assert [r["process"] for r in results] == list(range(n))
    assert all(r["processes"] == n and r["devices"] == n for r in results)
    return results


@pytest.mark.slow
def test_two_processes_train_checkpoint_and_resume_as_one_process(tmp_path):
    run = tmp_path / "run"
    _launch(
        tmp_path, ["train", "--workdir", run, "--steps", 3, "--out", tmp_path / "a{process}.npz"]
    )
    assert Checkpointer(run).all_steps() == [3]
    # A fresh pair restores step 3 from the checkpoint both processes wrote, and goes on to 6.
    _launch(
        tmp_path, ["train", "--workdir", run, "--steps", 6, "--out", tmp_path / "b{process}.npz"]
    )
    assert Checkpointer(run).all_steps() == [3, 6]
    b0, b1 = np.load(tmp_path / "b0.npz"), np.load(tmp_path / "b1.npz")
    ref = {
        jax.tree_util.keystr(k): v
        for k, v in jax.tree_util.tree_leaves_with_path(worker.train(str(tmp_path / "one"), 6))
    }
    assert sorted(b0.files) == sorted(ref) and int(b0[".step"]) == 6
    # Two processes of one device vs one process of two: the same SPMD program on the same
    # halves, and a 2-way all-reduce (a + b == b + a): equal up to a few eps of each step's
    # gradient. Adam's update m / sqrt(v) is scale-invariant, so relative rounding of g stays
    # relative in the step (lr x ~1e-6 per step, ~3e-7 after 6); it would only blow up for a
    # gradient within rounding of 0 but not 0 (dead ReLUs give exact zeros on both sides).
    for k in ref:
        np.testing.assert_array_equal(b0[k], b1[k], err_msg=k)  # replicated: the same everywhere
        np.testing.assert_allclose(b0[k], ref[k], rtol=1e-5, atol=1e-6, err_msg=k)
    # Logs from process 0 only: each step once (steps 4-6 appended by the resumed pair).
    steps = [json.loads(x)["step"] for x in (run / "metrics.jsonl").read_text().splitlines()]
    assert steps == [1, 2, 3, 4, 5, 6]
    ref_loss = [json.loads(x)["loss"] for x in (tmp_path / "one" / "metrics.jsonl").open()]
    loss = [json.loads(x)["loss"] for x in (run / "metrics.jsonl").open()]
    np.testing.assert_allclose(loss, ref_loss, rtol=1e-5)  # means of 8 squares: ~1e-6, as above
    # The run moves to another process count: this one process (2 devices) resumes it at 6.
    resumed = worker.train(str(run), 7)
    longer = worker.train(str(tmp_path / "one"), 7)
    for a, b in zip(jax.tree.leaves(resumed), jax.tree.leaves(longer), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)  # one more step: as above


def _files(root: Path) -> dict[str, bytes]:
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in root.rglob("*") if p.is_file()}


@pytest.mark.slow
def test_two_processes_extract_the_store_one_process_extracts(tmp_path):
    one = tmp_path / "one"
    report = worker.extract(str(one))
    assert sorted(report.failed) == ["short_one"]
    two = tmp_path / "two"
    # Resume: one video already complete, one half-written by a killed run.
    shutil.copytree(one / "demo_000", two / "demo_000")
    (two / "demo_001").mkdir()
    (two / "demo_001" / "flow_x_00001.jpg").write_bytes(b"half-written")
    results = _launch(tmp_path, ["extract", "--store", two])
    for r in results:  # every process reports the whole store
        assert r["skipped"] == ["demo_000"]
        assert r["done"] == ["demo_001", "demo_002"]
        assert r["failed"] == ["short_one"]
    want, got = _files(one), _files(two)
    assert sorted(got) == sorted(want)
    # Byte for byte: each video is extracted by the same program on the same frames, and the
    # files are quantised JPEGs of identical flows (a rounding difference would show here).
    assert [k for k in want if got[k] != want[k]] == []  # byte for byte


def test_worker_threads_single_threads_spawned_workers_only_when_cpus_are_short(monkeypatch):
    keys = (*parallel.SINGLE_THREAD_ENV, "XLA_FLAGS")
    for k in keys:
        monkeypatch.delenv(k, raising=False)
    monkeypatch.setenv("XLA_FLAGS", "--xla_dump_to=/tmp/x")
    monkeypatch.setenv("OMP_NUM_THREADS", "3")  # the user's own setting is kept
    with parallel.worker_threads(2, cpus=2):
        assert os.environ["XLA_FLAGS"] == "--xla_dump_to=/tmp/x --xla_cpu_multi_thread_eigen=false"
        assert os.environ["OMP_NUM_THREADS"] == "3"
        assert os.environ["OPENCV_FOR_THREADS_NUM"] == "1"
        # What a spawned child sees (it copies the environment when it starts).
        out = subprocess.run(
            [sys.executable, "-c", "import os; print(os.environ['XLA_FLAGS'])"],
            capture_output=True, text=True, check=True,
        )  # fmt: skip
        assert "--xla_cpu_multi_thread_eigen=false" in out.stdout
    assert os.environ["XLA_FLAGS"] == "--xla_dump_to=/tmp/x"
    assert os.environ["OMP_NUM_THREADS"] == "3"
    assert "OPENCV_FOR_THREADS_NUM" not in os.environ
    # Enough CPUs for each worker, or one worker: nothing changes.
    for workers, cpus in ((2, 4), (1, 1)):
        with parallel.worker_threads(workers, cpus=cpus):
            assert os.environ["XLA_FLAGS"] == "--xla_dump_to=/tmp/x"
            assert "OPENCV_FOR_THREADS_NUM" not in os.environ
