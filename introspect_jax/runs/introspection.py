"""The main job: from sequences to a trained introspection model and its evaluation (§III, §V).

``run(cfg, workdir, ...)`` (``Config``: :class:`~introspect_jax.introspection.config.IntrospectionConfig`):

1. sequences: the built-in forest dataset (written once under ``data_root``, or reused), or
   the user's (our format, TUM RGB-D, KITTI, EuRoC), split by contiguous sequences;
2. targets: every perception system run once per sequence and cached
   (:mod:`introspect_jax.introspection.dataset`); flow into the flow store;
3. the two-stack network trained with a softmax on the failure classes
   (:mod:`introspect_jax.introspection.model`), spatial conv1-5 from an ImageNet file when given,
   the temporal stack from ``pretrain_flow.py``'s output when given (or found in its default run
   folder); resumable (:func:`introspect_jax.train.loop.train_loop`);
4. the hinge regressors on fc8: fitted on the frozen training features (``mode="two_stage"``,
   the paper's order) or trained with the network in one jitted step (``mode="joint"``);
5. evaluation on the validation sequences: EFR curves of ours, the confidence baseline, oracle
   and chance for each system, gains, AURC / E-AURC, AUROC; the timing table; the online model
   (``introspector.msgpack`` / ``.json``) for :class:`~introspect_jax.introspection.Introspector`.

Run folder: ``metrics.json``, ``efr.png``, ``tb/``, ``metrics.jsonl``, the checkpoints,
``introspector.*``, ``data.json`` (the identities of the training and validation sequences:
the checkpoints resume only on them, and the online example's target chain loads the
estimators fitted on them), ``cache/`` (targets, fitted estimators, flow store).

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
    """``smoke`` (a test's seconds), ``demo`` (about 15 minutes on a 2-core CPU), ``paper``."""
    check_preset(name)
    if name == "smoke":
        s = tiny_stack()
        data = D.IntrospectionDataConfig(
            flow_size=(80, 60),
            flow_length=4,
            image_size=67,
            extract=D.ExtractConfig(method="dis", workers=0),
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
            flow_size=(320, 240), image_size=227, extract=D.ExtractConfig(workers=4, batch_size=16)
        ),
        model=TwoStackConfig(),
        optim=OptimConfig(learning_rate=0.001, decay_every=10_000, total_steps=steps),
        loop=LoopConfig(
            total_steps=steps, batch_size=128, log_every=100, eval_every=0, checkpoint_every=2000
        ),
        forest=forest.preset("paper"),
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
    default = default_workdir("pretrain_flow", preset_name)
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


ERRORS = ("task", "depth")


def evaluate_system(
    errors: dict[str, np.ndarray], ours, confidence, softmax, cfg: IntrospectionConfig
) -> tuple[dict, dict]:
    """Metrics and EFR curves of one system on the validation frames, for each error.

    Args:
      errors: ``{"task": 1 - y (the target the model learns), "depth": mean inverse-depth
        error vs stereo (the paper's Fig. 5, NaN where undefined: those frames are dropped)}``.
      ours, confidence, softmax: (N,) failure scores (higher = worse).
    Returns:
      ``(summary, curves)``: per error the :func:`~introspect_jax.introspection.metrics.
      evaluate_scores` summary (plus frame counts and the mean error) and the EFR curves of
      ours, the confidence baseline, oracle and chance.
    """
    summary, curves = {}, {}
    for name, errs in errors.items():
        ok = np.isfinite(errs)
        e = errs[ok]
        by = {"introspection": ours[ok], "confidence": confidence[ok], "softmax": softmax[ok]}
        r = M.evaluate_scores(e, by, num_points=cfg.efr_points)
        r["frames"] = int(ok.sum())
        r["frames_without_error"] = int((~ok).sum())
        r["mean_error"] = float(e.mean()) if len(e) else float("nan")
        summary[name] = r
        curves[name] = {
            "introspection": M.efr_curve(e, by["introspection"], num_points=cfg.efr_points),
            "confidence": M.efr_curve(e, by["confidence"], num_points=cfg.efr_points),
            "oracle": M.oracle_curve(e, num_points=cfg.efr_points),
            "chance": M.chance_curve(e, num_points=cfg.efr_points),
        }
    return summary, curves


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
    data_dir: str | os.PathLike | None = None,
    imagenet_weights: str = "",
    imagenet_layout: str = "caffe",
    temporal_weights: str = "",
    temporal_required: bool = True,
    progress: bool = True,
) -> dict[str, Any]:
    """Trains (or resumes) and evaluates the introspection model; returns ``metrics.json``.

    Args:
      cfg: the run's config.
      workdir: run folder (see the module docstring).
      train_sequences, val_sequences: the split (both or neither; None = built-in forest).
      data_dir: the folder of the built-in forest dataset ``cfg.forest`` (written or reused;
        default :func:`introspect_jax.runs.forest.folder` under ``checkpoints/data``).
      imagenet_weights, imagenet_layout: spatial conv1-5 weights file and its layout.
      temporal_weights: a ``pretrain_flow.py`` run folder (or its ``temporal_stack.msgpack``).
      temporal_required: a temporal stack that does not fit the model is an error (else it is
        reported and the temporal stack starts from scratch).
    """
    t0 = time.perf_counter()
    progress = progress and parallel.is_main_process()
    workdir = ensure_writable_dir(workdir)  # before any work: a folder we can write
    parallel.local_batch_size(cfg.loop.batch_size)  # divisible, before the data stages
    if (train_sequences is None) != (val_sequences is None):
        raise ValueError("give both train_sequences and val_sequences, or neither")
    spatial = None
    if imagenet_weights:  # read (and checked: nothing in it runs) before the data stages
        cfg = cfg.replace(normalisation=imagenet_layout)
        spatial = load_spatial_stack(imagenet_weights, imagenet_layout, cfg.model)
    if train_sequences is None:
        data_dir = forest.folder(cfg.forest) if data_dir is None else data_dir
        train_sequences, val_sequences = forest.builtin_sequences(
            cfg.forest, data_dir, progress=progress
        )
    if not train_sequences or not val_sequences:
        raise ValueError("need at least one training and one validation sequence")
    systems = cfg.data.systems
    cfg = cfg.replace(
        model=cfg.model.replace(num_classes=len(systems) * cfg.num_bins),
        data=cfg.data.replace(image_size=cfg.model.image_size, flow_length=cfg.model.flow_length),
    )
    data_identity = {
        split: {s.name: sequence_identity(s) for s in seqs}
        for split, seqs in (("train", train_sequences), ("val", val_sequences))
    }
    if parallel.is_main_process():  # what the run was trained on (read by the online example)
        (workdir / DATA_FILE).write_text(json.dumps(data_identity, indent=1, sort_keys=True))
    cache = workdir / "cache"
    targets = D.build_targets(train_sequences, val_sequences, cache, cfg.data, progress=progress)
    store = cache / "flow_store"
    D.extract_flows([*train_sequences, *val_sequences], store, cfg.data, progress=progress)
    f_train = D.stack_targets(targets, train_sequences, systems)
    train_reader = D.FrameReader(
        train_sequences, store, D.frame_refs(train_sequences), f_train, cfg.data
    )
    f_val = D.stack_targets(targets, val_sequences, systems)
    val_reader = D.FrameReader(val_sequences, store, D.frame_refs(val_sequences), f_val, cfg.data)
    print(
        f"introspection: {len(train_reader.refs)} train / {len(val_reader.refs)} val frames; "
        "mean failure "
        + ", ".join(
            f"{s} {f_train[:, k].mean():.3f}/{f_val[:, k].mean():.3f}"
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
    model = TwoStackAlexNet(cfg.model)
    forward = IM.make_forward(
        model,
        len(systems),
        cfg.num_bins,
        cfg.data.flow_scale,
        cfg.normalisation,
        cfg.data.extract.bound,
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
        desc="introspection",
        data_identity=data_identity,
    )
    params = jax.device_get(state.params)

    fc8_val, logits_val = features(params, forward, val_reader, cfg, progress=progress)
    if cfg.mode == "two_stage":
        fc8_train, _ = features(params, forward, train_reader, cfg, progress=progress)
        regressors = {
            s: hinge.fit_hinge_regressor(fc8_train, f_train[:, k], C=cfg.C, epsilon=cfg.epsilon)
            for k, s in enumerate(systems)
        }
    else:
        regressors = {s: hinge.from_params(params["regressors"][s]) for s in systems}
    ours = np.asarray(IM.scores(regressors, jnp.asarray(fc8_val), systems))
    soft = np.asarray(IM.softmax_failure(jnp.asarray(logits_val), cfg.bin_edges))

    results: dict[str, Any] = {
        "systems": {},
        "bin_edges": dict(zip(systems, cfg.bin_edges, strict=True)),
    }
    curves: dict[str, dict] = {e: {} for e in ERRORS}
    preds = {}
    for k, s in enumerate(systems):
        errors = {
            "task": f_val[:, k],
            "depth": D.stack_targets(targets, val_sequences, [s], "error")[:, 0],
        }
        conf = D.stack_targets(targets, val_sequences, [s], "confidence")[:, 0]
        summary, c = evaluate_system(errors, ours[:, k], conf, soft[:, k], cfg)
        for e in ERRORS:
            curves[e][s] = c[e]
        summary["alert_rate"] = float(np.mean(ours[:, k] > cfg.threshold))
        summary["score_failure_corr"] = (
            float(np.corrcoef(ours[:, k], f_val[:, k])[0, 1]) if np.std(ours[:, k]) > 0 else 0.0
        )
        results["systems"][s] = summary
        preds[s] = np.stack([ours[:, k], soft[:, k], conf, errors["task"], errors["depth"]], -1)
    spf = {
        # The median over sequences: the first run at an image size includes compilation.
        s: float(
            np.median(
                [
                    targets[s][q.name]["seconds_per_frame"]
                    for q in [*train_sequences, *val_sequences]
                ]
            )
        )
        for s in systems
    }
    results["timing"] = timing_table(params, forward, cfg, spf)
    results["train_frames"] = len(train_reader.refs)
    results["val_frames"] = len(val_reader.refs)
    results["steps"] = int(state.step)
    results["seconds"] = time.perf_counter() - t0
    if not parallel.is_main_process():  # every process evaluates (same numbers); 0 writes
        return results
    np.savez(
        workdir / "predictions.npz",
        columns=np.asarray(["score", "softmax", "confidence", "task_error", "depth_error"]),
        sequences=np.asarray([val_sequences[r.sequence].name for r in val_reader.refs]),
        frames=np.asarray([r.frame for r in val_reader.refs]),
        **preds,
    )

    from introspect_jax.introspection.plots import plot_efr

    plot_efr(workdir / "efr.png", curves)
    save_introspector(workdir, params["net"], regressors, cfg)
    with open(workdir / "metrics.json", "w", encoding="utf-8") as f:
        json.dump(_jsonable(results), f, indent=2, sort_keys=True)
    return results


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
    """The one-screen summary printed by ``train_introspection.py``: per system, the normalised
    EFR gains (0 = chance, 1 = oracle) of ours and of the confidence baseline on the task error
    and on the depth error, the AUROC of ours on the task error, alerts and costs."""
    lines = [
        f"{'':18s} {'task error (1 - y)':^23s} {'depth error (1/m)':^23s}",
        f"{'system':18s} {'gain ours':>11s} {'gain conf':>11s} {'gain ours':>11s} "
        f"{'gain conf':>11s} {'AUROC':>7s} {'alerts':>7s} {'ms/frame':>9s}",
    ]
    for s, r in results["systems"].items():
        t, d = r["task"]["scores"], r["depth"]["scores"]
        lines.append(
            f"{s:18s} {_f(t['introspection']['normalised_gain']):>11s} "
            f"{_f(t['confidence']['normalised_gain']):>11s} "
            f"{_f(d['introspection']['normalised_gain']):>11s} "
            f"{_f(d['confidence']['normalised_gain']):>11s} "
            f"{_f(t['introspection']['auroc']):>7s} {r['alert_rate']:7.2f} "
            f"{results['timing']['perception_s'][s] * 1e3:9.1f}"
        )
    t = results["timing"]
    lines.append(
        f"introspection per frame: network {t['introspection_network_s'] * 1e3:.1f} ms + flow "
        f"{t['introspection_flow_s'] * 1e3:.1f} ms = {t['introspection_total_s'] * 1e3:.1f} ms"
    )
    return "\n".join(lines)


def _f(x) -> str:
    return "n/a" if x is None else f"{x:.3f}"
