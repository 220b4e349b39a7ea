"""The experiment scripts end to end at a tiny budget: compression sweep (train, resume, score, table, PNG),
wire-AP table, robustness curves. They only have to run and be consistent; the numbers come from real runs."""
import json
import subprocess
import sys
from pathlib import Path

import cv2
import pytest
from tests.core.small_train import SMALL, sample_root

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def data_root(tmp_path_factory):
    return sample_root(tmp_path_factory, pairs=3, seed=4)


def _bench(script, *args):
    return subprocess.run([sys.executable, str(ROOT / "bench" / script), *args], capture_output=True, text=True,
                          cwd=ROOT, timeout=900)


def test_compression_curve_trains_scores_and_resumes(tmp_path, data_root):
    args = ["--data", str(data_root), "--split", "all", "--val-split", "all", "--preset", "tiny", "--points", "16:256",
            "--epochs", "1", "--max-steps", "1", "--limit", "1", "--val-limit", "2", "--train-arg=--repeat=1",
            *SMALL, "--out", str(tmp_path)]
    r = _bench("compression_curve.py", *args)
    assert r.returncode == 0, r.stderr[-2000:]
    score = json.loads((tmp_path / "ccr16_scr256" / "score.json").read_text())
    assert score["bytes"] == 4 * score["shape"][2] * score["shape"][3] and score["cr"] == 4096
    assert "| 16 | 256 | 4096 |" in (tmp_path / "compression.md").read_text()
    assert cv2.imread(str(tmp_path / "compression.png")).shape == (360, 640, 3)
    steps = (tmp_path / "ccr16_scr256" / "metrics.jsonl").read_text()
    r2 = _bench("compression_curve.py", *args)                     # the same command again: nothing retrained
    assert r2.returncode == 0 and "emiff train" not in r2.stderr
    assert (tmp_path / "ccr16_scr256" / "metrics.jsonl").read_text() == steps


def test_wire_ap_and_robustness_on_the_shipped_checkpoint(tmp_path, data_root):
    r = _bench("wire_ap.py", "--data", str(data_root), "--split", "all", "--limit", "1",
               "--wires", "fp32", "int8-per-channel", "--out", str(tmp_path / "w"))
    assert r.returncode == 0, r.stderr[-2000:]
    rows = json.loads((tmp_path / "w" / "wire_ap.json").read_text())
    fp32, int8 = rows
    assert fp32["ab_bytes"] == 3840 and int8["ab_bytes"] == 960 + 4      # lite f_T (1, 1, 24, 40), one scale
    assert fp32["frame_bytes"] > fp32["ab_bytes"] and int8["frame_zstd_bytes"] <= int8["frame_bytes"] + 32
    r = _bench("robustness.py", "--data", str(data_root), "--split", "all", "--limit", "2", "--async-k", "0", "1",
               "--pose-noise-m", "1", "--checkpoint", "emiff=emiff_core/checkpoints/lite_synthetic.pt",
               "--out", str(tmp_path / "r"))
    assert r.returncode == 0, r.stderr[-2000:]
    rows = json.loads((tmp_path / "r" / "robustness.json").read_text())
    assert [(x["axis"], x["value"]) for x in rows] == [("async_k", 0), ("async_k", 1), ("pose_noise_m", 1.0)]
    assert all(x["frames"] == 2 for x in rows)                           # --limit applies after the async filter
    assert cv2.imread(str(tmp_path / "r" / "robustness.png")).shape == (360, 1280, 3)


def test_compression_curve_stopped_point_is_not_taken_for_finished(tmp_path, data_root):
    """SIGINT while a point trains: last.pt is saved, no trained.json, a one-line message; the same command
    resumes the point from its step instead of scoring a half-trained run."""
    import signal
    import time
    args = ["--data", str(data_root), "--split", "all", "--val-split", "all", "--preset", "tiny", "--points", "16:4",
            "--epochs", "50", "--limit", "1", "--val-limit", "2", "--train-arg=--repeat=1", *SMALL, "--out", str(tmp_path)]
    proc = subprocess.Popen([sys.executable, str(ROOT / "bench" / "compression_curve.py"), *args], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    metrics = tmp_path / "ccr16_scr4" / "metrics.jsonl"
    deadline = time.monotonic() + 300
    while time.monotonic() < deadline and not (metrics.is_file() and metrics.read_text().strip()):
        time.sleep(0.2)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=300)
    assert proc.returncode == 1, err[-2000:]
    assert err.strip().splitlines()[-1].startswith("compression_curve: stopped while training")
    run = tmp_path / "ccr16_scr4"
    assert (run / "last.pt").is_file() and not (run / "trained.json").exists() and not (run / "score.json").exists()
    done = len(metrics.read_text().splitlines())
    r = _bench("compression_curve.py", *args, "--max-steps", str(done + 1))   # one more step, then score
    assert r.returncode == 0, r.stderr[-2000:]
    assert "--resume" in r.stderr and (run / "trained.json").is_file()
    steps = [json.loads(x)["step"] for x in metrics.read_text().splitlines()]
    assert steps == list(range(1, done + 2))
