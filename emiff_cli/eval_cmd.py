"""`emiff eval`: score result JSONs (or a checkpoint, or a recording) with the DAIR-V2X protocol.

    emiff eval --results DIR --data DAIR_ROOT --split val [--split-file F] [--protocol dair|emiff] [--json]
    emiff eval --checkpoint CK [--out RESULTS] [--device cpu] [--async-k K] [--pose-noise-m S] --data DAIR_ROOT ...
    emiff eval --late-fusion VEH_CK INF_CK [--out RESULTS] --data DAIR_ROOT --split val ...
    emiff eval --mcap REC.mcap [--out RESULTS] --data DAIR_ROOT --split val ...

GT comes from the DAIR-V2X-C reader (emiff_core.data.load_pairs: cooperative data_info order, car superclass,
world_8_points), mapped to vehicle_lidar with the true inverse of T_world_vehicle_lidar (the toolkit uses
np.matrix(R).I). A split frame without a result file is scored as an empty prediction (no box) and counted;
result files of frames outside the split are ignored and counted. With --mcap only the recorded frames are
scored (a recording of 10 frames is not 170 empty ones), and the split frames absent from it are counted. Protocol: emiff_core/evaluate.py.
--checkpoint runs the model on the split's pairs in memory (emiff_core/validate.py) with a progress bar,
writes OUT/{vehicle_id}.json and OUT/pairing.json (which infrastructure frame each vehicle frame used: with
--async-k K, frame i-k), and scores them. --late-fusion runs a veh_only and an inf_only checkpoint and
merges their boxes (emiff_core/late_fusion.py).
With --json the LAST stdout line is the result object (NaN written as null).
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
from pathlib import Path

from emiff_core.checkpoint import CheckpointError
from emiff_core.data import DatasetError, load_pairs
from emiff_core.evaluate import BUCKETS, PROTOCOLS, THRESHOLDS, EvalError
from emiff_core.results import ResultsError, read_results
from emiff_core.scoring import score  # noqa: F401  (also imported from here by demo and tests)
from replay.out_path import OutputPathError

class _Exit(Exception):
    """A one-line failure with an exit code."""

    def __init__(self, message: str, code: int = 1):
        super().__init__(message)
        self.code = code


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="emiff eval", description="Score detections with the DAIR-V2X VIC3D protocol "
                                "(AP_3D / AP_BEV at IoU 0.3/0.5/0.7, Overall and 0-30/30-50/50-100 m, AB).")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--results", type=Path, help="folder of {vehicle_id}.json result files")
    src.add_argument("--checkpoint", type=Path, help="run this checkpoint on the split first, then score")
    src.add_argument("--mcap", type=Path, help="recording of /vehicle/emiff/detections to score")
    src.add_argument("--late-fusion", type=Path, nargs=2, metavar=("VEH_CK", "INF_CK"),
                     help="late fusion of a veh_only and an inf_only checkpoint (boxes cross the link)")
    p.add_argument("--out", type=Path, help="where --checkpoint/--mcap write result files (default: a new temp folder)")
    p.add_argument("--device", default="auto", help="torch device for --checkpoint (default auto)")
    p.add_argument("--no-infra", action="store_true",
                   help="--checkpoint: score the vehicle-only fallback (no infrastructure feature, AB 0)")
    p.add_argument("--wire", default=None, help="--checkpoint: simulate the link (fp32, fp16, int8-per-tensor, ...)")
    p.add_argument("--fast", action=argparse.BooleanOptionalAction, default=True,
                   help="--checkpoint: the nodes' exact fast path (equal to eager within 1e-4; default on)")
    p.add_argument("--bf16", action="store_true", help="--checkpoint: conv-heavy modules in bf16 (faster, NOT exact)")
    p.add_argument("--data", type=Path, required=True, help="DAIR-V2X-C root (cooperative-vehicle-infrastructure/)")
    p.add_argument("--split", default="val", help="cooperative split: train/val/test/test_A or all (default val)")
    p.add_argument("--split-file", type=Path, help="split JSON (default: DATA/cooperative-split-data.json, else bundled)")
    p.add_argument("--async-k", type=int, default=0,
                   help="VIC-Async-k: vehicle frame i with infrastructure frame i-k (default 0, VIC-Sync)")
    p.add_argument("--pose-noise-m", type=float, default=0.0,
                   help="--checkpoint/--late-fusion: Gaussian x/y translation error (sigma, metres) on the infra pose")
    p.add_argument("--seed", type=int, default=0, help="seed of the pose noise (per frame)")
    p.add_argument("--lf-infra-score", type=float, default=None, metavar="F",
                   help="--late-fusion: score factor of an infrastructure box no vehicle box matched (default 0.4, "
                        "OpenDAIRV2X's; 1.0 keeps the roadside's scores)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    p.add_argument("--protocol", choices=PROTOCOLS, default="dair", help="dair (OpenDAIRV2X) or emiff (docs/evaluation.md#emiffs-protocol)")
    p.add_argument("--json", action="store_true", help="print the result object as the last line")
    return p


def _load_models(args) -> list:
    """--checkpoint / --late-fusion: the detector(s), built and loaded (weights checked against the config)."""
    cks = ([args.checkpoint] if args.checkpoint is not None else []) + list(args.late_fusion or [])
    if not cks:
        return []
    from emiff_core.device import pick_device
    from emiff_core.infer import load_model
    device = pick_device(args.device)
    wire = args.wire if args.checkpoint is not None else None
    return [load_model(ck, device, wire, args.fast, args.bf16) for ck in cks]


def _run_models(args, pairs, out: Path) -> Path:
    """--checkpoint / --late-fusion: run on `pairs` (the split, VIC-Async-k if asked), write OUT; -> OUT."""
    from emiff_core.device import pick_device
    from emiff_core.validate import pairing_manifest, predict_pairs
    device = pick_device(args.device)
    kw = dict(pose_noise_m=args.pose_noise_m, seed=args.seed, progress=not args.no_progress)
    out.mkdir(parents=True, exist_ok=True)
    (out / "pairing.json").write_text(json.dumps(pairing_manifest(pairs), indent=1))
    if args.checkpoint is not None:
        predict_pairs(args.models[0], pairs, device, no_infra=args.no_infra, out_dir=out, **kw)
        return out
    from emiff_core.late_fusion import predict_late_fusion
    veh, inf = args.models
    if args.lf_infra_score is not None:
        kw["unmatched_infra_score"] = args.lf_infra_score
    predict_late_fusion(veh, inf, pairs, device, out_dir=out, **kw)
    return out


def _source_dir(args, pairs) -> Path:
    """The folder of result files: given, or produced by an extension source."""
    if args.results is not None:
        return args.results
    kind = "mcap" if args.mcap is not None else "checkpoint"
    if kind == "mcap" and args.pose_noise_m:
        raise _Exit("emiff eval --mcap: the recording's detections are fixed; --pose-noise-m needs --checkpoint", 2)
    if args.out is None:
        args.temp_out = out = Path(tempfile.mkdtemp(prefix=f"emiff_eval_{kind}_"))   # removed if eval fails
    else:
        from replay.out_path import check_output_dir
        out = check_output_dir(args.out, datasets=[args.data] if args.data else [])
    print(f"writing result files to {out}")
    if kind == "checkpoint":
        return _run_models(args, pairs, out)
    from replay.record_results import mcap_to_results
    return Path(mcap_to_results(args.mcap, out))


def format_table(res: dict, num_gt: dict[str, int], protocol: str) -> str:
    head = f"{'range':<9}" + "".join(f"{'AP_3D@' + str(t):>10}" for t in THRESHOLDS) + \
        "".join(f"{'AP_BEV@' + str(t):>11}" for t in THRESHOLDS) + f"{'#GT':>8}"
    lines = [f"protocol {protocol}, {res['frames']} frames", head]
    for name, _, _ in BUCKETS:
        label = name if name == "overall" else f"{name} m"
        row = f"{label:<9}" + "".join(f"{res['3d'][str(t)][name]:>10.2f}" for t in THRESHOLDS)
        row += "".join(f"{res['bev'][str(t)][name]:>11.2f}" for t in THRESHOLDS) + f"{num_gt[name]:>8d}"
        lines.append(row)
    lines.append(f"AB {res['ab_bytes']:.2f} bytes/frame")
    return "\n".join(lines)


def _json_safe(obj):
    if isinstance(obj, dict):
        return {k: _json_safe(v) for k, v in obj.items()}
    return None if isinstance(obj, float) and math.isnan(obj) else obj


def _drop_temp(args) -> None:
    """A failed eval leaves no temp folder of its own behind (a folder given with --out is the user's)."""
    import shutil
    tmp = getattr(args, "temp_out", None)
    if tmp is not None:
        shutil.rmtree(tmp, ignore_errors=True)
        print(f"removed {tmp}")


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    try:
        if args.pose_noise_m < 0 or not math.isfinite(args.pose_noise_m):
            raise _Exit(f"emiff eval: --pose-noise-m {args.pose_noise_m}: expected a finite sigma >= 0 (metres)", 2)
        if args.lf_infra_score is not None and (args.late_fusion is None or not 0 <= args.lf_infra_score <= 1):
            raise _Exit(f"emiff eval: --lf-infra-score {args.lf_infra_score}: expected a factor in [0, 1] with "
                        "--late-fusion", 2)
        args.models = _load_models(args)   # a bad checkpoint fails in one line before the split is read
        pairs = load_pairs(args.data, args.split, split_file=args.split_file, async_k=args.async_k)
        if not pairs:
            raise _Exit(f"emiff eval: split {args.split!r} of {args.data} has no frames")
        results = read_results(_source_dir(args, pairs))
        absent = 0
        if args.mcap is not None:   # score exactly what was recorded
            recorded = [p for p in pairs if p.vehicle_id in results]
            absent = len(pairs) - len(recorded)
            if not recorded:
                raise _Exit(f"emiff eval: {args.mcap} holds none of the {len(pairs)} frames of split {args.split!r}", 2)
            pairs = recorded
        res, ev, missing, extra = score(pairs, results, args.protocol)
    except _Exit as e:
        _drop_temp(args)
        print(str(e), file=sys.stderr)
        return e.code
    except (CheckpointError, OutputPathError) as e:
        _drop_temp(args)
        print(f"emiff eval: {e}", file=sys.stderr)
        return 2
    except (ResultsError, EvalError, DatasetError, OSError, ValueError) as e:
        _drop_temp(args)
        print(f"emiff eval: {e}", file=sys.stderr)
        return 1
    if args.mcap is not None:
        print(f"{len(pairs)} recorded frames of split {args.split!r} scored; {absent} split frames are not in the "
              f"recording and are not scored; {extra} recorded frames outside the split ignored")
    else:
        print(f"{len(results)} result files; {missing} of {len(pairs)} split frames have none and are scored as "
              f"empty predictions; {extra} files outside the split ignored")
    print(format_table(res, ev.num_gt(), args.protocol))
    if args.json:
        print(json.dumps(_json_safe({**res, "absent": absent} if args.mcap is not None else res)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
