"""The introspection model's head: a linear regressor with the hinge (epsilon-insensitive) loss.

The paper regresses a per-frame failure score from the network's fc8 features with a linear
SVR. Here the same model is a differentiable JAX function, so it can be fitted on frozen
features *or* trained jointly with the network.

Data contract:

* ``features``: float32 (N, d), the network's fc8 features (any units; see ``standardize``).
* ``targets``: float32 (N,), the failure target, higher = the perception served the task
  worse (e.g. ``1 - y`` with the paper's trajectory agreement ``y``, in [0, 1], or an
  inverse-depth error in 1/m).
* ``params``: the pytree ``{"w": (d,), "b": ()}``; the raw prediction is ``x . w + b`` in the
  targets' units.

Objective (scikit-learn ``LinearSVR(loss="epsilon_insensitive")``, i.e. liblinear solver 13):

    0.5 ||w||^2 + 0.5 (b / s)^2 + C sum_i max(0, |y_i - (w . x_i + b)| - epsilon)

liblinear fits the intercept by appending a constant feature ``s = intercept_scaling`` to
every ``x_i`` and penalising its weight ``b / s`` like the others, so **the intercept is
regularised** with weight ``1 / s^2``; ``intercept_scaling=1.0`` (sklearn's default) is the
default here too, and ``intercept_scaling=None`` drops the ``0.5 (b / s)^2`` term (the
textbook SVR with a free intercept).

Entry points: :func:`hinge_loss` / :func:`svr_objective` (losses, for joint training),
:func:`fit_hinge_regressor` (frozen features; :func:`fit_params` is its pure, vmappable core),
:func:`from_params` (wrap jointly trained params), :func:`predict` / :func:`predict_raw`, and
:func:`to_state` / :func:`from_state` for storage. The fitted :class:`HingeRegressor` maps the
raw value to a failure score in [0, 1] (higher = more likely to fail), see :func:`score_map`;
:func:`calibrate` replaces that map by an isotonic fit of a failure event on held-out raw
values (:func:`isotonic_knots`), so the score reads as that event's probability.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax.typing import ArrayLike

Params = dict[str, jax.Array]

SCORE_MAPS = ("cdf", "clip", "calibrated")
# Weight of the raw values' ranking in the "calibrated" map (the isotonic fit gets 1 - it).
CALIBRATION_TIE_BREAK = 1e-3
_HIGHEST = jax.lax.Precision.HIGHEST


# --------------------------------------------------------------------------------------------
# Shapes and the linear model.


def _float(x: ArrayLike) -> jax.Array:
    """``x`` as a floating jax array (float32 for ints; float64 stays float64 under x64)."""
    x = jnp.asarray(x)
    return x if jnp.issubdtype(x.dtype, jnp.floating) else x.astype(jnp.float32)


def _check_params(params: Any) -> tuple[jax.Array, jax.Array]:
    try:
        w, b = params["w"], params["b"]
    except (KeyError, TypeError) as e:
        raise ValueError(f"params must be a dict {{'w': (d,), 'b': ()}}, got {params!r}") from e
    w, b = _float(w), _float(b)
    if w.ndim != 1 or b.ndim != 0:
        raise ValueError(
            f"params must have w of shape (d,) and b of shape (), got w {w.shape} b {b.shape}"
        )
    return w, b


def _check_features(features: jax.Array, d: int, *, name: str = "features") -> None:
    if features.ndim < 1 or features.shape[-1] != d:
        raise ValueError(
            f"{name} must have shape (..., {d}) (the regressor's feature dimension d={d}), "
            f"got shape {features.shape}"
        )


def _check_data(features: jax.Array, targets: jax.Array, d: int) -> None:
    if features.ndim != 2:
        raise ValueError(f"features must have shape (N, d), got {features.shape}")
    _check_features(features, d)
    if targets.shape != features.shape[:1]:
        raise ValueError(
            f"targets must have shape (N,) = ({features.shape[0]},) to match features "
            f"{features.shape}, got {targets.shape}"
        )


def init_params(d: int, *, dtype: Any = jnp.float32) -> Params:
    """Zero parameters ``{"w": (d,), "b": ()}`` for a ``d``-dimensional feature vector."""
    return {"w": jnp.zeros((d,), dtype), "b": jnp.zeros((), dtype)}


def linear(params: Params, features: ArrayLike) -> jax.Array:
    """The raw linear model ``x . w + b``.

    Args:
      params: ``{"w": float (d,), "b": float ()}``.
      features: float (..., d).
    Returns:
      float (...), in the targets' units.
    """
    w, b = _check_params(params)
    x = _float(features)
    _check_features(x, w.shape[0])
    return jnp.matmul(x, w, precision=_HIGHEST) + b


# --------------------------------------------------------------------------------------------
# Losses.


def epsilon_insensitive(
    residual: ArrayLike, *, epsilon: float, smoothing: float = 0.0
) -> jax.Array:
    """``max(0, |r| - epsilon)`` per element, optionally Huber-smoothed at the kink.

    With ``u = |r| - epsilon`` and ``m = smoothing``: 0 for ``u <= 0``, ``u^2 / (2 m)`` for
    ``0 < u < m`` and ``u - m / 2`` beyond (C^1; it lies below the exact loss by at most
    ``m / 2``). ``smoothing = 0`` is the exact loss.

    Gradient at the kinks: at ``|r| = epsilon`` (and at ``r = 0`` when ``epsilon = 0``) the
    gradient is 0, the inside-the-tube one-sided derivative, which is a valid subgradient
    (``0`` lies in ``[0, 1]``); elsewhere it is ``sign(r)`` outside the tube and 0 inside.

    Args:
      residual: float (...), ``y - prediction`` in the targets' units.
      epsilon: tube half-width, targets' units, >= 0.
      smoothing: Huber width ``m``, targets' units, >= 0.
    Returns:
      float (...), targets' units.
    """
    r = _float(residual)
    u = jnp.abs(r) - epsilon
    m = jnp.asarray(smoothing, r.dtype)
    quad = u * u / (2.0 * jnp.where(m > 0, m, 1.0))
    smooth = jnp.where(u < m, quad, u - 0.5 * m)
    return jnp.where(u > 0, smooth, 0.0)


def _masked(targets: jax.Array, mask: ArrayLike | None) -> jax.Array:
    if mask is None:
        return jnp.ones(targets.shape, targets.dtype)
    m = jnp.asarray(mask)
    if m.shape != targets.shape:
        raise ValueError(f"mask must have the targets' shape {targets.shape}, got {m.shape}")
    return m.astype(targets.dtype)


def _regulariser(w: jax.Array, b: jax.Array, intercept_scaling: float | None) -> jax.Array:
    reg = 0.5 * jnp.sum(w * w)
    if intercept_scaling is not None:
        reg = reg + 0.5 * (b / intercept_scaling) ** 2
    return reg


def svr_objective(
    params: Params,
    features: ArrayLike,
    targets: ArrayLike,
    *,
    C: float,
    epsilon: float,
    intercept_scaling: float | None = 1.0,
    mask: ArrayLike | None = None,
) -> jax.Array:
    """scikit-learn ``LinearSVR``'s primal objective (loss="epsilon_insensitive").

    ``0.5 ||w||^2 + 0.5 (b / s)^2 + C sum_i max(0, |y_i - (w . x_i + b)| - epsilon)`` with
    ``s = intercept_scaling`` (liblinear's regularised intercept; ``None`` drops the term).

    Args:
      params: ``{"w": float (d,), "b": float ()}``.
      features: float (N, d).
      targets: float (N,), targets' units.
      C: weight of the data term, > 0.
      epsilon: tube half-width, targets' units.
      intercept_scaling: liblinear's ``s``; ``None`` = unpenalised intercept.
      mask: optional bool/float (N,), frames to include (others contribute nothing).
    Returns:
      float (), the objective.
    """
    w, b = _check_params(params)
    x, y = _float(features), _float(targets)
    _check_data(x, y, w.shape[0])
    keep = _masked(y, mask)
    r = y - (jnp.matmul(x, w, precision=_HIGHEST) + b)
    data = jnp.sum(keep * epsilon_insensitive(r, epsilon=epsilon))
    return _regulariser(w, b, intercept_scaling) + C * data


def hinge_loss(
    params: Params,
    features: ArrayLike,
    targets: ArrayLike,
    *,
    C: float,
    epsilon: float,
    intercept_scaling: float | None = 1.0,
    smoothing: float = 0.0,
    mask: ArrayLike | None = None,
) -> jax.Array:
    """The mean-normalised SVR objective, ``svr_objective / (C N)``, for use inside a loss.

    ``mean_i max(0, |y_i - (w . x_i + b)| - epsilon) + (0.5 ||w||^2 + 0.5 (b/s)^2) / (C N)``:
    the per-frame hinge plus the regulariser spread over the N frames of the batch (with a
    ``mask``, N is the number of frames kept). It has the same minimiser as
    :func:`svr_objective`, is differentiable w.r.t. params *and* features (subgradient 0 at
    the kink, see :func:`epsilon_insensitive`), and is jit/vmap/grad friendly, so it can be a
    term of the network's loss in a jointly trained step. Note that on minibatches the
    regulariser's weight ``1 / (C N)`` follows the batch size.

    Args:
      params: ``{"w": float (d,), "b": float ()}``.
      features: float (N, d).
      targets: float (N,), targets' units.
      C: data-term weight of the SVR objective, > 0.
      epsilon: tube half-width, targets' units.
      intercept_scaling: liblinear's ``s``; ``None`` = unpenalised intercept.
      smoothing: Huber width of the hinge at its kink, targets' units (0 = exact).
      mask: optional bool/float (N,), frames to include.
    Returns:
      float (), targets' units.
    """
    w, b = _check_params(params)
    x, y = _float(features), _float(targets)
    _check_data(x, y, w.shape[0])
    keep = _masked(y, mask)
    n = jnp.maximum(jnp.sum(keep), 1.0)
    r = y - (jnp.matmul(x, w, precision=_HIGHEST) + b)
    data = jnp.sum(keep * epsilon_insensitive(r, epsilon=epsilon, smoothing=smoothing)) / n
    return data + _regulariser(w, b, intercept_scaling) / (C * n)


# Jitted once for the host-side fit (C, epsilon traced; intercept_scaling=None is an empty pytree).
_svr_objective_jit = jax.jit(svr_objective)
_linear_jit = jax.jit(linear)

# --------------------------------------------------------------------------------------------
# Fitting.


@functools.partial(
    jax.jit, static_argnames=("steps", "refine_steps", "refine_stages", "penalise_intercept")
)
def _fit_core(
    x,
    y,
    C,
    epsilon,
    s,
    learning_rate,
    smoothing_final,
    *,
    steps,
    refine_steps,
    refine_stages,
    penalise_intercept,
):
    """Adam then staged L-BFGS on the smoothed :func:`hinge_loss` (continuation in the smoothing).

    Optimises preconditioned coordinates ``(z, c)``: ``w = sy z / sx``, ``b = my + sy c - w.mx``
    (``mx, sx``: feature means/stds, ``my, sy``: target mean/std), so the step sizes do not
    depend on the features' or targets' scale; the loss itself is the objective in ``(w, b)``.
    """
    d = x.shape[1]
    mx = jnp.mean(x, axis=0)
    sx = jnp.std(x, axis=0)
    sx = jnp.where(sx > 0, sx, 1.0)
    my = jnp.mean(y)
    sy = jnp.std(y)
    sy = jnp.where(sy > 0, sy, 1.0)
    scale_s = s if penalise_intercept else None
    mu0 = sy + epsilon  # initial smoothing, targets' units: about the residuals' scale
    # Adam ends at mu0 * mu_mid; the L-BFGS stages go on geometrically to mu0 * smoothing_final.
    mu_mid = jnp.sqrt(smoothing_final) if refine_steps > 0 else smoothing_final

    def to_params(q):
        w = sy * q["z"] / sx
        b = my + sy * q["c"] - jnp.matmul(w, mx, precision=_HIGHEST)
        return {"w": w, "b": b}

    def loss(q, mu):
        return hinge_loss(
            to_params(q), x, y, C=C, epsilon=epsilon, intercept_scaling=scale_s, smoothing=mu
        )

    def exact(q):
        return hinge_loss(to_params(q), x, y, C=C, epsilon=epsilon, intercept_scaling=scale_s)

    def keep_better(best, q):  # (q, f) of the lower exact objective; non-finite never wins
        f = exact(q)
        better = jnp.isfinite(f) & (f < best[1])
        return jax.tree_util.tree_map(lambda a, b: jnp.where(better, b, a), best, (q, f))

    q = {"z": jnp.zeros((d,), x.dtype), "c": jnp.median((y - my) / sy)}
    best = (q, exact(q))

    adam = optax.adam(optax.cosine_decay_schedule(learning_rate, max(steps, 1), alpha=1e-2))

    def adam_step(carry, i):
        q, st = carry
        mu = mu0 * mu_mid ** (i / max(steps - 1, 1))
        upd, st = adam.update(jax.grad(loss)(q, mu), st, q)
        return (optax.apply_updates(q, upd), st), None

    if steps > 0:
        (q, _), _ = jax.lax.scan(adam_step, (q, adam.init(q)), jnp.arange(steps))
        best = keep_better(best, q)

    if refine_steps > 0:
        lbfgs = optax.lbfgs(memory_size=10)
        per_stage = max(refine_steps // refine_stages, 1)

        def lbfgs_step(carry, _, mu):
            q, st = carry
            f = functools.partial(loss, mu=mu)
            v, g = jax.value_and_grad(f)(q)
            upd, st = lbfgs.update(g, st, q, value=v, grad=g, value_fn=f)
            return (optax.apply_updates(q, upd), st), None

        def stage(carry, k):  # fixed smoothing per stage, fresh L-BFGS memory
            q, best = carry
            t = (k + 1) / refine_stages
            mu = mu0 * mu_mid * (smoothing_final / mu_mid) ** t
            (q, _), _ = jax.lax.scan(
                functools.partial(lbfgs_step, mu=mu), (q, lbfgs.init(q)), None, length=per_stage
            )
            return (q, keep_better(best, q)), None

        (q, best), _ = jax.lax.scan(stage, (q, best), jnp.arange(refine_stages))
    return to_params(best[0])


def fit_params(
    features: ArrayLike,
    targets: ArrayLike,
    *,
    C: float = 1.0,
    epsilon: float = 0.1,
    intercept_scaling: float | None = 1.0,
    steps: int = 1000,
    refine_steps: int = 2000,
    refine_stages: int = 8,
    learning_rate: float = 0.05,
    smoothing_final: float = 1e-4,
) -> Params:
    """Minimise :func:`svr_objective` on ``(features, targets)``: a pure, jittable, vmappable fit.

    Full-batch gradient descent with optax on :func:`hinge_loss` (same minimiser), with the
    hinge Huber-smoothed and the smoothing shrunk geometrically (continuation) from
    ``mu0 = std(y) + epsilon`` to ``smoothing_final * mu0``:

    1. ``steps`` Adam steps (cosine-decayed learning rate) from ``w = 0``, ``b = median(y)``,
       the smoothing going from ``mu0`` to ``sqrt(smoothing_final) * mu0``;
    2. ``refine_steps`` L-BFGS steps (``optax.lbfgs``, zoom line search) in ``refine_stages``
       stages of fixed smoothing, each with fresh curvature memory, the smoothing going on
       geometrically to ``smoothing_final * mu0``.

    The result is the iterate (end of Adam or of a stage) with the lowest *exact* objective.
    The smoothed loss lies below the exact one by at most ``mu / 2`` per frame. Parameters are
    optimised in coordinates scaled by the feature and target standard deviations, so the
    learning rate does not depend on their units. The problem is convex: no randomness.
    Measured against scikit-learn's liblinear on random problems (N = 50..1000, d = 20..400,
    C = 0.01..100) the objective comes within 0.3 %; the hardest regime is d >~ N with large
    C (nearly every frame on the tube's edge), where more ``refine_steps`` help.
    No NaN check here (it may run under jit/vmap): :func:`fit_hinge_regressor` validates.

    Args:
      features: float32 (N, d).
      targets: float32 (N,), targets' units.
      C, epsilon, intercept_scaling: as in :func:`svr_objective`.
      steps: Adam steps (static, >= 0).
      refine_steps: L-BFGS steps after Adam (static, >= 0; 0 = Adam only, ending at
        ``smoothing_final``).
      refine_stages: number of L-BFGS stages (static, >= 1).
      learning_rate: Adam's peak learning rate, in the scaled coordinates (target standard
        deviations per feature standard deviation).
      smoothing_final: final smoothing relative to ``mu0``, in (0, 1].
    Returns:
      ``{"w": float32 (d,), "b": float32 ()}``.
    """
    x, y = _float(features), _float(targets)
    if x.ndim != 2:
        raise ValueError(f"features must have shape (N, d), got {x.shape}")
    _check_data(x, y, x.shape[1])
    if steps < 0 or refine_steps < 0 or steps + refine_steps < 1:
        raise ValueError(
            f"need steps, refine_steps >= 0 and at least one step, got {steps}, {refine_steps}"
        )
    if refine_stages < 1 or (refine_steps > 0 and refine_steps < refine_stages):
        raise ValueError(
            f"need 1 <= refine_stages <= refine_steps, got {refine_stages}, {refine_steps}"
        )
    if not 0 < smoothing_final <= 1:
        raise ValueError(f"smoothing_final must be in (0, 1], got {smoothing_final}")
    dt = x.dtype
    s = 1.0 if intercept_scaling is None else intercept_scaling
    return _fit_core(
        x,
        y.astype(dt),
        jnp.asarray(C, dt),
        jnp.asarray(epsilon, dt),
        jnp.asarray(s, dt),
        jnp.asarray(learning_rate, dt),
        jnp.asarray(smoothing_final, dt),
        steps=steps,
        refine_steps=refine_steps,
        refine_stages=refine_stages,
        penalise_intercept=intercept_scaling is not None,
    )


# --------------------------------------------------------------------------------------------
# The fitted model and its score map.


@functools.partial(
    jax.tree_util.register_dataclass,
    data_fields=["params", "mean", "scale", "knots", "levels", "tail", "objective"],
    meta_fields=["score_map"],
)
@dataclasses.dataclass(frozen=True)
class HingeRegressor:
    """A fitted hinge regressor (a pytree; ``score_map`` is static).

    Attributes:
      params: ``{"w": float32 (d,), "b": float32 ()}`` on standardised features.
      mean: float32 (d,), feature mean subtracted before the linear model (zeros when not
        standardised), features' units.
      scale: float32 (d,), feature divisor (ones when not standardised; 1 for constant
        features).
      knots: float32 (K,), strictly increasing quantiles of the raw predictions on the
        training frames; the "cdf" score map's breakpoints ((0,) when built by
        :func:`from_params` without training features).
      levels: float32 (K,), the "cdf" map's values at the knots, :func:`cdf_levels`.
      tail: float32 (), length scale of the "cdf" map's exponential tails, targets' units
        (NaN without training features).
      objective: float32 (), the :func:`svr_objective` reached on the (standardised) training
        features.
      score_map: ``"cdf"`` or ``"clip"``, see :func:`predict`.
    """

    params: Params
    mean: jax.Array
    scale: jax.Array
    knots: jax.Array
    levels: jax.Array
    tail: jax.Array
    objective: jax.Array
    score_map: str = "cdf"


def cdf_levels(num_knots: int, num_train: int) -> np.ndarray:
    """The "cdf" map's values at its knots: float64 (K,) from ``tau`` to ``1 - tau``, ``tau = 1/(2N)``."""
    tau = 0.5 / max(num_train, 1)
    return tau + (1.0 - 2.0 * tau) * np.linspace(0.0, 1.0, num_knots)


def _fit_knots(raw: np.ndarray, num_knots: int) -> tuple[np.ndarray, float]:
    q = np.quantile(raw.astype(np.float64), np.linspace(0.0, 1.0, num_knots))
    span = float(q[-1] - q[0])
    # Strictly increasing knots (ties among the predictions would make flat steps).
    delta = 1e-6 * (np.max(np.abs(q)) + span) + 1e-12
    q = q + delta * np.arange(num_knots)
    q32 = q.astype(np.float32)
    q32 = np.maximum.accumulate(q32)
    for k in range(1, num_knots):  # float32 rounding could still tie two knots
        if q32[k] <= q32[k - 1]:
            q32[k] = np.nextafter(q32[k - 1], np.float32(np.inf))
    tail = max(span / max(num_knots - 1, 1), float(delta), 1e-6)
    return q32, tail


def from_params(
    params: Params,
    train_features: ArrayLike | None = None,
    *,
    mean: ArrayLike | None = None,
    scale: ArrayLike | None = None,
    score_map: str | None = None,
    num_knots: int = 33,
    objective: ArrayLike = float("nan"),
) -> HingeRegressor:
    """Wrap ``params`` (e.g. trained jointly with the network) into a :class:`HingeRegressor`.

    With ``train_features`` the "cdf" score map is fitted on their raw predictions (host-side);
    without, the map is "clip" (joint training regresses failure scores in [0, 1]) and the
    knots/levels are empty (0,) arrays; that case is pure jnp and works under jit.

    Args:
      params: ``{"w": (d,), "b": ()}`` acting on ``(x - mean) / scale``.
      train_features: optional float32 (N, d) raw (unstandardised) training features.
      mean, scale: float32 (d,) feature standardisation (default: none).
      score_map: ``"cdf"`` or ``"clip"``; default "cdf" with ``train_features``, else "clip".
      num_knots: number of quantile knots of the "cdf" map, >= 2.
      objective: the training objective to record, float ().
    Returns:
      The :class:`HingeRegressor`.
    """
    if score_map is None:
        score_map = "clip" if train_features is None else "cdf"
    if score_map not in SCORE_MAPS:
        raise ValueError(f"score_map must be one of {SCORE_MAPS}, got {score_map!r}")
    if score_map == "cdf" and train_features is None:
        raise ValueError('score_map="cdf" is fitted on training predictions: pass train_features')
    if num_knots < 2:
        raise ValueError(f"num_knots must be >= 2, got {num_knots}")
    w, b = _check_params(params)
    d = w.shape[0]
    mean_ = jnp.zeros((d,), jnp.float32) if mean is None else jnp.asarray(mean, jnp.float32)
    scale_ = jnp.ones((d,), jnp.float32) if scale is None else jnp.asarray(scale, jnp.float32)
    if mean_.shape != (d,) or scale_.shape != (d,):
        raise ValueError(
            f"mean and scale must have shape ({d},), got {mean_.shape}, {scale_.shape}"
        )
    params32 = {"w": w.astype(jnp.float32), "b": b.astype(jnp.float32)}
    if train_features is None:
        knots = levels = jnp.zeros((0,), jnp.float32)
        tail = jnp.asarray(jnp.nan, jnp.float32)
    else:
        x = np.asarray(train_features, np.float32)
        if x.ndim != 2 or x.shape[0] < 1:
            raise ValueError(f"train_features must have shape (N, d) with N >= 1, got {x.shape}")
        _check_features(x, d, name="train_features")
        xs = (jnp.asarray(x) - mean_[None, :]) / scale_[None, :]
        k32, t = _fit_knots(np.asarray(_linear_jit(params32, xs)), num_knots)
        knots = jnp.asarray(k32)
        levels = jnp.asarray(cdf_levels(num_knots, x.shape[0]), jnp.float32)
        tail = jnp.asarray(t, jnp.float32)
    return HingeRegressor(
        params=params32,
        mean=mean_,
        scale=scale_,
        knots=knots,
        levels=levels,
        tail=tail,
        objective=jnp.asarray(objective, jnp.float32),
        score_map=score_map,
    )


def to_state(model: HingeRegressor) -> dict[str, Any]:
    """A plain nested dict of NumPy arrays (and the map's name) for msgpack/JSON-like storage."""
    arrays = {
        f.name: np.asarray(getattr(model, f.name))
        for f in dataclasses.fields(model)
        if f.name not in ("params", "score_map")
    }
    params = {k: np.asarray(v) for k, v in model.params.items()}
    return {"params": params, **arrays, "score_map": model.score_map}


def from_state(state: Any) -> HingeRegressor:
    """Inverse of :func:`to_state`; a bare ``{"w", "b"}`` dict is taken as :func:`from_params`."""
    if isinstance(state, HingeRegressor):
        return state
    if not isinstance(state, dict):
        raise ValueError(f"regressor state must be a dict, got {type(state).__name__}")
    if "w" in state and "b" in state and "params" not in state:
        return from_params(state)
    need = {"params", "mean", "scale", "knots", "levels", "tail", "objective", "score_map"}
    missing = need - set(state)
    if missing:
        raise ValueError(f"regressor state lacks {sorted(missing)}")
    sm = state["score_map"]
    sm = sm.decode() if isinstance(sm, bytes) else str(sm)
    if sm not in SCORE_MAPS:
        raise ValueError(f"score_map must be one of {SCORE_MAPS}, got {sm!r}")
    w, b = _check_params(state["params"])
    f32 = lambda k: jnp.asarray(state[k], jnp.float32)
    return HingeRegressor(
        params={"w": w.astype(jnp.float32), "b": b.astype(jnp.float32)},
        mean=f32("mean"),
        scale=f32("scale"),
        knots=f32("knots"),
        levels=f32("levels"),
        tail=f32("tail"),
        objective=f32("objective"),
        score_map=sm,
    )


def fit_hinge_regressor(
    features: ArrayLike,
    targets: ArrayLike,
    *,
    C: float = 1.0,
    epsilon: float = 0.1,
    intercept_scaling: float | None = 1.0,
    standardize: bool = True,
    score_map: str = "cdf",
    num_knots: int = 33,
    steps: int = 1000,
    refine_steps: int = 2000,
    refine_stages: int = 8,
    learning_rate: float = 0.05,
    smoothing_final: float = 1e-4,
) -> HingeRegressor:
    """Fit the hinge regressor on frozen features (the paper's linear SVR), by gradient descent.

    Minimises :func:`svr_objective` with :func:`fit_params` (Adam, then staged L-BFGS, on a
    hinge with shrinking smoothing). With ``standardize`` the objective is that of the standardised
    features ``(x - mean) / std`` (constant features get std 1), i.e. the same as sklearn's
    ``LinearSVR`` fitted after a ``StandardScaler``; otherwise that of the raw features.

    Args:
      features: float32 (N, d) training features, finite.
      targets: float32 (N,) failure targets, finite, targets' units.
      C, epsilon, intercept_scaling: as in :func:`svr_objective`.
      standardize: standardise the features first (recorded in the model).
      score_map: ``"cdf"`` or ``"clip"``, see :func:`predict`.
      num_knots: knots of the "cdf" map.
      steps, refine_steps, refine_stages, learning_rate, smoothing_final: see
        :func:`fit_params`.
    Returns:
      The fitted :class:`HingeRegressor`.
    Raises:
      ValueError: on wrong shapes, non-finite features or targets, or bad options.
    """
    x = np.asarray(features, np.float32)
    y = np.asarray(targets, np.float32)
    if x.ndim != 2 or x.shape[0] < 2:
        raise ValueError(f"features must have shape (N, d) with N >= 2, got {x.shape}")
    if y.shape != (x.shape[0],):
        raise ValueError(
            f"targets must have shape ({x.shape[0]},) to match features {x.shape}, got {y.shape}"
        )
    for name, a in (("features", x), ("targets", y)):
        bad = ~np.isfinite(a)
        if bad.any():
            raise ValueError(
                f"{name} has {int(bad.sum())} non-finite (NaN/inf) values; drop those frames first"
            )
    if not C > 0 or not epsilon >= 0:
        raise ValueError(f"need C > 0 and epsilon >= 0, got C={C}, epsilon={epsilon}")
    if intercept_scaling is not None and not intercept_scaling > 0:
        raise ValueError(f"intercept_scaling must be > 0 or None, got {intercept_scaling}")
    if score_map not in SCORE_MAPS:
        raise ValueError(f"score_map must be one of {SCORE_MAPS}, got {score_map!r}")
    if standardize:
        mean = x.mean(axis=0)
        std = x.std(axis=0)
        scale = np.where(std > 0, std, 1.0).astype(np.float32)
    else:
        mean = np.zeros(x.shape[1], np.float32)
        scale = np.ones(x.shape[1], np.float32)
    xs = (x - mean[None, :]) / scale[None, :]
    params = fit_params(
        xs,
        y,
        C=C,
        epsilon=epsilon,
        intercept_scaling=intercept_scaling,
        steps=steps,
        refine_steps=refine_steps,
        refine_stages=refine_stages,
        learning_rate=learning_rate,
        smoothing_final=smoothing_final,
    )
    obj = _svr_objective_jit(
        params, xs, y, C=C, epsilon=epsilon, intercept_scaling=intercept_scaling
    )
    return from_params(
        params,
        x,
        mean=mean,
        scale=scale,
        score_map=score_map,
        num_knots=num_knots,
        objective=obj,
    )


def isotonic_knots(
    x: ArrayLike, y: ArrayLike, weights: ArrayLike | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """The non-decreasing least-squares fit of ``y`` on ``x`` (pool adjacent violators) as
    interpolation knots: ``(knots float64 (K,) strictly increasing, levels float64 (K,))``, the
    thresholds scikit-learn's ``IsotonicRegression`` keeps (``X_thresholds_``,
    ``y_thresholds_``); ``np.interp(x, knots, levels)`` is its ``predict`` with
    ``out_of_bounds="clip"``.

    Args:
      x: float (N,) finite inputs (ties are pooled first, their weighted mean).
      y: float (N,) finite values (e.g. a 0/1 failure event).
      weights: optional float (N,) positive weights.
    """
    x = np.asarray(x, np.float64).reshape(-1)
    y = np.asarray(y, np.float64).reshape(-1)
    w = np.ones_like(x) if weights is None else np.asarray(weights, np.float64).reshape(-1)
    if x.shape != y.shape or w.shape != x.shape or len(x) == 0:
        raise ValueError(
            f"isotonic_knots: x, y, weights must be (N,), N >= 1; got {x.shape}, "
            f"{y.shape}, {w.shape}"
        )
    if not (np.all(np.isfinite(x)) and np.all(np.isfinite(y)) and np.all(w > 0)):
        raise ValueError("isotonic_knots: x and y must be finite and the weights positive")
    order = np.lexsort((y, x))
    x, y, w = x[order], y[order], w[order]
    ux, start = np.unique(x, return_index=True)
    ws = np.add.reduceat(w, start)
    ys = np.add.reduceat(w * y, start) / ws
    # Pool adjacent violators on the unique inputs: a stack of blocks (value, weight, count).
    val, wt, cnt = [], [], []
    for yi, wi in zip(ys, ws, strict=True):
        val.append(yi)
        wt.append(wi)
        cnt.append(1)
        while len(val) > 1 and val[-2] > val[-1]:
            v1, w1, c1 = val.pop(), wt.pop(), cnt.pop()
            val[-1] = (val[-1] * wt[-1] + v1 * w1) / (wt[-1] + w1)
            wt[-1] += w1
            cnt[-1] += c1
    fit = np.repeat(np.asarray(val), cnt)
    keep = np.ones(len(ux), bool)
    if len(ux) > 2:  # scikit-learn's: drop the inner points of flat stretches
        keep[1:-1] = (fit[1:-1] != fit[:-2]) | (fit[1:-1] != fit[2:])
    return ux[keep], fit[keep]


def calibrate(
    model: HingeRegressor, raw: ArrayLike, event: ArrayLike, weights: ArrayLike | None = None
) -> HingeRegressor:
    """``model`` with the ``"calibrated"`` score map: the isotonic fit (:func:`isotonic_knots`)
    of ``event`` (float (N,) in [0, 1], e.g. 1 where a frame failed) on ``raw`` (float (N,),
    the model's raw predictions on *held-out* frames), so that a score is the frequency of the
    event among held-out frames with that raw value, and 0.5 reads "more likely than not"."""
    e = np.asarray(event, np.float64)
    if np.any((e < 0) | (e > 1)):
        raise ValueError("calibrate: event must lie in [0, 1]")
    knots, levels = isotonic_knots(raw, e, weights)
    # The map runs in float32: knots that float32 cannot tell apart are merged (their mean
    # level), so the interpolation never divides by a zero knot spacing.
    k32 = knots.astype(np.float32)
    start = np.flatnonzero(np.concatenate([[True], np.diff(k32) > 0]))
    levels = np.add.reduceat(levels, start) / np.diff(np.append(start, len(k32)))
    return dataclasses.replace(
        model,
        knots=jnp.asarray(k32[start], jnp.float32),
        levels=jnp.asarray(levels, jnp.float32),
        tail=jnp.asarray(jnp.nan, jnp.float32),
        score_map="calibrated",
    )


def _as_model(model: Any) -> HingeRegressor:
    if isinstance(model, HingeRegressor):
        return model
    if isinstance(model, dict) and set(model) == {"w", "b"}:
        return from_params(model)
    raise ValueError(
        f"expected a HingeRegressor or a {{'w', 'b'}} dict, got {type(model).__name__}"
    )


@jax.jit
def predict_raw(model: HingeRegressor, features: ArrayLike) -> jax.Array:
    """The unmapped regression value ``((x - mean) / scale) . w + b``.

    Args:
      model: a fitted :class:`HingeRegressor`, or a bare ``{"w", "b"}`` dict
        (:func:`from_params`: no standardisation, "clip" map).
      features: float32 (..., d) raw features.
    Returns:
      float32 (...), targets' units.
    """
    model = _as_model(model)
    x = _float(features)
    d = model.params["w"].shape[0]
    _check_features(x, d)
    lead = (1,) * (x.ndim - 1)
    xs = (x - model.mean.reshape(lead + (d,))) / model.scale.reshape(lead + (d,))
    return linear(model.params, xs)


@jax.jit
def score_map(model: HingeRegressor, raw: ArrayLike) -> jax.Array:
    """Map raw predictions to failure scores in [0, 1], non-decreasing (higher = more likely to fail).

    * ``"cdf"``: the empirical CDF of the *training* raw predictions, piecewise linear through
      the knots (quantiles) ``knots[k] -> cdf_levels[k]`` (from ``tau = 1/(2N)`` to
      ``1 - tau``), with exponential tails ``tau exp((raw - knots[0]) / tail)`` below and
      ``1 - tau exp(-(raw - knots[-1]) / tail)`` above. It is continuous and strictly increasing
      (up to float32 saturation far in the tails), so it keeps the ranking of the raw values,
      which is all the error-vs-failure-rate curve, AURC and AUROC see; a score of 0.8 reads
      "predicted to fail more than 80 % of the training frames".
    * ``"clip"``: ``clip(raw, 0, 1)``, for targets that are already failure scores in [0, 1]
      (e.g. ``1 - y``): the score keeps the target's meaning but ties beyond 0 and 1.
    * ``"calibrated"``: piecewise linear through ``knots -> levels`` (:func:`calibrate`: an
      isotonic fit of a failure event on held-out raw values), flat beyond the end knots:
      the probability of the event; plus :data:`CALIBRATION_TIE_BREAK` (1e-3) times a
      strictly increasing sigmoid of the raw value (the isotonic fit's weight is 1 minus
      that), so that frames on a flat step of the fit keep the raw values' ranking (an
      isotonic map alone ties them, and a tie group is rejected as a whole by chance).

    Args:
      model: the fitted model (its knots, tail and ``score_map``).
      raw: float (...) raw predictions, targets' units.
    Returns:
      float32 (...) in [0, 1].
    """
    model = _as_model(model)
    r = jnp.asarray(raw, jnp.float32)
    if model.score_map == "clip":
        return jnp.clip(r, 0.0, 1.0)
    if model.score_map == "calibrated":
        iso = jnp.interp(r, model.knots, model.levels)
        span = jnp.maximum(model.knots[-1] - model.knots[0], 1e-6)
        rank = jax.nn.sigmoid(4.0 * (r - 0.5 * (model.knots[0] + model.knots[-1])) / span)
        return jnp.clip((1.0 - CALIBRATION_TIE_BREAK) * iso + CALIBRATION_TIE_BREAK * rank, 0, 1)
    knots, levels = model.knots, model.levels
    tau = levels[0]
    mid = jnp.interp(r, knots, levels)
    lo = tau * jnp.exp(jnp.minimum(r - knots[0], 0.0) / model.tail)
    hi = 1.0 - tau * jnp.exp(-jnp.maximum(r - knots[-1], 0.0) / model.tail)
    out = jnp.where(r < knots[0], lo, jnp.where(r > knots[-1], hi, mid))
    return jnp.clip(out, 0.0, 1.0)


@jax.jit
def predict(model: HingeRegressor, features: ArrayLike) -> jax.Array:
    """Failure scores in [0, 1] (higher = more likely to fail): :func:`score_map` of :func:`predict_raw`.

    Args:
      model: a fitted :class:`HingeRegressor`, or a bare ``{"w", "b"}`` dict ("clip" map).
      features: float32 (..., d) raw features.
    Returns:
      float32 (...) in [0, 1].
    """
    return score_map(model, predict_raw(model, features))
