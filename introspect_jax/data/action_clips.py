"""Action clips for temporal-stack pretraining: split lists -> flow store -> batches of stacks.

The pipeline of ``experiments/pretrain_flow.py`` (Simonyan & Zisserman 2014, multi-task):

1. :func:`prepare_videos` turns a split list (``load_ucf101_split`` / ``load_hmdb51_split``)
   into :class:`ActionVideo` records whose flows are in the flow store, running the flow
   extractor (:func:`introspect_jax.data.flow_store.extract_flow_store`) on the videos not yet
   extracted: the first run extracts, later runs (and a killed run, restarted) reuse every
   complete video folder. Videos the extractor cannot read are reported by name and left out.
2. :class:`ClipSampler` makes training example ``i`` (a pure function of ``(seed, i)``, so a
   resumed run sees the same examples): slot ``i mod batch`` of the batch says the dataset
   (the mix ratio is exact per batch), then a uniformly drawn video of that dataset, L
   consecutive flows at a uniformly drawn time, a uniformly placed crop and a horizontal flip
   with probability 1/2. Short videos (fewer than L flows) repeat their last flow.
3. :class:`EvalReader` reads the test protocol's stacks of one video: ``num_stacks`` (25)
   evenly spaced start times; the 10 crops and the averaging happen on the device.
4. :func:`train_batches` / :func:`eval_videos` run them with grain
   (:mod:`introspect_jax.data.loader`): a random-access ``MapDataset`` over example indices,
   batched, prefetched by spawned worker processes.

Everything stays uint8 on the host (the stored grey levels, 4x smaller than float32): the
flip is exact there (mirror the columns, ``q_x -> 255 - q_x`` negates the x-flow exactly, see
``introspect_jax.flow.codec``), and the device dequantises and subtracts the mean flow of every
channel (:func:`introspect_jax.runs.pretrain.prepare_stacks`).
"""

from __future__ import annotations

import dataclasses
import os
import sys
from collections.abc import Iterator, Sequence
from pathlib import Path

import grain
import numpy as np

from introspect_jax.data.loader import iterate, step_batches
from introspect_jax.data.splits import Entry, resolve_video
from introspect_jax.flow import codec


@dataclasses.dataclass(frozen=True)
class ActionVideo:
    """One video of an action dataset whose flows are in the flow store.

    Attributes:
      dataset: the head it trains (``"ucf101"``, ``"hmdb51"``).
      head: index of that head in the model's ``heads``.
      key: the video's flow-store key (relative path without extension).
      folder: its flow folder.
      label: 0-based class.
      num_flows: flows stored (frames - 1).
      height, width: flow size, pixels.
      bound: quantisation bound, pixels.
      fmt: ``"jpg"`` or ``"png"``.
    """

    dataset: str
    head: int
    key: str
    folder: str
    label: int
    num_flows: int
    height: int
    width: int
    bound: float
    fmt: str


def flow_indices(start: int, length: int, num_flows: int) -> list[int]:
    """1-based flow indices ``start .. start + length - 1``, clamped to the last flow."""
    return [min(start + t, num_flows) for t in range(length)]


def prepare_videos(
    dataset: str,
    head: int,
    video_root: str | os.PathLike,
    entries: Sequence[Entry],
    store_dir: str | os.PathLike,
    extract_config=None,
    *,
    progress: bool = True,
) -> list[ActionVideo]:
    """The flow-store records of a split list, extracting the videos not yet in the store.

    Args:
      dataset: head name (``"ucf101"``, ``"hmdb51"``).
      head: head index.
      video_root: folder of the videos the list's relative paths point into.
      entries: ``(relative_video_path, label)`` pairs (missing videos already dropped).
      store_dir: this dataset's flow store (one folder per video).
      extract_config: :class:`~introspect_jax.data.flow_store.ExtractConfig` (None = defaults).
    Returns:
      The records, in the order of ``entries``; videos whose flows could not be made are
      left out, named on stderr (and in ``<store_dir>/failures.json``).
    """
    from introspect_jax.data.flow_store import extract_flow_store  # JAX: main process only

    root = Path(video_root)
    keyed: list[tuple[str, str, int]] = []
    for rel, label in entries:
        path = resolve_video(str(root), rel)
        if path is None:
            raise FileNotFoundError(f"{dataset}: listed video {rel} is missing under {root}")
        key = Path(path).relative_to(root).with_suffix("").as_posix()
        keyed.append((key, path, label))
    report = extract_flow_store(
        {k: p for k, p, _ in keyed}, store_dir, extract_config, progress=progress
    )
    out = []
    for key, _, label in keyed:
        if key in report.failed:
            continue
        folder = Path(store_dir) / key
        meta = codec.read_marker(folder)
        if meta["num_flows"] < 1:
            continue
        out.append(
            ActionVideo(
                dataset,
                head,
                key,
                str(folder),
                int(label),
                int(meta["num_flows"]),
                int(meta["height"]),
                int(meta["width"]),
                float(meta["bound"]),
                str(meta["format"]),
            )
        )
    if len(out) < len(keyed):
        print(
            f"{dataset}: {len(keyed) - len(out)} of {len(keyed)} videos have no flow "
            f"(left out; see {Path(store_dir) / 'failures.json'})",
            file=sys.stderr,
        )
    return out


def check_videos(videos: Sequence[ActionVideo], crop: int, bound: float, what: str) -> None:
    """Raises ``ValueError`` naming a video smaller than the crop or stored with another bound."""
    for v in videos:
        if v.height < crop or v.width < crop:
            raise ValueError(
                f"{what}: video {v.key} has {v.width}x{v.height} flow, smaller than the "
                f"{crop}x{crop} crop; extract it at a larger size or lower model.image_size"
            )
        if abs(v.bound - bound) > 1e-6:
            raise ValueError(
                f"{what}: video {v.key} was stored with bound {v.bound}, the run expects {bound}"
            )


class ClipSampler:
    """Training example ``index`` -> ``{"flow": uint8 (c, c, 2L), "label", "head"}`` (int32).

    Args:
      videos: per head, that head's training videos (an empty list for a head not used).
      slots: head index of each slot of a batch (length = batch size).
      length: L, flows per stack.
      crop: c, crop side, pixels.
      seed: the run's seed.
    """

    def __init__(
        self,
        videos: Sequence[Sequence[ActionVideo]],
        slots: Sequence[int],
        length: int,
        crop: int,
        seed: int,
    ):
        self.videos = [list(v) for v in videos]
        self.slots = np.asarray(slots, np.int64)
        self.length, self.crop, self.seed = int(length), int(crop), int(seed)
        for h in set(self.slots.tolist()):
            if not self.videos[h]:
                raise ValueError(f"ClipSampler: batch slots use head {h}, which has no videos")

    def __call__(self, index: int) -> dict[str, np.ndarray]:
        index = int(index)
        head = int(self.slots[index % len(self.slots)])
        rng = np.random.default_rng((self.seed, index))
        vids = self.videos[head]
        v = vids[int(rng.integers(len(vids)))]
        start = int(rng.integers(1, max(1, v.num_flows - self.length + 1) + 1))
        q = codec.read_quantised_stack(
            v.folder, flow_indices(start, self.length, v.num_flows), fmt=v.fmt
        )
        c = self.crop
        top = int(rng.integers(0, q.shape[0] - c + 1))
        left = int(rng.integers(0, q.shape[1] - c + 1))
        q = q[top : top + c, left : left + c]
        q = codec.flip_quantised(q) if rng.random() < 0.5 else np.ascontiguousarray(q)
        return {"flow": q, "label": np.int32(v.label), "head": np.int32(head)}


def mix_slots(batch_size: int, mix: Sequence[float]) -> list[int]:
    """Head of each batch slot: head h gets ``mix[h] / sum(mix)`` of the slots (largest
    remainders, ties to the first head; each head with a positive weight at least one), in
    head order."""
    w = np.asarray(mix, np.float64)
    if w.ndim != 1 or np.any(w < 0) or w.sum() <= 0:
        raise ValueError(f"mix weights must be >= 0 with a positive sum, got {tuple(mix)}")
    active = np.flatnonzero(w > 0)
    if batch_size < len(active):
        raise ValueError(f"batch_size {batch_size} < the {len(active)} mixed datasets")
    share = w / w.sum() * batch_size
    counts = np.floor(share).astype(np.int64)  # largest remainders get the rest (ties: first)
    for h in np.argsort(-(share - counts), kind="stable")[: batch_size - int(counts.sum())]:
        counts[h] += 1
    for h in active:  # every dataset with a weight gets a slot
        if counts[h] == 0:
            counts[int(np.argmax(counts))] -= 1
            counts[h] = 1
    return [h for h in range(len(w)) for _ in range(int(counts[h]))]


def train_batches(
    sampler: ClipSampler,
    *,
    start_step: int,
    total_steps: int,
    rows: Sequence[int] | None = None,
    workers: int = 2,
    prefetch: int = 2,
) -> Iterator[dict[str, np.ndarray]]:
    """Batches of steps ``start_step .. total_steps - 1`` (step s holds examples s*B .. s*B+B-1).

    Args:
      sampler: the example function (its ``slots`` give the global batch size B).
      rows: the rows of each global batch this process reads (None = all; see
        :func:`introspect_jax.data.loader.step_batches`).
      workers: grain worker processes (0 = threads in this process).
      prefetch: batches each worker keeps ready.
    Yields:
      ``{"flow": uint8 (b, c, c, 2L), "label": int32 (b,), "head": int32 (b,)}``, b = the
      number of rows (B in a single process).
    """
    return step_batches(
        sampler,
        start_step=start_step,
        total_steps=total_steps,
        global_batch=len(sampler.slots),
        rows=rows,
        workers=workers,
        prefetch=prefetch,
    )


class EvalReader:
    """Test video -> ``{"flow": uint8 (num_stacks, H, W, 2L), "label", "head", "index"}``: the
    stacks at ``num_stacks`` evenly spaced start times (rounded; repeats in short videos)."""

    def __init__(self, videos: Sequence[ActionVideo], length: int, num_stacks: int):
        self.videos, self.length, self.num_stacks = list(videos), int(length), int(num_stacks)

    def starts(self, v: ActionVideo) -> np.ndarray:
        last = max(1, v.num_flows - self.length + 1)
        return np.rint(np.linspace(1, last, self.num_stacks)).astype(np.int64)

    def __call__(self, index: int) -> dict[str, np.ndarray]:
        v = self.videos[int(index)]
        cache: dict[int, np.ndarray] = {}
        stacks = []
        for s in self.starts(v):
            chans = []
            for i in flow_indices(int(s), self.length, v.num_flows):
                if i not in cache:
                    cache[i] = codec.read_quantised_stack(v.folder, [i], fmt=v.fmt)
                chans.append(cache[i])
            stacks.append(np.concatenate(chans, axis=-1))
        return {
            "flow": np.stack(stacks),
            "label": np.int32(v.label),
            "head": np.int32(v.head),
            "index": np.int32(index),
        }


def eval_videos(
    videos: Sequence[ActionVideo],
    *,
    length: int,
    num_stacks: int = 25,
    workers: int = 2,
    prefetch: int = 2,
) -> Iterator[dict[str, np.ndarray]]:
    """The test stacks of every video, in order, read ahead by grain workers."""
    ds = grain.MapDataset.range(len(videos)).map(EvalReader(videos, length, num_stacks))
    return iterate(ds, workers=workers, prefetch=prefetch)
