"""An animation of a run from its ``steps.csv``: ``run.gif`` (and ``run.mp4`` where ffmpeg is).

One frame per recorded step (or every ``stride``-th step): the two roads and the exit
(lane edges and centrelines from `cavmerge.control.geometry`), every vehicle in the
control zone as a rectangle of the scenario's length and `visual.VEHICLE_WIDTH_M`, its
front bumper at the recorded (x, y) (SUMO's reference point) and turned by ψ, coloured
by `visual.vehicle_state` (blue feasible, red infeasible: least violation applied,
orange fallback, grey human-driven), and on top the time, the vehicles in the CZ, the
vehicles that have left it and the infeasible / fallback steps so far.

Frames are drawn with Pillow straight into a palette image (no matplotlib, no colour
quantisation), so a 50-CAV paper run (~400 steps) takes a few seconds
(``benchmarks/animate.py``). The GIF plays at ``speed`` times real time (default 2);
MP4 (H.264, same frames) is written when an ``ffmpeg`` binary is on PATH.
"""

from __future__ import annotations

import json
import logging
import math
import os
import shutil
import subprocess
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from cavmerge.errors import ConfigError
from cavmerge.io import read_table
from cavmerge.run.visual import STATE_RGB, VEHICLE_WIDTH_M, vehicle_state

log = logging.getLogger(__name__)

WIDTH_PX = 960  # frame width [px]; the height follows the network's aspect
MARGIN_PX = 16
HEADER_PX = 46  # band for the time and counters
STATES = tuple(STATE_RGB)
# palette indices: 0 background, 1 lane edge, 2 centreline, 3 text, then the states
PALETTE = [(255, 255, 255), (40, 40, 40), (190, 190, 190), (0, 0, 0), *STATE_RGB.values()]
_BG, _EDGE, _CENTRE, _TEXT = 0, 1, 2, 3


def _font(size: int) -> Any:
    from PIL import ImageFont

    try:
        return ImageFont.load_default(size=size)
    except TypeError:  # Pillow < 10.1: the fixed bitmap font
        return ImageFont.load_default()


def _geometry(meta: dict) -> Any:
    from cavmerge.config import GeometryConfig

    return GeometryConfig.model_validate(meta["scenario"]["geometry"]).params()


class _Canvas:
    """World [m] -> pixel transform (y up in the world, down on screen)."""

    def __init__(self, lo: np.ndarray, hi: np.ndarray) -> None:
        self.lo = lo
        self.scale = (WIDTH_PX - 2 * MARGIN_PX) / float(hi[0] - lo[0])
        h = math.ceil((hi[1] - lo[1]) * self.scale) + 2 * MARGIN_PX + HEADER_PX
        self.size = (WIDTH_PX, h + h % 2)  # even sides for H.264
        self.top = self.size[1] - MARGIN_PX  # pixel row of the world's lo[1]

    def px(self, xy: np.ndarray) -> np.ndarray:
        out = np.empty_like(xy, dtype=float)
        out[..., 0] = MARGIN_PX + (xy[..., 0] - self.lo[0]) * self.scale
        out[..., 1] = self.top - (xy[..., 1] - self.lo[1]) * self.scale
        return out


def _background(geom: Any) -> tuple[Any, _Canvas]:
    from PIL import Image, ImageDraw

    half_w = geom.lane_width_m / 2
    lines: list[tuple[int, np.ndarray]] = []
    for road in ("main", "merge"):
        s = np.linspace(0.0, geom.total_length(road), 300)
        pts = np.array([geom.point(road, si) for si in s])
        psi = np.array([geom.heading(road, si) for si in s])
        normal = np.stack([-np.sin(psi), np.cos(psi)], axis=1)
        lines.append((_CENTRE, pts))
        lines += [(_EDGE, pts + side * half_w * normal) for side in (-1, 1)]
    every = np.concatenate([p for _, p in lines])
    canvas = _Canvas(every.min(axis=0) - 2.0, every.max(axis=0) + 2.0)
    img = Image.new("P", canvas.size, _BG)
    img.putpalette([c for rgb in PALETTE for c in rgb])
    draw = ImageDraw.Draw(img)
    for colour, pts in lines:
        draw.line([tuple(p) for p in canvas.px(pts)], fill=colour, width=2 if colour == _EDGE else 1)
    mp = canvas.px(np.array([0.0, 0.0]))
    draw.line([(mp[0] - 4, mp[1] - 4), (mp[0] + 4, mp[1] + 4)], fill=_TEXT)
    draw.line([(mp[0] - 4, mp[1] + 4), (mp[0] + 4, mp[1] - 4)], fill=_TEXT)
    draw.text((mp[0] + 6, mp[1] + 2), "MP", fill=_TEXT, font=_font(12))
    return img, canvas


def _bodies(steps: pd.DataFrame, length_m: float, width_m: float) -> np.ndarray:
    """(rows, 4, 2) world corners of every vehicle-step: front bumper at (x, y), heading ψ."""
    x, y, psi = (steps[c].to_numpy(float) for c in ("x_m", "y_m", "psi_rad"))
    c, s = np.cos(psi), np.sin(psi)
    dx = np.array([0.0, 0.0, -length_m, -length_m])  # along the heading, from the front bumper
    dy = np.array([width_m / 2, -width_m / 2, -width_m / 2, width_m / 2])
    cx = x[:, None] + dx[None, :] * c[:, None] - dy[None, :] * s[:, None]
    cy = y[:, None] + dx[None, :] * s[:, None] + dy[None, :] * c[:, None]
    return np.stack([cx, cy], axis=-1)


def render_frames(folder: str | Path, stride: int = 1) -> tuple[list[Any], float, dict]:
    """The frames (Pillow palette images) of a run folder with steps.csv, the time between
    two frames [s], and run.json."""
    from PIL import ImageDraw

    d = Path(folder)
    if not isinstance(stride, int) or stride < 1:
        raise ConfigError(f"--stride must be an integer >= 1, got {stride!r}")
    if not (d / "steps.csv").is_file():
        raise ConfigError(f"{d}: no steps.csv; run it with --steps to animate it")
    if not (d / "run.json").is_file():
        raise ConfigError(f"{d}: no run.json; give a run folder of `cavmerge run --steps`")
    meta = json.loads((d / "run.json").read_text())
    steps = read_table(d / "steps.csv")
    if steps.empty:
        raise ConfigError(f"{d / 'steps.csv'} has no rows")
    geom = _geometry(meta)
    length = float(meta["scenario"].get("vehicle", {}).get("length_m", 5.0))
    background, canvas = _background(geom)
    state = [
        vehicle_state(bool(c), bool(i), str(f))
        for c, i, f in zip(steps["is_cav"], steps["infeasible"], steps["fallback"], strict=True)
    ]
    steps = steps.assign(_state=pd.Categorical(state, categories=STATES))
    corners = canvas.px(_bodies(steps, length, VEHICLE_WIDTH_M))
    colour = steps["_state"].cat.codes.to_numpy() + len(PALETTE) - len(STATES)
    times = np.sort(steps["time_s"].unique())
    dt = float(np.median(np.diff(times))) if len(times) > 1 else float(meta["scenario"]["mpc"]["dt_s"])
    last_seen = steps.groupby("vehicle_id")["time_s"].max()
    left_at = np.sort(last_seen.to_numpy())  # a vehicle has left after its last recorded step
    order = np.argsort(steps["time_s"].to_numpy(), kind="stable")
    t_sorted = steps["time_s"].to_numpy()[order]
    # infeasible / fallback steps before each row (in time order)
    st = steps["_state"].to_numpy()[order]
    n_inf_before = np.concatenate([[0], np.cumsum(st == "infeasible")])
    n_fb_before = np.concatenate([[0], np.cumsum(st == "fallback")])
    n_target = int(meta.get("scenario", {}).get("demand", {}).get("n_vehicles", len(last_seen)))
    title = f"{meta.get('controller', '')}, seed {meta.get('seed', '')}, {n_target} vehicles to finish"
    font, small = _font(15), _font(12)
    frames = []
    for t in times[::stride]:
        lo, hi = np.searchsorted(t_sorted, [t - 1e-9, t + 1e-9])
        idx = order[lo:hi]
        img = background.copy()
        draw = ImageDraw.Draw(img)
        for i in idx:
            draw.polygon([tuple(p) for p in corners[i]], fill=int(colour[i]), outline=_EDGE)
        n_left = int(np.searchsorted(left_at, t - 1e-9))
        n_inf, n_fb = int(n_inf_before[lo]), int(n_fb_before[lo])
        draw.text(
            (MARGIN_PX, 6),
            f"t = {t:6.1f} s    in CZ {len(idx):3d}    left the CZ {n_left:3d}    "
            f"infeasible steps {n_inf}    fallback steps {n_fb}",
            fill=_TEXT,
            font=font,
        )
        x0 = MARGIN_PX
        for k, s in enumerate(STATES):
            draw.rectangle([x0, 28, x0 + 10, 38], fill=len(PALETTE) - len(STATES) + k)
            draw.text((x0 + 14, 26), s, fill=_TEXT, font=small)
            x0 += 22 + int(draw.textlength(s, font=small))
        draw.text((x0 + 10, 26), title, fill=_TEXT, font=small)
        frames.append(img)
    return frames, dt * stride, meta


def animate_run(folder: str | Path, out_dir: str | Path | None = None, stride: int = 1,
                speed: float = 2.0) -> list[Path]:  # fmt: skip
    """Write ``run.gif`` (and ``run.mp4`` with ffmpeg) of a run folder; returns the paths.

    ``stride``: one frame every ``stride`` recorded steps; ``speed``: playback speed
    relative to real time."""
    if not speed > 0:
        raise ConfigError(f"speed must be > 0, got {speed}")
    frames, frame_dt, _ = render_frames(folder, stride)
    out = Path(out_dir) if out_dir is not None else Path(folder)
    out.mkdir(parents=True, exist_ok=True)
    ms = max(20, round(1000 * frame_dt / speed / 10) * 10)  # GIF delays are in 10 ms
    gif = out / "run.gif"
    tmp = out / ".run.gif.tmp"  # written under a temporary name, then renamed: never a half file
    try:
        frames[0].save(tmp, format="GIF", save_all=True, append_images=frames[1:], duration=ms, loop=0)
        os.replace(tmp, gif)
    finally:
        tmp.unlink(missing_ok=True)
    paths = [gif]
    ffmpeg = shutil.which("ffmpeg")
    if ffmpeg is None:
        log.info("no ffmpeg on PATH: run.mp4 not written")
        return paths
    mp4, tmp = out / "run.mp4", out / ".run.mp4.tmp"
    w, h = frames[0].size
    cmd = [ffmpeg, "-y", "-loglevel", "error", "-f", "rawvideo", "-pix_fmt", "rgb24", "-s", f"{w}x{h}",
           "-r", f"{1000 / ms:g}", "-i", "-", "-pix_fmt", "yuv420p", "-c:v", "libx264", "-f", "mp4",
           str(tmp)]  # fmt: skip
    try:
        proc = subprocess.Popen(cmd, stdin=subprocess.PIPE)
        assert proc.stdin is not None
        try:
            for f in frames:
                proc.stdin.write(f.convert("RGB").tobytes())
        finally:
            proc.stdin.close()
            proc.wait()
        if proc.returncode != 0:
            log.warning("ffmpeg failed (exit %d): run.mp4 not written", proc.returncode)
            return paths
        os.replace(tmp, mp4)
    finally:
        tmp.unlink(missing_ok=True)
    return [*paths, mp4]
