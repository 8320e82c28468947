"""Multi-frame flow inputs of the temporal stack: flow stacking, trajectory stacking, augmentation.

Simonyan & Zisserman (2014), "Two-stream convolutional networks", section 3.1. ``L`` consecutive
flows ``d_1 .. d_L`` (each float32 (H, W, 2), pixels, (dx, dy), flow ``k`` from frame ``t+k-1``
to frame ``t+k``) become one (H, W, 2L) input.

Channel order (both stackings, and every function here): **interleaved**,
``channel 2k = dx of flow k``, ``channel 2k + 1 = dy of flow k`` (k = 0 .. L-1), i.e.
``(dx_1, dy_1, dx_2, dy_2, ...)`` — Simonyan's ``I(u, v, 2k-1) = d^x``, ``I(u, v, 2k) = d^y``.
``introspect_jax.data.synthetic_motion`` produces the same order.

All functions are pure and jittable; sizes of crops are static. Arrays may carry leading batch
axes where stated (``(..., H, W, C)``); otherwise vmap them.
"""

from __future__ import annotations

from collections.abc import Sequence

import jax
import jax.numpy as jnp
from jax.typing import ArrayLike

from introspect_jax.flow.warp import pixel_coordinates, sample_clamped


def _check_flows(flows: jax.Array, name: str) -> None:
    if flows.ndim != 4 or flows.shape[-1] != 2:
        raise ValueError(f"{name}: flows must be (L, H, W, 2), got {flows.shape}")


def stack_flows(flows: ArrayLike) -> jax.Array:
    """Optical-flow stacking: the flows sampled at the same pixel.

    Args:
      flows: float32 (L, H, W, 2), pixels, (dx, dy).

    Returns:
      float32 (H, W, 2L), interleaved ``(dx_1, dy_1, ..., dx_L, dy_L)``.
    """
    flows = jnp.asarray(flows, jnp.float32)
    _check_flows(flows, "stack_flows")
    n, h, w, _ = flows.shape
    return jnp.transpose(flows, (1, 2, 0, 3)).reshape(h, w, 2 * n)


def unstack_flows(stack: ArrayLike) -> jax.Array:
    """Inverse of :func:`stack_flows`: (..., H, W, 2L) -> (..., L, H, W, 2)."""
    stack = jnp.asarray(stack)
    if stack.ndim < 3 or stack.shape[-1] % 2:
        raise ValueError(f"unstack_flows: expected (..., H, W, 2L), got {stack.shape}")
    *lead, h, w, c = stack.shape
    x = stack.reshape(*lead, h, w, c // 2, 2)
    return jnp.moveaxis(x, -2, -4)


def trajectory_stack(flows: ArrayLike) -> jax.Array:
    """Trajectory stacking: each flow sampled where the previous flows carried the pixel.

    ``p_1 = (x, y)``, ``p_{k+1} = p_k + d_k(p_k)``; channels ``2k, 2k+1`` hold ``d_k(p_k)``.
    Sampling is bilinear with the border replicated (a path leaving the image reads the
    nearest border flow).

    Args:
      flows: float32 (L, H, W, 2), pixels, (dx, dy).

    Returns:
      float32 (H, W, 2L), interleaved as :func:`stack_flows`.
    """
    flows = jnp.asarray(flows, jnp.float32)
    _check_flows(flows, "trajectory_stack")
    _, h, w, _ = flows.shape
    xs, ys = pixel_coordinates(h, w)

    def step(p, flow):
        d = sample_clamped(flow, p[0], p[1])
        return (p[0] + d[..., 0], p[1] + d[..., 1]), d

    _, ds = jax.lax.scan(step, (xs, ys), flows)
    return stack_flows(ds)


def subtract_mean_displacement(stack: ArrayLike) -> jax.Array:
    """Removes each channel's mean over the image (Simonyan's mean flow subtraction).

    A global camera motion adds a constant to a flow; subtracting the mean displacement of
    every dx and dy channel removes it.

    Args:
      stack: float32 (..., H, W, C), pixels (a flow, C = 2, or a stack, C = 2L).

    Returns:
      float32 (..., H, W, C) with zero mean over (H, W) per channel.
    """
    stack = jnp.asarray(stack, jnp.float32)
    if stack.ndim < 3:
        raise ValueError(f"subtract_mean_displacement: expected (..., H, W, C), got {stack.shape}")
    return stack - jnp.mean(stack, axis=(-3, -2), keepdims=True)


def _x_sign(channels: int) -> jax.Array:
    if channels % 2:
        raise ValueError(f"flow stacks have an even number of channels, got {channels}")
    return jnp.tile(jnp.array([-1.0, 1.0], jnp.float32), channels // 2)


def flip_horizontal(stack: ArrayLike) -> jax.Array:
    """Mirrors left-right and negates the x-flow channels (even channels).

    Args:
      stack: float32 (..., H, W, 2L), interleaved (a single flow is L = 1).

    Returns:
      float32 (..., H, W, 2L). Applying it twice gives the input back exactly.
    """
    stack = jnp.asarray(stack, jnp.float32)
    if stack.ndim < 3:
        raise ValueError(f"flip_horizontal: expected (..., H, W, 2L), got {stack.shape}")
    sign = _x_sign(stack.shape[-1]).reshape((1,) * (stack.ndim - 1) + (-1,))
    return jnp.flip(stack, axis=-2) * sign


def random_flip(key: jax.Array, stack: ArrayLike) -> jax.Array:
    """:func:`flip_horizontal` with probability 1/2 (one draw for the whole (H, W, 2L) stack)."""
    stack = jnp.asarray(stack, jnp.float32)
    return jnp.where(jax.random.bernoulli(key), flip_horizontal(stack), stack)


def _check_crop(x: jax.Array, size: Sequence[int], name: str) -> tuple[int, int]:
    if x.ndim < 3:
        raise ValueError(f"{name}: expected (..., H, W, C), got {x.shape}")
    ch, cw = int(size[0]), int(size[1])
    h, w = x.shape[-3], x.shape[-2]
    if not (0 < ch <= h and 0 < cw <= w):
        raise ValueError(f"{name}: crop {ch}x{cw} does not fit in {h}x{w}")
    return ch, cw


def crop(x: ArrayLike, top: ArrayLike, left: ArrayLike, size: Sequence[int]) -> jax.Array:
    """The (size[0], size[1]) window at (``top``, ``left``) of (..., H, W, C); offsets traced."""
    x = jnp.asarray(x)
    ch, cw = _check_crop(x, size, "crop")
    lead = x.ndim - 3
    starts = (0,) * lead + (top, left, 0)
    return jax.lax.dynamic_slice(x, starts, (*x.shape[:lead], ch, cw, x.shape[-1]))


def center_crop(x: ArrayLike, size: Sequence[int]) -> jax.Array:
    """Centre crop of (..., H, W, C) to (..., size[0], size[1], C); offsets floor((H-h)/2)."""
    x = jnp.asarray(x)
    ch, cw = _check_crop(x, size, "center_crop")
    top = (x.shape[-3] - ch) // 2
    left = (x.shape[-2] - cw) // 2
    return x[..., top : top + ch, left : left + cw, :]


def random_crop(key: jax.Array, x: ArrayLike, size: Sequence[int]) -> jax.Array:
    """Uniformly placed crop of (..., H, W, C) to (..., size[0], size[1], C), one for all lead."""
    x = jnp.asarray(x)
    ch, cw = _check_crop(x, size, "random_crop")
    ky, kx = jax.random.split(key)
    top = jax.random.randint(ky, (), 0, x.shape[-3] - ch + 1)
    left = jax.random.randint(kx, (), 0, x.shape[-2] - cw + 1)
    return crop(x, top, left, (ch, cw))


def ten_crops(stack: ArrayLike, size: Sequence[int]) -> jax.Array:
    """The test-time 10 crops: 4 corners and centre, then the same 5 flipped (x-flow negated).

    Args:
      stack: float32 (H, W, 2L) flow stack.
      size: (h, w) of a crop.

    Returns:
      float32 (10, h, w, 2L): top-left, top-right, bottom-left, bottom-right, centre, then
      their :func:`flip_horizontal` images in the same order.
    """
    stack = jnp.asarray(stack, jnp.float32)
    ch, cw = _check_crop(stack, size, "ten_crops")
    h, w = stack.shape[-3], stack.shape[-2]
    crops = [
        stack[..., :ch, :cw, :],
        stack[..., :ch, w - cw :, :],
        stack[..., h - ch :, :cw, :],
        stack[..., h - ch :, w - cw :, :],
        center_crop(stack, (ch, cw)),
    ]
    five = jnp.stack(crops, axis=-4)
    return jnp.concatenate([five, flip_horizontal(five)], axis=-4)
