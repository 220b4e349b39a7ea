"""bench/bench_nodes.py, the real-time bench, runs end to end (two node processes, tiny preset, two pairs per
phase) and its JSON line holds the headline fields with sane values; the numbers themselves are the README's."""
from __future__ import annotations

import json
import subprocess
import sys

from pathlib import Path

REPO = Path(__file__).resolve().parents[2]


def test_bench_nodes_json_line(ros_domain, tiny_set, tmp_path):
    cmd = [sys.executable, str(REPO / "bench" / "bench_nodes.py"), "--preset", "tiny", "--pairs", "3",
           "--checkpoint", str(tiny_set.checkpoint), "--data", str(tiny_set.root), "--node-threads", "1",
           "--domain", ros_domain["ROS_DOMAIN_ID"], "--ahead", "--json"]
    out = subprocess.run(cmd, env=ros_domain, capture_output=True, text=True, timeout=600, cwd=tmp_path)
    assert out.returncode == 0, out.stderr[-3000:]
    res = json.loads(out.stdout.strip().splitlines()[-1])
    for k in ("vehicle_frame_ms_p50", "vehicle_compute_ms_p50", "infra_frame_ms_p50", "end_to_end_ms_p50",
              "vehicle_node_over_plain", "infra_node_over_plain"):
        assert res[k] > 0, k
    assert res["exact_max_diff"] < 1e-4 and res["fast"] and res["ahead"]
    assert "fused 2/2" in out.stdout          # both timed frames of each phase used their feature
