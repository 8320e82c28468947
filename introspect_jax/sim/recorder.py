"""The record of a flight: :class:`FlightRecord`, and the :class:`FlightRecorder` that builds it
frame by frame (per-frame logs, alert onsets, interventions with what the last seconds before
them looked like, and the frame strips of Fig. 7c around alerts and before interventions)."""

from __future__ import annotations

import collections
import dataclasses
from typing import Any

import numpy as np

from introspect_jax.planning.control import EMERGENCY_NAMES

DELIBERATIVE, EMERGENCY = 0, 1  # the flight modes (as introspect_jax.sim.step)


def _mode_counts(above: np.ndarray, scored: np.ndarray, maneuver: np.ndarray) -> dict:
    """Scored and alerting frames in cruise (deliberative) and in maneuvers."""
    out = {}
    for name, sel in (("cruise", scored & ~maneuver), ("maneuver", scored & maneuver)):
        out[f"scored_frames_{name}"] = int(np.sum(sel))
        out[f"alert_frames_{name}"] = int(np.sum(above[sel] > 0))
    return out


@dataclasses.dataclass
class FlightRecord:
    """What a flight did. Per-frame arrays have N = frames entries (frame t's values at the time
    the frame was taken, before its control step).

    Attributes:
      condition: one of :data:`CONDITIONS` (or the map source's name).
      fps: frames per second.
      threshold: the alert threshold (NaN without scores).
      distance_m: autonomous path length, metres; ``emergency_distance_m`` the part flown in
        emergency maneuvers.
      position: float64 (N, 3) metres; yaw float64 (N,) rad; mode int8 (N,)
        (:data:`DELIBERATIVE` / :data:`EMERGENCY`); score float32 (N,) (NaN without scores);
        best int16 (N,) the chosen library path (-1 in emergency); converged bool (N,) VO
        tracking; map_fraction float32 (N,) pixels with a depth in the map; overexposed float32
        (N,) fraction of saturated pixels; clearance float32 (N,) true clearance, metres;
        cloud_points int32 (N,) points in the planner's memory; unseen_paths int16 (N,) library
        paths entering space no remembered view saw (-1 in emergency).
      interventions: one dict per intervention (frame, position, obstacle kind, time to
        contact, mode, and the diagnostics of :func:`_diagnostics`), with ``reset_to``.
      alerts: one dict per alert onset (a frame above the threshold after one below it, or the
        first alerting frame after a maneuver), ``acted`` when it started a maneuver.
      strips: ``{"alert": [...], "intervention": [...]}``, each a dict with ``frames`` uint8
        (k, H, W, 3), ``indices`` (k,), ``scores`` (k,), ``frame`` (the event's frame).
      seconds: wall-clock time of the flight.
      lead_s: the window of "alerted before an intervention", seconds.
      stage_seconds: wall-clock seconds spent per stage over the flight: ``render`` (frame and
        effects, and the right view when stereo is needed), ``perception``, ``introspection``,
        ``planning`` (planner or maneuver choice, control step), ``pilot``.
    """

    condition: str
    fps: float
    threshold: float
    distance_m: float
    emergency_distance_m: float
    position: np.ndarray
    yaw: np.ndarray
    mode: np.ndarray
    score: np.ndarray
    best: np.ndarray
    converged: np.ndarray
    map_fraction: np.ndarray
    overexposed: np.ndarray
    clearance: np.ndarray
    cloud_points: np.ndarray
    unseen_paths: np.ndarray
    interventions: list[dict]
    alerts: list[dict]
    strips: dict[str, list[dict]]
    seconds: float
    stage_seconds: dict[str, float] = dataclasses.field(default_factory=dict)
    lead_s: float = 2.0

    @property
    def frames(self) -> int:
        return int(self.position.shape[0])

    def summary(self) -> dict[str, Any]:
        """JSON-serialisable totals of the flight."""
        n = self.frames
        scored = np.isfinite(self.score)
        alerted = [i for i in self.interventions if i.get("alerted")]
        # Chance level of "alerted before": the fraction of frames with an alert in the lead_s
        # up to them (an intervention at a random frame would be "alerted" this often).
        above = np.where(scored, self.score > self.threshold, False).astype(float)
        w = max(1, int(round(self.lead_s * self.fps)))
        window = np.convolve(above, np.ones(w), mode="full")[:n] > 0 if n else above
        return {
            "condition": self.condition,
            "frames": n,
            "seconds_simulated": n / self.fps,
            "distance_m": round(self.distance_m, 3),
            "emergency_distance_m": round(self.emergency_distance_m, 3),
            "interventions": len(self.interventions),
            "alert_onsets": len(self.alerts),
            "alert_frames": int(np.sum(self.score[scored] > self.threshold)) if scored.any() else 0,
            "scored_frames": int(scored.sum()),
            "emergency_maneuvers": int(sum(a["acted"] for a in self.alerts)),
            "emergency_fraction": float(np.mean(self.mode == EMERGENCY)) if n else 0.0,
            # Alerting / scored frames in calm flight and in maneuvers (the alert rates).
            **_mode_counts(above, scored, self.mode == EMERGENCY),
            "interventions_alerted": len(alerted),
            "alert_window_fraction": round(float(np.mean(window)), 4) if scored.any() else None,
            "vo_lost_frames": int(np.sum(~self.converged)),
            "mean_map_fraction": float(np.mean(self.map_fraction)) if n else 0.0,
            "wall_s": round(self.seconds, 2),
            "ms_per_frame": round(1e3 * self.seconds / max(n, 1), 2),
            "stage_ms_per_frame": {
                k: round(1e3 * v / max(n, 1), 2) for k, v in self.stage_seconds.items()
            },
        }

    def log(self) -> dict[str, list]:
        """The per-frame arrays as JSON lists (positions to the millimetre)."""
        r = lambda a, d: np.round(np.asarray(a, np.float64), d).tolist()
        score = [None if not np.isfinite(s) else round(float(s), 4) for s in self.score]
        return {
            "position": r(self.position, 3),
            "yaw": r(self.yaw, 4),
            "mode": self.mode.astype(int).tolist(),
            "score": score,
            "best": self.best.astype(int).tolist(),
            "converged": self.converged.astype(bool).tolist(),
            "map_fraction": r(self.map_fraction, 4),
            "overexposed": r(self.overexposed, 4),
            "clearance": r(self.clearance, 3),
            "cloud_points": self.cloud_points.astype(int).tolist(),
            "unseen_paths": self.unseen_paths.astype(int).tolist(),
        }


def _diagnostics(rows: list[dict], t: int, fps: float, lead_s: float, threshold: float) -> dict:
    """What the last second (and ``lead_s``) before frame ``t`` looked like."""
    w1 = [r for r in rows if t - fps < r["t"] <= t]
    wl = [r for r in rows if t - lead_s * fps < r["t"] <= t]
    scores = [r["score"] for r in wl if np.isfinite(r["score"])]
    last = rows[-1]
    return {
        "lost_frames_1s": int(sum(not r["converged"] for r in w1)),
        "yaw_rate_dps_1s": round(float(np.mean([abs(r["yaw_rate"]) for r in w1])) * 180 / np.pi, 2),
        "overexposed_max_1s": round(float(max(r["overexposed"] for r in w1)), 4),
        "underexposed_max_1s": round(float(max(r["underexposed"] for r in w1)), 4),
        "map_fraction": round(float(last["map_fraction"]), 4),
        "score_max_lead": round(float(max(scores)), 4) if scores else None,
        "alerted": bool(scores) and max(scores) > threshold,
        "frames_since_start": int(last["since_start"]),
    }


class FlightRecorder:
    """Collects one flight's record (per frame :meth:`frame`, per intervention
    :meth:`intervention`, then :meth:`record`).

    Args:
      cfg: the :class:`~introspect_jax.sim.flight.ClosedLoopConfig` (``fps``, ``lead_s``,
        ``strip_offsets``, ``max_strips``).
      n: frames the flight will have; act: whether alerts act (the acting condition);
      threshold: the alert threshold.
    """

    KEYS = ("position", "yaw", "mode", "score", "best", "converged", "map_fraction",
            "overexposed", "clearance", "cloud_points", "unseen_paths")  # fmt: skip

    def __init__(self, cfg, n: int, *, act: bool, threshold: float):
        self.cfg, self.n, self.act, self.threshold = cfg, int(n), bool(act), float(threshold)
        self.rows: list[dict] = []
        self.logs: dict[str, list] = {k: [] for k in self.KEYS}
        self.interventions: list[dict] = []
        self.alerts: list[dict] = []
        self.distance = self.em_distance = 0.0
        off = np.asarray(cfg.strip_offsets, int)
        self.off, self.off_int = off, off - off.max()
        self.ring: collections.deque = collections.deque(
            maxlen=int(max(-off.min(), -self.off_int.min())) + 1
        )
        self.pending: list[dict] = []
        self.strips: dict[str, list[dict]] = {"alert": [], "intervention": []}

    def frame(self, t: int, frame, position, yaw: float, yaw_rate: float, score: float,
              info: dict, map_fraction: float, clearance: float, log: dict,
              since_start: int) -> None:  # fmt: skip
        """Frame ``t``: the camera ``frame``, the vehicle's ``position`` (3,) and ``yaw`` when
        it was taken, ``yaw_rate`` rad/s, the ``score``, the perception's ``info``, the map's
        known fraction, the true ``clearance`` and the step's ``log`` (host values)."""
        cfg = self.cfg
        mode = int(log["mode"])
        seg = float(log["segment"])
        self.distance += seg
        if mode == EMERGENCY:
            self.em_distance += seg
        converged = bool(info.get("converged", True))
        row = {
            "t": t,
            "score": score,
            "converged": converged,
            "yaw_rate": yaw_rate,
            "overexposed": frame.overexposed,
            "underexposed": frame.underexposed,
            "map_fraction": map_fraction,
            "since_start": since_start,
        }
        self.rows.append(row)
        self.rows = self.rows[-int(max(cfg.lead_s, 1.0) * cfg.fps) - 2 :]
        values = (np.asarray(position, np.float64).copy(), yaw, mode, score, int(log["best"]),
                  converged, map_fraction, frame.overexposed, clearance,
                  int(log["cloud_points"]),
                  int(log["unseen_paths"]) if mode != EMERGENCY else -1)  # fmt: skip
        for k, val in zip(self.KEYS, values, strict=True):
            self.logs[k].append(val)
        # Frame strips.
        u8 = np.round(frame.rgb * 255.0).astype(np.uint8)
        self.ring.append((t, u8, score))
        for s in self.pending:
            if t in s["want"]:
                s["got"][t] = (u8, score)
        for s in [s for s in self.pending if len(s["got"]) == len(s["want"])]:
            self.pending.remove(s)
            self.strips["alert"].append(_strip(s["frame"], s["want"], s["got"]))
        if not bool(log["onset"]):
            return
        acted, armed = bool(log["fired"]), bool(log["armed"])
        name = EMERGENCY_NAMES[int(log["maneuver"])] if acted else None
        self.alerts.append(
            {
                "frame": t,
                "position": np.round(np.asarray(position, np.float64), 3).tolist(),
                "score": round(score, 4),
                "acted": acted,
                "maneuver": name,
                "during": "emergency"
                if (mode == EMERGENCY and not acted)
                else ("rearm" if not armed else "deliberative"),
                "overexposed": round(frame.overexposed, 4),
                "underexposed": round(frame.underexposed, 4),
                "yaw_rate_dps": round(abs(yaw_rate) * 180 / np.pi, 2),
                "converged": converged,
                "map_fraction": round(map_fraction, 4),
            }
        )
        # Strips of the alerts that act (or would act, in the passive condition).
        room = len(self.strips["alert"]) + len(self.pending) < cfg.max_strips
        if room and (acted or (not self.act and armed)):
            want = [int(t + o) for o in self.off if 0 <= t + o < self.n]
            have = {i: (f, sc) for i, f, sc in self.ring if i in want}
            self.pending.append({"frame": t, "want": want, "got": have})

    def intervention(self, t: int, iv, mode: int) -> None:
        """The pilot's :class:`~introspect_jax.sim.pilot.Intervention` after frame ``t``."""
        rec = {
            "frame": t,
            "position": np.round(iv.position, 3).tolist(),
            "kind": iv.kind,
            "ttc_s": round(iv.ttc_s, 3),
            "mode": "emergency" if mode == EMERGENCY else "deliberative",
            "reset_to": np.round(iv.reset_to, 3).tolist(),
            "reset_yaw": round(iv.reset_yaw, 4),
            "repeat": iv.repeat,
        }
        cfg = self.cfg
        rec.update(_diagnostics(self.rows, t, cfg.fps, cfg.lead_s, self.threshold))
        self.interventions.append(rec)
        if len(self.strips["intervention"]) < cfg.max_strips:
            want = [int(t + o) for o in self.off_int if t + o >= 0]
            have = {i: (f, sc) for i, f, sc in self.ring if i in want}
            self.strips["intervention"].append(_strip(t, want, have))

    def record(self, condition: str, scoring: bool, seconds: float,
               stage: dict[str, float]) -> FlightRecord:  # fmt: skip
        """The finished :class:`FlightRecord`."""
        lg = self.logs
        return FlightRecord(
            condition=condition,
            fps=float(self.cfg.fps),
            threshold=self.threshold if scoring else float("nan"),
            distance_m=float(self.distance),
            emergency_distance_m=float(self.em_distance),
            position=np.asarray(lg["position"], np.float64).reshape(-1, 3),
            yaw=np.asarray(lg["yaw"], np.float64),
            mode=np.asarray(lg["mode"], np.int8),
            score=np.asarray(lg["score"], np.float32),
            best=np.asarray(lg["best"], np.int16),
            converged=np.asarray(lg["converged"], bool),
            map_fraction=np.asarray(lg["map_fraction"], np.float32),
            overexposed=np.asarray(lg["overexposed"], np.float32),
            clearance=np.asarray(lg["clearance"], np.float32),
            cloud_points=np.asarray(lg["cloud_points"], np.int32),
            unseen_paths=np.asarray(lg["unseen_paths"], np.int16),
            interventions=self.interventions,
            alerts=self.alerts,
            strips=self.strips,
            seconds=float(seconds),
            stage_seconds=dict(stage),
            lead_s=float(self.cfg.lead_s),
        )


def _strip(frame: int, want: list[int], got: dict) -> dict:
    idx = sorted(i for i in want if i in got)
    return {
        "frame": int(frame),
        "indices": np.asarray(idx, np.int32),
        "frames": np.stack([got[i][0] for i in idx]),
        "scores": np.asarray([got[i][1] for i in idx], np.float32),
    }
