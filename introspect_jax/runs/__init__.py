"""Whole runs, one module per entry point, each giving its ``Config``, ``preset(name)`` and
``run(cfg, workdir)``: ``two_stack`` (the two-stack classifier demo), ``pretrain`` (multi-task
flow pretraining), ``introspection`` (learn to predict the perception's failures), ``fly``
(closed-loop flights), ``forest`` (the built-in forest dataset) and ``extract_flow`` (a flow
store). ``experiments/*.py`` parse flags (:mod:`introspect_jax.cli`) and call ``run``.

This is the top layer of the package (with :mod:`introspect_jax.cli` above it): it may import
every subpackage, and none imports it.

One default data folder, :data:`DATA_ROOT` (``checkpoints/data``), holds the built-in data and
the default flow stores of every run: ``forest/<preset>`` (:mod:`.forest`), ``builtin_actions``
and ``builtin_flow_store`` (:mod:`.pretrain`), ``flow_store`` and ``flow_store_demo``
(:mod:`.extract_flow`).
"""

import os

DATA_ROOT = os.path.join("checkpoints", "data")


def default_workdir(run: str, preset: str) -> str:
    """A run's default folder: ``checkpoints/<run>/<preset>`` under the current directory."""
    return os.path.join("checkpoints", run, preset)
