"""The PNG charts: plot_lines keeps its legend clear of the data; the robustness curves' points."""
import importlib.util
from pathlib import Path

import numpy as np

from emiff_core.curves import COLORS, H, M, W, plot_lines

_spec = importlib.util.spec_from_file_location("robustness", Path(__file__).resolve().parents[2] / "bench" / "robustness.py")
robustness = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(robustness)


def test_legend_band_stays_free_of_data():
    """Four flat lines, the top one at the data maximum: every line pixel lies below the legend's rows."""
    x = np.array([1.0, 2.0, 3.0])
    series = [(f"s{k}", x, np.full(3, 100.0 - 10 * k)) for k in range(4)]
    img = plot_lines(series, "t", "x", "y")                    # (H, W, 3) BGR
    legend_bottom = M + 16 * len(series) + 8
    inner = img[M + 2:H - M - 1, M + 2:W - M - 201]           # the plot left of the legend's text column
    rows = [np.nonzero((inner == np.array(c, np.uint8)).all(-1).any(1))[0] for c in COLORS[:4]]
    assert all(len(r) for r in rows)                          # each line is drawn
    assert min(int(r.min()) for r in rows) + M + 2 > legend_bottom


def _row(model, axis, value, ap):
    return {"model": model, "axis": axis, "value": value, "frames": 45, "ap_3d_0.5": ap - 1, "ap_bev_0.5": ap}


def test_pose_curve_starts_at_sigma_zero_from_the_synchronous_row():
    rows = [_row("a", "async_k", 0, 40.0), _row("a", "async_k", 1, 31.0), _row("a", "pose_noise_m", 0.5, 27.0),
            _row("b", "async_k", 0, 48.0), _row("b", "pose_noise_m", 0.5, 30.0)]
    x, y = robustness.curve(rows, "a", "pose_noise_m")
    assert x.tolist() == [0.0, 0.5] and y.tolist() == [40.0, 27.0]
    x, y = robustness.curve(rows, "a", "async_k")
    assert x.tolist() == [0.0, 1.0] and y.tolist() == [40.0, 31.0]
    x, y = robustness.curve(rows, "b", "pose_noise_m")
    assert y.tolist() == [48.0, 30.0]
    own_zero = rows + [_row("a", "pose_noise_m", 0.0, 39.0)]   # a measured sigma = 0 row is kept, not replaced
    x, y = robustness.curve(own_zero, "a", "pose_noise_m")
    assert x.tolist() == [0.5, 0.0] and y.tolist() == [27.0, 39.0]
