"""`emiff demo --frames N --json` end to end on the tiny set: the JSON line, one MCAP with every topic that
reads back with mcap_ros2, result files, pictures. And the synthetic cache is generated once, then reused."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import cv2
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

from replay.convert import METADATA_PAIRS, TOPIC_TYPES

KEYS = ("frames", "fused", "vehicle_only", "feature_payload_bytes", "feature_message_bytes", "ap_3d_0.5",
        "ap_bev_0.5", "latency_ms", "mcap")
N = 3


def test_demo_json_mcap_and_pictures(ros_domain, tiny_set, tmp_path):
    out = tmp_path / "demo"
    res = subprocess.run([sys.executable, "-m", "emiff_cli", "demo", "--data", str(tiny_set.root), "--checkpoint",
                          str(tiny_set.checkpoint), "--preset", "tiny", "--frames", str(N), "--out", str(out), "--json"],
                         env=ros_domain, capture_output=True, text=True, timeout=400)
    assert res.returncode == 0, res.stderr[-3000:]
    s = json.loads(res.stdout.strip().splitlines()[-1])
    assert all(k in s for k in KEYS), sorted(s)
    assert (s["frames"], s["fused"], s["vehicle_only"]) == (N, N, 0)
    assert s["exit_codes"] == {"infra": 0, "vehicle": 0, "record": 0, "replay": 0}
    assert 0 < s["feature_payload_bytes"] < s["feature_message_bytes"]
    assert s["latency_ms"]["vehicle.model_ms"]["p50"] > 0 and s["latency_ms"]["infra.model_ms"]["p95"] > 0
    assert s["latency_ms"]["vehicle.decode_ms"]["p50"] > 0 and s["latency_ms"]["infra.decode_ms"]["p50"] > 0
    mcap = Path(s["mcap"])
    with open(mcap, "rb") as f:
        reader = make_reader(f, validate_crcs=True, decoder_factories=[DecoderFactory()])
        decoded = list(reader.iter_decoded_messages())
        meta = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
    by_topic: dict[str, list] = {}
    for _, channel, _, msg in decoded:
        by_topic.setdefault(channel.topic, []).append(msg)
    want = set(TOPIC_TYPES) | {"/infrastructure/emiff/feature", "/vehicle/emiff/detections", "/diagnostics",
                                "/tf", "/tf_static"}
    assert set(by_topic) == want
    with open(mcap, "rb") as f:   # each channel keeps the QoS its publisher offered (rosbag2's channel metadata)
        offered = {c.topic: c.metadata["offered_qos_profiles"] for c in make_reader(f).get_summary().channels.values()}
    assert "durability: transient_local" in offered["/infrastructure/emiff/feature"]
    assert "reliability: reliable" in offered["/vehicle/camera/image/compressed"]
    assert len(by_topic["/vehicle/emiff/detections"]) == N and len(by_topic["/vehicle/camera/image/compressed"]) == N
    assert all(m.format.startswith("emiff/v1") for m in by_topic["/infrastructure/emiff/feature"])
    assert METADATA_PAIRS in meta
    # AP from the recorded detections: result files for the replayed frames, ab_cost = the feature payload
    results = sorted((out / "results").glob("*.json"))
    assert [r.stem for r in results] == [p.vehicle_id for p in tiny_set.pairs_of_split("val")[:N]]
    assert {json.loads(r.read_text())["ab_cost"] for r in results} == {int(s["feature_payload_bytes"])}
    for r in results:
        for kind in ("bev", "cameras"):
            img = cv2.imread(str(Path(s["pictures"]) / f"{r.stem}_{kind}.png"))
            assert img is not None and img.shape[0] > 100 and img.std() > 0


def test_synthetic_cache_is_made_once_then_reused(tmp_path, monkeypatch):
    from emiff_cli import demo
    monkeypatch.setattr(demo, "CACHE", tmp_path / "cache")
    monkeypatch.setattr(demo, "DEMO_PAIRS", 2)
    monkeypatch.setattr(demo, "DEMO_FRAMES_PER_SCENE", 1)
    root = demo.ensure_data(None)
    assert root.parent == tmp_path / "cache" and str(demo.DEMO_SEED) in root.name
    info = root / "cooperative" / "data_info.json"
    stamp = info.stat().st_mtime_ns
    assert demo.ensure_data(None) == root and info.stat().st_mtime_ns == stamp     # reused, not rewritten
    assert demo.ensure_data(tmp_path / "given") == tmp_path / "given"              # --data wins


def test_demo_late_fusion_over_the_same_topics(ros_domain, tiny_set, tmp_path):
    """--wire boxes: the infrastructure node sends its inf_only boxes on the feature topic, the vehicle fuses
    them with its veh_only boxes; the summary and the results count the boxes' bytes (64 B each) as AB."""
    from tests.nodes.conftest import make_lf_checkpoints
    veh, inf = make_lf_checkpoints(tmp_path)
    out = tmp_path / "demo"
    res = subprocess.run([sys.executable, "-m", "emiff_cli", "demo", "--data", str(tiny_set.root), "--wire", "boxes",
                          "--checkpoint", str(veh), "--infra-checkpoint", str(inf), "--frames", str(N),
                          "--out", str(out), "--json"], env=ros_domain, capture_output=True, text=True, timeout=400)
    assert res.returncode == 0, res.stderr[-3000:]
    s = json.loads(res.stdout.strip().splitlines()[-1])
    assert (s["frames"], s["fused"], s["wire"]) == (N, N, "boxes")
    with open(s["mcap"], "rb") as f:
        feats = [msg for _, ch, _, msg in make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages()
                 if ch.topic == "/infrastructure/emiff/feature"]
    assert len(feats) == N and all(m.format == "emiff_boxes/v1" for m in feats)
    payloads = [len(m.data) - 164 for m in feats]
    assert all(b % 64 == 0 for b in payloads) and any(payloads)
    assert abs(s["feature_payload_bytes"] - sum(payloads) / N) < 1e-6
    costs = sorted(json.loads(r.read_text())["ab_cost"] for r in (out / "results").glob("*.json"))
    assert costs == sorted(payloads)


def test_demo_late_fusion_refuses_a_feature_checkpoint_before_starting(tiny_set, tmp_path):
    res = subprocess.run([sys.executable, "-m", "emiff_cli", "demo", "--data", str(tiny_set.root), "--wire", "boxes",
                          "--checkpoint", str(tiny_set.checkpoint), "--out", str(tmp_path / "demo")],
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 2
    assert res.stderr.strip().splitlines()[-1].endswith("is variant 'emiff'; late fusion needs a 'veh_only' one")
    assert not (tmp_path / "demo" / "logs" / "infra.log").exists()
