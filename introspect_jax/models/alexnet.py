"""The two-stack AlexNet of the paper (Fig. 2): spatial stack on a frame, temporal on flow.

Data contract: inputs are NHWC float32. The spatial stack takes RGB frames in [0, 1] (or
mean-subtracted, as the caller prefers), shape (N, H, W, 3); the temporal stack takes flow
stacks in pixels, shape (N, H, W, 2L) (channel order as in ``introspect_jax.flow.stacking``).

Two layouts of the stack are supported so that either family of ImageNet weights loads:

* ``caffe`` -- the original AlexNet / ``bvlc_alexnet``: conv1 96x11x11/4, ReLU, LRN, max-pool
  3/2; conv2 256x5x5 in 2 groups, ReLU, LRN, pool; conv3 384x3x3; conv4 384x3x3 in 2 groups;
  conv5 256x3x3 in 2 groups; pool; fc6, fc7 (4096, ReLU, dropout). Pooling rounds up (Caffe's
  ceil mode). At 227x227 RGB this has 56,868,224 parameters up to fc7.
* ``torchvision`` -- torchvision's ``alexnet``: 64-192-384-256-256 channels, conv1 padded by 2,
  no LRN, no groups, floor pooling, an adaptive average pool to 6x6, dropout before fc6 and fc7.

Grouped convolutions keep the Caffe parameter shape ``(kh, kw, cin / groups, cout)`` so that
weights load unchanged. How a convolution is computed is chosen by ``conv_impl`` (all give the
same function, tested): ``split`` runs one XLA convolution per group and concatenates (XLA's CPU
grouped convolution is several times slower); ``xla`` uses ``feature_group_count``; ``matmul``
computes it as a sum of per-tap matrix products (:func:`conv_as_matmuls`), whose gradient XLA:CPU
runs on its GEMM path; ``hybrid`` uses ``matmul`` for the strided conv1 (whose kernel gradient
is XLA:CPU's slowest operation in this network) and ``split`` elsewhere; ``auto`` (the default)
is ``hybrid`` on CPU and ``xla`` on GPU/TPU (measured by ``benchmarks/nets.py``).

LRN is Caffe's ACROSS_CHANNELS normalisation ``x / (k + alpha / n * sum_window x^2) ^ beta``
with n = 5, alpha = 1e-4, beta = 0.75, k = 1; the windowed sum over channels is one matmul with a
banded 0/1 matrix, which XLA fuses with the power and the product on every backend.

Parameter paths are stable and explicit: ``spatial/conv1/kernel``, ``temporal/fc7/bias``,
``fc8/kernel``, ``head/kernel``, ``heads/ucf101/kernel``.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Mapping
from typing import Any, ClassVar

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from introspect_jax.configs import Config

# ---------------------------------------------------------------------------------------------
# Layout tables.


@dataclasses.dataclass(frozen=True)
class _ConvSpec:
    name: str
    features: int
    kernel: int
    stride: int
    padding: int
    groups: int
    lrn: bool
    pool: bool


_LAYOUTS: dict[str, tuple[_ConvSpec, ...]] = {
    "caffe": (
        _ConvSpec("conv1", 96, 11, 4, 0, 1, True, True),
        _ConvSpec("conv2", 256, 5, 1, 2, 2, True, True),
        _ConvSpec("conv3", 384, 3, 1, 1, 1, False, False),
        _ConvSpec("conv4", 384, 3, 1, 1, 2, False, False),
        _ConvSpec("conv5", 256, 3, 1, 1, 2, False, True),
    ),
    "torchvision": (
        _ConvSpec("conv1", 64, 11, 4, 2, 1, False, True),
        _ConvSpec("conv2", 192, 5, 1, 2, 1, False, True),
        _ConvSpec("conv3", 384, 3, 1, 1, 1, False, False),
        _ConvSpec("conv4", 256, 3, 1, 1, 1, False, False),
        _ConvSpec("conv5", 256, 3, 1, 1, 1, False, True),
    ),
}
LAYOUTS = tuple(_LAYOUTS)
CONV_NAMES = ("conv1", "conv2", "conv3", "conv4", "conv5")
FC_NAMES = ("fc6", "fc7")


def layout_specs(layout: str) -> tuple[_ConvSpec, ...]:
    if layout not in _LAYOUTS:
        raise ValueError(f"unknown AlexNet layout {layout!r}; choose one of {LAYOUTS}")
    return _LAYOUTS[layout]


# ---------------------------------------------------------------------------------------------
# Configs.


@dataclasses.dataclass(frozen=True)
class StackConfig(Config):
    """One AlexNet stack (conv1-5, fc6, fc7)."""

    RANGES: ClassVar[dict[str, str]] = {"width": "> 0", "fc_dim": ">= 1", "dropout": "[0, 1)"}

    layout: str = "caffe"  # "caffe" (LRN, grouped conv2/4/5) or "torchvision"
    width: float = 1.0  # multiplier on every conv's channel count (tests use ~1/8)
    fc_dim: int = 4096  # width of fc6 and fc7
    dropout: float = 0.5  # dropout rate on fc6 and fc7 while training
    conv_impl: str = "auto"  # "auto", "hybrid", "split", "xla" or "matmul" (see GroupedConv)
    dtype: str = "float32"  # compute dtype of convs and matmuls ("float32" or "bfloat16")


@dataclasses.dataclass(frozen=True)
class TwoStackConfig(Config):
    """The two-stack network: spatial and temporal stacks, fc7 (+) fc7 -> fc8 -> softmax head."""

    RANGES: ClassVar[dict[str, str]] = {
        "image_size": ">= 1",
        "flow_length": ">= 1",
        "feature_dim": ">= 1",
        "num_classes": ">= 0",
        "fc8_dropout": "[0, 1)",
    }

    spatial: StackConfig = StackConfig()
    temporal: StackConfig = StackConfig()
    image_size: int = 227  # input height = width of both stacks, pixels
    flow_length: int = 10  # L consecutive flows -> 2L input channels of the temporal stack
    feature_dim: int = 4096  # d, the fc8 feature dimension fed to the introspection regressor
    num_classes: int = 2  # classes of the softmax head (0 = no head, fc8 only)
    fc8_dropout: float = 0.0  # dropout on fc8 before the head while training


@dataclasses.dataclass(frozen=True)
class MultiHeadConfig(Config):
    """A temporal stack with one named softmax head per dataset (multi-task pretraining)."""

    RANGES: ClassVar[dict[str, str]] = {"image_size": ">= 1", "flow_length": ">= 1"}

    stack: StackConfig = StackConfig()
    image_size: int = 224  # input height = width, pixels
    flow_length: int = 10  # L; input channels are 2L
    heads: tuple[tuple[str, int], ...] = (("ucf101", 101), ("hmdb51", 51))  # (name, classes)


def scaled(features: int, width: float) -> int:
    """Channel count of a layer at width multiplier ``width`` (at least 2, even for groups)."""
    return max(2, int(round(features * width / 2)) * 2)


# ---------------------------------------------------------------------------------------------
# Layers.


def local_response_norm(
    x: jax.Array, *, size: int = 5, alpha: float = 1e-4, beta: float = 0.75, k: float = 1.0
) -> jax.Array:
    """Caffe's across-channel LRN: ``x / (k + alpha / size * sum_{|c'-c|<=size//2} x_c'^2)^beta``.

    Args:
      x: (..., C) activations.
    Returns:
      (..., C) normalised activations, same dtype.
    """
    c = x.shape[-1]
    idx = np.arange(c)
    band = (np.abs(idx[:, None] - idx[None, :]) <= size // 2).astype(np.float32)
    sq = jnp.square(x.astype(jnp.float32))
    s = jnp.matmul(sq, jnp.asarray(band), precision=jax.lax.Precision.HIGHEST)
    base = k + (alpha / size) * s
    if beta == 0.75:  # x^-0.75 = rsqrt(x) * rsqrt(sqrt(x)): cheaper than pow and fusable
        scale = jax.lax.rsqrt(base) * jax.lax.rsqrt(jnp.sqrt(base))
    else:
        scale = base ** (-beta)
    return (x * scale).astype(x.dtype)


def max_pool(x: jax.Array, *, window: int = 3, stride: int = 2, ceil_mode: bool) -> jax.Array:
    """Max pooling over H and W of NHWC ``x``; ``ceil_mode`` rounds the output size up (Caffe)."""
    pads = []
    for n in x.shape[1:3]:
        out_floor = (n - window) // stride + 1
        out = -(-(n - window) // stride) + 1 if ceil_mode else out_floor
        # Caffe drops a last window that starts past the input.
        if ceil_mode and (out - 1) * stride >= n:
            out -= 1
        pads.append((0, max(0, (out - 1) * stride + window - n)))
    return nn.max_pool(x, (window, window), strides=(stride, stride), padding=pads)


def adaptive_avg_pool(x: jax.Array, out_hw: tuple[int, int]) -> jax.Array:
    """PyTorch's ``AdaptiveAvgPool2d`` on NHWC ``x``: bin i covers [floor(i n/o), ceil((i+1) n/o))."""
    n, h, w, c = x.shape
    oh, ow = out_hw
    if (h, w) == (oh, ow):
        return x

    def pool_matrix(size: int, out: int) -> np.ndarray:
        m = np.zeros((out, size), np.float32)
        for i in range(out):
            a, b = (i * size) // out, -(-((i + 1) * size) // out)
            m[i, a:b] = 1.0 / (b - a)
        return m

    ph, pw = jnp.asarray(pool_matrix(h, oh)), jnp.asarray(pool_matrix(w, ow))
    return jnp.einsum("ih,jw,nhwc->nijc", ph, pw, x, precision=jax.lax.Precision.HIGHEST)


def conv_as_matmuls(x: jax.Array, kernel: jax.Array, stride: int, padding: int) -> jax.Array:
    """A 2-D convolution (NHWC, HWIO, symmetric padding) computed as a sum of matrix products.

    A stride-``s`` convolution first becomes a stride-1 one on a space-to-depth input
    (``a = s p + q`` splits each tap), then ``y = sum_taps x[tap window] @ K[tap]``, one matrix
    product per tap, accumulated in float32. Same function as ``lax.conv_general_dilated``; its
    point is that XLA:CPU runs matrix products (and their transposes, in the gradient) on the
    fast GEMM path (AMX tiles for bfloat16 on recent Xeons), which its convolution does not.

    Args:
      x: (N, H, W, C); kernel: (kh, kw, C, O); same dtype.
    Returns:
      (N, OH, OW, O) float32.
    """
    n, h, w, c = x.shape
    kh, kw, _, o = kernel.shape
    s = stride
    x = jnp.pad(x, ((0, 0), (padding, padding), (padding, padding), (0, 0)))
    hp, wp = h + 2 * padding, w + 2 * padding
    oh, ow = (hp - kh) // s + 1, (wp - kw) // s + 1
    if s > 1:
        th, tw = -(-kh // s), -(-kw // s)
        nh, nw = (oh - 1 + th) * s, (ow - 1 + tw) * s
        x = jnp.pad(x, ((0, 0), (0, max(0, nh - hp)), (0, max(0, nw - wp)), (0, 0)))[:, :nh, :nw]
        x = x.reshape(n, nh // s, s, nw // s, s, c).transpose(0, 1, 3, 2, 4, 5)
        x = x.reshape(n, nh // s, nw // s, s * s * c)
        kernel = jnp.pad(kernel, ((0, th * s - kh), (0, tw * s - kw), (0, 0), (0, 0)))
        kernel = kernel.reshape(th, s, tw, s, c, o).transpose(0, 2, 1, 3, 4, 5)
        kernel = kernel.reshape(th, tw, s * s * c, o)
        kh, kw, c = th, tw, s * s * c
    y = None
    for a in range(kh):
        for b in range(kw):
            xt = x[:, a : a + oh, b : b + ow, :].reshape(n * oh * ow, c)
            t = jax.lax.dot_general(
                xt, kernel[a, b], (((1,), (0,)), ((), ())), preferred_element_type=jnp.float32
            )
            y = t if y is None else y + t
    return y.reshape(n, oh, ow, o)


CONV_IMPLS = ("auto", "hybrid", "split", "xla", "matmul")


def resolve_conv_impl(impl: str, stride: int) -> str:
    """The implementation one convolution uses: ``split``, ``xla`` or ``matmul``.

    ``hybrid``: strided convolutions (conv1) as GEMMs, the others as XLA convolutions with the
    groups split (fastest on XLA:CPU, measured by ``benchmarks/nets.py``); ``auto``: ``hybrid``
    on CPU, ``xla`` elsewhere (cuDNN's grouped convolutions are fast).
    """
    if impl not in CONV_IMPLS:
        raise ValueError(f"unknown conv impl {impl!r}; choose one of {CONV_IMPLS}")
    if impl == "auto":
        impl = "hybrid" if jax.default_backend() == "cpu" else "xla"
    if impl == "hybrid":
        impl = "matmul" if stride > 1 else "split"
    return impl


class GroupedConv(nn.Module):
    """A convolution with Caffe's parameter layout ``kernel: (kh, kw, cin // groups, cout)``.

    ``impl="split"`` runs one convolution per group and concatenates (fast on XLA:CPU);
    ``impl="xla"`` uses ``feature_group_count``; ``impl="matmul"`` runs each group as
    :func:`conv_as_matmuls`; ``hybrid`` and ``auto`` choose per layer
    (:func:`resolve_conv_impl`). All compute the same function (tested).
    """

    features: int
    kernel_size: int
    stride: int = 1
    padding: int = 0
    groups: int = 1
    impl: str = "auto"
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        cin = x.shape[-1]
        g = self.groups
        if cin % g or self.features % g:
            raise ValueError(
                f"{self.name}: channels in {cin} / out {self.features} not divisible by groups {g}"
            )
        k = self.kernel_size
        kernel = self.param(
            "kernel",
            nn.initializers.variance_scaling(2.0, "fan_in", "truncated_normal"),
            (k, k, cin // g, self.features),
            jnp.float32,
        )
        bias = self.param("bias", nn.initializers.zeros, (self.features,), jnp.float32)
        x = x.astype(self.dtype)
        kernel = kernel.astype(self.dtype)
        conv = functools.partial(
            jax.lax.conv_general_dilated,
            window_strides=(self.stride, self.stride),
            padding=[(self.padding, self.padding)] * 2,
            dimension_numbers=("NHWC", "HWIO", "NHWC"),
        )
        impl = resolve_conv_impl(self.impl, self.stride)
        if impl == "matmul":
            one = lambda xi, ki: conv_as_matmuls(xi, ki, self.stride, self.padding).astype(
                self.dtype
            )
        else:
            one = conv
        if g == 1:
            y = one(x, kernel)
        elif impl == "xla":
            y = conv(x, kernel, feature_group_count=g)
        else:
            xs = jnp.split(x, g, axis=-1)
            ks = jnp.split(kernel, g, axis=-1)
            y = jnp.concatenate([one(xi, ki) for xi, ki in zip(xs, ks, strict=True)], axis=-1)
        return y + bias.astype(self.dtype).reshape(1, 1, 1, -1)


class AlexNetStack(nn.Module):
    """conv1-5 with max-pooling (and LRN in the Caffe layout), then fc6 and fc7 with dropout.

    Input channels are whatever the input has: 3 for RGB, 2L for a flow stack.

    Returns:
      ``(fc7, intermediates)``: fc7 (N, fc_dim) after ReLU and dropout, and a dict with every
      layer's output (``conv1`` ... ``conv5``, ``pool5``, ``fc6``, ``fc7``).
    """

    config: StackConfig = StackConfig()

    @nn.compact
    def __call__(self, x: jax.Array, *, train: bool = False) -> tuple[jax.Array, dict]:
        cfg = self.config
        if x.ndim != 4:
            raise ValueError(f"{self.name}: expected NHWC input, got shape {x.shape}")
        dtype = jnp.dtype(cfg.dtype)
        caffe = cfg.layout == "caffe"
        inter: dict[str, jax.Array] = {}
        for spec in layout_specs(cfg.layout):
            x = GroupedConv(
                scaled(spec.features, cfg.width),
                spec.kernel,
                spec.stride,
                spec.padding,
                spec.groups,
                impl=cfg.conv_impl,
                dtype=dtype,
                name=spec.name,
            )(x)
            # Named scopes only label the compiled ops (benchmarks/nets.py --profile).
            with jax.named_scope(f"relu_{spec.name}"):
                x = nn.relu(x)
            inter[spec.name] = x
            if spec.lrn:
                with jax.named_scope(f"lrn_{spec.name}"):
                    x = local_response_norm(x)
            if spec.pool:
                with jax.named_scope(f"pool_{spec.name}"):
                    x = max_pool(x, ceil_mode=caffe)
        if not caffe:
            x = adaptive_avg_pool(x, (6, 6))
        inter["pool5"] = x
        x = x.reshape(x.shape[0], -1)  # (h, w, c) order: matches bvlc_alexnet.npy's fc6
        for name in FC_NAMES:
            if not caffe:
                x = nn.Dropout(cfg.dropout, deterministic=not train, name=f"{name}_dropout")(x)
            x = nn.Dense(cfg.fc_dim, dtype=dtype, name=name)(x)
            with jax.named_scope(f"relu_{name}"):
                x = nn.relu(x)
            if caffe:
                x = nn.Dropout(cfg.dropout, deterministic=not train, name=f"{name}_dropout")(x)
            inter[name] = x
        return x.astype(jnp.float32), inter


class TwoStackAlexNet(nn.Module):
    """Spatial stack on a frame, temporal stack on a flow stack, fc7 (+) fc7 -> fc8 -> head.

    Call as ``model.apply(variables, frame, flow, train=..., rngs={"dropout": key})``.

    Args:
      frame: (N, S, S, 3) float32 RGB.
      flow: (N, S, S, 2L) float32 flow stack in pixels.
    Returns:
      ``(logits, intermediates)``: logits (N, num_classes) float32 (``fc8`` when
      ``num_classes == 0``) and a dict with ``fc7_spatial`` (N, fc_dim), ``fc7_temporal``
      (N, fc_dim) and ``fc8`` (N, d), the introspection features, taken before any ReLU.
    """

    config: TwoStackConfig = TwoStackConfig()

    @nn.compact
    def __call__(
        self, frame: jax.Array, flow: jax.Array, *, train: bool = False
    ) -> tuple[jax.Array, dict]:
        cfg = self.config
        if frame.shape[0] != flow.shape[0]:
            raise ValueError(f"frame batch {frame.shape[0]} != flow batch {flow.shape[0]}")
        if flow.shape[-1] != 2 * cfg.flow_length:
            raise ValueError(
                f"flow stack has {flow.shape[-1]} channels; config.flow_length={cfg.flow_length} "
                f"expects {2 * cfg.flow_length}"
            )
        fc7_s, _ = AlexNetStack(cfg.spatial, name="spatial")(frame, train=train)
        fc7_t, _ = AlexNetStack(cfg.temporal, name="temporal")(flow, train=train)
        fused = jnp.concatenate([fc7_s, fc7_t], axis=-1)
        fc8 = nn.Dense(cfg.feature_dim, name="fc8")(fused)
        inter = {"fc7_spatial": fc7_s, "fc7_temporal": fc7_t, "fc8": fc8}
        if cfg.num_classes == 0:
            return fc8, inter
        h = nn.relu(fc8)
        h = nn.Dropout(cfg.fc8_dropout, deterministic=not train, name="fc8_dropout")(h)
        logits = nn.Dense(cfg.num_classes, name="head")(h)
        return logits, inter


class MultiHeadTemporal(nn.Module):
    """A temporal stack shared by several named softmax heads (UCF-101 + HMDB-51 pretraining).

    The trunk is named ``temporal`` so its parameters drop straight into a
    :class:`TwoStackAlexNet`'s ``temporal`` subtree.

    Returns:
      ``(logits, intermediates)``: logits a dict ``{head_name: (N, classes)}``; intermediates
      has ``fc7`` (N, fc_dim).
    """

    config: MultiHeadConfig = MultiHeadConfig()

    @nn.compact
    def __call__(self, flow: jax.Array, *, train: bool = False) -> tuple[dict, dict]:
        cfg = self.config
        if flow.shape[-1] != 2 * cfg.flow_length:
            raise ValueError(
                f"flow stack has {flow.shape[-1]} channels; config.flow_length={cfg.flow_length} "
                f"expects {2 * cfg.flow_length}"
            )
        fc7, _ = AlexNetStack(cfg.stack, name="temporal")(flow, train=train)
        logits = {name: nn.Dense(n, name=f"head_{name}")(fc7) for name, n in cfg.heads}
        return logits, {"fc7": fc7}


# ---------------------------------------------------------------------------------------------
# Presets and helpers.


def tiny_stack(layout: str = "caffe") -> StackConfig:
    """A tiny stack for tests: 1/8 width, fc 64."""
    return StackConfig(layout=layout, width=0.125, fc_dim=64)


def two_stack_preset(preset: str, *, num_classes: int = 2) -> TwoStackConfig:
    """``smoke``: tiny widths at 67x67; ``demo``: 1/4 width at 115x115; ``paper``: full size."""
    if preset == "smoke":
        s = tiny_stack()
        return TwoStackConfig(s, s, 67, 2, 32, num_classes)
    if preset == "demo":
        s = StackConfig(width=0.25, fc_dim=256)
        return TwoStackConfig(s, s, 115, 5, 128, num_classes)
    if preset == "paper":
        return TwoStackConfig(num_classes=num_classes)
    raise ValueError(f"unknown preset {preset!r}; choose smoke, demo or paper")


def count_params(tree: Any) -> int:
    """Number of scalars in a parameter tree (abstract or concrete)."""
    return int(sum(math.prod(x.shape) for x in jax.tree_util.tree_leaves(tree)))


def abstract_stack_params(config: StackConfig, in_channels: int, size: int) -> Mapping[str, Any]:
    """Parameter shapes of one stack at input (size, size, in_channels), via ``eval_shape``."""
    x = jax.ShapeDtypeStruct((1, size, size, in_channels), jnp.float32)
    shapes = jax.eval_shape(lambda x: AlexNetStack(config).init(jax.random.PRNGKey(0), x), x)
    return shapes["params"]


def stack_input_size(layout: str) -> int:
    """The input size at which pool5 is 6x6 with the standard layout (227 caffe, 224 torch)."""
    return 227 if layout == "caffe" else 224
