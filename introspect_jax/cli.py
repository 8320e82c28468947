"""Shared command-line plumbing of the experiment scripts: presets, ``--set``, work dirs, and
the flags that join a multi-process run (``--coordinator-address``, ``--num-processes``,
``--process-id``; each falls back to ``JAX_COORDINATOR_ADDRESS`` / ``JAX_NUM_PROCESSES`` /
``JAX_PROCESS_ID``, then to SLURM's variables, see :mod:`introspect_jax.parallel`)."""

from __future__ import annotations

import argparse
import os
from collections.abc import Callable
from typing import TypeVar

from introspect_jax.configs import PRESETS, Config, override

C = TypeVar("C", bound=Config)


def add_config_args(parser: argparse.ArgumentParser, *, default_preset: str = "demo") -> None:
    """Adds ``--config`` (a preset name or a JSON file), ``--preset`` (the same, names only),
    ``--set key=value``, ``--workdir`` and ``--no-progress``."""
    parser.add_argument(
        "--preset",
        choices=PRESETS,
        default=default_preset,
        help="size preset: smoke (seconds), demo (CPU minutes), paper (GPU)",
    )
    parser.add_argument(
        "--config",
        default="",
        help="a preset name (smoke, demo, paper) or a config JSON file (overrides --preset)",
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
    if args.config in PRESETS:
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


def default_workdir(experiment: str, preset: str) -> str:
    """``checkpoints/<experiment>/<preset>`` under the current directory."""
    return os.path.join("checkpoints", experiment, preset)
