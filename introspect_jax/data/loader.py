"""Host-side loading with grain: a random-access ``MapDataset`` iterated with worker processes.

grain (Google's data loader for JAX) is used rather than our own pool because its
``MapDataset`` is indexable (example ``i`` of step ``s`` is a pure function of its index, so a
resumed run reads exactly what the uninterrupted one would have read), it batches, and its
``mp_prefetch`` runs the map functions in spawned worker processes (no fork of a process that
runs JAX threads) with a bounded read-ahead. The map functions must be picklable (module-level
classes) and should import NumPy / OpenCV only, not JAX.

Known and harmless: a run whose workers still held prefetched batches when it ended prints
grain's ``resource_tracker: There appear to be N leaked shared_memory objects`` at exit
(google/grain#398); the tracker frees them.

Training batches (:func:`step_batches`) follow one convention, so that the data of a step does
not depend on how many processes read it: row ``r`` of step ``s``'s global batch of B is
example ``s * B + r`` of the example function, and each process reads only its own rows
(``introspect_jax.parallel.batch_rows``); a resumed run starts at ``s * B``.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
from typing import Any

import grain
import numpy as np


def iterate(ds: grain.MapDataset, *, workers: int = 2, prefetch: int = 2) -> Iterator[Any]:
    """Iterates ``ds`` in order.

    Args:
      ds: the dataset (already mapped and batched).
      workers: worker processes (0 = two reader threads in this process).
      prefetch: elements each worker keeps ready.
    Yields:
      The elements of ``ds``; the workers stop when the iterator is closed or exhausted.
    """
    it = ds.to_iter_dataset(grain.ReadOptions(num_threads=0 if workers else 2))
    if workers > 0:
        it = it.mp_prefetch(
            grain.MultiprocessingOptions(num_workers=workers, per_worker_buffer_size=prefetch)
        )
    it = iter(it)
    try:
        yield from it
    finally:
        close = getattr(it, "close", None)
        if close is not None:
            close()


class StepExamples:
    """Local example ``j`` -> global example index: row ``rows[j % b]`` of step ``j // b``'s
    global batch of ``global_batch``, i.e. ``(j // b) * global_batch + rows[j % b]``
    (b = ``len(rows)``; picklable, NumPy only)."""

    def __init__(self, global_batch: int, rows: Sequence[int]):
        self.global_batch = int(global_batch)
        self.rows = np.asarray(rows, np.int64)
        if self.rows.ndim != 1 or not len(self.rows):
            raise ValueError(f"StepExamples: rows must be a non-empty list, got {rows!r}")
        if self.rows.min() < 0 or self.rows.max() >= self.global_batch:
            raise ValueError(f"StepExamples: rows must be in 0 .. {self.global_batch - 1}")

    def __call__(self, j: int) -> int:
        step, k = divmod(int(j), len(self.rows))
        return step * self.global_batch + int(self.rows[k])


def step_batches(
    example_fn: Callable[[int], Any],
    *,
    start_step: int,
    total_steps: int,
    global_batch: int,
    rows: Sequence[int] | None = None,
    workers: int = 2,
    prefetch: int = 2,
) -> Iterator[Any]:
    """This process's rows of the training batches of steps ``start_step .. total_steps - 1``.

    Args:
      example_fn: global example index -> example (a pytree of NumPy arrays; picklable for
        workers, a pure function of the index so that a resumed run reads the same data).
      global_batch: B, examples per step over all processes.
      rows: the rows of each global batch this process reads (None = all B, one process).
      workers: grain worker processes (0 = threads in this process).
      prefetch: batches each worker keeps ready.
    Yields:
      Batches with leading size ``len(rows)``: row k of step s is ``example_fn(s * B +
      rows[k])``.
    """
    rows = np.arange(global_batch) if rows is None else np.asarray(rows, np.int64)
    b = len(rows)
    ds = grain.MapDataset.range(start_step * b, total_steps * b)
    ds = ds.map(StepExamples(global_batch, rows)).map(example_fn)
    return iterate(ds.batch(b, drop_remainder=True), workers=workers, prefetch=prefetch)
