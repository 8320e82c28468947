"""VO accuracy metrics (host-side NumPy): trajectory alignment (Umeyama), absolute trajectory
error, relative pose error of a pair, and semi-dense inverse-depth error against exact depth."""

from __future__ import annotations

import numpy as np


def umeyama(src: np.ndarray, dst: np.ndarray, *, with_scale: bool = True):
    """Least-squares similarity ``dst ~ s R src + t`` (Umeyama 1991).

    Args:
      src, dst: float (N, 3) corresponding points, N >= 3 (N >= 2 for a pure scale fit).
      with_scale: fit the scale ``s`` (sim(3), monocular VO) or fix it to 1 (SE(3)).

    Returns:
      ``(s, R (3, 3), t (3,))``.
    """
    src = np.asarray(src, np.float64)
    dst = np.asarray(dst, np.float64)
    if src.shape != dst.shape or src.ndim != 2 or src.shape[1] != 3 or len(src) < 2:
        raise ValueError(
            f"umeyama: need two (N, 3) arrays with N >= 2, got {src.shape}, {dst.shape}"
        )
    mu_s, mu_d = src.mean(0), dst.mean(0)
    xs, xd = src - mu_s, dst - mu_d
    cov = xd.T @ xs / len(src)
    U, D, Vt = np.linalg.svd(cov)
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2, 2] = -1
    R = U @ S @ Vt
    var_s = np.mean(np.sum(xs * xs, 1))
    s = float(np.trace(np.diag(D) @ S) / var_s) if with_scale and var_s > 0 else 1.0
    t = mu_d - s * R @ mu_s
    return s, R, t


def ate(T_w_c_est: np.ndarray, T_w_c_gt: np.ndarray, *, align: str = "sim3") -> float:
    """Absolute trajectory error: RMSE of camera positions after alignment, metres.

    Args:
      T_w_c_est, T_w_c_gt: (N, 4, 4) poses; frames with non-finite poses are skipped.
      align: "sim3" (scale, as monocular VO allows), "se3" or "none".
    """
    pe = np.asarray(T_w_c_est, np.float64)[:, :3, 3]
    pg = np.asarray(T_w_c_gt, np.float64)[:, :3, 3]
    ok = np.all(np.isfinite(pe), 1) & np.all(np.isfinite(pg), 1)
    pe, pg = pe[ok], pg[ok]
    if align == "none":
        d = pe - pg
    elif align in ("sim3", "se3"):
        s, R, t = umeyama(pe, pg, with_scale=align == "sim3")
        d = (s * (R @ pe.T)).T + t - pg
    else:
        raise ValueError(f"ate: align must be 'sim3', 'se3' or 'none', got {align!r}")
    return float(np.sqrt(np.mean(np.sum(d * d, 1))))


def pose_error(T_est: np.ndarray, T_true: np.ndarray) -> tuple[float, float]:
    """(rotation error in degrees, translation error in metres) of ``E = T_true^-1 T_est``.

    The angle is ``atan2(sin, cos)`` of ``E``'s rotation block: ``sin`` from its antisymmetric
    part (``R - R^T = 2 sin(angle) [axis]x``), ``cos = (trace - 1) / 2``. Not ``arccos`` of the
    cosine alone: near zero that turns the rounding of a float32 pose (``R`` orthonormal only
    to ~1e-7, which moves the trace by as much) into an angle of ~sqrt(1e-7) rad ~ 0.02 deg,
    a floor that hid every error below it; the antisymmetric part moves by ~1e-7 rad.
    """
    E = np.linalg.inv(np.asarray(T_true, np.float64)) @ np.asarray(T_est, np.float64)
    R = E[:3, :3]
    sin = 0.5 * np.linalg.norm([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    cos = (np.trace(R) - 1.0) / 2.0
    return float(np.degrees(np.arctan2(sin, cos))), float(np.linalg.norm(E[:3, 3]))


def idepth_error(idepth: np.ndarray, depth_gt: np.ndarray) -> tuple[float, float]:
    """Semi-dense map quality against exact depth.

    Args:
      idepth: (..., H, W) estimated inverse depth, 1/m, 0 where unknown.
      depth_gt: (..., H, W) exact depth, metres, 0 where unknown (sky).

    Returns:
      (median of ``|idepth * depth_gt - 1|`` over pixels with both, i.e. the relative
      inverse-depth error; fraction of all pixels that carry an estimate).
    """
    idepth = np.asarray(idepth, np.float64)
    depth_gt = np.asarray(depth_gt, np.float64)
    if idepth.shape != depth_gt.shape:
        raise ValueError(f"idepth_error: shapes differ, {idepth.shape} vs {depth_gt.shape}")
    has = np.isfinite(idepth) & (idepth > 0)
    both = has & np.isfinite(depth_gt) & (depth_gt > 0)
    rel = np.abs(idepth[both] * depth_gt[both] - 1.0)
    return (float(np.median(rel)) if rel.size else float("nan")), float(has.mean())
