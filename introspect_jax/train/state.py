"""The training state: one explicit pytree, passed in and returned by every step."""

from __future__ import annotations

from typing import Any

import flax.struct
import jax
import jax.numpy as jnp
import optax


@flax.struct.dataclass
class TrainState:
    """Step counter, parameters and optimiser state (big_vision's ``{"params", "opt"}``).

    Attributes:
      step: int32 scalar, the number of updates applied so far.
      params: the model parameter tree.
      opt_state: the optax state of ``params``.
    """

    step: jax.Array
    params: Any
    opt_state: Any

    @classmethod
    def create(cls, params: Any, optimizer: optax.GradientTransformation) -> TrainState:
        return cls(step=jnp.zeros((), jnp.int32), params=params, opt_state=optimizer.init(params))
