"""The compression curve (the paper's Fig. 4): AP versus transmitted bytes over CCR x SCR, trained as needed.

    .venv/bin/python bench/compression_curve.py --data data/synth --preset lite [--points 32:1 32:4 32:16 ...] \
        [--epochs 10] [--train-arg=--lr=1e-3 ...] [--val-limit N] [--out runs/compression]

Each point (CCR:SCR) is one `emiff train` run in OUT/ccr{C}_scr{S} with `--set ccr=C --set scr=S` (the pad
divisor follows SCR). Resumable: a point whose run finished (OUT/.../trained.json) is not trained again, one
with a last.pt is resumed (--resume: the same loss curve as an uninterrupted run), a scored one
(OUT/.../score.json) is not scored again; stop it any time (Ctrl-C saves last.pt) and run the same command.
Scoring: the run's best.pt if it validated, else last.pt, on --val-split with the DAIR-V2X protocol.
Writes OUT/compression.md (table) and OUT/compression.png (AP vs bytes, log x, the paper's three published
points marked for reference: they are DAIR-V2X-C AP_3D, another scale than a synthetic set).
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

# the paper (DAIR-V2X-C val, AP_3D@0.5): Fig. 4's ends (CR 64 and 16384) and Table IV's full model (CR 256);
# bytes of the paper preset's f_T as fp32 at the unpadded 136 x 240 P2 (how the paper counts 0.51 KB)
PAPER_POINTS = [(1 * 136 * 240 * 4, 15.33, "CR 64"), (32_640, 15.61, "CR 256"), (510, 12.63, "CR 16384")]
DEFAULT_POINTS = {"paper": ["64:1", "64:4", "64:16", "64:64", "64:256"],
                  "lite": ["32:1", "32:4", "32:16", "32:64", "32:256", "8:4", "2:4"]}


def parse_point(text: str) -> tuple[int, int]:
    try:
        c, s = (int(v) for v in text.split(":"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"point {text!r}: expected CCR:SCR, e.g. 32:4") from None
    return c, s


def train_point(a, ccr: int, scr: int, run: Path) -> None:
    from emiff_cli.train import main as train_main
    from emiff_core.train import STOPPED
    if (run / "trained.json").exists():
        return
    argv = ["--preset", a.preset, "--variant", a.variant, "--data", a.data, "--split", a.split, "--out", str(run),
            "--epochs", str(a.epochs), "--set", f"ccr={ccr}", "--set", f"scr={scr}", "--threads", str(a.threads),
            *(["--limit", str(a.limit)] if a.limit else []), *(["--max-steps", str(a.max_steps)] if a.max_steps else []),
            *(["--resume"] if (run / "last.pt").exists() else []), *a.set_args, *a.train_arg]
    print("emiff train " + " ".join(argv), file=sys.stderr)
    rc = train_main(argv)
    if rc == STOPPED:   # Ctrl-C / SIGTERM: last.pt is saved, the point is not finished
        raise SystemExit(f"compression_curve: stopped while training {run}; the same command resumes it")
    if rc != 0:
        raise SystemExit(f"compression_curve: training {run} failed (see above); fix and rerun to resume")
    (run / "trained.json").write_text(json.dumps({"argv": argv}))


def score_point(a, ccr: int, scr: int, run: Path) -> dict:
    import torch

    from emiff_core.data import load_pairs
    from emiff_core.infer import load_model
    from emiff_core.model.summary import summarize
    from emiff_core.validate import evaluate_model
    if (run / "score.json").exists():
        return json.loads((run / "score.json").read_text())
    ck = run / "best.pt" if (run / "best.pt").exists() else run / "last.pt"
    device = torch.device("cpu")
    model = load_model(ck, device)
    res = evaluate_model(model, load_pairs(a.data, split=a.val_split, limit=a.val_limit), device, progress=False)
    s = summarize(model.cfg)
    rec = {"ccr": ccr, "scr": scr, "cr": ccr * scr, "bytes": s["transmitted_bytes"], "shape": s["transmitted_shape"],
           "checkpoint": str(ck), "frames": res["frames"], "ap_3d_0.5": res["3d"]["0.5"]["overall"],
           "ap_bev_0.5": res["bev"]["0.5"]["overall"]}
    (run / "score.json").write_text(json.dumps(rec))
    return rec


def write_outputs(rows: list[dict], out: Path) -> None:
    from emiff_core.curves import plot_lines
    rows = sorted(rows, key=lambda r: -r["bytes"])
    lines = ["| CCR | SCR | CR | f_T shape | bytes (fp32) | frames | AP_3D@0.5 | AP_BEV@0.5 |",
             "|---:|---:|---:|---|---:|---:|---:|---:|"]
    lines += [f"| {r['ccr']} | {r['scr']} | {r['cr']} | {r['shape']} | {r['bytes']:,} | {r['frames']} | "
              f"{r['ap_3d_0.5']:.2f} | {r['ap_bev_0.5']:.2f} |" for r in rows]
    (out / "compression.md").write_text("\n".join(lines) + "\n")
    x = np.array([r["bytes"] for r in rows], float)
    img = plot_lines([("ours AP_3D@0.5", x, np.array([r["ap_3d_0.5"] for r in rows], float)),
                      ("ours AP_BEV@0.5", x, np.array([r["ap_bev_0.5"] for r in rows], float))],
                     "AP vs transmitted bytes", "bytes per frame", "AP %", log_x=True,
                     markers=[("paper AP_3D (DAIR-V2X-C)", np.array([p[0] for p in PAPER_POINTS], float),
                               np.array([p[1] for p in PAPER_POINTS], float))])
    cv2.imwrite(str(out / "compression.png"), img)
    print("\n".join(lines))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", required=True)
    p.add_argument("--preset", default="lite")
    p.add_argument("--variant", default="emiff")
    p.add_argument("--points", nargs="+", type=parse_point, default=None, help="CCR:SCR ... (default per preset)")
    p.add_argument("--split", default="train")
    p.add_argument("--val-split", default="val")
    p.add_argument("--val-limit", type=int, default=None)
    p.add_argument("--limit", type=int, default=None, help="train on the first N pairs only")
    p.add_argument("--epochs", type=int, default=10)
    p.add_argument("--max-steps", type=int, default=None, help="smoke runs: stop each point after N steps")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--set", dest="set_args", action="append", default=[], type=lambda v: f"--set={v}",
                   help="a ModelConfig override for every point (as emiff train --set)")
    p.add_argument("--train-arg", action="append", default=[], help="passed to emiff train, e.g. --train-arg=--lr=1e-3")
    p.add_argument("--out", default="runs/compression")
    a = p.parse_args(argv)
    points = a.points or [parse_point(t) for t in DEFAULT_POINTS.get(a.preset, DEFAULT_POINTS["lite"])]
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    for ccr, scr in points:
        run = out / f"ccr{ccr}_scr{scr}"
        train_point(a, ccr, scr, run)
        rows.append(score_point(a, ccr, scr, run))
        write_outputs(rows, out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
