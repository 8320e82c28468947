"""The training loop: init or resume, jitted steps, logging, evaluation, checkpoints.

The loop is generic: an experiment gives an ``init_fn(key) -> params``, a loss function (see
``introspect_jax.train.steps``), an optimiser, and ``batches(start_step)``, an iterator of the
batches for steps ``start_step, start_step + 1, ...``. Making the data a function of the step is
what lets a resumed run see the very batches the uninterrupted run would have seen; together
with the RNG folded by step, a run resumed from its checkpoint ends with the same parameters.

Safety: the step reports whether loss and gradients were finite; the loop folds that flag on the
device every step (no host sync) and checks it before every log, evaluation and checkpoint. A
non-finite loss raises :class:`NonFiniteLossError` naming the step window and the last good
checkpoint, which is never overwritten with the bad state. A ``KeyboardInterrupt`` saves the
current (finite) state before it propagates, so no work is lost (in a single process; the
processes of a multi-process run need not stop at the same step, so they resume from the last
periodic checkpoint).

Devices and hosts (:mod:`introspect_jax.parallel`): the step runs on a mesh over all
devices, the state replicated and every batch sharded on ``"data"``; it is the same code on one
device, on N devices of one host and on several processes. ``batches(start_step)`` yields, in
each process, that process's rows of every global batch (``parallel.batch_rows(
loop.batch_size)``: all of them in a single process), which the loop assembles into the global
batch. Checkpoints are saved and restored by every process together (orbax), straight onto the
mesh; only process 0 writes ``config.json``, TensorBoard, ``metrics.jsonl`` and shows the bar.
"""

from __future__ import annotations

import dataclasses
import json
import os
from collections.abc import Callable, Iterator, Mapping
from typing import Any, ClassVar

import jax
import jax.numpy as jnp
import optax

from introspect_jax import parallel
from introspect_jax.configs import Config
from introspect_jax.train.checkpoint import Checkpointer
from introspect_jax.train.metrics import MetricsWriter
from introspect_jax.train.state import TrainState
from introspect_jax.train.steps import LossFn, make_train_step


@dataclasses.dataclass(frozen=True)
class LoopConfig(Config):
    """Length, logging, evaluation and checkpointing of a training run."""

    RANGES: ClassVar[dict[str, str]] = {
        "total_steps": ">= 1",
        "batch_size": ">= 1",
        "log_every": ">= 0",
        "eval_every": ">= 0",
        "checkpoint_every": ">= 0",
        "keep_checkpoints": ">= 1",
        "seed": ">= 0",
    }

    total_steps: int = 1000  # number of optimiser updates
    batch_size: int = 32  # examples per step, all devices and processes together (the global
    # batch: a multiple of the device count; each device gets batch_size / devices)
    log_every: int = 50  # steps between metric writes
    eval_every: int = 500  # steps between evaluations (0 = only at the end)
    checkpoint_every: int = 500  # steps between checkpoints (and one at the end)
    keep_checkpoints: int = 3  # checkpoints kept on disk
    seed: int = 0  # base PRNG seed (init and per-step keys derive from it)


class NonFiniteLossError(FloatingPointError):
    """Training produced a NaN or infinite loss or gradient."""


class LastEval:
    """An ``eval_fn`` for :func:`train_loop` that keeps its last result.

    ``final(state)`` is that result, or, when the loop ran no evaluation (a run resumed at its
    last step), the evaluation of ``state`` done once now.
    """

    def __init__(self, eval_fn: Callable[[TrainState], dict[str, Any]]):
        self.eval_fn = eval_fn
        self.last: dict[str, Any] = {}

    def __call__(self, state: TrainState) -> dict[str, Any]:
        self.last = dict(self.eval_fn(state))
        return self.last

    def final(self, state: TrainState) -> dict[str, Any]:
        if not self.last:
            self(parallel.local_copy(state))
        return dict(self.last)


def train_loop(
    *,
    workdir: str | os.PathLike,
    loop: LoopConfig,
    init_fn: Callable[[jax.Array], Any],
    loss_fn: LossFn,
    optimizer: optax.GradientTransformation,
    batches: Callable[[int], Iterator[Any]],
    eval_fn: Callable[[TrainState], dict[str, Any]] | None = None,
    config: Config | None = None,
    progress: bool = True,
    desc: str = "train",
    data_identity: Mapping[str, Any] | None = None,
) -> TrainState:
    """Trains to ``loop.total_steps``, resuming from the latest checkpoint in ``workdir``.

    Args:
      workdir: run folder (checkpoints, ``config.json``, TensorBoard, ``metrics.jsonl``).
      loop: the loop's config.
      init_fn: ``key -> params``.
      loss_fn: ``(params, batch, key, *, train) -> (loss, metrics)``.
      optimizer: an optax transformation.
      batches: ``start_step -> iterator`` of batches from that step on: this process's rows
        (``parallel.batch_rows(loop.batch_size)``) of each global batch, NumPy or JAX arrays.
      eval_fn: ``state -> metrics`` run every ``loop.eval_every`` steps and at the end, in every
        process, on the process-local copy of the (replicated) state.
      config: the experiment's whole config, saved as ``config.json`` and with every checkpoint
        (its ``model`` entry must match to resume).
      data_identity: what the training data is (e.g. ``{sequence name: sequence_identity}``),
        saved with every checkpoint; when given, a checkpoint made from other data is not
        resumed (:class:`CheckpointMismatchError` naming both).
    Returns:
      The final :class:`TrainState`, replicated on the mesh (``jax.device_get`` gives NumPy).
    Raises:
      NonFiniteLossError: on a NaN/inf loss or gradient (the last good checkpoint is kept).
      CheckpointMismatchError: ``workdir`` holds a checkpoint of another model.
      ValueError: ``loop.batch_size`` does not divide by the number of devices.
    """
    workdir = os.fspath(workdir)
    mesh = parallel.data_mesh()
    parallel.local_batch_size(loop.batch_size, mesh)  # fails early, naming loop.batch_size
    main = parallel.is_main_process()
    cfg_dict = config.to_dict() if config is not None else {"loop": loop.to_dict()}
    keys: tuple[str, ...] = ("model",)
    if data_identity is not None:
        cfg_dict["data_identity"] = json.loads(json.dumps(dict(data_identity)))
        keys += ("data_identity",)
    if main:
        os.makedirs(workdir, exist_ok=True)
        with open(os.path.join(workdir, "config.json"), "w", encoding="utf-8") as f:
            f.write(config.to_json() if config is not None else loop.to_json())

    init_key, step_key = jax.random.split(jax.random.PRNGKey(loop.seed))
    step_key = jax.device_put(step_key, parallel.replicated(mesh))
    create = lambda k: TrainState.create(init_fn(k), optimizer)
    ckpt = Checkpointer(
        workdir,
        config=cfg_dict,
        save_every=loop.checkpoint_every,
        max_to_keep=loop.keep_checkpoints,
        compatible_keys=keys,
    )
    start = ckpt.latest_step()
    if start is not None:
        state = ckpt.restore(parallel.shard_state(jax.eval_shape(create, init_key), mesh))
        start = int(state.step)
    else:
        state = jax.jit(create, out_shardings=parallel.replicated(mesh))(init_key)
        start = 0

    train_step = make_train_step(loss_fn, optimizer, mesh=mesh)
    writer = MetricsWriter(
        workdir,
        total_steps=loop.total_steps,
        initial_step=start,
        examples_per_step=loop.batch_size,
        progress=progress,
        desc=desc,
        enabled=main,
    )
    last_good = start if ckpt.latest_step() is not None else None
    window_start = start
    finite = jnp.ones((), jnp.float32)
    metrics: dict[str, jax.Array] = {}

    def check_finite(step: int) -> None:
        if float(finite) < 1.0:
            where = f"a checkpoint at step {last_good} in {ckpt.directory}" if last_good else "none"
            raise NonFiniteLossError(
                f"non-finite loss or gradient between steps {window_start + 1} and {step} "
                f"(last loss {float(metrics.get('loss', jnp.nan)):.4g}); training stopped. "
                f"Last good checkpoint: {where}. Lower the learning rate or check the data."
            )

    step = start
    data = None
    try:
        data = batches(start)
        while step < loop.total_steps:
            batch = parallel.host_batch_to_global(next(data), mesh, loop.batch_size)
            state, metrics = train_step(state, batch, step_key)
            finite = finite * metrics["finite"]
            step += 1
            writer.advance(step)
            last = step == loop.total_steps
            do_log = loop.log_every > 0 and step % loop.log_every == 0
            do_eval = eval_fn is not None and (
                last or (loop.eval_every > 0 and step % loop.eval_every == 0)
            )
            do_ckpt = last or (loop.checkpoint_every > 0 and step % loop.checkpoint_every == 0)
            if do_log or do_eval or do_ckpt:
                check_finite(step)
                window_start = step
            if do_log or last:
                writer.write(step, {k: v for k, v in metrics.items() if k != "finite"})
            if do_eval:
                writer.write(step, eval_fn(parallel.local_copy(state)), prefix="eval")
            if do_ckpt and ckpt.save(step, state, force=last):
                last_good = step
    except KeyboardInterrupt:
        if step > start and jax.process_count() == 1 and float(finite) >= 1.0:
            ckpt.save(step, state, force=True)
        raise
    except StopIteration as e:
        raise RuntimeError(f"the data ran out at step {step} of {loop.total_steps}") from e
    finally:
        close = getattr(data, "close", None)  # stop loader workers (generators, grain)
        if close is not None:
            close()
        ckpt.close()
        writer.close()
    return state
