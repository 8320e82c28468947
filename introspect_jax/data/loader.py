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
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import grain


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
