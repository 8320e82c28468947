"""A small encoder-decoder CNN for monocular inverse depth with a per-pixel variance.

Data contract: input RGB float32 (N, h, w, 3) in [0, 1], NHWC, any h, w (odd sizes are fine:
the decoder resizes to each skip's size). Output inverse depth ``mean`` float32 (N, h, w) in 1/m
and ``log_var`` float32 (N, h, w), the log of its variance in 1/m^2.

Architecture (U-Net-like, L levels; the perception default is ``features=(8, 16, 32, 64)``):

* input: RGB - 0.5, plus (``coord_channel``) the normalised image row y in [-1, 1] as a fourth
  channel -- the row is the strongest monocular depth cue for a forward camera over ground, and
  a zero-padded CNN only finds it indirectly;
* ``stem``: two 3x3 convs at the input resolution (``features[0]``);
* ``enc{l}``: a 3x3 stride-2 conv then a 3x3 conv (``features[l]``), l = 1..L-1;
* ``dec{l}``, l = L-2..0: bilinear upsampling to level l's size and a merge with its skip, then
  a 3x3 conv (``features[l]``). ``decoder="add"`` merges FPN-style (a 1x1 ``dec{l}_proj`` to
  ``features[l]`` channels before upsampling, then a sum: about half the multiply-adds, as
  accurate on our forests); ``"concat"`` is the U-Net concatenation;
* ``head``: a 3x3 conv to 2 channels: ``mean = softplus(a + b0)`` (positive, b0 chosen so an
  untrained net predicts ``init_idepth``), ``log_var = clip(v + init_log_var, log_var_range)``.

All activations are ReLU, no normalisation layers (no batch statistics to carry).

Losses: the heteroscedastic Gaussian negative log-likelihood of the target inverse depth ``y``
under N(mean, exp(log_var)), per pixel ``0.5 * (log_var + (mean - y)^2 / exp(log_var) +
log 2 pi)`` (:func:`gaussian_nll`), or the Laplace NLL with the same variance
(:func:`laplace_nll`, scale ``b = sqrt(var / 2)``), averaged over valid target pixels. With
``beta > 0`` each pixel's term is weighted by ``stop_gradient(var) ** beta`` (beta-NLL, Seitzer
et al. 2022), which keeps the mean from stalling on pixels the variance has given up on.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence as Seq
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import optax


class DepthNet(nn.Module):
    """Encoder-decoder inverse-depth network (see the module docstring).

    Attributes:
      features: channels of the stem and of each stride-2 level; len = number of levels.
      coord_channel: append the normalised row y as an input channel.
      init_idepth: inverse depth (1/m) the untrained head predicts.
      init_log_var: log variance (log 1/m^2) the untrained head predicts.
      log_var_range: clip range of the predicted log variance.
      decoder: ``"add"`` (FPN-style merge) or ``"concat"`` (U-Net).
    """

    features: Seq[int] = (16, 32, 48, 64)
    coord_channel: bool = True
    init_idepth: float = 0.2
    init_log_var: float = -6.0
    log_var_range: tuple[float, float] = (-16.0, 2.0)
    decoder: str = "concat"

    @nn.compact
    def __call__(self, rgb: jax.Array, *, train: bool = False):
        """Predicts inverse depth and its log variance.

        Args:
          rgb: float32 (N, h, w, 3) in [0, 1].
          train: unused (no dropout or normalisation); kept for the common signature.

        Returns:
          ``((mean float32 (N, h, w) 1/m, log_var float32 (N, h, w)), intermediates)`` with
          ``intermediates`` a dict of the encoder levels' activations.
        """
        del train
        if self.decoder not in ("add", "concat"):
            raise ValueError(f"DepthNet.decoder must be 'add' or 'concat', got {self.decoder!r}")
        if rgb.ndim != 4 or rgb.shape[-1] != 3:
            raise ValueError(f"DepthNet: expected (N, h, w, 3) RGB, got {rgb.shape}")
        n, h, w, _ = rgb.shape
        x = rgb.astype(jnp.float32) - 0.5
        if self.coord_channel:
            y = jnp.linspace(-1.0, 1.0, h, dtype=jnp.float32)
            x = jnp.concatenate([x, jnp.broadcast_to(y[None, :, None, None], (n, h, w, 1))], -1)
        conv = functools.partial(nn.Conv, kernel_size=(3, 3), padding="SAME")
        f0 = self.features[0]
        x = nn.relu(conv(f0, name="stem_conv1")(x))
        x = nn.relu(conv(f0, name="stem_conv2")(x))
        skips = [x]
        for level, f in enumerate(self.features[1:], start=1):
            x = nn.relu(conv(f, strides=(2, 2), name=f"enc{level}_conv1")(x))
            x = nn.relu(conv(f, name=f"enc{level}_conv2")(x))
            skips.append(x)
        inter = {f"enc{i}": s for i, s in enumerate(skips)}
        for level in range(len(self.features) - 2, -1, -1):
            skip = skips[level]
            f = self.features[level]
            if self.decoder == "add":
                x = nn.Conv(f, (1, 1), name=f"dec{level}_proj")(x)
                x = jax.image.resize(x, (n, *skip.shape[1:3], f), method="linear") + skip
            else:
                x = jax.image.resize(x, (n, *skip.shape[1:3], x.shape[-1]), method="linear")
                x = jnp.concatenate([x, skip], -1)
            x = nn.relu(conv(f, name=f"dec{level}_conv")(x))
        b0 = math.log(math.expm1(self.init_idepth))
        out = conv(
            2,
            name="head",
            kernel_init=nn.initializers.variance_scaling(0.01, "fan_in", "truncated_normal"),
            bias_init=lambda *_: jnp.array([b0, 0.0], jnp.float32),
        )(x)
        mean = jax.nn.softplus(out[..., 0])
        log_var = jnp.clip(out[..., 1] + self.init_log_var, *self.log_var_range)
        return (mean, log_var), inter


TinyDepthNet = functools.partial(DepthNet, features=(4, 8))


def gaussian_nll(
    mean: jax.Array,
    log_var: jax.Array,
    target: jax.Array,
    mask: jax.Array,
    *,
    beta: float = 0.0,
) -> jax.Array:
    """Masked heteroscedastic Gaussian NLL of ``target`` (optionally beta-weighted).

    Args:
      mean: float32 (...,) predicted inverse depth, 1/m.
      log_var: float32 (...,) log of the predicted variance, log(1/m^2).
      target: float32 (...,) target inverse depth, 1/m.
      mask: bool or float (...,) 1 where the target is valid.
      beta: beta-NLL exponent (0 = the plain NLL).

    Returns:
      float32 scalar: ``sum(mask * nll * w) / max(sum(mask), 1)`` with
      ``nll = 0.5 * (log_var + (mean - target)^2 exp(-log_var) + log(2 pi))`` and
      ``w = stop_gradient(exp(log_var)) ** beta``.
    """
    m = mask.astype(jnp.float32)
    nll = 0.5 * (log_var + jnp.square(mean - target) * jnp.exp(-log_var) + math.log(2 * math.pi))
    if beta:
        nll = nll * jax.lax.stop_gradient(jnp.exp(beta * log_var))
    return jnp.sum(nll * m) / jnp.maximum(jnp.sum(m), 1.0)


def laplace_nll(
    mean: jax.Array,
    log_var: jax.Array,
    target: jax.Array,
    mask: jax.Array,
    *,
    beta: float = 0.0,
) -> jax.Array:
    """Masked heteroscedastic Laplace NLL of ``target``, parameterised by its variance.

    A Laplace density with scale b has variance 2 b^2, so ``log b = (log_var - log 2) / 2``.

    Args:
      mean: float32 (...,) predicted inverse depth (the Laplace location), 1/m.
      log_var: float32 (...,) log of the predicted variance, log(1/m^2).
      target: float32 (...,) target inverse depth, 1/m.
      mask: bool or float (...,) 1 where the target is valid.
      beta: weight exponent as in :func:`gaussian_nll` (0 = the plain NLL).

    Returns:
      float32 scalar: ``sum(mask * nll * w) / max(sum(mask), 1)`` with
      ``nll = log(2 b) + |mean - target| / b`` and ``w = stop_gradient(exp(log_var)) ** beta``.
    """
    m = mask.astype(jnp.float32)
    log_b = 0.5 * (log_var - math.log(2.0))
    nll = math.log(2.0) + log_b + jnp.abs(mean - target) * jnp.exp(-log_b)
    if beta:
        nll = nll * jax.lax.stop_gradient(jnp.exp(beta * log_var))
    return jnp.sum(nll * m) / jnp.maximum(jnp.sum(m), 1.0)


LIKELIHOODS = {"gaussian": gaussian_nll, "laplace": laplace_nll}


def augment_batch(key: jax.Array, rgb: jax.Array, target: jax.Array, mask: jax.Array):
    """Random horizontal flips (depth is mirror-invariant) and a global gain in [0.8, 1.25].

    Args:
      rgb: float32 (B, h, w, 3); target: float32 (B, h, w); mask: bool (B, h, w).

    Returns:
      The augmented ``(rgb, target, mask)``.
    """
    kf, kg = jax.random.split(key)
    b = rgb.shape[0]
    flip = jax.random.bernoulli(kf, 0.5, (b,))
    rgb = jnp.where(flip[:, None, None, None], rgb[:, :, ::-1], rgb)
    target = jnp.where(flip[:, None, None], target[:, :, ::-1], target)
    mask = jnp.where(flip[:, None, None], mask[:, :, ::-1], mask)
    gain = jnp.exp(jax.random.uniform(kg, (b, 1, 1, 1), minval=-0.223, maxval=0.223))
    return jnp.clip(rgb * gain, 0.0, 1.0), target, mask


def make_loss_fn(
    model: nn.Module,
    *,
    batch_size: int,
    beta: float,
    augment: bool,
    likelihood: str = "gaussian",
):
    """``loss_fn(params, data, key, *, train) -> (loss, metrics)`` over a random minibatch.

    ``likelihood`` is ``"gaussian"`` (:func:`gaussian_nll`) or ``"laplace"``
    (:func:`laplace_nll`); ``metrics`` holds the plain (beta = 0) NLL and the MAE (1/m).

    ``data`` is the whole training set on the device, ``(rgb float32 (M, h, w, 3), target
    float32 (M, h, w) 1/m, mask bool (M, h, w))``; each call draws ``batch_size`` frames (with
    replacement) from ``key``, so a train step moves no data from the host.
    """

    if likelihood not in LIKELIHOODS:
        raise ValueError(f"likelihood must be one of {sorted(LIKELIHOODS)}, got {likelihood!r}")
    nll_fn = LIKELIHOODS[likelihood]

    def loss_fn(params, data, key, *, train: bool):
        rgb, target, mask = data
        ki, ka = jax.random.split(key)
        idx = jax.random.randint(ki, (batch_size,), 0, rgb.shape[0])
        x, y, m = rgb[idx], target[idx], mask[idx]
        if augment and train:
            x, y, m = augment_batch(ka, x, y, m)
        (mean, log_var), _ = model.apply({"params": params}, x, train=train)
        loss = nll_fn(mean, log_var, y, m, beta=beta)
        mf = m.astype(jnp.float32)
        cnt = jnp.maximum(jnp.sum(mf), 1.0)
        metrics = {
            "nll": nll_fn(mean, log_var, y, m),
            "mae": jnp.sum(jnp.abs(mean - y) * mf) / cnt,
        }
        return loss, metrics

    return loss_fn


def make_optimizer(
    *, learning_rate: float, steps: int, weight_decay: float, warmup: int = 20
) -> optax.GradientTransformation:
    """AdamW with linear warm-up and cosine decay to 5% of ``learning_rate``, grads clipped to 1."""
    sched = optax.warmup_cosine_decay_schedule(
        0.0, learning_rate, min(warmup, max(steps // 4, 1)), max(steps, 2), learning_rate * 0.05
    )
    return optax.chain(
        optax.clip_by_global_norm(1.0), optax.adamw(sched, weight_decay=weight_decay)
    )


def predict(model: nn.Module, params: Any, rgb: jax.Array) -> tuple[jax.Array, jax.Array]:
    """``(mean (N, h, w) 1/m, var (N, h, w) 1/m^2)`` of ``rgb`` float32 (N, h, w, 3)."""
    (mean, log_var), _ = model.apply({"params": params}, rgb, train=False)
    return mean, jnp.exp(log_var)
