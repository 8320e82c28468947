"""Networks: the two-stack AlexNet (spatial + temporal stacks), multi-head temporal stack, and
ImageNet weight import."""

from introspect_jax.models.alexnet import (
    AlexNetStack,
    MultiHeadConfig,
    MultiHeadTemporal,
    StackConfig,
    TwoStackAlexNet,
    TwoStackConfig,
    count_params,
    two_stack_preset,
)
from introspect_jax.models.weights import (
    WeightFileError,
    cross_modality_conv1,
    load_imagenet_weights,
    merge_stack_params,
)

__all__ = [
    "AlexNetStack",
    "MultiHeadConfig",
    "MultiHeadTemporal",
    "StackConfig",
    "TwoStackAlexNet",
    "TwoStackConfig",
    "WeightFileError",
    "count_params",
    "cross_modality_conv1",
    "load_imagenet_weights",
    "merge_stack_params",
    "two_stack_preset",
]
