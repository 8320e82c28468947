"""Checkpoints: one orbax ``CheckpointManager`` per run, config saved beside the state as JSON.

Layout of a run folder ``workdir``::

    workdir/ckpt/<step>/state/   the TrainState (orbax StandardSave)
    workdir/ckpt/<step>/config/  the run's config (orbax JsonSave)

``restore`` puts the latest intact (or a given) step into an *abstract* state (``jax.eval_shape`` of the
init function), after checking that the saved config agrees with the current one on the keys
that fix the shapes (by default ``model``) and that every parameter has the saved shape; a
mismatch raises :class:`CheckpointMismatchError` naming the folder and the first differences.
A latest checkpoint whose files cannot be read (:class:`DamagedCheckpointError`) is set aside as
``ckpt/<step>.damaged`` with a warning and the previous step is restored instead.

Several processes: every process makes the ``Checkpointer`` and calls ``save`` / ``restore``
at the same steps (orbax coordinates them: each array is written once, the config by process
0), on a folder all processes share. ``restore`` puts every array onto the sharding of its
abstract leaf (``introspect_jax.parallel.shard_state``), so a run saved by N processes
resumes on any number of devices.
"""

from __future__ import annotations

import json
import os
import shutil
import warnings
from collections.abc import Mapping, Sequence
from typing import Any

import jax
import orbax.checkpoint as ocp

from introspect_jax.artifacts import FolderError
from introspect_jax.configs import Config


class CheckpointMismatchError(ValueError):
    """The checkpoint on disk does not fit the current config or state."""


class DamagedCheckpointError(CheckpointMismatchError):
    """A checkpoint whose files cannot be read (truncated, overwritten, a disk error)."""


def _one_line(e: BaseException) -> str:
    text = str(e).strip().splitlines()
    return f"{type(e).__name__}: {text[0] if text else ''}"[:300]


def _shapes(tree: Any) -> dict[str, tuple[int, ...]]:
    flat, _ = jax.tree_util.tree_flatten_with_path(tree)
    return {jax.tree_util.keystr(p): tuple(getattr(x, "shape", ())) for p, x in flat}


class Checkpointer:
    """Saves every ``save_every`` steps, keeps ``max_to_keep``, restores the latest.

    Args:
      workdir: the run folder (checkpoints go to ``workdir/ckpt``).
      config: the run's config (a :class:`Config` or a JSON-able dict), saved with every step.
      save_every: save when ``step % save_every == 0`` (``save(force=True)`` always saves).
      max_to_keep: number of checkpoints kept on disk.
      compatible_keys: top-level config keys that must be equal to restore (shape-defining).
    """

    def __init__(
        self,
        workdir: str | os.PathLike,
        *,
        config: Config | Mapping[str, Any] | None = None,
        save_every: int = 1000,
        max_to_keep: int = 3,
        compatible_keys: Sequence[str] = ("model",),
    ):
        self.directory = os.path.abspath(os.path.join(os.fspath(workdir), "ckpt"))
        if isinstance(config, Config):
            config = config.to_dict()
        self.config = dict(config or {})
        self.save_every = int(save_every)
        self.compatible_keys = tuple(compatible_keys)
        options = ocp.CheckpointManagerOptions(max_to_keep=max_to_keep, create=True)
        handlers = {
            "state": ocp.StandardCheckpointHandler(),
            "config": ocp.JsonCheckpointHandler(),
        }
        self._mngr = ocp.CheckpointManager(self.directory, options=options, item_handlers=handlers)

    def latest_step(self) -> int | None:
        return self._mngr.latest_step()

    def all_steps(self) -> list[int]:
        return list(self._mngr.all_steps())

    def save(self, step: int, state: Any, *, force: bool = False) -> bool:
        """Saves ``state`` at ``step`` if due (or ``force``); returns whether it saved."""
        step = int(step)
        if not force and (self.save_every <= 0 or step % self.save_every):
            return False
        if step in self._mngr.all_steps():
            return False
        self._check_space(state)
        args = ocp.args.Composite(
            state=ocp.args.StandardSave(state), config=ocp.args.JsonSave(self.config)
        )
        return bool(self._mngr.save(step, args=args, force=True))

    def _check_space(self, state: Any) -> None:
        """A full disk is said before orbax starts writing (one line, and the last checkpoint
        is untouched): raises :class:`~introspect_jax.artifacts.FolderError` when the folder
        has less room than the state's size plus a fifth and 1 MiB."""
        from introspect_jax import parallel

        need = sum(int(getattr(x, "nbytes", 0)) for x in jax.tree.leaves(state))
        try:
            free = shutil.disk_usage(self.directory).free
        except OSError:
            free = None
        # Every process decides alike (one short of room stops them all, none hangs in orbax).
        frees = [f for f in parallel.gather_objects(free) if f is not None]
        free = min(frees) if frees else None
        if free is not None and free < 1.2 * need + (1 << 20):
            last = self.latest_step()
            kept = f"; the checkpoint of step {last} is intact" if last is not None else ""
            raise FolderError(
                f"{self.directory}: no space left on device for a checkpoint (about "
                f"{need / 1e6:.1f} MB needed, {free / 1e6:.1f} MB free){kept}"
            )

    def saved_config(self, step: int | None = None) -> dict[str, Any]:
        step = self._resolve(step)
        restored = self._mngr.restore(step, args=ocp.args.Composite(config=ocp.args.JsonRestore()))
        return dict(restored["config"])

    def _resolve(self, step: int | None) -> int:
        step = self.latest_step() if step is None else int(step)
        if step is None or step not in self._mngr.all_steps():
            raise FileNotFoundError(
                f"no checkpoint{'' if step is None else f' at step {step}'} in {self.directory}"
            )
        return step

    def check_compatible(self, abstract_state: Any, step: int | None = None) -> None:
        """Raises :class:`CheckpointMismatchError` if config or shapes differ from the saved
        (:class:`DamagedCheckpointError` if the step's files cannot be read)."""
        step = self._resolve(step)
        try:
            saved = self.saved_config(step)
            meta = self._mngr.item_metadata(step)["state"]
        except Exception as e:  # orbax raises various types for damaged files
            raise DamagedCheckpointError(
                f"checkpoint {self.directory}/{step} is unreadable: {_one_line(e)}"
            ) from e
        for key in self.compatible_keys:
            a, b = saved.get(key), self.config.get(key)
            if a != b:
                raise CheckpointMismatchError(
                    f"checkpoint {self.directory}/{step}: config '{key}' differs from the current "
                    f"run's.\n  saved:   {json.dumps(a, sort_keys=True)}\n  current: "
                    f"{json.dumps(b, sort_keys=True)}\nUse a new --workdir, or the saved config."
                )
        tree = getattr(meta, "tree", meta)
        has_params = hasattr(abstract_state, "params")
        if has_params and not (isinstance(tree, Mapping) and "params" in tree):
            raise CheckpointMismatchError(
                f"checkpoint {self.directory}/{step} holds no training state with 'params'"
            )
        want = _shapes(abstract_state.params if has_params else abstract_state)
        got = _shapes(tree["params"] if has_params else tree)
        diffs = [
            f"{k}: saved {got.get(k, 'missing')} vs current {want.get(k, 'missing')}"
            for k in sorted(set(want) | set(got))
            if got.get(k) != want.get(k)
        ]
        if diffs:
            more = f"\n  ... and {len(diffs) - 8} more" if len(diffs) > 8 else ""
            raise CheckpointMismatchError(
                f"checkpoint {self.directory}/{step} does not fit the model:\n  "
                + "\n  ".join(diffs[:8])
                + more
            )

    def _restore_step(self, abstract_state: Any, step: int) -> Any:
        self.check_compatible(abstract_state, step)
        try:
            restored = self._mngr.restore(
                step, args=ocp.args.Composite(state=ocp.args.StandardRestore(abstract_state))
            )
        except Exception as e:  # orbax raises various types for damaged files
            raise DamagedCheckpointError(
                f"cannot restore checkpoint {self.directory}/{step}: {_one_line(e)}"
            ) from e
        return restored["state"]

    def restore(self, abstract_state: Any, step: int | None = None) -> Any:
        """Restores step ``step`` (default: the latest intact one) into the structure of
        ``abstract_state``.

        With ``step=None`` a damaged latest checkpoint (unreadable files: a disk error, a
        hand-edited or truncated file) is set aside as ``ckpt/<step>.damaged`` with a warning
        and the step before it is restored, and so on; a checkpoint of another config or
        model is never skipped (:class:`CheckpointMismatchError`).

        Raises:
          FileNotFoundError: no checkpoint (or not the given step).
          CheckpointMismatchError: the saved config or shapes differ from the current ones.
          DamagedCheckpointError: the given step, or every step, cannot be read.
        """
        if step is not None:
            return self._restore_step(abstract_state, self._resolve(step))
        steps = sorted(self.all_steps(), reverse=True)
        if not steps:
            self._resolve(None)  # raises FileNotFoundError naming the folder
        from introspect_jax import parallel

        damaged: list[str] = []
        for s in steps:
            err = None
            for _ in range(2):  # a second try: a passing read error is not damage
                try:
                    state = self._restore_step(abstract_state, s)
                    err = None
                    break
                except DamagedCheckpointError as e:
                    err = str(e)
            # Every process acts alike: the step is damaged when any process cannot read it.
            errs = [e for e in parallel.gather_objects(err) if e]
            if errs:
                damaged.append(errs[0])
                continue
            if damaged:
                for d in steps[: len(damaged)]:
                    self._set_aside(d)
                warnings.warn(
                    f"{damaged[0]}; resuming from step {s} instead (the damaged "
                    f"checkpoint{'s are' if len(damaged) > 1 else ' is'} kept as "
                    f"{self.directory}/<step>.damaged)",
                    stacklevel=2,
                )
            return state
        raise DamagedCheckpointError(
            f"no readable checkpoint in {self.directory}: " + "; ".join(damaged)
        )

    def _set_aside(self, step: int) -> None:
        """Moves a damaged step out of orbax's sight (``<step>.damaged``), so that the run can
        save that step again."""
        from introspect_jax import parallel

        if parallel.is_main_process():
            src = os.path.join(self.directory, str(step))
            dst = src + ".damaged"
            n = 1
            while os.path.exists(dst):
                n += 1
                dst = f"{src}.damaged{n}"
            os.replace(src, dst)
        parallel.barrier(f"checkpoint: set aside step {step}")
        self._mngr.reload()

    def wait(self) -> None:
        self._mngr.wait_until_finished()

    def close(self) -> None:
        self._mngr.wait_until_finished()
        self._mngr.close()
