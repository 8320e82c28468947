"""Metrics: TensorBoard (tensorboardX), a JSONL log and a tqdm progress bar, in one writer."""

from __future__ import annotations

import json
import math
import os
import time
from collections.abc import Mapping
from typing import Any

import numpy as np
import tqdm
from tensorboardX import SummaryWriter


class MetricsWriter:
    """Writes scalars to ``workdir/tb`` and ``workdir/metrics.jsonl``; drives a progress bar.

    Args:
      workdir: run folder.
      total_steps: the loop's last step (for the bar).
      initial_step: the step the loop starts at (after a resume).
      examples_per_step: for the throughput shown on the bar (examples/s).
      progress: show the tqdm bar (off in tests).
      enabled: False writes nothing and shows no bar (the processes other than 0 of a
        multi-process run); ``write`` still returns the values.
    """

    def __init__(
        self,
        workdir: str | os.PathLike,
        *,
        total_steps: int,
        initial_step: int = 0,
        examples_per_step: int = 1,
        progress: bool = True,
        desc: str = "train",
        enabled: bool = True,
    ):
        self.enabled = bool(enabled)
        self._tb = self._jsonl = None
        if self.enabled:
            workdir = os.fspath(workdir)
            os.makedirs(workdir, exist_ok=True)
            # A resumed run repeats the steps after its checkpoint: drop what was logged for
            # them (TensorBoard's purge_step, and the same for metrics.jsonl).
            # (A run killed before its first checkpoint starts again at 0: all of it goes.)
            self._tb = SummaryWriter(os.path.join(workdir, "tb"), purge_step=initial_step + 1)
            jsonl = os.path.join(workdir, "metrics.jsonl")
            _keep_steps_up_to(jsonl, initial_step)
            self._jsonl = open(jsonl, "a", encoding="utf-8")  # noqa: SIM115
        self._bar = tqdm.tqdm(
            total=total_steps,
            initial=initial_step,
            desc=desc,
            disable=not (progress and self.enabled),
            dynamic_ncols=True,
        )
        self._examples = examples_per_step
        self._last_step = initial_step
        self._last_time = time.perf_counter()

    def write(self, step: int, scalars: Mapping[str, Any], *, prefix: str = "train") -> dict:
        """Writes ``scalars`` at ``step`` under ``prefix/`` and returns them as floats."""
        values = {k: float(np.asarray(v)) for k, v in scalars.items()}
        if not self.enabled:
            return values
        for k, v in values.items():
            self._tb.add_scalar(f"{prefix}/{k}", v, step)
        record = {"step": int(step), "prefix": prefix, "time": time.time(), **values}
        self._jsonl.write(json.dumps({k: _jsonable(v) for k, v in record.items()}) + "\n")
        self._jsonl.flush()
        if prefix == "train":
            now = time.perf_counter()
            dt = max(now - self._last_time, 1e-9)
            rate = (step - self._last_step) * self._examples / dt
            self._last_step, self._last_time = step, now
            post = {k: f"{v:.4g}" for k, v in values.items() if k in ("loss", "accuracy")}
            post["ex/s"] = f"{rate:.1f}"
            self._bar.set_postfix(post, refresh=False)
        return values

    def advance(self, step: int) -> None:
        """Moves the bar to ``step``."""
        self._bar.update(max(0, step - self._bar.n))

    def close(self) -> None:
        self._bar.close()
        if self.enabled:
            self._tb.close()
            self._jsonl.close()


def _keep_steps_up_to(path: str, step: int) -> None:
    """Rewrites the log ``path`` without its records after ``step`` (and a half-written last
    line, from a run killed while writing), so that a resumed run logs each step once."""
    if not os.path.isfile(path):
        return
    with open(path, encoding="utf-8") as f:
        lines = f.readlines()
    keep = []
    for line in lines:
        try:
            rec_step = int(json.loads(line)["step"])
        except (ValueError, KeyError, TypeError):
            continue
        if rec_step <= step and line.endswith("\n"):
            keep.append(line)
    if len(keep) != len(lines):
        tmp = path + ".tmp"
        with open(tmp, "w", encoding="utf-8") as f:
            f.writelines(keep)
        os.replace(tmp, path)


def _jsonable(v: Any) -> Any:
    if isinstance(v, float) and not math.isfinite(v):
        return str(v)
    return v
