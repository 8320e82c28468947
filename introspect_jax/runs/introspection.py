"""The main job: from sequences to a trained introspection model and its evaluation (§III, §V).

``run(cfg, workdir, ...)`` (``Config``: :class:`~introspect_jax.introspection.config.IntrospectionConfig`):

1. sequences: the built-in forest dataset (written once under ``data_root``, or reused), or
   the user's (our format, TUM RGB-D, KITTI, EuRoC), split by contiguous sequences into
   training, validation and test;
2. targets: every perception system run once per sequence and cached
   (:mod:`introspect_jax.introspection.dataset`; the learned systems fitted on the training
   sequences); flow into the flow store;
3. the two-stack network(s) trained with a softmax on the failure classes
   (:mod:`introspect_jax.introspection.model`; one shared by all systems, or one per system,
   ``networks``), spatial conv1-5 from an ImageNet file when given, the temporal stack from
   ``pretrain_flow.py``'s output when given (or found in its default run folder); resumable
   (:func:`introspect_jax.train.loop.train_loop`);
4. the hinge regressors on fc8 (``mode="two_stage"``: fitted on frozen features, by default
   the validation frames', C chosen and the score calibrated there, out of fold; ``"joint"``:
   trained with the network, calibrated on validation), and the combination with the
   confidence (:mod:`introspect_jax.introspection.evaluation`);
5. evaluation on the **test** sequences, used for no choice: per error (task, safety, depth)
   the normalised EFR gains of ours, the confidence baseline and the combination over the
   whole range and at the rejection rates, with 95 % intervals by a bootstrap over test
   sequences, AUROC, the per-mode table; the timing table; the online model(s)
   (``introspector.msgpack`` / ``.json``) for :class:`~introspect_jax.introspection.Introspector`.

Run folder: ``metrics.json``, ``efr.png`` (with interval bands), ``reliability.png``,
``predictions.npz`` (the test frames; and ``val_score_<system>``, the calibrated score of
every validation frame), ``tb/``, ``metrics.jsonl``, the checkpoints,
``introspector.*`` (``networks/<system>/`` each with its own for ``networks="per_system"``),
``data.json`` (the identities of the training, validation and test sequences: the checkpoints
resume only on them, and the online example's target chain loads the estimators fitted on the
training ones), ``cache/`` (targets, fitted estimators, flow store).

Several processes (:mod:`introspect_jax.parallel`; every process runs the same call, the
run folder and data on a shared filesystem): process 0 writes the built-in forest, the targets
and flows are split between the processes, each trains on its rows of every global batch, and
every process evaluates on its copy of the parameters; process 0 writes the outputs.
"""

from __future__ import annotations

import json
import os
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from introspect_jax import parallel
from introspect_jax.artifacts import ensure_writable_dir
from introspect_jax.configs import check_preset
from introspect_jax.data.loader import iterate, step_batches
from introspect_jax.data.sequence import sequence_identity
from introspect_jax.introspection import dataset as D
from introspect_jax.introspection import metrics as M
from introspect_jax.introspection import model as IM
from introspect_jax.introspection.config import IntrospectionConfig
from introspect_jax.introspection.online import save_introspector
from introspect_jax.models import regressor as hinge
from introspect_jax.models.alexnet import StackConfig, TwoStackAlexNet, TwoStackConfig, tiny_stack
from introspect_jax.models.weights import (
    TEMPORAL_STACK_FILE,
    WeightFileError,
    load_spatial_stack,
    load_temporal_stack,
    with_pretrained_stacks,
)
from introspect_jax.perception.depth_cnn import DepthCNNConfig
from introspect_jax.perception.patch_regression import PatchRegressionConfig
from introspect_jax.runs import default_workdir, forest
from introspect_jax.train.loop import LoopConfig, train_loop
from introspect_jax.train.optim import OptimConfig, make_optimizer
from introspect_jax.train.state import TrainState

Config = IntrospectionConfig

# The identities of the run's training and validation sequences ({"train": {name: id}, ...}).
DATA_FILE = "data.json"


def preset(name: str) -> IntrospectionConfig:
    """``smoke`` (a test's seconds), ``demo`` (about 15 minutes on a 2-core CPU), ``paper``;
    ``eval``: the demo's model and training on the eval protocol's forest (24 test sequences)
    with three training seeds (:func:`run_seeds`; under an hour on a 2-core CPU)."""
    check_preset(name, forest.EXTRA_PRESETS)
    if name == "eval":
        return preset("demo").replace(forest=forest.preset("eval"), seeds=(0, 1, 2))
    if name == "smoke":
        s = tiny_stack()
        data = D.IntrospectionDataConfig(
            flow_size=(80, 60),
            flow_length=4,
            image_size=67,
            extract=D.ExtractConfig(method="dis", workers=0, fmt="png"),
            depth_cnn=DepthCNNConfig(internal_size=(48, 36), features=(4, 8, 8, 16), steps=10),
            patch_regression=PatchRegressionConfig(internal_size=(48, 36), num_fourier=64),
        )
        return IntrospectionConfig(
            data=data,
            model=TwoStackConfig(s, s, 67, 4, 32),
            optim=OptimConfig(
                name="adam", learning_rate=1e-3, weight_decay=0.0, schedule="constant"
            ),
            loop=LoopConfig(
                total_steps=4, batch_size=4, log_every=2, eval_every=0, checkpoint_every=2
            ),
            forest=forest.preset("smoke"),
            workers=0,
            eval_batch=8,
            C_times_frames=(1.5,),  # one candidate: seconds, not a choice worth making
            bootstrap=20,
        )
    if name == "demo":
        stack = StackConfig(width=0.25, fc_dim=256)
        steps = 400
        return IntrospectionConfig(
            data=D.IntrospectionDataConfig(),
            model=TwoStackConfig(stack, stack, 115, 10, 128, fc8_dropout=0.0),
            optim=OptimConfig(
                name="adam",
                learning_rate=3e-4,
                weight_decay=0.0,
                schedule="cosine",
                warmup_steps=20,
                total_steps=steps,
            ),
            loop=LoopConfig(
                total_steps=steps, batch_size=16, log_every=20, eval_every=0, checkpoint_every=100
            ),
            forest=forest.preset("demo"),
        )
    steps = 30_000
    return IntrospectionConfig(
        data=D.IntrospectionDataConfig(
            flow_size=(320, 240),
            image_size=227,
            extract=D.ExtractConfig(workers=4, batch_size=16, fmt="png"),
        ),
        model=TwoStackConfig(),
        optim=OptimConfig(learning_rate=0.001, decay_every=10_000, total_steps=steps),
        loop=LoopConfig(
            total_steps=steps, batch_size=128, log_every=100, eval_every=0, checkpoint_every=2000
        ),
        forest=forest.preset("paper"),
        networks="per_system",  # the paper: one network per perception system
        C=3e-5,
        workers=8,
        prefetch=4,
        eval_batch=128,
    )


# ---------------------------------------------------------------------------------------------
# Sequences and initial weights.


def temporal_init(path: str | os.PathLike, cfg: IntrospectionConfig) -> dict:
    """The pretrained temporal stack at ``path``, checked against the run's temporal stack."""
    params, meta = load_temporal_stack(path)
    want = {
        "stack": cfg.model.temporal.to_dict(),
        "image_size": cfg.model.image_size,
        "flow_length": cfg.model.flow_length,
    }
    bad = {k: (meta.get(k), v) for k, v in want.items() if meta.get(k) != v}
    if bad:
        raise WeightFileError(
            f"temporal stack {path} does not fit this model: "
            + "; ".join(f"{k}: file {a} vs model {b}" for k, (a, b) in bad.items())
        )
    return params


def temporal_source(path: str, preset_name: str, *, disabled: bool = False) -> tuple[str, bool]:
    """The temporal stack a run starts from, as ``(path, required)``: ``path`` when given
    (it must fit the model); else, unless ``disabled``, ``pretrain_flow.py``'s default run
    folder of the same preset when it holds a stack (used only when it fits); else none."""
    if path or disabled:
        return path, bool(path)
    # The eval preset has the demo's model: the demo's pretraining fits it.
    default = default_workdir("pretrain_flow", "demo" if preset_name == "eval" else preset_name)
    if os.path.isfile(os.path.join(default, TEMPORAL_STACK_FILE)):
        print(f"temporal stack from {default} (pretrain_flow.py)", file=sys.stderr)
        return default, False
    return "", False


def make_init_fn(
    cfg, model, *, imagenet_weights="", imagenet_layout="caffe", temporal=None, spatial=None
):
    """``key -> params``: the network (spatial conv1-5 from ``imagenet_weights``, or the
    already loaded ``spatial`` stack, and the temporal stack from ``temporal`` when given) and,
    in joint mode, zero regressors."""
    s, L = cfg.model.image_size, cfg.model.flow_length
    if imagenet_weights and spatial is None:
        spatial = load_spatial_stack(imagenet_weights, imagenet_layout, cfg.model)
    dim = cfg.model.feature_dim
    systems = cfg.data.systems

    def init_fn(key):
        net = model.init(key, jnp.zeros((1, s, s, 3)), jnp.zeros((1, s, s, 2 * L)))["params"]
        params = {"net": with_pretrained_stacks(net, spatial=spatial, temporal=temporal)}
        if cfg.mode == "joint":
            params["regressors"] = IM.init_regressors(systems, dim)
        return params

    return init_fn


class RandomFrames:
    """Training example ``i``: a frame drawn uniformly (seeded by ``(seed, i)``) from a reader,
    mirrored with probability 1/2 when ``flip`` (frame and flow stack, x-flow negated)."""

    def __init__(self, reader: D.FrameReader, seed: int, *, flip: bool = False):
        self.reader, self.seed, self.flip = reader, int(seed), bool(flip)

    def __call__(self, index: int):
        from introspect_jax.flow.codec import flip_quantised

        rng = np.random.default_rng((self.seed, int(index)))
        item = self.reader(int(rng.integers(len(self.reader.refs))))
        if self.flip and rng.random() < 0.5:
            item = {
                **item,
                "frame": item["frame"][:, ::-1].copy(),
                "flow": flip_quantised(item["flow"]),
            }
        return item


def train_network(
    cfg: IntrospectionConfig,
    workdir,
    train_reader: D.FrameReader,
    data_identity,
    temporal,
    spatial,
    *,
    progress: bool,
):
    """Trains (or resumes) the two-stack network of ``cfg`` (its ``data.systems``, classes and
    edges) on ``train_reader`` in ``workdir``; returns ``(params on the host, forward, the
    step reached)``."""
    model = TwoStackAlexNet(cfg.model)
    systems = cfg.data.systems
    forward = IM.make_forward(
        model,
        len(systems),
        cfg.num_bins,
        cfg.data.flow_scale,
        cfg.normalisation,
        cfg.data.extract.bound,
        cfg.flow_mean,
    )
    loss_fn = IM.make_loss_fn(
        forward,
        systems,
        cfg.bin_edges,
        joint=cfg.mode == "joint",
        C=cfg.C,
        epsilon=cfg.epsilon,
        hinge_weight=cfg.hinge_weight,
    )
    init_fn = make_init_fn(cfg, model, temporal=temporal, spatial=spatial)
    sampler = RandomFrames(train_reader, cfg.loop.seed, flip=cfg.flip)

    def batches(start: int):  # this process's rows of every global batch
        return step_batches(
            sampler,
            start_step=start,
            total_steps=cfg.loop.total_steps,
            global_batch=cfg.loop.batch_size,
            rows=parallel.batch_rows(cfg.loop.batch_size),
            workers=cfg.workers,
            prefetch=cfg.prefetch,
        )

    state: TrainState = train_loop(
        workdir=workdir,
        loop=cfg.loop,
        init_fn=init_fn,
        loss_fn=loss_fn,
        optimizer=make_optimizer(cfg.optim),
        batches=batches,
        config=cfg,
        progress=progress,
        desc="introspection" + ("" if len(systems) > 1 else f" ({systems[0]})"),
        data_identity=data_identity,
    )
    return jax.device_get(state.params), forward, int(state.step)


def features(params, forward, reader: D.FrameReader, cfg: IntrospectionConfig, *, progress=False):
    """fc8 (N, d) and logits (N, systems, bins) of every example of ``reader``, in order."""
    import grain
    from tqdm.auto import tqdm

    fwd = jax.jit(lambda p, b: forward(p, b, None, False))
    n, bs = len(reader.refs), cfg.eval_batch
    ds = grain.MapDataset.range(n).map(reader).batch(bs)
    fc8s, logits = [], []
    bar = tqdm(total=n, desc="features", disable=not progress, leave=False, unit="frame")
    for batch in iterate(ds, workers=cfg.workers, prefetch=cfg.prefetch):
        k = len(batch["index"])
        batch = parallel.pad_batch(batch, bs)  # one compiled shape; the padding is dropped
        lg, f = jax.device_get(fwd(params["net"], batch))
        fc8s.append(f[:k])
        logits.append(lg[:k])
        bar.update(k)
    bar.close()
    return np.concatenate(fc8s), np.concatenate(logits)


# ---------------------------------------------------------------------------------------------
# Evaluation and timing.


ERRORS = ("task", "safety", "depth")
TARGET_OF_ERROR = {"task": "failure", "safety": "safety", "depth": "error"}


def _groups(reader: D.FrameReader) -> np.ndarray:
    """The sequence name of each example of ``reader``."""
    return np.asarray([reader.sequences[r.sequence].name for r in reader.refs])


def evaluate(
    targets,
    val_sequences,
    test_sequences,
    val,
    test,
    groups,
    cfg: IntrospectionConfig,
    *,
    train=None,
    prefit=None,
) -> tuple[dict, dict, dict, dict, dict]:
    """Regressors, calibration and combination chosen on validation; figures on test.

    Args:
      targets: :func:`~introspect_jax.introspection.dataset.build_targets`' output.
      val, test: ``{system: {"fc8": (N, d), "softmax": (N,)}}`` of the validation and test
        frames (the system's network); ``groups``: ``{"val": (N,), "test": (M,)}`` the sequence
        of each frame; ``train``: ``{system: {"fc8", "failure"}}`` of the training frames
        (``regressor_fit="train"``); ``prefit``: ``{system: regressor}`` trained jointly with
        the network (only calibrated).
    Returns:
      ``(summary {system: ...}, curves {error: {system: {score: (fr, err, lo, hi)}}},
      regressors {system: HingeRegressor}, per-frame test predictions {system: (N, 7)},
      reliability rows {system: {split: ...}}, the calibrated score of every validation frame
      {system: (N,)})``.
    """
    from introspect_jax.introspection import evaluation as E

    systems = cfg.data.systems
    col = lambda seqs, s, key: D.stack_targets(targets, seqs, [s], key)[:, 0]
    summary, regressors, preds = {}, {}, {}
    curves: dict[str, dict] = {e: {} for e in ERRORS}
    rel, val_scores = {}, {}
    for s in systems:
        y_val = col(val_sequences, s, "failure")
        extra = {} if prefit is None else {"prefit": prefit[s]}
        if cfg.regressor_fit == "train" and prefit is None:
            extra = dict(fc8_train=train[s]["fc8"], target_train=train[s]["failure"])
        reg, raw_val, info = E.fit_calibrated_regressor(
            val[s]["fc8"], y_val, groups["val"], cfg, **extra
        )
        regressors[s] = reg
        event_val = (y_val > cfg.failure_event).astype(np.float64)
        conf_val = col(val_sequences, s, "confidence")
        comb = E.fit_combination(raw_val, conf_val, event_val)
        raw_test = np.asarray(hinge.predict_raw(reg, jnp.asarray(test[s]["fc8"])), np.float64)
        ours = np.asarray(hinge.score_map(reg, raw_test), np.float64)
        conf = col(test_sequences, s, "confidence")
        scores = {
            "introspection": ours,
            "confidence": conf,
            "combination": E.combination_score(comb, raw_test, conf),
            "softmax": test[s]["softmax"],
        }
        errors = {e: col(test_sequences, s, TARGET_OF_ERROR[e]) for e in ERRORS}
        rep = E.report(errors, scores, groups["test"], cfg)
        exact = col(test_sequences, s, "failure_exact")
        event_test = (errors["task"] > cfg.failure_event).astype(np.float64)
        cal_val = np.asarray(hinge.score_map(reg, raw_val), np.float64)
        val_scores[s] = cal_val
        rel[s] = {
            "validation": E.reliability(cal_val, event_val),
            "test": E.reliability(ours, event_test),
        }
        for e in ERRORS:
            by = {
                n: E.bootstrap_curve(errors[e], scores[n], groups["test"], cfg)
                for n in ("introspection", "confidence", "combination")
            }
            ok = np.isfinite(errors[e])
            if ok.sum() >= 2:
                by["oracle"] = M.oracle_curve(errors[e][ok], num_points=cfg.efr_points)
                by["chance"] = M.chance_curve(errors[e][ok], num_points=cfg.efr_points)
            curves[e][s] = by
        summary[s] = {
            **rep,
            "regressor": info,
            "alert_rate": float(np.mean(ours > cfg.threshold)),
            "event_rate_test": float(event_test.mean()),
            "calibration_error_test": E.calibration_error(rel[s]["test"]),
            "modes": failure_modes(test_sequences, {**errors, "task_vs_exact": exact}),
        }
        preds[s] = np.stack(
            [ours, scores["softmax"], conf, scores["combination"], errors["task"],
             errors["safety"], errors["depth"]], -1,
        )  # fmt: skip
    return summary, curves, regressors, preds, rel, val_scores


def failure_modes(sequences, errors: dict[str, np.ndarray]) -> dict[str, dict]:
    """Per flight segment (``meta["segments"]`` of simulated sequences: cruise and the failure
    events), the share of the frames and each error's mean there (empty without segments)."""
    labels = []
    for q in sequences:
        seg = (getattr(q, "meta", None) or {}).get("segments")
        if seg is None or len(seg) != len(q):
            return {}
        labels += list(seg)
    labels = np.asarray(labels)
    out = {}
    for m in sorted(set(labels)):
        sel = labels == m
        out[m] = {"share": float(sel.mean())}
        for e, v in errors.items():
            x = np.asarray(v, np.float64)[sel]
            x = x[np.isfinite(x)]
            out[m][f"mean_{e}"] = float(x.mean()) if len(x) else None
    return out


def timing_table(params, forward, cfg: IntrospectionConfig, perception_spf: dict) -> dict:
    """Seconds per frame: introspection (network + regressors at batch 1, the new frame's
    TV-L1 flow at flow size) against each perception system's measured cost."""
    from introspect_jax.flow.tv_l1 import tvl1

    S, L = cfg.model.image_size, cfg.model.flow_length
    batch = {
        "frame": np.zeros((1, S, S, 3), np.uint8),
        "flow": np.full((1, S, S, 2 * L), 128, np.uint8),
    }
    fwd = jax.jit(lambda p, b: forward(p, b, None, False))

    def best(fn, reps=5):
        jax.block_until_ready(fn())
        ts = []
        for _ in range(reps):
            t0 = time.perf_counter()
            jax.block_until_ready(fn())
            ts.append(time.perf_counter() - t0)
        return float(np.median(ts))

    w, h = cfg.data.flow_size
    rng = np.random.default_rng(0)
    a = jnp.asarray(rng.random((h, w)), jnp.float32)
    b = jnp.roll(a, 1, axis=1)
    tv = jax.jit(lambda x, y: tvl1(x, y, config=cfg.data.extract.tvl1))
    t_net = best(lambda: fwd(params["net"], batch))
    t_flow = best(lambda: tv(a, b))
    return {
        "introspection_network_s": t_net,
        "introspection_flow_s": t_flow,
        "introspection_total_s": t_net + t_flow,
        "perception_s": {k: float(v) for k, v in perception_spf.items()},
    }


# ---------------------------------------------------------------------------------------------
# The whole run.


def run(
    cfg: IntrospectionConfig,
    workdir: str | os.PathLike,
    *,
    train_sequences: Sequence | None = None,
    val_sequences: Sequence | None = None,
    test_sequences: Sequence | None = None,
    data_dir: str | os.PathLike | None = None,
    imagenet_weights: str = "",
    imagenet_layout: str = "caffe",
    temporal_weights: str = "",
    temporal_required: bool = True,
    progress: bool = True,
    cache_dir: str | os.PathLike | None = None,
) -> dict[str, Any]:
    """Trains (or resumes) and evaluates the introspection model; returns ``metrics.json``.

    Args:
      cfg: the run's config.
      workdir: run folder (see the module docstring).
      train_sequences, val_sequences, test_sequences: the split by sequence (all three or
        none; None = the built-in forest's): the network trains on the training sequences,
        every choice (C, the calibration, the combination) is made on the validation ones, and
        the figures are measured on the test ones.
      data_dir: the folder of the built-in forest dataset ``cfg.forest`` (written or reused;
        default :func:`introspect_jax.runs.forest.folder` under ``checkpoints/data``).
      imagenet_weights, imagenet_layout: spatial conv1-5 weights file and its layout.
      temporal_weights: a ``pretrain_flow.py`` run folder (or its ``temporal_stack.msgpack``).
      temporal_required: a temporal stack that does not fit the model is an error (else it is
        reported and the temporal stack starts from scratch).
      cache_dir: the targets, fitted estimators and flow store (default ``workdir/cache``;
        :func:`run_seeds` gives its runs one).
    """
    if cfg.seeds:
        raise ValueError(f"cfg.seeds = {cfg.seeds}: run_seeds trains one run per seed")
    t0 = time.perf_counter()
    progress = progress and parallel.is_main_process()
    workdir = ensure_writable_dir(workdir)  # before any work: a folder we can write
    parallel.local_batch_size(cfg.loop.batch_size)  # divisible, before the data stages
    given = [x is not None for x in (train_sequences, val_sequences, test_sequences)]
    if any(given) and not all(given):
        raise ValueError("give train_sequences, val_sequences and test_sequences, or none")
    spatial = None
    if imagenet_weights:  # read (and checked: nothing in it runs) before the data stages
        cfg = cfg.replace(normalisation=imagenet_layout)
        spatial = load_spatial_stack(imagenet_weights, imagenet_layout, cfg.model)
    if train_sequences is None:
        data_dir = forest.folder(cfg.forest) if data_dir is None else data_dir
        train_sequences, val_sequences, test_sequences = forest.builtin_sequences(
            cfg.forest, data_dir, progress=progress
        )
    if not train_sequences or not val_sequences or not test_sequences:
        raise ValueError(
            "need at least one training, one validation and one test sequence, got "
            f"{len(train_sequences)}, {len(val_sequences)}, {len(test_sequences)} (the built-in "
            "forest: DatasetConfig.test_fraction > 0)"
        )
    systems = cfg.data.systems
    cfg = cfg.replace(
        model=cfg.model.replace(num_classes=len(systems) * cfg.num_bins),
        data=cfg.data.replace(image_size=cfg.model.image_size, flow_length=cfg.model.flow_length),
    )
    data_identity = {
        split: {s.name: sequence_identity(s) for s in seqs}
        for split, seqs in (
            ("train", train_sequences), ("val", val_sequences), ("test", test_sequences)
        )
    }  # fmt: skip
    if parallel.is_main_process():  # what the run was trained on (read by the online example)
        (workdir / DATA_FILE).write_text(json.dumps(data_identity, indent=1, sort_keys=True))
    cache = workdir / "cache" if cache_dir is None else Path(cache_dir)
    held_out = [*val_sequences, *test_sequences]  # estimators are fitted on train only
    store = cache / "flow_store"
    targets = D.build_targets(train_sequences, held_out, cache, cfg.data, progress=progress)
    D.extract_flows([*train_sequences, *held_out], store, cfg.data, progress=progress)
    f_train = D.stack_targets(targets, train_sequences, systems)
    train_reader = D.FrameReader(
        train_sequences, store, D.frame_refs(train_sequences), f_train, cfg.data
    )
    f_val = D.stack_targets(targets, val_sequences, systems)
    val_reader = D.FrameReader(val_sequences, store, D.frame_refs(val_sequences), f_val, cfg.data)
    f_test = D.stack_targets(targets, test_sequences, systems)
    test_reader = D.FrameReader(
        test_sequences, store, D.frame_refs(test_sequences), f_test, cfg.data
    )
    print(
        f"introspection: {len(train_reader.refs)} train / {len(val_reader.refs)} val / "
        f"{len(test_reader.refs)} test frames; mean failure "
        + ", ".join(
            f"{s} {f_train[:, k].mean():.3f}/{f_val[:, k].mean():.3f}/{f_test[:, k].mean():.3f}"
            for k, s in enumerate(systems)
        ),
        file=sys.stderr,
    )

    if not cfg.bin_edges:
        edges = IM.quantile_edges(f_train, cfg.failure_classes)
        cfg = cfg.replace(bin_edges=tuple(tuple(float(x) for x in e) for e in edges))
    elif len(cfg.bin_edges) != len(systems):
        raise ValueError(f"bin_edges: one row per system {systems}, got {len(cfg.bin_edges)}")
    temporal = None
    if temporal_weights:
        try:
            temporal = temporal_init(temporal_weights, cfg)
        except WeightFileError as e:
            if temporal_required:
                raise
            print(f"not using the temporal stack: {e}", file=sys.stderr)
    # One network for every system (the multi-task version), or one per system (the paper's).
    nets = {"shared": systems} if cfg.networks == "shared" else {s: (s,) for s in systems}
    val, test, train, prefit, trained = {}, {}, {}, {}, {}
    for key, subset in nets.items():
        cols = [systems.index(s) for s in subset]
        sub = cfg.replace(
            data=cfg.data.replace(systems=subset),
            model=cfg.model.replace(num_classes=len(subset) * cfg.num_bins),
            bin_edges=tuple(cfg.bin_edges[k] for k in cols),
        )
        folder = workdir if key == "shared" else workdir / "networks" / key
        readers = {
            name: D.FrameReader(seqs, store, r.refs, r.failure[:, cols], cfg.data)
            for name, seqs, r in (
                ("train", train_sequences, train_reader),
                ("val", val_sequences, val_reader),
                ("test", test_sequences, test_reader),
            )
        }
        params, forward, step = train_network(
            sub, folder, readers["train"], data_identity, temporal, spatial, progress=progress
        )
        trained[key] = (sub, params, forward, step)

        def split_features(reader, params=params, forward=forward, sub=sub):
            fc8, logits = features(params, forward, reader, sub, progress=progress)
            soft = np.asarray(IM.softmax_failure(jnp.asarray(logits), sub.bin_edges))
            return fc8, soft

        by_split = {"val": split_features(readers["val"]), "test": split_features(readers["test"])}
        if cfg.mode != "joint" and cfg.regressor_fit == "train":
            by_split["train"] = split_features(readers["train"])
        for j, s in enumerate(subset):
            k = systems.index(s)
            val[s] = {"fc8": by_split["val"][0], "softmax": by_split["val"][1][:, j]}
            test[s] = {"fc8": by_split["test"][0], "softmax": by_split["test"][1][:, j]}
            if "train" in by_split:
                train[s] = {"fc8": by_split["train"][0], "failure": f_train[:, k]}
            if cfg.mode == "joint":  # the jointly trained regressors, calibrated on validation
                prefit[s] = hinge.from_params(params["regressors"][s])
    groups = {"val": _groups(val_reader), "test": _groups(test_reader)}
    summary, curves, regressors, preds, reliability_rows, val_scores = evaluate(
        targets,
        val_sequences,
        test_sequences,
        val,
        test,
        groups,
        cfg,
        train=train or None,
        prefit=prefit or None,
    )
    results: dict[str, Any] = {
        "systems": summary,
        "bin_edges": dict(zip(systems, cfg.bin_edges, strict=True)),
    }
    spf = {
        # The median over sequences: the first run at an image size includes compilation.
        s: float(
            np.median(
                [targets[s][q.name]["seconds_per_frame"] for q in [*train_sequences, *held_out]]
            )
        )
        for s in systems
    }
    first_cfg, first_params, first_forward, _ = next(iter(trained.values()))
    results["timing"] = timing_table(first_params, first_forward, first_cfg, spf)
    results["networks"] = list(nets)
    results["train_frames"] = len(train_reader.refs)
    results["val_frames"] = len(val_reader.refs)
    results["test_frames"] = len(test_reader.refs)
    results["sequences"] = {
        "train": len(train_sequences), "val": len(val_sequences), "test": len(test_sequences)
    }  # fmt: skip
    results["steps"] = min(v[3] for v in trained.values())
    results["seconds"] = time.perf_counter() - t0
    if not parallel.is_main_process():  # every process evaluates (same numbers); 0 writes
        return results
    np.savez(
        workdir / "predictions.npz",
        columns=np.asarray(
            [
                "score",
                "softmax",
                "confidence",
                "combination",
                "task_error",
                "safety_error",
                "depth_error",
            ]
        ),  # fmt: skip
        sequences=groups["test"],
        frames=np.asarray([r.frame for r in test_reader.refs]),
        **preds,
        # The validation frames' calibrated scores (a flight threshold is chosen on them).
        val_sequences=groups["val"],
        **{f"val_score_{s}": v for s, v in val_scores.items()},
    )

    from introspect_jax.introspection.plots import plot_efr, plot_reliability

    plot_efr(workdir / "efr.png", curves)
    plot_reliability(workdir / "reliability.png", reliability_rows)
    results["reliability"] = reliability_rows
    for key, (sub, params, _, _) in trained.items():  # the online model(s)
        folder = workdir if key == "shared" else workdir / "networks" / key
        save_introspector(folder, params["net"], {q: regressors[q] for q in sub.data.systems}, sub)
    with open(workdir / "metrics.json", "w", encoding="utf-8") as f:
        json.dump(_jsonable(results), f, indent=2, sort_keys=True)
    return results


def run_seeds(
    cfg: IntrospectionConfig, workdir: str | os.PathLike, *, progress: bool = True, **kwargs
) -> dict[str, Any]:
    """The eval protocol: one :func:`run` per training seed of ``cfg.seeds`` (``loop.seed``
    set to it) in ``workdir/seed_<k>``, every run over the same sequences and one data cache
    (``workdir/cache``: the targets and flows do not depend on the seed), then the figures
    averaged over the seeds; returns (and writes, as ``workdir/metrics.json``) them.

    Per system and error, each score's normalised EFR gain (whole range and at the rejection
    rates) is the mean over the seeds of its gain on the test frames, with a 95 % interval by
    a bootstrap over the test sequences of that mean (the same resample for every seed); the
    confidence baseline does not depend on the seed. Each seed's own figures are kept
    (``per_seed``), and its run folder has its ``metrics.json``, plots and online model.
    ``kwargs`` go to :func:`run` (the split, the weights).
    """
    if not cfg.seeds:
        raise ValueError("run_seeds: cfg.seeds is empty (use run)")
    workdir = ensure_writable_dir(workdir)
    per_seed = {}
    for k in cfg.seeds:
        if progress:
            print(f"training seed {k} ({len(per_seed) + 1} of {len(cfg.seeds)})", file=sys.stderr)
        sub = cfg.replace(seeds=(), loop=cfg.loop.replace(seed=k))
        folder = workdir / f"seed_{k}"
        per_seed[k] = run(sub, folder, cache_dir=workdir / "cache", progress=progress, **kwargs)
    results = seed_results(cfg, [workdir / f"seed_{k}" for k in cfg.seeds], per_seed)
    if parallel.is_main_process():
        with open(workdir / "metrics.json", "w", encoding="utf-8") as f:
            json.dump(_jsonable(results), f, indent=2, sort_keys=True)
    return results


def seed_results(cfg: IntrospectionConfig, folders, per_seed: dict) -> dict[str, Any]:
    """The figures of :func:`run_seeds` from its runs' ``predictions.npz`` (``folders``, one
    per seed) and ``metrics.json`` contents (``per_seed``: {seed: results})."""
    from introspect_jax.introspection import evaluation as E

    seeds = list(per_seed)
    preds = [np.load(Path(f) / "predictions.npz") for f in folders]
    cols = [str(c) for c in preds[0]["columns"]]
    groups = preds[0]["sequences"]
    first = per_seed[seeds[0]]
    for f, p in zip(folders, preds, strict=True):
        if not np.array_equal(p["sequences"], groups) or not np.array_equal(
            p["frames"], preds[0]["frames"]
        ):
            raise ValueError(f"{f}: other test frames than {folders[0]} (not one protocol)")
    systems = {}
    for s, r0 in first["systems"].items():
        arrs = [np.asarray(p[s], np.float64) for p in preds]
        col = lambda a, name: a[:, cols.index(name)]
        errors = {e: col(arrs[0], f"{e}_error") for e in ERRORS}
        for f, a in zip(folders, arrs, strict=True):
            for e in ERRORS:  # the targets are the data's: the same in every run
                if not np.array_equal(col(a, f"{e}_error"), errors[e], equal_nan=True):
                    raise ValueError(f"{f}: other {e} errors than {folders[0]} for {s}")
        scores = {
            "introspection": np.stack([col(a, "score") for a in arrs]),
            "confidence": col(arrs[0], "confidence")[None],
            "combination": np.stack([col(a, "combination") for a in arrs]),
        }
        rep = E.report(errors, scores, groups, cfg)
        full = lambda k, e, n, s=s: per_seed[k]["systems"][s][e]["scores"][n]["full"]["value"]
        systems[s] = {
            **rep,
            "per_seed": {
                e: {n: [full(k, e, n) for k in seeds] for n in ERRORS_SCORES} for e in ERRORS
            },
            "regressor": {
                "C_times_frames": [
                    per_seed[k]["systems"][s]["regressor"]["C_times_frames"] for k in seeds
                ]
            },
            "alert_rate": float(np.mean([per_seed[k]["systems"][s]["alert_rate"] for k in seeds])),
            "event_rate_test": r0["event_rate_test"],
            "calibration_error_test": float(
                np.mean([per_seed[k]["systems"][s]["calibration_error_test"] for k in seeds])
            ),
            "modes": r0["modes"],
        }
    keep = ("timing", "train_frames", "val_frames", "test_frames", "sequences", "networks")
    return {
        "seeds": seeds,
        "systems": systems,
        **{k: first[k] for k in keep},
        "seconds": float(sum(r["seconds"] for r in per_seed.values())),
    }


def _jsonable(x):
    if isinstance(x, dict):
        return {k: _jsonable(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.generic | np.ndarray):
        return _jsonable(x.tolist())
    if isinstance(x, float) and not np.isfinite(x):
        return str(x)
    return x


def summary_table(results: dict) -> str:
    """The one-screen summary printed by ``train_introspection.py``: per system and error (on
    the test sequences), the normalised EFR gain (0 = chance, 1 = oracle) of ours, of the
    confidence baseline and of their combination, each with its 95 % bootstrap interval over
    test sequences; then alerts, calibration and costs."""
    seeds = results.get("seeds")
    over = f", mean over training seeds {', '.join(map(str, seeds))}" if seeds else ""
    lines = [
        f"test: {results['test_frames']} frames of {results['sequences']['test']} sequences; "
        f"normalised EFR gain [95 % interval over sequences]{over}",
        f"{'system':17s} {'error':7s} {'ours':>21s} {'confidence':>21s} {'combination':>21s}",
    ]
    for s, r in results["systems"].items():
        for e in ERRORS:
            sc = r[e]["scores"]
            cells = [_interval(sc.get(n, {}).get("full")) for n in ERRORS_SCORES]
            lines.append(f"{s:17s} {e:7s} " + " ".join(f"{c:>21s}" for c in cells))
    for s, r in results["systems"].items():
        lines.append(
            f"{s}: alerts {r['alert_rate']:.2f} (failure events {r['event_rate_test']:.2f}), "
            f"calibration error {r['calibration_error_test']:.3f}, C x frames "
            f"{r['regressor']['C_times_frames']}, "
            f"{results['timing']['perception_s'][s] * 1e3:.1f} ms/frame"
        )
    t = results["timing"]
    lines.append(
        f"introspection per frame: network {t['introspection_network_s'] * 1e3:.1f} ms + flow "
        f"{t['introspection_flow_s'] * 1e3:.1f} ms = {t['introspection_total_s'] * 1e3:.1f} ms"
    )
    return "\n".join(lines)


ERRORS_SCORES = ("introspection", "confidence", "combination")


def _interval(r) -> str:
    if not r or r.get("value") is None:
        return "n/a"
    lo, hi = r.get("low"), r.get("high")
    if lo is None or hi is None:
        return f"{r['value']:.2f}"
    return f"{r['value']:.2f} [{lo:.2f}, {hi:.2f}]"


def _f(x) -> str:
    return "n/a" if x is None else f"{x:.3f}"
