"""Built-in two-stream data: textured frames with flow stacks of known camera-motion classes.

This is the data the two-stack network trains on before any real dataset is given (and in the
tests): each example is a procedurally textured RGB frame and a stack of L optical-flow fields
whose *type* is the label. The flow is generated analytically (no flow estimation), so the
classes are exactly separable by the temporal stack and the spatial stack sees texture only.

Classes (``NUM_CLASSES = 6``), on normalised pixel coordinates (u, v) in [-1, 1]:
  0 translate right / 1 translate left (dx = +-a), 2 zoom in / 3 zoom out (expansion
  +-s (u, v), forward or backward motion), 4 roll counter-clockwise / 5 clockwise
  (+-w (-v, u)). Magnitudes are random per example (0.5-6 px) and drift smoothly over the L
  flows; Gaussian noise of 0.3 px is added.

Everything is jittable and deterministic given the key: ``batch_for_step(seed, step, ...)``
derives the key from the step so that a resumed run sees the same data.

Returns float32 NHWC: ``frame`` (N, S, S, 3) in [0, 1]; ``flow`` (N, S, S, 2L) in pixels with
channels (dx_1, dy_1, dx_2, dy_2, ...) (interleaved, as ``introspect_jax.flow.stacking``);
``label`` int32 (N,).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

NUM_CLASSES = 6
CLASS_NAMES = (
    "translate_right",
    "translate_left",
    "zoom_in",
    "zoom_out",
    "roll_ccw",
    "roll_cw",
)


def _texture(key: jax.Array, size: int) -> jax.Array:
    """A smooth random RGB texture (sum of 8 random oriented sinusoids per channel)."""
    k1, k2, k3 = jax.random.split(key, 3)
    yy, xx = jnp.meshgrid(jnp.linspace(0, 1, size), jnp.linspace(0, 1, size), indexing="ij")
    freq = jax.random.uniform(k1, (3, 8, 2), minval=-12.0, maxval=12.0)
    phase = jax.random.uniform(k2, (3, 8), maxval=2 * jnp.pi)
    amp = jax.random.uniform(k3, (3, 8), minval=0.2, maxval=1.0)
    arg = (
        freq[..., 0, None, None] * xx[None, None] + freq[..., 1, None, None] * yy[None, None]
    ) * (2 * jnp.pi) + phase[..., None, None]
    img = jnp.sum(amp[..., None, None] * jnp.sin(arg), axis=1)  # (3, S, S)
    img = img / jnp.sum(amp, axis=1)[:, None, None]
    return jnp.transpose(0.5 + 0.5 * img, (1, 2, 0)).astype(jnp.float32)


def _flow_stack(key: jax.Array, label: jax.Array, size: int, length: int) -> jax.Array:
    k1, k2, k3 = jax.random.split(key, 3)
    lin = jnp.linspace(-1.0, 1.0, size)
    v, u = jnp.meshgrid(lin, lin, indexing="ij")
    mag0 = jax.random.uniform(k1, (), minval=0.5, maxval=6.0)
    drift = jax.random.uniform(k2, (), minval=-0.3, maxval=0.3)
    mags = mag0 * (1.0 + drift * jnp.linspace(0.0, 1.0, length))  # (L,)
    sign = jnp.where(label % 2 == 0, 1.0, -1.0)
    kind = label // 2
    one = jnp.ones_like(u)
    fx = jnp.select([kind == 0, kind == 1, kind == 2], [one, u, -v], one)
    fy = jnp.select([kind == 0, kind == 1, kind == 2], [0 * one, v, u], 0 * one)
    base = jnp.stack([fx, fy], axis=-1) * sign  # (S, S, 2)
    flows = mags[:, None, None, None] * base[None]  # (L, S, S, 2)
    flows = flows + 0.3 * jax.random.normal(k3, flows.shape)
    return jnp.transpose(flows, (1, 2, 0, 3)).reshape(size, size, 2 * length)


@functools.partial(jax.jit, static_argnames=("batch_size", "size", "length"))
def motion_batch(key: jax.Array, *, batch_size: int, size: int, length: int) -> dict:
    """A batch of ``batch_size`` examples (see the module docstring for shapes)."""
    kl, kt, kf = jax.random.split(key, 3)
    label = jax.random.randint(kl, (batch_size,), 0, NUM_CLASSES)
    frames = jax.vmap(_texture, in_axes=(0, None))(jax.random.split(kt, batch_size), size)
    flows = jax.vmap(_flow_stack, in_axes=(0, 0, None, None))(
        jax.random.split(kf, batch_size), label, size, length
    )
    return {"frame": frames, "flow": flows, "label": label.astype(jnp.int32)}


def batch_for_step(seed: int, step: int, *, batch_size: int, size: int, length: int) -> dict:
    """The batch of training step ``step`` of a run with ``seed`` (same step, same batch)."""
    key = jax.random.fold_in(jax.random.PRNGKey(seed), step)
    return motion_batch(key, batch_size=batch_size, size=size, length=length)
