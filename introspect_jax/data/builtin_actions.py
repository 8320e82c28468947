"""A built-in action dataset: procedural motion clips written in the UCF-101 and HMDB-51 layouts.

Without the real datasets, the flow-pretraining code still runs its real-data path on this:
short clips of procedural motion classes, written once as XVID ``.avi`` files exactly where and how the official releases put theirs, with
their split files (CRLF line endings, 1-based ``classInd.txt``; HMDB tags 1 / 2 / 0).

Each clip shows a textured disc (the actor) moving over a textured background while the
whole scene drifts by a random camera motion; the class is the actor's motion (magnitudes
random per clip), so it survives the mean-flow subtraction of the temporal stack's input.
Classes:

* UCF-like (CamelCase, ``UCF-101/<Class>/v_<Class>_gGG_cCC.avi``): ``PanLeft``, ``PanRight``,
  ``TiltUp``, ``TiltDown``, ``ZoomIn``, ``ZoomOut``, ``RollClockwise``,
  ``RollCounterClockwise``.
* HMDB-like (snake case, ``hmdb51/<class>/<class>_<n>.avi``): ``shake_horizontal``,
  ``shake_vertical``, ``orbit``, ``pan_fast``, ``pan_slow``, ``zoom_pulse``.

UCF splits follow the official group scheme: 25 groups, split k tests on groups
7(k-1)+1 .. 7k and trains on the rest. HMDB splits: per class and split, 70 % of the clips
tagged 1 (train), 30 % tagged 2 (test), chosen by a seeded permutation per split.

Writing is resumable: a clip is written to a temporary name and renamed, existing clips are
kept, and ``builtin_actions.json`` (the generator parameters) is written last. Clips kept from
an unfinished run are reused only when that run had the same config (recorded in
``builtin_actions.json.writing`` when writing starts); a finished dataset with another config
is an error naming both.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import sys
from pathlib import Path
from typing import ClassVar

import cv2
import numpy as np
import tqdm

from introspect_jax.configs import Config
from introspect_jax.data.video import write_video

UCF_CLASSES = (
    "PanLeft",
    "PanRight",
    "TiltUp",
    "TiltDown",
    "ZoomIn",
    "ZoomOut",
    "RollClockwise",
    "RollCounterClockwise",
)
HMDB_CLASSES = ("shake_horizontal", "shake_vertical", "orbit", "pan_fast", "pan_slow", "zoom_pulse")
MARKER = "builtin_actions.json"


@dataclasses.dataclass(frozen=True)
class BuiltinActionsConfig(Config):
    """Size of the built-in action dataset."""

    RANGES: ClassVar[dict[str, str]] = {
        "frames": ">= 2",
        "width": ">= 16",
        "height": ">= 16",
        "fps": "> 0",
        "ucf_groups": ">= 1",
        "ucf_clips_per_group": ">= 1",
        "hmdb_clips_per_class": ">= 1",
        "object_radius": "> 0",
        "camera_drift": ">= 0",
    }

    frames: int = 24  # frames per clip
    width: int = 160  # pixels (the real UCF-101 is 320x240)
    height: int = 120
    fps: float = 25.0
    ucf_groups: int = 25  # UCF groups (the official 25); split k tests on 7 of them
    ucf_clips_per_group: int = 1  # clips per class and group
    hmdb_clips_per_class: int = 20
    object_radius: float = 0.3  # the actor disc's radius, fraction of min(width, height)
    camera_drift: float = 1.0  # largest random scene drift, pixels per frame in x and y
    seed: int = 0


def _texture(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    """A smooth random RGB texture (uint8, (2h, 2w, 3)) with detail at several scales."""
    yy, xx = np.mgrid[0 : 2 * h, 0 : 2 * w].astype(np.float32)
    img = np.zeros((2 * h, 2 * w, 3), np.float32)
    for scale in (4.0, 12.0, 40.0):
        for _ in range(4):
            f = rng.uniform(-1, 1, 2) * (2 * np.pi / scale)
            ph = rng.uniform(0, 2 * np.pi)
            col = rng.uniform(0.2, 1.0, 3)
            img += np.sin(f[0] * xx + f[1] * yy + ph)[..., None] * col
    img -= img.min()
    img /= img.max()
    return (img * 255).astype(np.uint8)


def _motion(name: str, t: np.ndarray, rng: np.random.Generator, fps: float):
    """Per-frame (dx, dy, angle_deg, scale) of the camera motion of class ``name``."""
    n = len(t)
    dx, dy, ang, sc = np.zeros(n), np.zeros(n), np.zeros(n), np.ones(n)
    v = rng.uniform(1.5, 3.5)  # pixels per frame
    s = rng.uniform(0.008, 0.02)  # relative zoom per frame
    r = rng.uniform(0.8, 2.0)  # degrees per frame
    k = np.arange(n)
    if name in ("PanLeft", "pan_slow"):
        dx = -v * k * (0.5 if name == "pan_slow" else 1.0)
    elif name in ("PanRight", "pan_fast"):
        dx = v * k * (2.0 if name == "pan_fast" else 1.0)
    elif name == "TiltUp":
        dy = -v * k
    elif name == "TiltDown":
        dy = v * k
    elif name == "ZoomIn":
        sc = (1 + s) ** k
    elif name == "ZoomOut":
        sc = (1 + s) ** (-k)
    elif name == "RollClockwise":
        ang = -r * k
    elif name == "RollCounterClockwise":
        ang = r * k
    elif name == "shake_horizontal":
        dx = 3 * v * np.sin(2 * np.pi * rng.uniform(2, 4) * t)
    elif name == "shake_vertical":
        dy = 3 * v * np.sin(2 * np.pi * rng.uniform(2, 4) * t)
    elif name == "orbit":
        w = 2 * np.pi * rng.uniform(0.8, 1.5)
        dx, dy = 4 * v * np.cos(w * t), 4 * v * np.sin(w * t)
    elif name == "zoom_pulse":
        sc = 1 + 0.15 * np.sin(2 * np.pi * rng.uniform(1, 2) * t)
    else:
        raise ValueError(f"unknown built-in action class {name!r}")
    return dx, dy, ang, sc


def make_clip(
    name: str, rng: np.random.Generator, cfg: BuiltinActionsConfig, *, with_masks: bool = False
):
    """One clip of class ``name``: uint8 (frames, height, width, 3) RGB.

    A textured disc (the "actor", radius ``cfg.object_radius`` of the frame's smaller side)
    moves in the class's way over a textured background; the whole scene drifts by a random
    camera motion (up to ``cfg.camera_drift`` px per frame in x and y), so the class is in the
    actor's motion relative to the scene, which survives mean-flow subtraction, not in the
    global motion, which it removes. With ``with_masks`` also returns bool (frames, h, w)
    actor masks.
    """
    h, w = cfg.height, cfg.width
    bg = _texture(rng, h, w)
    fg = _texture(rng, h, w)
    t = np.arange(cfg.frames) / cfg.fps
    dx, dy, ang, sc = _motion(name, t, rng, cfg.fps)
    dx = dx - (dx.max() + dx.min()) / 2  # the actor's path is centred on the frame
    dy = dy - (dy.max() + dy.min()) / 2
    cam = rng.uniform(-1.0, 1.0, 2) * cfg.camera_drift
    radius = cfg.object_radius * min(h, w)
    cbx, cby = bg.shape[1] / 2, bg.shape[0] / 2
    cfx, cfy = fg.shape[1] / 2, fg.shape[0] / 2
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    out = np.empty((cfg.frames, h, w, 3), np.uint8)
    masks = np.empty((cfg.frames, h, w), bool)
    for i in range(cfg.frames):
        ox, oy = w / 2 + dx[i] + cam[0] * i, h / 2 + dy[i] + cam[1] * i
        Mb = np.float32([[1, 0, cam[0] * i - (cbx - w / 2)], [0, 1, cam[1] * i - (cby - h / 2)]])
        back = cv2.warpAffine(bg, Mb, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
        Mf = cv2.getRotationMatrix2D((cfx, cfy), float(ang[i]), float(sc[i]))
        Mf[0, 2] += ox - cfx
        Mf[1, 2] += oy - cfy
        front = cv2.warpAffine(
            fg, Mf, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT
        )
        m = (xx - ox) ** 2 + (yy - oy) ** 2 <= (radius * sc[i]) ** 2
        out[i] = np.where(m[..., None], front, back)
        masks[i] = m
    return (out, masks) if with_masks else out


def _write_clip(path: Path, clip: np.ndarray, fps: float) -> None:
    if path.exists():
        return
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.stem + ".part" + path.suffix)
    write_video(tmp, clip, fps=fps, fourcc="XVID")
    os.replace(tmp, path)


def _crlf(path: Path, lines: list[str]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(("\r\n".join(lines) + "\r\n").encode())


def write_builtin_actions(
    root: str | os.PathLike,
    cfg: BuiltinActionsConfig = BuiltinActionsConfig(),
    *,
    progress: bool = True,
) -> dict[str, Path]:
    """Writes (or completes) the built-in dataset under ``root``.

    Returns:
      ``{"ucf101_videos", "ucf101_splits", "hmdb51_videos", "hmdb51_splits"}``: the folders to
      pass to ``load_ucf101_split`` / ``load_hmdb51_split`` (``video_root=`` the videos).
    """
    root = Path(root)
    paths = {
        "ucf101_videos": root / "UCF-101",
        "ucf101_splits": root / "ucfTrainTestlist",
        "hmdb51_videos": root / "hmdb51",
        "hmdb51_splits": root / "testTrainMulti_7030_splits",
    }
    marker = root / MARKER
    if marker.exists():
        saved = json.loads(marker.read_text())
        if saved != cfg.to_dict():
            raise ValueError(
                f"{marker}: the dataset there was written with another config {saved}; "
                "use another folder or the same config"
            )
        return paths
    # Clips kept from a killed run are reused only if that run had this config.
    writing = root / (MARKER + ".writing")
    if writing.exists() and writing.read_text() != json.dumps(cfg.to_dict(), sort_keys=True):
        print(f"{root}: clips of an unfinished run with another config; rewriting", file=sys.stderr)
        for folder in (paths["ucf101_videos"], paths["hmdb51_videos"]):
            shutil.rmtree(folder, ignore_errors=True)
    root.mkdir(parents=True, exist_ok=True)
    writing.write_text(json.dumps(cfg.to_dict(), sort_keys=True))
    jobs = []
    ucf_entries: dict[int, list[str]] = {}
    for ci, name in enumerate(UCF_CLASSES):
        for g in range(1, cfg.ucf_groups + 1):
            for c in range(1, cfg.ucf_clips_per_group + 1):
                rel = f"{name}/v_{name}_g{g:02d}_c{c:02d}.avi"
                jobs.append((paths["ucf101_videos"] / rel, name, (cfg.seed, 0, ci, g, c)))
                ucf_entries.setdefault(g, []).append(rel)
    hmdb_names = {}
    for ci, name in enumerate(HMDB_CLASSES):
        hmdb_names[name] = [f"{name}_{n:03d}.avi" for n in range(cfg.hmdb_clips_per_class)]
        for n, fname in enumerate(hmdb_names[name]):
            jobs.append((paths["hmdb51_videos"] / name / fname, name, (cfg.seed, 1, ci, n, 0)))
    for path, name, seed in tqdm.tqdm(jobs, desc="built-in actions", disable=not progress):
        if not path.exists():
            _write_clip(path, make_clip(name, np.random.default_rng(seed), cfg), cfg.fps)

    _crlf(
        paths["ucf101_splits"] / "classInd.txt", [f"{i + 1} {n}" for i, n in enumerate(UCF_CLASSES)]
    )
    label = {n: i + 1 for i, n in enumerate(UCF_CLASSES)}
    for k in (1, 2, 3):
        test_groups = set(range(7 * (k - 1) + 1, 7 * k + 1))
        train = [r for g, rs in sorted(ucf_entries.items()) if g not in test_groups for r in rs]
        test = [r for g, rs in sorted(ucf_entries.items()) if g in test_groups for r in rs]
        _crlf(
            paths["ucf101_splits"] / f"trainlist0{k}.txt",
            [f"{r} {label[r.split('/')[0]]}" for r in sorted(train)],
        )
        _crlf(paths["ucf101_splits"] / f"testlist0{k}.txt", sorted(test))
    for ci, name in enumerate(HMDB_CLASSES):
        files = hmdb_names[name]
        for k in (1, 2, 3):
            perm = np.random.default_rng((cfg.seed, 2, ci, k)).permutation(len(files))
            n_train = int(round(0.7 * len(files)))
            tag = np.full(len(files), 2)
            tag[perm[:n_train]] = 1
            if len(files) >= 10:
                tag[perm[-1]] = 0  # the official files leave some clips unused
            _crlf(
                paths["hmdb51_splits"] / f"{name}_test_split{k}.txt",
                [f"{f} {t}" for f, t in zip(files, tag, strict=True)],
            )
    tmp = marker.with_suffix(".tmp")
    tmp.write_text(json.dumps(cfg.to_dict(), indent=2, sort_keys=True))
    os.replace(tmp, marker)
    return paths
