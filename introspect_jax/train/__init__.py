"""Training core: state, optimisers, pure jitted steps, checkpoints, metrics and the loop."""

from introspect_jax.train.checkpoint import Checkpointer, CheckpointMismatchError
from introspect_jax.train.loop import LoopConfig, NonFiniteLossError, train_loop
from introspect_jax.train.metrics import MetricsWriter
from introspect_jax.train.optim import OptimConfig, make_optimizer, make_schedule
from introspect_jax.train.state import TrainState
from introspect_jax.train.steps import make_eval_step, make_train_step

__all__ = [
    "CheckpointMismatchError",
    "Checkpointer",
    "LoopConfig",
    "MetricsWriter",
    "NonFiniteLossError",
    "OptimConfig",
    "TrainState",
    "make_eval_step",
    "make_optimizer",
    "make_schedule",
    "make_train_step",
    "train_loop",
]
