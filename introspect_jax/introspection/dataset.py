"""The introspection dataset: (frame, flow stack, targets) from sequences, cached per sequence.

For every sequence and every perception system the perception runs **once** and is reduced to
per-frame records, cached as ``<cache>/targets/<system>/<sequence>.npz``:

* ``failure`` = 1 - y_i, where y_i is the paper's task score: the fraction of the 78 library
  trajectories whose collision label from the perception's depth equals the label from the
  ground-truth depth (:func:`introspect_jax.introspection.targets.trajectory_agreement`);
* ``safety``: the share of the trajectories the perception calls free that the ground truth
  says collide (missed obstacles, :func:`~introspect_jax.introspection.targets.missed_obstacles`;
  0 when it calls none free);
* ``error``: mean |inverse depth - 1 / ground-truth depth| on the pixels where both exist
  (1/m), the error of the EFR evaluation ("mean reconstruction error w.r.t. stereo"); NaN on
  frames with fewer than ``min_pixels`` such pixels (left out of the EFR, and counted);
* ``failure_exact``: the task failure against the sequence's exact depth where it has one
  (simulated data; NaN otherwise): how well each perception works, stereo's own errors aside;
* ``confidence``: the perception's own mean per-pixel inverse-depth variance (the baseline);
* the two label sets, and the estimator's seconds per frame.

The ground truth (``ground_truth``) is the sequence's stereo depth (the paper's: its stereo rig
recorded it; default) or its exact depth (``"exact"``, simulated data only). Both sides of a
label go through the same planner test (:func:`~introspect_jax.planning.collision.
label_depth_batch`, ``collision``): where the ground truth has no depth (stereo unmatched, sky)
a block is **unknown**, and unknown blocks are free space for both the perception and the
ground truth (``CollisionConfig.unknown="free"``, the default): a trajectory is labelled
colliding only by depth someone measured. The ground truth is read for labels only: the
perception systems get the frames (and, for the VO, its start) and nothing else.

Every target file records what it was made from: the estimator's settings, the sequences it
was fitted on, and the identity of the data (:func:`introspect_jax.data.sequence.
sequence_identity`, a content hash of the sequence's poses, calibration and frames, of the
estimator's training sequences too). A file whose record differs from the current run's (the
same sequence name, other data or settings) is reported in one line and recomputed, never
reused; a fitted estimator is cached in a folder named by its training sequences and their
identities, so other data means a new fit.

The learned estimators (depth CNN, patch regression) are fitted on training sequences only.
Their training-sequence targets are **cross-fitted** (``crossfit_folds``): the training
sequences are cut into folds, and each fold's targets come from an estimator fitted on the
other folds, so the introspection model learns from out-of-sample failures, as it will meet
them; the validation targets come from an estimator fitted on all training sequences.

Flow comes from the flow store (:func:`introspect_jax.data.flow_store.extract_flow_store` on the
sequences, frames resized to ``flow_size`` first), extracted once. The network's inputs are
made on the host in grain workers (:class:`FrameReader`): the RGB frame resized to S x S and
the L flows ending at the frame (flow j is from frame j-1 to frame j; the first frames repeat
flow 1), each stored uint8 image resized to S x S; the device dequantises, scales the vectors
to the S x S image (``flow_scale``) and subtracts each channel's mean flow. No flips or crops:
the target depends on where obstacles are in the whole frame.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import sys
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from introspect_jax.configs import Config
from introspect_jax.data.flow_store import ExtractConfig, extract_flow_store
from introspect_jax.data.sequence import sequence_identity
from introspect_jax.flow import codec
from introspect_jax.geometry.depth import safe_inverse
from introspect_jax.image import resize_area
from introspect_jax.perception.depth_cnn import DepthCNNConfig
from introspect_jax.perception.interface import PerceptionOutput
from introspect_jax.perception.patch_regression import PatchRegressionConfig
from introspect_jax.perception.registry import make_perception
from introspect_jax.planning.collision import CollisionConfig, label_depth_batch
from introspect_jax.planning.library import LibraryConfig, trajectory_library
from introspect_jax.vo.pipeline import VOConfig

SYSTEMS = ("vo", "depth_cnn", "patch_regression")
TARGET_KEYS = (
    "failure", "safety", "failure_exact", "error", "confidence", "labels", "labels_truth",
    "pixels",
)  # fmt: skip
GROUND_TRUTHS = ("stereo", "exact")


@dataclasses.dataclass(frozen=True)
class IntrospectionDataConfig(Config):
    """How sequences become introspection examples."""

    RANGES: ClassVar[dict[str, str]] = {
        "flow_size": ">= 8",
        "flow_length": ">= 1",
        "image_size": ">= 1",
        "min_pixels": ">= 1",
        "crossfit_folds": ">= 1",
    }

    # Perception systems, each with its own targets (subset of SYSTEMS, in that order).
    systems: tuple[str, ...] = SYSTEMS
    # Frames are resized to this (width, height) before the flow.
    flow_size: tuple[int, int] = (160, 120)
    # L: flows per stack.
    flow_length: int = 10
    # Network input side S (frame and flow stack are resized to S x S).
    image_size: int = 115
    # Flow extraction; lossless levels (png), so the stored flow equals the online
    # introspector's quantised flow (jpg would add a training-only compression error).
    extract: ExtractConfig = ExtractConfig(workers=1, fmt="png")
    # Collision labels (the same for perception and stereo depth).
    collision: CollisionConfig = CollisionConfig()
    # The 78-trajectory library.
    library: LibraryConfig = LibraryConfig()
    # Frames with fewer common pixels get a NaN error (kept for training, not for the EFR).
    min_pixels: int = 50
    # The depth the labels come from: "stereo" (the sequence's stereo depth, the paper's) or
    # "exact" (its exact depth; simulated data). Unknown ground truth is free space (module doc).
    ground_truth: str = "stereo"
    # Cross-fitting folds of the learned estimators' training targets (<= 1: in-sample).
    crossfit_folds: int = 2
    # The three estimators.
    vo: VOConfig = VOConfig(progress=False)
    depth_cnn: DepthCNNConfig = DepthCNNConfig()
    patch_regression: PatchRegressionConfig = PatchRegressionConfig()

    def __post_init__(self):
        bad = [s for s in self.systems if s not in SYSTEMS]
        if bad or not self.systems:
            raise ValueError(f"systems: unknown {bad}; choose from {SYSTEMS}")
        if self.flow_length < 1 or self.image_size < 1:
            raise ValueError("flow_length and image_size must be >= 1")
        if self.ground_truth not in GROUND_TRUTHS:
            raise ValueError(
                f"IntrospectionDataConfig.ground_truth must be one of {GROUND_TRUTHS}, "
                f"got {self.ground_truth!r}"
            )

    @property
    def flow_scale(self) -> tuple[float, float]:
        """Factors (x, y) taking flow-size pixels to S x S input pixels."""
        return self.image_size / self.flow_size[0], self.image_size / self.flow_size[1]


# ---------------------------------------------------------------------------------------------
# Targets.


def inverse_to_depth(idepth: np.ndarray) -> np.ndarray:
    """float32 depth (m, 0 where unknown) of an inverse-depth map (1/m, 0 where unknown)."""
    return safe_inverse(np.asarray(idepth, np.float32)).astype(np.float32)


def sequence_targets(
    out: PerceptionOutput,
    truth_depth: np.ndarray,
    K: np.ndarray,
    paths: np.ndarray,
    cfg: IntrospectionDataConfig,
    *,
    exact_depth: np.ndarray | None = None,
    labels_truth: np.ndarray | None = None,
    labels_exact: np.ndarray | None = None,
    chunk: int = 16,
) -> dict[str, np.ndarray]:
    """Per-frame targets of one perception output against the ground-truth depth.

    Args:
      out: the perception's (N, H, W) inverse depth and variance.
      truth_depth: float32 (N, H, W) ground-truth depth (``cfg.ground_truth``), metres,
        0 unknown (free space in the labels, as for the perception).
      K: (3, 3) intrinsics.
      paths: (T, S, 3) library.
      exact_depth: optional float32 (N, H, W) exact depth (metres, 0 = sky) for
        ``failure_exact`` (NaN without it).
      labels_truth, labels_exact: optional bool (N, T), :func:`depth_labels` of
        ``truth_depth`` / ``exact_depth`` already computed (they are the same for every
        perception system of a sequence).
    Returns:
      ``failure`` (N,) in [0, 1], ``safety`` (N,) in [0, 1], ``failure_exact`` (N,),
      ``error`` (N,) 1/m (NaN: too few pixels), ``confidence`` (N,) 1/m^2, ``labels`` /
      ``labels_truth`` bool (N, T), ``pixels`` int32 (N,).
    """
    import jax.numpy as jnp

    from introspect_jax.introspection.metrics import confidence_baseline
    from introspect_jax.introspection.targets import (
        idepth_error,
        missed_obstacles,
        trajectory_agreement,
    )

    n = len(out.idepth)
    if truth_depth.shape != out.idepth.shape:
        raise ValueError(
            f"ground-truth depth {truth_depth.shape} and perception {out.idepth.shape} differ"
        )
    res: dict[str, list] = {k: [] for k in TARGET_KEYS}
    for s in range(0, n, chunk):
        idep = out.idepth[s : s + chunk]
        gt = truth_depth[s : s + chunk]
        lp = np.asarray(label_depth_batch(inverse_to_depth(idep), K, paths, cfg=cfg.collision))
        lt = (
            np.asarray(label_depth_batch(gt, K, paths, cfg=cfg.collision))
            if labels_truth is None
            else labels_truth[s : s + chunk]
        )
        err, count = idepth_error(idep, gt, min_pixels=cfg.min_pixels)
        conf = confidence_baseline(
            jnp.asarray(out.idepth_var[s : s + chunk]), jnp.asarray(idep > 0)
        )
        res["failure"].append(1.0 - np.asarray(trajectory_agreement(lp, lt)))
        res["safety"].append(np.asarray(missed_obstacles(lp, lt)))
        if exact_depth is None and labels_exact is None:
            res["failure_exact"].append(np.full(len(idep), np.nan, np.float32))
        else:
            le = (
                np.asarray(
                    label_depth_batch(exact_depth[s : s + chunk], K, paths, cfg=cfg.collision)
                )
                if labels_exact is None
                else labels_exact[s : s + chunk]
            )
            res["failure_exact"].append(1.0 - np.asarray(trajectory_agreement(lp, le)))
        res["error"].append(np.asarray(err))
        res["confidence"].append(np.asarray(conf))
        res["labels"].append(lp)
        res["labels_truth"].append(lt)
        res["pixels"].append(np.asarray(count))
    return {k: np.concatenate(v).astype(v[0].dtype) for k, v in res.items()}


def depth_labels(depth, K, paths, cfg: IntrospectionDataConfig, *, chunk: int = 16):
    """bool (N, T) collision labels of the library against each depth map (N, H, W), or None
    for None (the planner's test, ``cfg.collision``)."""
    if depth is None:
        return None
    return np.concatenate(
        [
            np.asarray(label_depth_batch(depth[s : s + chunk], K, paths, cfg=cfg.collision))
            for s in range(0, len(depth), chunk)
        ]
    )


def ground_truth_depth(seq, kind: str = "stereo") -> np.ndarray:
    """float32 (N, H, W) ground-truth depth of every frame (metres, 0 unknown): the stereo
    depth (``"stereo"``) or the exact depth (``"exact"``); a ValueError names the sequence and
    frame that has none. For labels and evaluation only."""
    if kind not in GROUND_TRUTHS:
        raise ValueError(f"ground truth must be one of {GROUND_TRUTHS}, got {kind!r}")
    read = seq.stereo_depth if kind == "stereo" else seq.depth
    out = []
    for i in range(len(seq)):
        d = read(i)
        if d is None:
            raise ValueError(
                f"sequence {seq.name}: frame {i} has no {kind} depth (the targets need it; "
                f"IntrospectionDataConfig.ground_truth={kind!r})"
            )
        out.append(np.asarray(d, np.float32))
    return np.stack(out)


def exact_depth_or_none(seq) -> np.ndarray | None:
    """float32 (N, H, W) exact depth of every frame, or None when a frame has none (real
    recordings without a depth sensor). For labels only."""
    out = []
    for i in range(len(seq)):
        d = seq.depth(i)
        if d is None:
            return None
        out.append(np.asarray(d, np.float32))
    return np.stack(out)


def _target_file(cache: Path, system: str, name: str) -> Path:
    return cache / "targets" / system / f"{name}.npz"


def _save_targets(path: Path, targets: Mapping[str, np.ndarray], meta: Mapping[str, Any]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.stem + ".part.npz")
    np.savez(tmp, meta=np.asarray(json.dumps(dict(meta))), **targets)
    os.replace(tmp, path)


def load_targets(path: str | os.PathLike) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """A cached target file -> ``(targets, meta)``; raises ``ValueError`` naming a bad file."""
    try:
        with np.load(path) as z:
            targets = {k: z[k] for k in TARGET_KEYS}
            meta = json.loads(str(z["meta"]))
    except (OSError, KeyError, ValueError) as e:
        raise ValueError(f"target cache {path} is unreadable ({e}); delete it to recompute") from e
    return targets, meta


def _folds(names: Sequence[str], k: int) -> list[list[str]]:
    """Contiguous folds of the training sequences."""
    k = max(1, min(k, len(names)))
    return [list(f) for f in np.array_split(np.asarray(names, dtype=object), k)]


def _target_plan(system: str, train_names: list[str], all_names: list[str], cfg):
    """Which estimator (fitted on which sequences) makes each sequence's targets: a list of
    ``(fitted_on, sequences)``, ``fitted_on`` None for the VO (nothing to fit)."""
    if system == "vo":
        return [(None, list(all_names))]
    folds = _folds(train_names, cfg.crossfit_folds) if cfg.crossfit_folds > 1 else []
    plan = [([n for n in train_names if n not in f], f) for f in folds if len(f) < len(train_names)]
    done_train = {n for _, f in plan for n in f}
    rest = [n for n in all_names if n not in train_names]  # validation
    plan.append((train_names, rest + [n for n in train_names if n not in done_train]))
    return plan


def build_targets(
    train: Sequence,
    val: Sequence,
    cache_dir: str | os.PathLike,
    cfg: IntrospectionDataConfig,
    *,
    progress: bool = True,
) -> dict[str, dict[str, dict[str, np.ndarray]]]:
    """Runs every perception system once per sequence (cached) and returns the targets.

    In a run of several processes every process calls it with the same arguments: the missing
    target files are split between them (:func:`introspect_jax.parallel.process_share`;
    the estimators they need are fitted first, each by one process), each process writes only
    its own files, and after a barrier every process reads the complete cache. Resume is per
    file, as in one process.

    Args:
      train, val: the training and validation sequences (contiguous split by sequence).
      cache_dir: cache root (``targets/<system>/<sequence>.npz``, fitted estimators in
        ``estimators/<system>/<fold>``), on a filesystem all processes share.
    Returns:
      ``{system: {sequence name: targets}}`` (keys of :func:`sequence_targets`) with
      ``seconds_per_frame`` (a 0-d array) added.
    """
    from tqdm.auto import tqdm

    from introspect_jax import parallel

    progress = progress and parallel.is_main_process()
    cache = Path(cache_dir)
    paths, _ = trajectory_library(cfg.library)
    seqs = {s.name: s for s in [*train, *val]}
    if len(seqs) != len(train) + len(val):
        raise ValueError("sequence names must be unique across train and val")
    train_names = [s.name for s in train]
    plans = {s: _target_plan(s, train_names, list(seqs), cfg) for s in cfg.systems}
    settings = {s: _target_settings(s, cfg) for s in cfg.systems}
    ids = {n: sequence_identity(s) for n, s in seqs.items()}  # the data, not just its name

    def identity(system, fit_on, name):  # what a target file depends on
        fit_ids = None if fit_on is None else [ids[m] for m in fit_on]
        return dict(
            settings=settings[system], fitted_on=fit_on, fit_ids=fit_ids, sequence_id=ids[name]
        )

    # The missing files, (system, fitted on, sequence): the same list in every process.
    todo = []
    for system, plan in plans.items():
        for fit_on, targets_for in plan:
            todo += [
                (system, fit_on, n)
                for n in targets_for
                if not _cached(_target_file(cache, system, n), identity(system, fit_on, n))
            ]
    parallel.barrier("targets: scanned")  # nobody writes before every process has looked
    fits = []
    for system, fit_on, _ in todo:
        if fit_on is not None and (system, fit_on) not in fits:
            fits.append((system, fit_on))
    for system, fit_on in parallel.process_share(fits):
        _estimator(system, cfg, fit_on, seqs, ids, cache, progress=progress)  # fitted, saved
    parallel.barrier("targets: estimators")
    truth: dict[str, np.ndarray] = {}
    current, est = None, None
    for system, fit_on, name in tqdm(
        parallel.process_share(todo), desc="targets", disable=not progress, leave=False
    ):
        if current != (system, fit_on):
            est = None  # the previous estimator goes first
            current = (system, fit_on)
            est = _estimator(system, cfg, fit_on, seqs, ids, cache, progress=progress)
        seq = seqs[name]
        res = est.run(seq, progress=False)
        K = np.asarray(seq.K)
        if name not in truth:  # the ground truth's labels, once per sequence
            gt, exact = ground_truth_depth(seq, cfg.ground_truth), exact_depth_or_none(seq)
            truth[name] = dict(
                truth_depth=gt,
                labels_truth=depth_labels(gt, K, paths, cfg),
                labels_exact=depth_labels(exact, K, paths, cfg),
            )
        t = sequence_targets(res, K=K, paths=paths, cfg=cfg, **truth[name])
        meta = {
            "system": system,
            "sequence": name,
            "seconds_per_frame": res.seconds_per_frame,
            **identity(system, fit_on, name),
        }
        _save_targets(_target_file(cache, system, name), t, meta)
    parallel.barrier("targets: written")
    out: dict[str, dict[str, dict[str, np.ndarray]]] = {}
    for system, plan in plans.items():
        out[system] = {}
        for _, targets_for in plan:
            for name in targets_for:
                t, meta = load_targets(_target_file(cache, system, name))
                if len(t["failure"]) != len(seqs[name]):
                    raise ValueError(
                        f"target cache {_target_file(cache, system, name)} has "
                        f"{len(t['failure'])} frames, the sequence {len(seqs[name])}; delete it"
                    )
                t["seconds_per_frame"] = np.asarray(meta["seconds_per_frame"])
                out[system][name] = t
    return out


def _target_settings(system: str, cfg: IntrospectionDataConfig) -> dict[str, Any]:
    """What a cached target file depends on (a file made with other settings is redone)."""
    return json.loads(
        json.dumps(
            {
                "estimator": getattr(cfg, system).to_dict(),
                "collision": cfg.collision.to_dict(),
                "library": cfg.library.to_dict(),
                "min_pixels": cfg.min_pixels,
                "ground_truth": cfg.ground_truth,
            }
        )
    )


def _cached(path: Path, want: dict[str, Any]) -> bool:
    """Whether the target file ``path`` holds what ``want`` says (settings, the estimator's
    training sequences and the identities of all the data); a file made from other data or
    settings is reported in one line and redone."""
    if not path.is_file():
        return False
    try:
        _, meta = load_targets(path)
    except ValueError:
        return False  # unreadable (killed while writing): redo
    differs = [k for k in want if meta.get(k) != want[k]]
    if differs:
        old = {k: meta.get(k) for k in differs if k != "settings"}
        new = {k: want[k] for k in differs if k != "settings"}
        print(
            f"targets: {path} was made from other {' and '.join(differs)} "
            f"({old or 'settings'} -> {new or 'settings'}); recomputing",
            file=sys.stderr,
        )
    return not differs


def _estimator_folder(cache: Path, system: str, fit_on, fit_ids) -> Path:
    """Where the estimator of ``system`` fitted on ``fit_on`` (with those identities) lives."""
    if fit_on is None:
        return cache / "estimators" / system / "all"
    pairs = sorted(zip(fit_on, fit_ids, strict=True))
    digest = hashlib.sha256(" ".join(i for _, i in pairs).encode()).hexdigest()
    return (
        cache
        / "estimators"
        / system
        / ("fit_" + "_".join(n for n, _ in pairs)[:120] + "_" + digest[:12])
    )


def sequence_targets_with_run(
    seq,
    cache_dir: str | os.PathLike,
    cfg: IntrospectionDataConfig,
    *,
    train: Mapping[str, str] | None = None,
    progress: bool = False,
) -> dict[str, tuple[dict[str, np.ndarray], PerceptionOutput]]:
    """Every system's perception and targets on a new sequence ``seq`` (one the run never
    saw, e.g. a real recording), with the run's own estimators: the VO as configured, the
    learned systems as fitted on all the run's training sequences (read from the cache
    ``cache_dir`` that :func:`build_targets` wrote). ``seq`` needs stereo depth (the targets).
    ``train`` (``{name: sequence_identity}`` of the run's training sequences, its
    ``data.json``) names that fit exactly; without it the cache's record of the widest fit made
    with this config's settings is taken. ``seq`` needs the ground truth of
    ``cfg.ground_truth`` (stereo or exact depth) for the targets.

    Returns:
      ``{system: (targets, perception output)}`` (keys of :func:`sequence_targets`; the VO's
      also ``converged``, bool (N,): the frames it tracked).
    Raises:
      FileNotFoundError: the cache holds no fitted estimator of a learned system.
    """
    cache = Path(cache_dir)
    paths, _ = trajectory_library(cfg.library)
    truth = ground_truth_depth(seq, cfg.ground_truth)
    exact = exact_depth_or_none(seq)
    out = {}
    for system in cfg.systems:
        if system == "vo":
            est = make_perception("vo", config=cfg.vo)
        elif train is not None:
            names = sorted(train)
            folder = _estimator_folder(cache, system, names, [train[n] for n in names])
            if not (folder / "params.msgpack").is_file():
                raise FileNotFoundError(f"{folder}: no {system} fitted on the run's training data")
            est = make_perception(system, config=getattr(cfg, system)).load(folder)
        else:
            metas = [load_targets(f)[1] for f in sorted((cache / "targets" / system).glob("*.npz"))]
            want = _target_settings(system, cfg)  # records of this run's settings only
            fits = [m for m in metas if m.get("fitted_on") and m.get("settings") == want]
            if not fits:
                raise FileNotFoundError(
                    f"{cache / 'targets' / system}: no target of a fitted {system}"
                )
            best = max(fits, key=lambda m: len(m["fitted_on"]))  # the fit on all training data
            folder = _estimator_folder(cache, system, best["fitted_on"], best["fit_ids"])
            est = make_perception(system, config=getattr(cfg, system)).load(folder)
        res = est.run(seq, progress=progress)
        t = sequence_targets(res, truth, np.asarray(seq.K), paths, cfg, exact_depth=exact)
        if getattr(est, "last_run", None) is not None:  # the VO: which frames were tracked
            t["converged"] = np.asarray(est.last_run.converged, bool)
        out[system] = (t, res)
    return out


def _estimator(system, cfg, fit_on, seqs, ids, cache: Path, *, progress: bool):
    """The perception system, fitted on ``fit_on`` (cached under ``estimators/``, in a folder
    named by the training sequences and keyed by their identities)."""
    if system == "vo":
        return make_perception("vo", config=cfg.vo)
    est = make_perception(system, config=getattr(cfg, system))
    folder = _estimator_folder(cache, system, fit_on, [ids[n] for n in fit_on or ()])
    if (folder / "params.msgpack").is_file():
        try:
            return est.load(folder)
        except ValueError:
            pass  # another config: refit
    t0 = time.perf_counter()
    est.fit([seqs[n] for n in fit_on], progress=progress)
    est.save(folder)
    print(
        f"{system}: fitted on {len(fit_on)} sequences in {time.perf_counter() - t0:.1f} s",
        file=sys.stderr,
    )
    return est


# ---------------------------------------------------------------------------------------------
# Network inputs.


def extract_flows(
    sequences: Sequence,
    store_dir: str | os.PathLike,
    cfg: IntrospectionDataConfig,
    *,
    progress=True,
) -> None:
    """The flow store of the sequences (frames at ``flow_size``), extracted where missing."""
    ex = dataclasses.replace(cfg.extract, size=tuple(cfg.flow_size))
    report = extract_flow_store(list(sequences), store_dir, ex, progress=progress)
    if report.failed:
        raise RuntimeError(report.summary())


def stack_indices(t: int, length: int, num_frames: int) -> list[int]:
    """1-based flow indices of the stack of frame ``t`` (0-based): the L flows ending at t,
    clamped to ``[1, num_frames - 1]`` (the first frames repeat flow 1)."""
    last = max(1, num_frames - 1)
    return [min(max(t - length + 1 + j, 1), last) for j in range(length)]


@dataclasses.dataclass(frozen=True)
class FrameRef:
    """One example: a frame of a sequence on disk or in memory."""

    sequence: int  # index into the reader's sequences
    frame: int  # 0-based frame index


class FrameReader:
    """Example ``i`` -> ``{"frame": uint8 (S, S, 3), "flow": uint8 (S, S, 2L), "failure":
    float32 (systems,), "index": int32}`` for ``refs[i]`` (picklable, for grain workers).

    Args:
      sequences: the sequences (objects with ``rgb(i)`` and ``name``; those on disk pickle as
        their folders).
      store_dir: the flow store of :func:`extract_flows`.
      refs: the examples.
      failure: float32 (len(refs), systems) targets (zeros when unknown).
    """

    def __init__(self, sequences, store_dir, refs: Sequence[FrameRef], failure, cfg):
        self.sequences = list(sequences)
        self.store = Path(store_dir)
        self.refs = list(refs)
        self.failure = np.asarray(failure, np.float32)
        self.size = int(cfg.image_size)
        self.length = int(cfg.flow_length)
        self.formats = [codec.read_marker(self.store / s.name)["format"] for s in self.sequences]

    def __call__(self, index: int) -> dict[str, np.ndarray]:
        index = int(index)
        ref = self.refs[index]
        seq = self.sequences[ref.sequence]
        S = self.size
        rgb = np.asarray(seq.rgb(ref.frame), np.float32)
        frame = resize_area(rgb, (S, S))
        frame = np.clip(np.rint(frame * 255.0), 0, 255).astype(np.uint8)
        q = codec.read_quantised_stack(
            self.store / seq.name,
            stack_indices(ref.frame, self.length, len(seq)),
            fmt=self.formats[ref.sequence],
        )
        q = resize_area(q, (S, S))
        return {
            "frame": frame,
            "flow": q,
            "failure": self.failure[index],
            "index": np.int32(index),
        }


def frame_refs(sequences: Sequence) -> list[FrameRef]:
    """Every frame of every sequence, in order."""
    return [FrameRef(k, i) for k, s in enumerate(sequences) for i in range(len(s))]


def stack_targets(
    targets: Mapping[str, Mapping[str, Mapping[str, np.ndarray]]],
    sequences: Sequence,
    systems: Sequence[str],
    key: str = "failure",
) -> np.ndarray:
    """float32 (frames, systems): ``key`` of every frame of ``sequences`` (in order)."""
    cols = [
        np.concatenate([np.asarray(targets[s][seq.name][key], np.float32) for seq in sequences])
        for s in systems
    ]
    return np.stack(cols, axis=-1)
