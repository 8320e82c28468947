"""Multi-task pretraining of the temporal stack on UCF-101 and HMDB-51 (Simonyan & Zisserman).

One temporal AlexNet trunk, one softmax head per dataset (:class:`MultiHeadTemporal`); every
example's loss comes from the head of its own dataset, and the batches mix the datasets in a
fixed ratio (``PretrainConfig.mix``). The data are flow stacks of L = 10 consecutive TV-L1
flows from the flow store (extracted on first use, see
:mod:`introspect_jax.data.action_clips`), randomly placed in time and space, randomly flipped,
with the mean flow of every channel subtracted on the device.

Evaluation follows the standard protocol: 25 evenly spaced stacks per test video, 10 crops of
each (4 corners and the centre, and their mirror images), softmax scores averaged over the 250
inputs; top-1 and top-5 accuracy per dataset. TensorBoard gets train loss and accuracy per head
(``train/<head>/...``) and eval top-1 / top-5 per head (``eval/<head>/top1``).

At the end the trunk's parameters are written as ``temporal_stack.msgpack`` (+ ``.json``, the
input they expect) into the run folder, where ``train_introspection.py`` picks them up.

Choices where the papers leave room: the mix ratio is 1:1 by default (UCF-101 has 2.6x the
training videos of HMDB-51; a 1:1 mix lets the smaller dataset's head train as often);
training videos are drawn uniformly with replacement, not in epochs (each example is a pure
function of its index, which makes resumption exact); the paper preset's schedule is
Simonyan's (SGD with momentum 0.9, lr 1e-2, x0.1 every 30K steps, 80K steps, batch 256,
dropout 0.9 on fc6/fc7 of the temporal net).

Several processes (:mod:`introspect_jax.parallel`; every process runs the same call, the
data and run folder on a shared filesystem): process 0 writes the built-in clips, the flow
extraction is split between the processes, each reads its rows of every global batch, every
process evaluates on its copy of the parameters, and process 0 writes the outputs.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import sys
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any, ClassVar

import jax
import jax.numpy as jnp
import numpy as np
import optax

from introspect_jax import parallel
from introspect_jax.artifacts import ensure_writable_dir
from introspect_jax.configs import Config, check_preset
from introspect_jax.data import action_clips
from introspect_jax.data.builtin_actions import BuiltinActionsConfig, write_builtin_actions
from introspect_jax.data.flow_store import ExtractConfig
from introspect_jax.data.hmdb51 import load_hmdb51_split
from introspect_jax.data.ucf101 import load_ucf101_split
from introspect_jax.flow.codec import DEFAULT_BOUND, dequantise
from introspect_jax.flow.stacking import subtract_mean_displacement, ten_crops
from introspect_jax.models.alexnet import (
    MultiHeadConfig,
    MultiHeadTemporal,
    StackConfig,
    stack_input_size,
    tiny_stack,
)
from introspect_jax.models.weights import save_temporal_stack
from introspect_jax.train.loop import LastEval, LoopConfig, train_loop
from introspect_jax.train.optim import OptimConfig, make_optimizer
from introspect_jax.train.state import TrainState

DATASETS = ("ucf101", "hmdb51")
DEFAULT_DATA_ROOT = os.path.join("checkpoints", "data")


@dataclasses.dataclass(frozen=True)
class PretrainConfig(Config):
    """A multi-task pretraining run. ``model.heads`` is set from the datasets' class lists."""

    RANGES: ClassVar[dict[str, str]] = {
        "mix": ">= 0",
        "split": "[1, 3]",
        "eval_stacks": ">= 1",
        "eval_chunk": ">= 1",
        "max_eval_videos": ">= 0",
        "workers": ">= 0",
        "prefetch": ">= 0",
        "bound": "> 0",
    }

    model: MultiHeadConfig = MultiHeadConfig()
    optim: OptimConfig = OptimConfig()
    loop: LoopConfig = LoopConfig()
    # Weight of each dataset (ucf101, hmdb51) in every batch.
    mix: tuple[float, ...] = (0.5, 0.5)
    # Official split (1, 2 or 3).
    split: int = 1
    # Test protocol: evenly spaced stacks per video (x 10 crops).
    eval_stacks: int = 25
    # Stacks per device call in evaluation (x 10 crops each).
    eval_chunk: int = 5
    # Test videos per dataset in evaluation (0 = all).
    max_eval_videos: int = 0
    # Loader: grain worker processes (0 = threads in the main process) and batches they prefetch.
    workers: int = 2
    prefetch: int = 2
    # Quantisation bound of the flow store, pixels.
    bound: float = DEFAULT_BOUND
    # Flow extraction (first use of a dataset).
    extract: ExtractConfig = ExtractConfig()
    # The built-in action dataset (used when no dataset paths are given).
    builtin: BuiltinActionsConfig = BuiltinActionsConfig()

    def __post_init__(self):
        if len(self.mix) != len(DATASETS):
            raise ValueError(f"PretrainConfig.mix: one weight per dataset {DATASETS}")
        if self.eval_stacks < 1 or self.eval_chunk < 1:
            raise ValueError("PretrainConfig: eval_stacks and eval_chunk must be >= 1")


Config = PretrainConfig


def preset(name: str) -> PretrainConfig:
    """``smoke`` (seconds, tests), ``demo`` (about 10 CPU minutes), ``paper`` (GPU, real data)."""
    check_preset(name)
    if name == "smoke":
        return PretrainConfig(
            model=MultiHeadConfig(stack=tiny_stack(), image_size=67, flow_length=4),
            optim=OptimConfig(
                name="adam", learning_rate=1e-3, weight_decay=0.0, schedule="constant"
            ),
            loop=LoopConfig(
                total_steps=4, batch_size=4, log_every=2, eval_every=0, checkpoint_every=2
            ),
            eval_stacks=2,
            eval_chunk=2,
            workers=0,
            extract=ExtractConfig(method="dis", workers=0),
            builtin=BuiltinActionsConfig(
                frames=8, width=80, height=72, ucf_groups=9, hmdb_clips_per_class=5
            ),
        )
    if name == "demo":
        steps = 500
        return PretrainConfig(
            model=MultiHeadConfig(
                stack=StackConfig(width=0.25, fc_dim=256), image_size=115, flow_length=10
            ),
            optim=OptimConfig(
                name="adam",
                learning_rate=3e-4,
                weight_decay=0.0,
                schedule="cosine",
                warmup_steps=20,
                total_steps=steps,
            ),
            loop=LoopConfig(
                total_steps=steps, batch_size=32, log_every=20, eval_every=0, checkpoint_every=100
            ),
            extract=ExtractConfig(workers=1),
            builtin=BuiltinActionsConfig(frames=16),
        )
    steps = 80_000
    return PretrainConfig(
        model=MultiHeadConfig(
            stack=StackConfig(dropout=0.9), image_size=stack_input_size("caffe"), flow_length=10
        ),
        optim=OptimConfig(learning_rate=0.01, decay_every=30_000, total_steps=steps),
        loop=LoopConfig(
            total_steps=steps,
            batch_size=256,
            log_every=100,
            eval_every=10_000,
            checkpoint_every=2000,
        ),
        max_eval_videos=0,
        workers=8,
        prefetch=4,
        extract=ExtractConfig(workers=4, batch_size=16),
        # Without dataset paths: built-in clips at UCF-101's size, so the 227 crops fit.
        builtin=BuiltinActionsConfig(frames=40, width=320, height=240),
    )


# ---------------------------------------------------------------------------------------------
# Device side: preprocessing, loss, evaluation.


def prepare_stacks(q: jax.Array, bound: float) -> jax.Array:
    """uint8 stacks (..., H, W, 2L) -> float32 pixels with each channel's mean flow removed."""
    x = dequantise(jnp.asarray(q), bound)
    return subtract_mean_displacement(x)


def multitask_loss(
    logits: Mapping[str, jax.Array], labels: jax.Array, heads: jax.Array, names: tuple[str, ...]
) -> tuple[jax.Array, jax.Array]:
    """Per-example cross-entropy and correctness from the head of each example's dataset.

    Args:
      logits: ``{name: (N, classes)}``.
      labels: int32 (N,) class within the example's dataset.
      heads: int32 (N,) index into ``names`` of the example's dataset.
    Returns:
      ``(ce, correct)``: float32 (N,) each.
    """
    ce = jnp.zeros(labels.shape, jnp.float32)
    correct = jnp.zeros(labels.shape, jnp.float32)
    for h, name in enumerate(names):
        mine = heads == h
        lab = jnp.where(mine, labels, 0)
        ce_h = optax.softmax_cross_entropy_with_integer_labels(logits[name], lab)
        ok = (jnp.argmax(logits[name], axis=-1) == lab).astype(jnp.float32)
        ce = jnp.where(mine, ce_h, ce)
        correct = jnp.where(mine, ok, correct)
    return ce, correct


def make_loss_fn(model: MultiHeadTemporal, bound: float):
    """``loss_fn(params, batch, key, *, train)`` for :func:`make_train_step`: mean loss over the
    batch, and loss / accuracy per head (``<head>/loss``, ``<head>/accuracy``)."""
    names = tuple(n for n, _ in model.config.heads)

    def loss_fn(params, batch, key, *, train):
        x = prepare_stacks(batch["flow"], bound)
        rngs = {"dropout": key} if train else {}
        logits, _ = model.apply({"params": params}, x, train=train, rngs=rngs)
        ce, correct = multitask_loss(logits, batch["label"], batch["head"], names)
        metrics = {"accuracy": correct.mean()}
        for h, name in enumerate(names):
            m = (batch["head"] == h).astype(jnp.float32)
            n = jnp.maximum(m.sum(), 1.0)
            metrics[f"{name}/loss"] = (ce * m).sum() / n
            metrics[f"{name}/accuracy"] = (correct * m).sum() / n
        return ce.mean(), metrics

    return loss_fn


def make_video_score_fn(model: MultiHeadTemporal, bound: float):
    """Jitted ``(params, q) -> {head: (k, classes)}``: softmax scores summed over the 10 crops
    of each of the k uint8 stacks ``q`` (k, H, W, 2L)."""
    size = (model.config.image_size, model.config.image_size)

    @jax.jit
    def scores(params, q):
        x = dequantise(jnp.asarray(q), bound)
        crops = jax.vmap(lambda s: ten_crops(s, size))(x)  # (k, 10, c, c, 2L)
        crops = subtract_mean_displacement(crops.reshape((-1, *crops.shape[2:])))
        logits, _ = model.apply({"params": params}, crops, train=False)
        k = q.shape[0]
        return {
            name: jax.nn.softmax(v, axis=-1).reshape((k, 10, -1)).sum(axis=1)
            for name, v in logits.items()
        }

    return scores


def topk_hits(scores: np.ndarray, label: int, ks=(1, 5)) -> dict[int, bool]:
    """Whether ``label`` is among the k highest of ``scores`` (ties broken by index)."""
    order = np.argsort(-scores, kind="stable")
    return {k: bool(label in order[:k]) for k in ks}


def evaluate(
    params: Any,
    model: MultiHeadTemporal,
    videos: Mapping[str, list[action_clips.ActionVideo]],
    cfg: PretrainConfig,
    *,
    progress: bool = False,
) -> dict[str, float]:
    """Per-dataset top-1 / top-5 video accuracy with the 25 x 10 test protocol.

    Returns:
      ``{"<head>/top1", "<head>/top5", "<head>/videos"}`` for every head with test videos.
    """
    from tqdm.auto import tqdm

    score_fn = make_video_score_fn(model, cfg.bound)
    out: dict[str, float] = {}
    for name, vids in videos.items():
        if cfg.max_eval_videos:
            vids = vids[: cfg.max_eval_videos]
        if not vids:
            continue
        hits = {1: 0, 5: 0}
        reader = action_clips.eval_videos(
            vids,
            length=model.config.flow_length,
            num_stacks=cfg.eval_stacks,
            workers=min(cfg.workers, len(vids)),
            prefetch=cfg.prefetch,
        )
        bar = tqdm(reader, total=len(vids), desc=f"eval {name}", disable=not progress, leave=False)
        for item in bar:
            q = item["flow"]
            total = 0.0
            for s in range(0, len(q), cfg.eval_chunk):
                chunk = q[s : s + cfg.eval_chunk]
                n = len(chunk)
                chunk = parallel.pad_batch(chunk, cfg.eval_chunk)  # the padding is dropped
                total = total + jax.device_get(score_fn(params, chunk))[name][:n].sum(axis=0)
            for k, hit in topk_hits(np.asarray(total), int(item["label"])).items():
                hits[k] += int(hit)
        out[f"{name}/top1"] = hits[1] / len(vids)
        out[f"{name}/top5"] = hits[5] / len(vids)
        out[f"{name}/videos"] = float(len(vids))
    return out


# ---------------------------------------------------------------------------------------------
# The whole run.


@dataclasses.dataclass(frozen=True)
class DatasetPaths:
    """Where one dataset lives: its videos and its split folder."""

    videos: str
    splits: str


def load_splits(name: str, paths: DatasetPaths, split: int):
    """``(train, test, class_names)`` of dataset ``name`` (missing videos reported, dropped)."""
    loader = load_ucf101_split if name == "ucf101" else load_hmdb51_split
    for what, p in (("videos", paths.videos), ("splits", paths.splits)):
        if not os.path.isdir(p):
            raise FileNotFoundError(f"{name} {what} folder {p} does not exist")
    return loader(paths.splits, split, video_root=paths.videos)


def _split_identity(splits) -> dict[str, str]:
    """``{dataset: hash}`` of each dataset's train and test lists and class names (the split
    and the videos it names); a checkpoint is not resumed on another split or dataset."""
    out = {}
    for name, (train, test, classes) in sorted(splits.items()):
        blob = json.dumps([list(map(list, train)), list(map(list, test)), list(classes)])
        out[name] = hashlib.sha256(blob.encode()).hexdigest()[:16]
    return out


def builtin_paths(data_root: str | os.PathLike, cfg: PretrainConfig, *, progress=True):
    """Writes (or reuses) the built-in action dataset; its :class:`DatasetPaths` per dataset.

    Process 0 writes it; the others wait, then find it written."""
    root = Path(data_root) / "builtin_actions"
    p = parallel.run_on_main_process(
        "builtin actions", write_builtin_actions, root, cfg.builtin, progress=progress
    )
    p = p or write_builtin_actions(root, cfg.builtin, progress=False)  # written: its paths
    return {
        "ucf101": DatasetPaths(str(p["ucf101_videos"]), str(p["ucf101_splits"])),
        "hmdb51": DatasetPaths(str(p["hmdb51_videos"]), str(p["hmdb51_splits"])),
    }


def run(
    cfg: PretrainConfig,
    workdir: str | os.PathLike,
    *,
    datasets: Mapping[str, DatasetPaths] | None = None,
    flow_store: str | os.PathLike | None = None,
    data_root: str | os.PathLike = DEFAULT_DATA_ROOT,
    progress: bool = True,
) -> tuple[TrainState, dict[str, float]]:
    """Pretrains (or resumes) the temporal stack; returns the state and the final evaluation.

    Args:
      cfg: the run's config (``model.heads`` is replaced by the datasets' class counts).
      workdir: run folder: checkpoints, TensorBoard, ``metrics.jsonl``, ``eval.json`` and the
        ``temporal_stack`` files.
      datasets: ``{"ucf101": DatasetPaths, "hmdb51": DatasetPaths}`` (either or both); None =
        the built-in action dataset under ``data_root``.
      flow_store: root of the flow store (one subfolder per dataset); None =
        ``<data_root>/flow_store`` (``<data_root>/builtin_flow_store`` for the built-in data).
      data_root: where built-in data and the default flow store go.
    """
    t0 = time.perf_counter()
    progress = progress and parallel.is_main_process()
    ensure_writable_dir(workdir)  # before any work: a folder we can write
    parallel.local_batch_size(cfg.loop.batch_size)  # divisible, before the data stages
    builtin = datasets is None
    if builtin:
        datasets = builtin_paths(data_root, cfg, progress=progress)
    unknown = set(datasets) - set(DATASETS)
    if unknown or not datasets:
        raise ValueError(f"datasets: expected some of {DATASETS}, got {sorted(datasets)}")
    store_root = Path(
        flow_store or Path(data_root) / ("builtin_flow_store" if builtin else "flow_store")
    )
    names = tuple(n for n in DATASETS if n in datasets)
    splits = {n: load_splits(n, datasets[n], cfg.split) for n in names}
    heads = tuple((n, len(splits[n][2])) for n in names)
    cfg = cfg.replace(model=cfg.model.replace(heads=heads))
    L, crop = cfg.model.flow_length, cfg.model.image_size

    train_videos, test_videos = {}, {}
    for h, n in enumerate(names):
        train, test, _ = splits[n]
        vids = action_clips.prepare_videos(
            n,
            h,
            datasets[n].videos,
            list(train) + list(test),
            store_root / n,
            cfg.extract,
            progress=progress,
        )
        train_keys = {Path(r).with_suffix("").as_posix().lower() for r, _ in train}
        train_videos[n] = [v for v in vids if v.key.lower() in train_keys]
        test_videos[n] = [v for v in vids if v.key.lower() not in train_keys]
        action_clips.check_videos(vids, crop, cfg.bound, n)
        print(
            f"{n}: {len(train_videos[n])} train / {len(test_videos[n])} test videos, "
            f"{heads[h][1]} classes",
            file=sys.stderr,
        )
    mix = [cfg.mix[DATASETS.index(n)] if train_videos[n] else 0.0 for n in names]
    sampler = action_clips.ClipSampler(
        [train_videos[n] for n in names],
        action_clips.mix_slots(cfg.loop.batch_size, mix),
        L,
        crop,
        cfg.loop.seed,
    )

    model = MultiHeadTemporal(cfg.model)

    def init_fn(key):
        x = jnp.zeros((1, crop, crop, 2 * L), jnp.float32)
        return model.init(key, x)["params"]

    def batches(start: int):  # this process's rows of every global batch
        return action_clips.train_batches(
            sampler,
            start_step=start,
            total_steps=cfg.loop.total_steps,
            rows=parallel.batch_rows(cfg.loop.batch_size),
            workers=cfg.workers,
            prefetch=cfg.prefetch,
        )

    eval_fn = LastEval(
        lambda state: evaluate(state.params, model, test_videos, cfg, progress=progress)
    )

    state = train_loop(
        workdir=workdir,
        loop=cfg.loop,
        init_fn=init_fn,
        loss_fn=make_loss_fn(model, cfg.bound),
        optimizer=make_optimizer(cfg.optim),
        batches=batches,
        eval_fn=eval_fn,
        config=cfg,
        progress=progress,
        desc="pretrain",
        data_identity=_split_identity(splits),
    )
    last_eval = eval_fn.final(state)
    chance = {f"{n}/chance_top1": 1.0 / c for n, c in heads}
    result = {**last_eval, **chance, "seconds": time.perf_counter() - t0}
    if not parallel.is_main_process():  # process 0 writes the outputs
        return state, result
    meta = {
        "stack": cfg.model.stack.to_dict(),
        "image_size": crop,
        "flow_length": L,
        "bound": cfg.bound,
        "mean_subtraction": True,
        "interleaved": True,
        "heads": [list(h) for h in heads],
        "step": int(state.step),
        "datasets": {n: dataclasses.asdict(datasets[n]) for n in names},
        "eval": last_eval,
    }
    save_temporal_stack(workdir, jax.device_get(state.params["temporal"]), meta)
    with open(os.path.join(workdir, "eval.json"), "w", encoding="utf-8") as f:
        json.dump(result, f, indent=2, sort_keys=True)
    return state, result
