"""The experiment scripts' shared command line: one set of flags, one default data folder.

Every script in ``experiments/`` takes the same flags, made here by :func:`make_parser`:

* ``--config NAME|FILE`` (a preset, ``smoke`` / ``demo`` / ``paper``, or a config JSON file;
  ``--preset NAME`` is the same for names), ``--set key.sub=value`` (any config field, repeated),
  ``--workdir`` (the run folder; the same folder resumes the run; default
  ``checkpoints/<run>/<preset>``), ``--no-progress``;
* ``--coordinator-address``, ``--num-processes``, ``--process-id``: join a multi-process run
  (each falls back to ``JAX_COORDINATOR_ADDRESS`` / ``JAX_NUM_PROCESSES`` / ``JAX_PROCESS_ID``,
  then to SLURM's variables, see :mod:`introspect_jax.parallel`);
* ``--data-root`` for the scripts that use data: built-in data and default flow stores live
  under it (default ``checkpoints/data``): ``forest/<preset>`` (the simulated forest of
  ``make_forest.py`` and ``train_introspection.py``), ``builtin_actions`` and
  ``builtin_flow_store`` (``pretrain_flow.py``), ``flow_store[_demo]`` (``extract_flow.py``).

:func:`setup` parses, joins the processes (before any JAX work), resolves and checks the config
(every field's type and range, :func:`introspect_jax.configs.validate`) and checks that the run
folder can be written; a bad flag, config value or folder exits with one line naming it.
:func:`main_guard` runs a script's ``main``: a full disk, a read-only folder or a folder that is
not ours, met at any point of the run (a checkpoint, a log, a cache), ends it with one line
naming the file instead of a long traceback; what was written before is kept (every file is
written under a temporary name and renamed, and resume starts from the last complete step).
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Callable
from typing import Any, TypeVar

from introspect_jax.artifacts import (
    FolderError,
    describe_storage_error,
    ensure_writable_dir,
    storage_error,
)
from introspect_jax.configs import PRESETS, Config, override
from introspect_jax.runs import DATA_ROOT, default_workdir

C = TypeVar("C", bound=Config)


def add_config_args(
    parser: argparse.ArgumentParser,
    *,
    default_preset: str = "demo",
    extra_presets: tuple[str, ...] = (),
) -> None:
    """Adds ``--config`` (a preset name or a JSON file), ``--preset`` (the same, names only),
    ``--set key=value``, ``--workdir`` and ``--no-progress``. ``extra_presets``: the script's
    own presets besides :data:`~introspect_jax.configs.PRESETS` (e.g. ``eval``)."""
    names = (*PRESETS, *extra_presets)
    extra = "".join(f", {n}" for n in extra_presets)
    parser.set_defaults(presets=names)
    parser.add_argument(
        "--preset",
        choices=names,
        default=default_preset,
        help=f"size preset: smoke (seconds), demo (CPU minutes), paper (GPU){extra}",
    )
    parser.add_argument(
        "--config",
        default="",
        help=f"a preset name (smoke, demo, paper{extra}) or a config JSON file (overrides "
        "--preset)",
    )
    parser.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override one config field, e.g. --set optim.learning_rate=0.001",
    )
    parser.add_argument(
        "--workdir", default="", help="run folder; restarting with the same folder resumes the run"
    )
    parser.add_argument("--no-progress", action="store_true", help="hide progress bars")


def add_distributed_args(parser: argparse.ArgumentParser) -> None:
    """Adds ``--coordinator-address``, ``--num-processes`` and ``--process-id`` (the script
    then calls :func:`init_distributed` first thing)."""
    group = parser.add_argument_group(
        "several processes (one per host or per GPU; default: the JAX_* or SLURM variables)"
    )
    group.add_argument(
        "--coordinator-address",
        default=None,
        metavar="HOST:PORT",
        help="process 0's address, reachable by all (env JAX_COORDINATOR_ADDRESS)",
    )
    group.add_argument(
        "--num-processes", type=int, default=None, help="processes in the run (JAX_NUM_PROCESSES)"
    )
    group.add_argument(
        "--process-id", type=int, default=None, help="this process, 0 .. N-1 (JAX_PROCESS_ID)"
    )


def make_parser(
    doc: str, *, data: bool = False, extra_presets: tuple[str, ...] = ()
) -> argparse.ArgumentParser:
    """The parser every experiment script starts from: the config flags, the distributed
    flags and, with ``data``, ``--data-root``. ``doc`` is the script's docstring (its first
    paragraph is the description, the rest the epilog); ``extra_presets`` the script's own."""
    head, _, rest = doc.strip().partition("\n\n")
    parser = argparse.ArgumentParser(
        description=head, epilog=rest, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    add_config_args(parser, extra_presets=extra_presets)
    add_distributed_args(parser)
    if data:
        parser.add_argument(
            "--data-root",
            default=DATA_ROOT,
            help="built-in data and default flow stores go here (default %(default)s)",
        )
    return parser


def init_distributed(args: argparse.Namespace) -> bool:
    """Joins the multi-process run the flags (or the environment) ask for, before any JAX
    work; returns whether there are several processes. A bad setting exits naming it."""
    from introspect_jax import parallel

    try:
        return parallel.initialize(args.coordinator_address, args.num_processes, args.process_id)
    except ValueError as e:
        raise SystemExit(str(e)) from e


def resolve_config(args: argparse.Namespace, cls: type[C], preset_fn: Callable[[str], C]) -> C:
    """The config from ``--config`` or ``--preset``, with ``--set`` overrides applied."""
    if args.config in getattr(args, "presets", PRESETS):
        args.preset, args.config = args.config, ""
    if args.config:
        if not os.path.isfile(args.config):
            raise SystemExit(f"--config: no such file: {args.config}")
        with open(args.config, encoding="utf-8") as f:
            try:
                cfg = cls.from_json(f.read())
            except ValueError as e:
                raise SystemExit(f"--config {args.config}: {e}") from e
    else:
        cfg = preset_fn(args.preset)
    try:
        return override(cfg, args.set)
    except ValueError as e:
        raise SystemExit(str(e)) from e


def setup(
    parser: argparse.ArgumentParser,
    argv: list[str] | None,
    cls: type[C],
    preset_fn: Callable[[str], C],
    experiment: str | None,
    *,
    writes: bool = True,
) -> tuple[argparse.Namespace, C, str]:
    """Parses ``argv``, joins the processes, resolves the config and the run folder.

    Returns:
      ``(args, cfg, workdir)``; ``workdir`` is ``--workdir`` or
      :func:`default_workdir(experiment, preset) <default_workdir>` (checked to be writable),
      or ``""`` when ``experiment`` is None and no ``--workdir`` was given (the script picks
      its own default). ``writes=False``: the folder is a run to read (not created here).
    """
    args = parser.parse_args(argv)
    init_distributed(args)  # several processes: before any JAX work
    cfg = resolve_config(args, cls, preset_fn)
    workdir = args.workdir or (default_workdir(experiment, args.preset) if experiment else "")
    try:
        if workdir and writes:
            ensure_writable_dir(workdir, "--workdir")
    except FolderError as e:
        raise SystemExit(f"error: {e}") from None
    return args, cfg, workdir


def main_guard(main: Callable[[], Any], *, quiet_shutdown: bool = True) -> int:
    """Runs a script's ``main()`` and returns its exit status (``main``'s int, else 0).

    A full disk, a read-only folder or a permission error anywhere in the run (found in the
    exception's cause chain, e.g. inside an orbax error) is printed as one line on stderr,
    ``error: <file>: No space left on device (errno 28)``, and gives status 1;
    every other error propagates with its traceback. With ``quiet_shutdown`` the background
    writers' own complaints while the interpreter shuts down (TensorBoard's flush, orbax's
    threads, which meet the same full disk) are not printed after that line.
    """
    try:
        result = main()
    except Exception as e:
        err = storage_error(e)
        if err is None:
            raise
        print(f"error: {describe_storage_error(err)}", file=sys.stderr, flush=True)
        if quiet_shutdown:
            import threading

            sys.unraisablehook = lambda *_: None  # "Exception ignored in atexit callback"
            threading.excepthook = lambda *_: None
        return 1
    return result if isinstance(result, int) and not isinstance(result, bool) else 0
