"""`cavmerge plot RUN --animate`: one GIF frame per recorded step (or per stride), the
vehicles drawn in their state's colour."""

import math
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from PIL import Image

from cavmerge import cli
from cavmerge.config import load_scenario
from cavmerge.run.experiment import run_scenario
from cavmerge.run.visual import STATE_RGB
from cavmerge.study.animate import HEADER_PX, render_frames

ROOT = Path(__file__).resolve().parents[1]
TINY = ROOT / "scenarios" / "tiny.toml"


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("anim") / "run"
    # the open-entry protocol: its close arrivals give infeasible steps to colour (under the
    # default admission the tiny run has none)
    sc = load_scenario(TINY, {"entry.mode": "open", "sequencing": "fifo", "mpc.state_barriers": "always"})
    run_scenario(sc, seed=1, out_dir=out, steps=True)
    return out


def _colours(img):
    """Colours of the road area (below the header with its legend)."""
    rgb = np.asarray(img.convert("RGB"))[HEADER_PX:].reshape(-1, 3)
    return {tuple(c) for c in np.unique(rgb, axis=0)}


@pytest.mark.parametrize("stride", [1, 3])
def test_gif_has_one_frame_per_step_or_stride(run_dir, tmp_path, stride):
    args = ["plot", str(run_dir), "--animate", "--out", str(tmp_path)]
    assert cli.main([*args, "--stride", str(stride)]) == 0
    steps = pd.read_csv(run_dir / "steps.csv")
    n_times = steps["time_s"].nunique()
    with Image.open(tmp_path / "run.gif") as gif:
        assert gif.format == "GIF" and gif.is_animated
        assert gif.n_frames == math.ceil(n_times / stride)
        assert gif.info["duration"] == 100 * stride  # 0.2 s steps at twice real time
        gif.seek(gif.n_frames // 2)
        assert gif.size[0] == 960


@pytest.mark.skipif(shutil.which("ffprobe") is None, reason="needs ffmpeg (apt-get install ffmpeg)")
def test_mp4_has_the_frames_of_the_gif(run_dir, tmp_path):
    assert cli.main(["plot", str(run_dir), "--animate", "--stride", "2", "--out", str(tmp_path)]) == 0
    p = subprocess.run(
        ["ffprobe", "-v", "error", "-count_frames", "-show_entries", "stream=nb_read_frames",
         "-of", "csv=p=0", str(tmp_path / "run.mp4")],
        capture_output=True, text=True, check=True,
    )  # fmt: skip
    with Image.open(tmp_path / "run.gif") as gif:
        assert int(p.stdout.strip()) == gif.n_frames > 10


def test_frames_show_each_vehicle_in_its_state_colour(run_dir):
    frames, frame_dt, _ = render_frames(run_dir)
    steps = pd.read_csv(run_dir / "steps.csv", keep_default_na=False, na_values=["nan"])
    times = np.sort(steps["time_s"].unique())
    assert len(frames) == len(times) and frame_dt == pytest.approx(0.2)
    red, blue = STATE_RGB["infeasible"], STATE_RGB["feasible"]
    by_time = steps.groupby("time_s")["infeasible"].agg(["sum", "size"])
    bad_t = by_time.index[by_time["sum"] > 0]
    good_t = by_time.index[(by_time["sum"] == 0) & (by_time["size"] > 0)]
    assert len(bad_t) > 0 and len(good_t) > 0  # the tiny run has both
    for t in (bad_t[0], good_t[len(good_t) // 2]):
        i = int(np.searchsorted(times, t))
        colours = _colours(frames[i])
        assert (red in colours) == (t in set(bad_t)), t
        assert (blue in colours) == bool(((steps["time_s"] == t) & (steps["infeasible"] == 0)).any())


def test_animate_needs_a_run_folder_with_steps(tmp_path, capsys):
    assert cli.main(["plot", str(tmp_path), "--animate"]) == 2
    (tmp_path / "run.json").write_text("{}")
    assert cli.main(["plot", str(tmp_path), "--animate"]) == 2
    assert "steps.csv" in capsys.readouterr().err
