"""Composed jitted steps: perception, planning, targets, network and regressor in one function.

:func:`make_eval_step` returns ``eval_step(params, batch) -> dict`` that, for a batch of frame
windows and without any cache, runs in one jitted function:

1. the batched direct VO alignment of each current frame to its reference frame with the
   reference's semi-dense inverse depth (:func:`introspect_jax.vo.tracking.align_batch`);
2. the reference map carried into the current frame with the aligned pose
   (:func:`introspect_jax.vo.mapping.project_map`): the VO's inverse depth and variance there;
3. the planner's collision labels of the 78 trajectories from that depth and from the stereo
   depth (:func:`introspect_jax.planning.collision.label_depth`), the target f = 1 - y, the
   inverse-depth error and the confidence baseline (mean variance);
4. the two-stack network on the frame and flow stack, and the VO's hinge regressor on fc8.

``params`` is ``{"net": network parameters, "regressors": {system: regressor}}`` as saved in
``introspector.msgpack``. The train step composes network, regressor and losses likewise: it is
:func:`introspect_jax.train.steps.make_train_step` over
:func:`introspect_jax.introspection.model.make_loss_fn` (``joint=True``).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from introspect_jax.geometry.depth import safe_inverse
from introspect_jax.introspection.metrics import confidence_baseline
from introspect_jax.introspection.targets import idepth_error, trajectory_agreement
from introspect_jax.models import regressor as hinge
from introspect_jax.planning.collision import CollisionConfig, label_depth
from introspect_jax.vo.mapping import DepthMap, project_map
from introspect_jax.vo.tracking import AlignConfig, align_batch

BATCH_KEYS = (
    "image_ref",
    "idepth_ref",
    "idepth_var_ref",
    "image_cur",
    "stereo_depth",
    "frame",
    "flow",
)


def make_eval_step(
    forward,
    K,
    paths,
    *,
    system: str = "vo",
    align: AlignConfig | None = None,
    collision: CollisionConfig | None = None,
    min_pixels: int = 1,
):
    """Builds the jitted ``eval_step(params, batch)``.

    Args:
      forward: :func:`introspect_jax.introspection.model.make_forward`'s function.
      K: (3, 3) intrinsics of the grey images.
      paths: (T, S, 3) trajectory library.
      system: whose regressor scores the frames (the VO here).
    Batch (B windows; grey images at the camera's size, network inputs at S x S):
      ``image_ref``, ``image_cur``: float32 (B, H, W) in [0, 1]; ``idepth_ref``,
      ``idepth_var_ref``: float32 (B, H, W) reference map (1/m, 1/m^2, 0 where unknown);
      ``stereo_depth``: float32 (B, H, W) metres of the current frame; ``frame`` uint8
      (B, S, S, 3); ``flow`` uint8 (B, S, S, 2L); optional ``T_init`` (B, 4, 4).
    Returns:
      dict of (B,) arrays: ``score`` in [0, 1], ``failure`` (the target 1 - y), ``error``
      (1/m, NaN below ``min_pixels``), ``confidence`` (1/m^2), ``converged``; and
      ``T_cur_ref`` (B, 4, 4), ``idepth`` (B, H, W) the VO map in the current frame.
    """
    align = align or AlignConfig()
    collision = collision or CollisionConfig()
    K = jnp.asarray(K, jnp.float32)
    paths = jnp.asarray(paths, jnp.float32)

    def carry(img_ref, idep, var, T, img_cur):
        valid = idep > 0
        dmap = DepthMap(img_ref, idep, jnp.where(valid, var, 0.0), valid, valid.astype(jnp.float32))
        return project_map(dmap, T, K, img_cur)

    def labels(idepth):
        ok = idepth > 0
        depth = safe_inverse(idepth, ok)
        return label_depth(depth, K, paths, cfg=collision)

    @jax.jit
    def eval_step(params, batch):
        missing = [k for k in BATCH_KEYS if k not in batch]
        if missing:
            raise KeyError(f"eval_step: the batch lacks {missing}")
        res = align_batch(
            batch["image_ref"],
            batch["idepth_ref"],
            batch["image_cur"],
            K,
            idepth_vars_ref=batch["idepth_var_ref"],
            T_init=batch.get("T_init"),
            config=align,
        )
        cur = jax.vmap(carry)(
            batch["image_ref"],
            batch["idepth_ref"],
            batch["idepth_var_ref"],
            res.T_cur_ref,
            batch["image_cur"],
        )
        lp = jax.vmap(labels)(cur.idepth)
        ls = jax.vmap(lambda d: label_depth(d, K, paths, cfg=collision))(batch["stereo_depth"])
        failure = 1.0 - trajectory_agreement(lp, ls)
        err, _ = idepth_error(cur.idepth, batch["stereo_depth"], min_pixels=min_pixels)
        conf = confidence_baseline(cur.var, cur.valid)
        _, fc8 = forward(params["net"], batch, None, False)
        score = hinge.predict(params["regressors"][system], fc8)
        return {
            "score": score,
            "failure": failure,
            "error": err,
            "confidence": conf,
            "converged": res.converged,
            "T_cur_ref": res.T_cur_ref,
            "idepth": cur.idepth,
        }

    return eval_step


def window_batch(sequence, frames, ref_offset: int, idepth_ref, var_ref, net_inputs) -> dict:
    """Host-side helper: the eval batch of frames ``frames`` of a sequence, each aligned to the
    frame ``ref_offset`` earlier whose map is ``idepth_ref[k]``/``var_ref[k]``; ``net_inputs``
    is a list of :class:`~introspect_jax.introspection.dataset.FrameReader` items."""
    grey = lambda i: np.asarray(sequence.grey(i), np.float32)
    return {
        "image_ref": np.stack([grey(i - ref_offset) for i in frames]),
        "idepth_ref": np.asarray(idepth_ref, np.float32),
        "idepth_var_ref": np.asarray(var_ref, np.float32),
        "image_cur": np.stack([grey(i) for i in frames]),
        "stereo_depth": np.stack(
            [np.asarray(sequence.stereo_depth(i), np.float32) for i in frames]
        ),
        "frame": np.stack([x["frame"] for x in net_inputs]),
        "flow": np.stack([x["flow"] for x in net_inputs]),
    }
