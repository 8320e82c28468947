"""Synthetic scenes of textured planes with exact depth, for VO tests and benchmarks.

A :class:`PlaneScene` is a few textured rectangles (a back wall, a floor, boards at several
depths); :func:`render` ray-casts it for any camera pose, giving a grey image (anti-aliased by
2x2 supersampling) and the exact depth (z, metres). Pairs with a known relative pose and whole
sequences (:func:`make_sequence`, an ``InMemorySequence``) follow from that. Host-side NumPy +
OpenCV; nothing here runs under ``jit``.
"""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np

from introspect_jax.data.sequence import InMemorySequence


def make_texture(seed: int, size: int = 512) -> np.ndarray:
    """Multi-octave smooth random texture, float32 (size, size) in about [0.1, 0.9], tileable."""
    rng = np.random.default_rng(seed)
    tex = np.zeros((size, size), np.float32)
    for sigma, amp in ((24.0, 1.0), (8.0, 0.7), (3.0, 0.5), (1.2, 0.3)):
        n = rng.standard_normal((size, size))
        f = np.fft.fftfreq(size)
        g = np.exp(-2.0 * (np.pi * sigma) ** 2 * (f[:, None] ** 2 + f[None, :] ** 2))
        n = np.real(np.fft.ifft2(np.fft.fft2(n) * g)).astype(np.float32)  # periodic blur
        tex += amp * n / (n.std() + 1e-8)
    tex = (tex - tex.mean()) / (tex.std() + 1e-8)
    return np.clip(0.5 + 0.15 * tex, 0.02, 0.98).astype(np.float32)


@dataclasses.dataclass(frozen=True)
class Plane:
    """A textured rectangle: centre ``c`` and in-plane axes ``e1``, ``e2`` (world frame)."""

    c: tuple[float, float, float]
    e1: tuple[float, float, float]
    e2: tuple[float, float, float]
    half: tuple[float, float] = (np.inf, np.inf)  # half extents along e1, e2, metres
    texel: float = 0.01  # metres per texture pixel
    texture: int = 0  # index into PlaneScene.textures


@dataclasses.dataclass
class PlaneScene:
    planes: list[Plane]
    textures: list[np.ndarray]


def default_scene(seed: int = 0) -> PlaneScene:
    """A corridor-like scene: back wall at 8 m, floor 1.5 m below, boards at 3-6 m."""
    rng = np.random.default_rng(seed)
    tex = [make_texture(seed * 7 + k) for k in range(3)]
    planes = [
        Plane((0, 0, 8.0), (1, 0, 0), (0, 1, 0), texel=0.02, texture=0),
        Plane((0, 1.5, 0), (1, 0, 0), (0, 0, 1), texel=0.015, texture=1),
    ]
    for _ in range(4):
        x = rng.uniform(-2.0, 2.0)
        z = rng.uniform(3.0, 6.0)
        planes.append(
            Plane(
                (x, rng.uniform(-0.5, 0.5), z),
                (1, 0, 0.2 * rng.standard_normal()),
                (0, 1, 0),
                half=(rng.uniform(0.4, 0.9), rng.uniform(0.5, 1.2)),
                texel=0.008,
                texture=2,
            )
        )
    return PlaneScene(planes, tex)


def default_K(width: int, height: int) -> np.ndarray:
    """Intrinsics with a 70 degree horizontal field of view, principal point at the centre."""
    f = 0.5 * width / np.tan(np.deg2rad(35.0))
    return np.array([[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1]], np.float64)


def _cast(scene: PlaneScene, T_w_c: np.ndarray, K: np.ndarray, uv: np.ndarray):
    """Returns (intensity, depth) for pixels uv (..., 2) of a camera at T_w_c."""
    x = np.stack(
        [
            (uv[..., 0] - K[0, 2]) / K[0, 0],
            (uv[..., 1] - K[1, 2]) / K[1, 1],
            np.ones(uv.shape[:-1]),
        ],
        -1,
    )
    R, t = T_w_c[:3, :3], T_w_c[:3, 3]
    dirs = x @ R.T  # world direction per unit camera z
    best = np.full(uv.shape[:-1], np.inf)
    val = np.zeros(uv.shape[:-1], np.float32)
    for pl in scene.planes:
        c, e1, e2 = (np.asarray(a, np.float64) for a in (pl.c, pl.e1, pl.e2))
        e1 = e1 / np.linalg.norm(e1)
        e2 = e2 - e1 * (e1 @ e2)
        e2 = e2 / np.linalg.norm(e2)
        n = np.cross(e1, e2)
        denom = dirs @ n
        with np.errstate(divide="ignore", invalid="ignore"):
            s = ((c - t) @ n) / denom
        p = t + s[..., None] * dirs
        a = (p - c) @ e1
        b = (p - c) @ e2
        hit = np.isfinite(s) & (s > 1e-3) & (np.abs(a) <= pl.half[0]) & (np.abs(b) <= pl.half[1])
        hit &= s < best
        if not hit.any():
            continue
        tex = scene.textures[pl.texture]
        mu = np.where(hit, a / pl.texel, 0).astype(np.float32)
        mv = np.where(hit, b / pl.texel, 0).astype(np.float32)
        size = tex.shape[0]
        mu = np.mod(mu, size).astype(np.float32)
        mv = np.mod(mv, size).astype(np.float32)
        smp = cv2.remap(
            tex,
            mu.reshape(hit.shape[0], -1),
            mv.reshape(hit.shape[0], -1),
            cv2.INTER_LINEAR,
            borderMode=cv2.BORDER_WRAP,
        ).reshape(hit.shape)
        val = np.where(hit, smp, val)
        best = np.where(hit, s, best)
    depth = np.where(np.isfinite(best), best, 0.0).astype(np.float32)
    return val, depth


def render(scene: PlaneScene, T_w_c: np.ndarray, K: np.ndarray, size: tuple[int, int]):
    """Ray-casts the scene.

    Args:
      scene: the planes.
      T_w_c: (4, 4) camera pose (camera to world).
      K: (3, 3) intrinsics.
      size: (width, height).

    Returns:
      image: float32 (H, W) grey in [0, 1] (2x2 supersampled); depth: float32 (H, W) metres,
      0 where no plane is hit.
    """
    W, H = size
    T_w_c = np.asarray(T_w_c, np.float64)
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    acc = np.zeros((H, W), np.float32)
    for du in (-0.25, 0.25):
        for dv in (-0.25, 0.25):
            acc += _cast(scene, T_w_c, K, np.stack([u + du, v + dv], -1))[0]
    _, depth = _cast(scene, T_w_c, K, np.stack([u, v], -1))
    return (acc / 4).astype(np.float32), depth


def se3_matrix(rotvec, trans) -> np.ndarray:
    """(4, 4) float64 pose from a rotation vector (radians) and a translation (metres)."""
    R, _ = cv2.Rodrigues(np.asarray(rotvec, np.float64).reshape(3, 1))
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = np.asarray(trans, np.float64)
    return T


def make_pair(T_cur_ref: np.ndarray, *, seed: int = 0, size=(160, 120), scene=None):
    """Reference image and depth at the origin, current image at ``T_w_cur = T_cur_ref^-1``.

    Returns:
      dict with ``image_ref``, ``depth_ref``, ``image_cur``, ``depth_cur`` (float32 (H, W)),
      ``K`` (3, 3) float64 and ``T_cur_ref`` (4, 4) float64.
    """
    scene = scene or default_scene(seed)
    K = default_K(*size)
    img0, dep0 = render(scene, np.eye(4), K, size)
    img1, dep1 = render(scene, np.linalg.inv(T_cur_ref), K, size)
    return dict(
        image_ref=img0,
        depth_ref=dep0,
        image_cur=img1,
        depth_cur=dep1,
        K=K,
        T_cur_ref=np.asarray(T_cur_ref, np.float64),
    )


def make_sequence(
    *,
    seed: int = 0,
    num_frames: int = 30,
    size=(160, 120),
    fps: float = 15.0,
    speed: float = 0.6,
    yaw_amp: float = 0.05,
    fast_yaw: tuple[int, int] | None = None,
    fast_yaw_rate: float = 0.15,
) -> InMemorySequence:
    """A camera flying forward (``speed`` m/s) with a gentle yaw oscillation through the scene.

    Args:
      seed: scene and trajectory seed.
      num_frames, size (width, height), fps: sequence layout.
      speed: forward speed, m/s.
      yaw_amp: amplitude of the yaw oscillation, radians.
      fast_yaw: optional (start, stop) frames where the camera yaws fast (``fast_yaw_rate``
        radians per frame), a failure mode labelled "fast_yaw" in ``meta["segments"]``.

    Returns:
      :class:`InMemorySequence` with RGB frames (grey replicated), exact depths (also as the
      stereo depths), poses ``T_w_c``, K, fps.
    """
    scene = default_scene(seed)
    K = default_K(*size)
    poses, frames, depths, segs = [], [], [], []
    yaw = 0.0
    for i in range(num_frames):
        tt = i / fps
        in_fast = fast_yaw is not None and fast_yaw[0] <= i < fast_yaw[1]
        yaw = yaw + (fast_yaw_rate if in_fast else 0.0)
        ang = yaw + yaw_amp * np.sin(2 * np.pi * 0.3 * tt)
        T = se3_matrix([0.0, ang, 0.0], [0.15 * np.sin(2 * np.pi * 0.2 * tt), 0.0, speed * tt])
        img, dep = render(scene, T, K, size)
        poses.append(T)
        frames.append(np.repeat(img[..., None], 3, -1))
        depths.append(dep)
        segs.append("fast_yaw" if in_fast else "cruise")
    depths = np.stack(depths)
    return InMemorySequence(
        name=f"planes_{seed}",
        K=K,
        image_size=tuple(size),
        fps=fps,
        timestamps=np.arange(num_frames) / fps,
        poses=np.stack(poses),
        baseline=None,
        frames=np.stack(frames),
        depths=depths,
        stereo_depths=depths,
        meta={"segments": segs},
    )


class OverexposedSequence:
    """Wraps a sequence, over-exposing frames ``[start, stop)``: grey and RGB values times
    ``gain``, clipped to 1 (a camera-effect failure mode for tests and benchmarks).

    Every other attribute and method is the wrapped sequence's; ``meta["segments"]`` (when
    present) labels the affected frames ``"overexposed"``.
    """

    def __init__(self, seq, start: int, stop: int, gain: float = 6.0):
        self.seq, self.start, self.stop, self.gain = seq, start, stop, gain
        meta = dict(getattr(seq, "meta", {}) or {})
        if "segments" in meta:
            segs = list(meta["segments"])
            for i in range(max(start, 0), min(stop, len(segs))):
                segs[i] = "overexposed"
            meta["segments"] = segs
        self.meta = meta

    def __getattr__(self, name):
        return getattr(self.seq, name)

    def __len__(self) -> int:
        return len(self.seq)

    def _over(self, i: int, x: np.ndarray) -> np.ndarray:
        if self.start <= i < self.stop:
            return np.minimum(x * self.gain, 1.0).astype(np.float32)
        return x

    def grey(self, i: int) -> np.ndarray:
        return self._over(i, self.seq.grey(i))

    def rgb(self, i: int) -> np.ndarray:
        return self._over(i, self.seq.rgb(i))
