"""Pure train and eval steps, built once from a loss function and an optimiser.

A *loss function* has the signature ``loss_fn(params, batch, key, *, train) -> (loss,
metrics)``: ``loss`` a float32 scalar, ``metrics`` a dict of float32 scalars (accuracy, ...).

``make_train_step`` returns ``train_step(state, batch, key) -> (state, metrics)``, jitted once
with the state donated (its buffers are reused for the new state). The key is the run's one base
key; the step folds in ``state.step`` so that dropout differs per step and a resumed run replays
exactly. ``make_eval_step`` returns ``eval_step(state, batch) -> metrics`` (no dropout, no key,
nothing donated: the state lives on). The undecorated pure functions are reachable as
``fn.__wrapped__`` for composing them in one's own jitted code.

Given a ``mesh`` (:func:`introspect_jax.parallel.data_mesh`), the train step is jitted
with explicit shardings: state, key and metrics replicated, the batch sharded on ``"data"``.
The code of the step does not change: the mean over the sharded batch makes XLA insert the
all-reduce of the gradient, and the fixed shardings make it compile once.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import optax
from jax.sharding import Mesh

from introspect_jax import parallel
from introspect_jax.train.state import TrainState

LossFn = Callable[..., tuple[jax.Array, dict[str, jax.Array]]]


def make_train_step(
    loss_fn: LossFn,
    optimizer: optax.GradientTransformation,
    *,
    jit: bool = True,
    mesh: Mesh | None = None,
) -> Callable[[TrainState, Any, jax.Array], tuple[TrainState, dict[str, jax.Array]]]:
    """Builds ``train_step(state, batch, key) -> (state, metrics)``.

    ``metrics`` holds the loss function's metrics plus ``loss``, ``grad_norm``,
    ``learning_rate``-free counters, and ``finite`` (1.0 when loss and gradients are finite).

    Args:
      loss_fn: see the module docstring.
      optimizer: an optax transformation.
      jit: jit the step (state donated); False gives the pure function.
      mesh: a data mesh: state and key replicated on it, the batch (global ``jax.Array``, see
        :func:`~introspect_jax.parallel.host_batch_to_global`) sharded on ``"data"``,
        metrics replicated. None: wherever the inputs are (one device).
    """

    def train_step(state: TrainState, batch: Any, key: jax.Array):
        step_key = jax.random.fold_in(key, state.step)

        def objective(params):
            return loss_fn(params, batch, step_key, train=True)

        (loss, metrics), grads = jax.value_and_grad(objective, has_aux=True)(state.params)
        updates, opt_state = optimizer.update(grads, state.opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
        grad_norm = optax.tree.norm(grads)
        finite = jnp.isfinite(loss) & jnp.isfinite(grad_norm)
        metrics = {
            **metrics,
            "loss": loss,
            "grad_norm": grad_norm,
            "finite": finite.astype(jnp.float32),
        }
        new_state = state.replace(step=state.step + 1, params=params, opt_state=opt_state)
        return new_state, metrics

    if not jit:
        return train_step
    if mesh is None:
        return jax.jit(train_step, donate_argnums=(0,))
    repl, data = parallel.replicated(mesh), parallel.batch_sharding(mesh)
    return jax.jit(
        train_step,
        in_shardings=(repl, data, repl),
        out_shardings=(repl, repl),
        donate_argnums=(0,),
    )


def make_eval_step(
    metrics_fn: Callable[[Any, Any], dict[str, jax.Array]], *, jit: bool = True
) -> Callable[[TrainState, Any], dict[str, jax.Array]]:
    """Builds ``eval_step(state, batch) -> metrics`` from ``metrics_fn(params, batch)``."""

    def eval_step(state: TrainState, batch: Any):
        return metrics_fn(state.params, batch)

    return jax.jit(eval_step) if jit else eval_step
