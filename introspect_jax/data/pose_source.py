"""A pose source: the metric odometry a MAV has besides its front camera, as a modelled sensor.

The paper's MAV (§IV-A) estimated its pose with a downward-looking camera and an IMU; the
front camera's monocular VO is the system under test. Here that sensor is made from the true
pose with a declared error model, so it is a *sensor* (shared/DESIGN.md: ground truth reaches
a system under test only through a modelled sensor, declared as such in its config). The VO
uses only its *relative* motions (to bridge and recover from tracking losses,
:mod:`introspect_jax.vo.pipeline`).

Error model, for true poses ``T_k = [R_k | p_k]`` (camera to world, k = 0 .. N-1), step
lengths ``d_k = |p_k - p_(k-1)|`` (metres, ``d_0 = 0``), independent standard normal 3-vectors
``n_k, m_k, v_k, u_k``:

* position drift, a random walk in the distance travelled (world frame):
  ``e_k = e_(k-1) + translation_drift * sqrt(d_k) * n_k``, ``e_0 = 0``;
* orientation drift, likewise (rotation vectors, world frame):
  ``E_k = Exp(rotation_drift_deg * pi / 180 * sqrt(d_k) * m_k) E_(k-1)``, ``E_0 = I``;
* the reading: ``P_k = [Exp(noise_std_deg * pi / 180 * u_k) E_k R_k | p_k + e_k +
  noise_std_m * v_k]`` (white noise per reading on top of the drift).

So between any two readings ``i < j`` that are ``D`` metres of path apart, the position
difference is off by ``N(0, (translation_drift^2 D + 2 noise_std_m^2) I_3)`` exactly, and the
relative rotation by an angle whose square has mean ``3 (rotation_drift^2 D + 2 noise_std^2)``
(rad^2, to first order in the angles). The drift grows with the distance flown, not with time
or the frame rate: hovering or turning on the spot adds only the per-reading noise. The
translation of a relative motion ``P_i^-1 P_j`` (what the VO uses) also carries the orientation
error times the displacement, as a real odometry's does.

Host-side NumPy, float64; deterministic for a seed. Non-finite true poses (a sequence without
ground truth there) give NaN readings, and the next finite step is measured from the last
finite pose.
"""

from __future__ import annotations

import dataclasses
from typing import ClassVar

import numpy as np

from introspect_jax.configs import Config


@dataclasses.dataclass(frozen=True)
class PoseSourceConfig(Config):
    """The pose source sensor (module docstring: the error model). A sensor, not ground truth."""

    RANGES: ClassVar[dict[str, str]] = {
        "translation_drift": ">= 0",
        "rotation_drift_deg": ">= 0",
        "noise_std_m": ">= 0",
        "noise_std_deg": ">= 0",
    }

    # Whether the system has the sensor (off: the VO bridges losses by constant velocity).
    enabled: bool = True
    # Position random walk in the distance travelled, m per sqrt(m): after D metres each axis
    # of the position error has standard deviation translation_drift * sqrt(D / 1 m) metres
    # (0.02: 2 cm, 2 % of the distance, after 1 m; 6 cm after 9 m).
    translation_drift: float = 0.02
    # Orientation random walk in the distance travelled, degrees per sqrt(m), per axis.
    rotation_drift_deg: float = 0.5
    # White noise of every reading: position (m) and orientation (degrees), per axis.
    noise_std_m: float = 0.002
    noise_std_deg: float = 0.05
    # Seed of the sensor's errors (combined with a caller's seed, when given).
    seed: int = 0

    @classmethod
    def perfect(cls) -> PoseSourceConfig:
        """The sensor without error (relative motions are the true ones)."""
        return cls(
            translation_drift=0.0, rotation_drift_deg=0.0, noise_std_m=0.0, noise_std_deg=0.0
        )


def so3_exp(w: np.ndarray) -> np.ndarray:
    """Rotation matrix of the rotation vector ``w`` float64 (3,), radians (Rodrigues; a Taylor
    branch below 1e-8 rad)."""
    w = np.asarray(w, np.float64)
    th = float(np.linalg.norm(w))
    Wx = np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])
    if th < 1e-8:
        return np.eye(3) + Wx + 0.5 * Wx @ Wx
    return np.eye(3) + np.sin(th) / th * Wx + (1.0 - np.cos(th)) / th**2 * (Wx @ Wx)


def rotation_angle(R: np.ndarray) -> float:
    """Angle (radians, [0, pi]) of a rotation matrix (3, 3), accurate at small angles."""
    R = np.asarray(R, np.float64)
    s = 0.5 * np.linalg.norm([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    c = 0.5 * (np.trace(R) - 1.0)
    return float(np.arctan2(s, c))


class PoseSource:
    """The sensor as a stream: one :meth:`read` per frame, in order (a flight's frames).

    Args:
      config: :class:`PoseSourceConfig`.
      seed: optional extra seed (e.g. a flight's), combined with ``config.seed``.
    """

    def __init__(self, config: PoseSourceConfig | None = None, *, seed: int | None = None):
        self.config = config or PoseSourceConfig()
        s = [self.config.seed] if seed is None else [self.config.seed, int(seed)]
        self._rng = np.random.default_rng(s)
        self._p_last: np.ndarray | None = None  # last finite true position
        self._e = np.zeros(3)
        self._E = np.eye(3)

    def read(self, T_w_c: np.ndarray) -> np.ndarray:
        """The sensor's reading at the true pose ``T_w_c`` float64 (4, 4) (camera to world).

        Returns:
          float64 (4, 4) the measured pose (NaN-filled where ``T_w_c`` is not finite).
        """
        cfg = self.config
        T = np.asarray(T_w_c, np.float64)
        if T.shape != (4, 4):
            raise ValueError(f"PoseSource.read: expected a (4, 4) pose, got {T.shape}")
        if not np.all(np.isfinite(T)):
            return np.full((4, 4), np.nan)
        p = T[:3, 3]
        d = 0.0 if self._p_last is None else float(np.linalg.norm(p - self._p_last))
        self._p_last = p.copy()
        n, m, v, u = self._rng.standard_normal((4, 3))
        rd = np.deg2rad(cfg.rotation_drift_deg)
        self._e = self._e + cfg.translation_drift * np.sqrt(d) * n
        self._E = so3_exp(rd * np.sqrt(d) * m) @ self._E
        out = np.eye(4)
        out[:3, :3] = so3_exp(np.deg2rad(cfg.noise_std_deg) * u) @ self._E @ T[:3, :3]
        out[:3, 3] = p + self._e + cfg.noise_std_m * v
        return out


def pose_source(
    true_poses: np.ndarray, config: PoseSourceConfig | None = None, seed: int | None = None
) -> np.ndarray:
    """The sensor's readings along a whole trajectory (:class:`PoseSource` over the poses).

    Args:
      true_poses: float64 (N, 4, 4) true ``T_w_c`` (camera to world), NaN where unknown.
      config: :class:`PoseSourceConfig` (its ``enabled`` flag is the caller's business).
      seed: optional extra seed, combined with ``config.seed``; same seeds, same readings.

    Returns:
      float64 (N, 4, 4) measured poses; their relative motions carry the documented error.
    """
    T = np.asarray(true_poses, np.float64)
    if T.ndim != 3 or T.shape[1:] != (4, 4):
        raise ValueError(f"pose_source: expected true poses (N, 4, 4), got {T.shape}")
    src = PoseSource(config, seed=seed)
    return np.stack([src.read(t) for t in T]) if len(T) else np.zeros((0, 4, 4))
