"""`emiff demo`: the whole system once, as separate processes, then a summary.

    emiff demo                                   synthetic pairs (cached), the shipped lite checkpoint, CPU
    emiff demo --data DAIR_ROOT --checkpoint CK --preset paper --device cuda      the same on real data
    emiff demo --wire boxes --checkpoint VEH_ONLY_CK --infra-checkpoint INF_ONLY_CK  late fusion, same topics

Steps: data (with no --data: `emiff sample` into a cache folder, reused; seed DEMO_SEED, not the shipped
checkpoint's training seed; the val split scenes) -> `emiff convert` of the first --frames pairs -> four
processes through launch.py: infrastructure node, vehicle node, `emiff record` (inputs, features,
detections, diagnostics, GT), `emiff replay --lock-step /vehicle/emiff/detections` -> when the replay ends,
everything stops cleanly (Ctrl-C too) -> OUT/demo.mcap (one file; opens in Foxglove) -> result JSONs
(replay/record_results.py) scored with the DAIR-V2X protocol -> BEV and camera pictures -> summary
(--json: the last line is one JSON object).
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

from msg_codec.topics import DETECTIONS, DIAGNOSTICS, FEATURE

DEMO_SEED = 2027                 # the shipped checkpoint trains on other seeds (emiff_core/checkpoints/MAKING.md)
DEMO_PAIRS, DEMO_FRAMES_PER_SCENE = 60, 10    # 6 scenes: the val split gets one (replay/synthetic/layout.py)
CACHE = Path(os.environ.get("EMIFF_CACHE", Path.home() / ".cache" / "emiff"))
REPLAY_RATE = 1000.0             # lock-step paces the replay; gaps between scenes/batches are not waited out
WAIT_MS = 60_000.0               # lock-step: every frame waits for its own feature (online == offline)


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="emiff demo", description=__doc__.split("\n")[0])
    p.add_argument("--data", type=Path, default=None, help="DAIR-V2X-C root (default: cached synthetic pairs)")
    p.add_argument("--split", default=None, help="split to replay (default: val)")
    p.add_argument("--checkpoint", default="", help="default: the shipped lite checkpoint")
    p.add_argument("--infra-checkpoint", default="",
                   help="the infrastructure node's checkpoint (default: --checkpoint); with --wire boxes an inf_only one")
    p.add_argument("--preset", default="", help="must match the checkpoint's (default: the checkpoint's)")
    p.add_argument("--device", default="cpu", help="cpu or cuda (default cpu)")
    p.add_argument("--wire", default="fp32", help="fp32 (paper), fp16, int8-per-tensor, int8-per-channel; boxes = "
                   "late fusion (--checkpoint veh_only, --infra-checkpoint inf_only)")
    p.add_argument("--fast", action=argparse.BooleanOptionalAction, default=True,
                   help="the nodes' exact fast path (equal to eager within 1e-4; default on)")
    p.add_argument("--out", type=Path, default=Path("emiff_demo"), help="output folder (default ./emiff_demo)")
    p.add_argument("--frames", type=int, default=10, help="vehicle frames to replay, 0 = the whole split (default 10)")
    p.add_argument("--json", action="store_true", help="print the summary as one JSON object on the last line")
    return p


class DemoError(Exception):
    """A step that failed; one line saying which and where its log is."""


class CheckpointUsage(DemoError):
    """--checkpoint / --preset that cannot work: exit 2 before any process starts."""


def ensure_data(data: Path | None) -> Path:
    """The DAIR-V2X-C root: given, or the synthetic demo set in the cache (generated once)."""
    if data is not None:
        return data
    root = CACHE / f"demo_synthetic_seed{DEMO_SEED}"
    if not (root / "cooperative" / "data_info.json").is_file():
        from replay.synthetic.dataset import generate
        print(f"emiff demo: generating {DEMO_PAIRS} synthetic pairs (seed {DEMO_SEED}) into {root} (once)", file=sys.stderr)
        root.parent.mkdir(parents=True, exist_ok=True)
        generate(root, DEMO_PAIRS, DEMO_SEED, frames_per_scene=DEMO_FRAMES_PER_SCENE, workers=min(os.cpu_count() or 1, 2))
    return root


def check_checkpoint(checkpoint: str, preset: str, option: str = "--checkpoint", variant: str = ""):
    """Fail before starting any process: the checkpoint loads, its preset is the one asked for and (with
    `variant`) it is that variant."""
    from emiff_core.checkpoint import CheckpointError, load_checkpoint
    try:
        cfg, _, _ = load_checkpoint(checkpoint or None)
    except CheckpointError as e:
        raise CheckpointUsage(f"{option}: {e}") from None
    if preset and preset != cfg.preset:
        raise CheckpointUsage(f"--preset {preset!r} does not match the {option} preset {cfg.preset!r}")
    if variant and cfg.variant != variant:
        raise CheckpointUsage(f"--wire boxes: {option} {checkpoint or '(shipped)'} is variant {cfg.variant!r}; "
                              f"late fusion needs a {variant!r} one")
    return cfg


def check_checkpoints(a):
    """The vehicle node's config (what the pictures are drawn with); with --wire boxes both variants checked."""
    boxes = a.wire == "boxes"
    cfg = check_checkpoint(a.checkpoint, a.preset, "--checkpoint", "veh_only" if boxes else "")
    if boxes or a.infra_checkpoint:
        check_checkpoint(a.infra_checkpoint or a.checkpoint, a.preset or cfg.preset, "--infra-checkpoint",
                         "inf_only" if boxes else "")
    return cfg


def processes(a, input_mcap: Path, rec_path: Path, logs: Path, n_frames: int) -> list:
    from emiff_cli.launch import Proc
    from emiff_core.device import cores_available
    from ros_runtime.ros_env import ros_env
    from msg_codec.topics import GT_BOXES, VEHICLE_POSE
    from replay.convert import TOPIC_TYPES
    py, env = sys.executable, ros_env()
    # both nodes share this host's cores: half each (1 on 2 cores), so their thread teams never oversubscribe
    # the cores (docs/realtime.md: 2 threads each were 2.6-6.4x slower than 1 each on a busy 2-core host).
    # lock-step: every frame must arrive, so the nodes read the replay RELIABLE (their default, best_effort,
    # is for camera drivers that publish with the sensor-data QoS)
    threads = max(1, cores_available() // 2)
    node = ["-p", f"device:={a.device}", "-p", "sensor_qos:=reliable", "-p", f"fast:={str(a.fast).lower()}",
            "-p", f"threads:={threads}"]  # `-p x:=` (empty) parses as no value
    node += ["-p", f"preset:={a.preset}"] if a.preset else []
    vehicle_ck = ["-p", f"checkpoint:={a.checkpoint}"] if a.checkpoint else []
    infra_ck = ["-p", f"checkpoint:={a.infra_checkpoint or a.checkpoint}"] if a.infra_checkpoint or a.checkpoint else []
    inputs = [t for t in TOPIC_TYPES if t != GT_BOXES]
    record = [FEATURE, DETECTIONS, DIAGNOSTICS, *inputs, GT_BOXES]
    # the replay starts when each input has its two readers (its node and the recorder) and GT its one (the
    # recorder): a node still discovering would miss the first frame and the vehicle would wait WAIT_MS for it.
    # With --wire boxes the infrastructure node reads the vehicle pose too (it sends boxes in the vehicle frame).
    readers = [arg for t in inputs
               for arg in ("--readers", f"{t}={3 if a.wire == 'boxes' and t == VEHICLE_POSE else 2}")]
    return [
        Proc("infra", [py, "-m", "emiff_infra_node", "--ros-args", *node, *infra_ck, "-p", f"wire:={a.wire}"], env,
             logs / "infra.log"),
        Proc("vehicle", [py, "-m", "emiff_vehicle_node", "--ros-args", *node, *vehicle_ck, "-p", f"wait_ms:={WAIT_MS}"],
             env, logs / "vehicle.log"),
        Proc("record", [py, "-m", "emiff_cli", "record", *record, "-o", str(rec_path), "--discover-timeout", "300"],
             env, logs / "record.log"),
        Proc("replay", [py, "-m", "emiff_cli", "replay", str(input_mcap), "--lock-step", DETECTIONS, "--rate",
                        str(REPLAY_RATE), "--wait-subscribers", "300", "--lock-timeout", "120", "--limit", str(n_frames),
                        *readers],
             env, logs / "replay.log"),
    ]


def finalize_recording(rec_path: Path, input_mcap: Path, out_mcap: Path, args_meta: dict[str, str]) -> None:
    """OUT/demo.mcap = the recording (exact CDR lengths) + the pair ids, so `emiff eval --mcap` can score it."""
    from replay.convert import METADATA_PAIRS, TF_TYPE
    from replay.mcap_io import McapWriter, exact_cdr, iter_raw, msg_class, read_metadata, read_summary
    classes: dict[str, type] = {}
    with McapWriter(out_mcap, library="emiff demo") as w:
        for c in read_summary(rec_path).channels:   # the recorded offered QoS (and TF channels) carried over
            w.channel(c.topic, c.type_name, c.offered_qos)
        for m in iter_raw(rec_path):
            if m.type_name == TF_TYPE:   # written by the recorder itself (no rclpy class): already exact
                w.write(m.topic, m.type_name, m.data, m.log_time_ns, m.publish_time_ns)
                continue
            cls = classes.setdefault(m.type_name, msg_class(m.type_name))
            w.write(m.topic, m.type_name, exact_cdr(m.data, cls), m.log_time_ns, m.publish_time_ns)
        w.add_metadata(METADATA_PAIRS, read_metadata(input_mcap)[METADATA_PAIRS])
        w.add_metadata("emiff.demo", args_meta)
    rec_path.unlink()


def _pct(values: list[float]) -> dict[str, float]:
    v = np.asarray(values, dtype=np.float64)
    return {"p50": round(float(np.percentile(v, 50)), 2), "p95": round(float(np.percentile(v, 95)), 2)} if v.size else {}


def summarize(mcap: Path, pairs, results_dir: Path) -> tuple[dict, object]:
    """The summary numbers of a finalized demo recording (AP via record_results + the evaluator)."""
    from emiff_cli.eval_cmd import score
    from emiff_core.results import read_results
    from replay.record_results import mcap_to_results, read_recording
    rec = read_recording(mcap)
    vd = [f.diag.timings_ms for f in rec.frames if f.diag is not None]
    fused = sum(f.diag is not None and f.diag.fused for f in rec.frames)
    lat = {f"vehicle.{k}": _pct([d[k] for d in vd if k in d])
           for k in ("decode_ms", "prepare_ms", "model_ms", "frame_ms", "waited_ms")}
    lat.update({f"infra.{k}": _pct([d.timings_ms[k] for d in rec.infra_diag if k in d.timings_ms])
                for k in ("decode_ms", "prepare_ms", "model_ms", "encode_ms", "frame_ms")})
    feats = list(rec.features.values())
    res, _, _, _ = score(pairs, read_results(mcap_to_results(mcap, results_dir)), "dair")
    diags = [f.diag for f in rec.frames if f.diag is not None]
    counted = {k: diags[-1].count(k) if diags else 0 for k in ("frames_dropped", "frames_failed", "bad_features")}
    return {"frames": len(rec.frames), "fused": fused, "vehicle_only": len(rec.frames) - fused, **counted,
            "feature_payload_bytes": float(np.mean([f[0] for f in feats])) if feats else 0.0,
            "feature_message_bytes": float(np.mean([f[1] for f in feats])) if feats else 0.0,
            "boxes_per_frame": float(np.mean([len(f.boxes) for f in rec.frames])) if rec.frames else 0.0,
            "ap_3d_0.5": res["3d"]["0.5"]["overall"], "ap_bev_0.5": res["bev"]["0.5"]["overall"],
            "ap_bev_0.5_50-100": res["bev"]["0.5"]["50-100"], "latency_ms": lat, "mcap": str(mcap)}, rec


def draw_frames(rec, pairs, cfg, out: Path) -> Path:
    """OUT/pictures/{vehicle_id}_bev.png and {vehicle_id}_cameras.png per recorded frame."""
    import cv2
    from emiff_cli.draw import bev_image, camera_strip
    by_id = {p.vehicle_id: p for p in pairs}
    pic = out / "pictures"
    pic.mkdir(parents=True, exist_ok=True)
    for fr in rec.frames:
        p = by_id.get(fr.vehicle_id)
        if p is None:
            continue
        cv2.imwrite(str(pic / f"{fr.vehicle_id}_bev.png"),
                    bev_image(p.gt_boxes, fr.boxes, fr.scores, cfg.point_cloud_range, title=fr.vehicle_id))
        views = [("vehicle", cv2.imread(str(p.vehicle_image)), p.vehicle_cam.K, p.E_v),
                 ("infrastructure", cv2.imread(str(p.infra_image)), p.infra_cam.K, p.E_i)]
        cv2.imwrite(str(pic / f"{fr.vehicle_id}_cameras.png"), camera_strip(views, p.gt_boxes, fr.boxes))
    return pic


def print_summary(s: dict) -> None:
    print(f"frames {s['frames']}: fused {s['fused']}, vehicle-only {s['vehicle_only']}; "
          f"{s['boxes_per_frame']:.1f} boxes per frame")
    print(f"dropped frames {s['frames_dropped']} (incomplete, overload or lost: /diagnostics frames_dropped), "
          f"failed frames {s['frames_failed']}, bad features {s['bad_features']}")
    print(f"feature: {s['feature_payload_bytes']:.0f} B tensor payload, {s['feature_message_bytes']:.0f} B per "
          f"serialized message")
    print(f"AP_3D@0.5 {s['ap_3d_0.5']:.2f}  AP_BEV@0.5 {s['ap_bev_0.5']:.2f}  (DAIR-V2X protocol, overall)")
    print("latency ms (p50 / p95):")
    for k, v in s["latency_ms"].items():
        if v:
            print(f"  {k:<22} {v['p50']:>9.1f} {v['p95']:>9.1f}")
    print(f"recording: {s['mcap']}\npictures:  {s['pictures']}")


def run(a) -> dict:
    from emiff_cli.launch import Launcher, exit_status
    from emiff_core.data import load_pairs
    from replay.convert import convert
    from ros_runtime.shm_clean import clean_dead_segments
    n_files, n_bytes = clean_dead_segments()   # what processes killed earlier left in /dev/shm
    if n_files:
        print(f"emiff demo: removed {n_files} shared-memory files of dead processes ({n_bytes / 1e6:.0f} MB)",
              file=sys.stderr)
    from replay.out_path import check_output_dir
    check_output_dir(a.out, datasets=[a.data] if a.data is not None else [])
    out = a.out.resolve()
    logs = out / "logs"
    logs.mkdir(parents=True, exist_ok=True)
    root = ensure_data(a.data)
    split = a.split or "val"
    limit = a.frames or None
    cfg = check_checkpoints(a)
    pairs = load_pairs(root, split=split, limit=limit)
    if not pairs:
        raise DemoError(f"split {split!r} of {root} has no frames")
    input_mcap, rec_path, mcap = out / "input.mcap", out / "recording.partial.mcap", out / "demo.mcap"
    convert(root, input_mcap, split=split, limit=limit, progress=False)
    t0 = time.monotonic()
    launcher = Launcher(processes(a, input_mcap, rec_path, logs, len(pairs)),
                        on_event=lambda line: print(f"emiff demo: {line}", file=sys.stderr))
    codes = launcher.run()
    if launcher.stop.is_set():
        raise KeyboardInterrupt
    if exit_status(codes) or not rec_path.is_file():
        raise DemoError(f"a process failed (exit codes {codes}); see the logs in {logs}")
    finalize_recording(rec_path, input_mcap, mcap, {"data": str(root), "split": split, "frames": str(len(pairs)),
                                                    "checkpoint": a.checkpoint, "infra_checkpoint": a.infra_checkpoint,
                                                    "wire": a.wire, "device": a.device})
    summary, rec = summarize(mcap, pairs, out / "results")
    summary.update(pictures=str(draw_frames(rec, pairs, cfg, out)), wall_s=round(time.monotonic() - t0, 1),
                   preset=cfg.preset, wire=a.wire, split=split, exit_codes=codes)
    if summary["frames"] != len(pairs):
        raise DemoError(f"{summary['frames']} detections recorded for {len(pairs)} frames; see the logs in {logs}")
    return summary


def main(argv: list[str] | None = None) -> int:
    a = _parser().parse_args(argv)
    if a.frames < 0:
        print(f"emiff demo: --frames {a.frames}: expected >= 0", file=sys.stderr)
        return 2
    from emiff_core.data import DatasetError
    from replay.mcap_io import McapIOError
    try:
        summary = run(a)
    except KeyboardInterrupt:
        print("emiff demo: interrupted; every process was stopped", file=sys.stderr)
        return 130
    except CheckpointUsage as e:
        print(f"emiff demo: {e}", file=sys.stderr)
        return 2
    except (DemoError, DatasetError, McapIOError, ValueError, OSError) as e:
        print(f"emiff demo: {e}", file=sys.stderr)
        return 1
    print_summary(summary)
    if a.json:
        print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    sys.exit(main())
