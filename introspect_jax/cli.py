"""Shared command-line plumbing of the experiment scripts: presets, ``--set`` and work dirs."""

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
