"""The README's results table: every variant of the lite preset trained with the same budget on the
synthetic train split, scored on the synthetic val split with the DAIR-V2X protocol (AP at IoU 0.5).

    python bench/results_table.py --data data/synth --out runs/table --epochs 3
    python bench/results_table.py --data SMALL --variants veh_only --max-steps 2     # smoke test of the script

Each variant trains into OUT/<variant>; a run that was stopped (Ctrl-C saves OUT/<variant>/last.pt) or
finished is resumed, so the table can be made in pieces: run the same command again. The `emiff` row is
followed by its vehicle-only fallback (the same weights, no infrastructure feature: `emiff eval --no-infra`).
`--shipped CK` adds a row for an already trained checkpoint (e.g. the bundled lite_synthetic.pt).
The variants are the paper's ablation rows (emiff_b, emiff_ccm, emiff_mca, emiff_mca_ccm, emiff), EMIFF_BEV
(emiff_bev) and the single-side detectors; when veh_only and inf_only are both in the run, an `lf` row
follows: their late fusion (`emiff eval --late-fusion`, the boxes cross the link; AB = their bytes).
The markdown table is printed and written to OUT/table.md, the raw result objects to OUT/table.json.
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from emiff_core.model.config import VARIANTS  # noqa: E402  (emiff_b ... emiff, emiff_bev, veh_only, inf_only)
BUCKETS = ("overall", "0-30", "30-50", "50-100")


def emiff(*args: str) -> list[str]:
    return [sys.executable, "-m", "emiff_cli", *args]


def train(variant: str, a) -> Path:
    out = a.out / variant
    cmd = emiff("train", "--preset", "lite", "--variant", variant, "--data", str(a.data), "--split", "train",
                "--out", str(out), "--epochs", str(a.epochs), "--repeat", "1", "--batch-size", "2",
                "--lr", "1e-3", "--backbone-lr-mult", "1.0", "--dcn-offset-lr-mult", "0.1", "--workers", "1",
                "--device", "cpu", "--seed", "0", "--log-every", "50")
    if a.threads:
        cmd += ["--threads", str(a.threads)]
    if a.max_steps:
        cmd += ["--max-steps", str(a.max_steps)]
    if (out / "last.pt").exists():
        cmd.append("--resume")
    print("+", " ".join(cmd[2:]), flush=True)
    subprocess.run(cmd, check=True)
    return out / "last.pt"


def score(checkpoint: Path | None, a, name: str, *extra: str) -> dict:
    src = ["--checkpoint", str(checkpoint)] if checkpoint is not None else []
    cmd = emiff("eval", *src, "--data", str(a.data), "--split", "val", "--device", "cpu",
                "--out", str(a.out / "results" / name), "--json", "--no-progress", *extra)
    print("+", " ".join(cmd[2:]), flush=True)
    out = subprocess.run(cmd, check=True, capture_output=True, text=True).stdout
    return json.loads(out.strip().splitlines()[-1])


def fmt(ap) -> str:
    return "n/a" if ap is None else f"{ap:.2f}"


def table(rows: list[tuple[str, dict]]) -> str:
    head = "| model | " + " | ".join(f"3D {b}" for b in BUCKETS) + " | " + " | ".join(f"BEV {b}" for b in BUCKETS)
    lines = [head + " | AB (B) |", "|---" * (2 * len(BUCKETS) + 2) + "|"]
    for name, res in rows:
        aps = [fmt(res[v]["0.5"][b]) for v in ("3d", "bev") for b in BUCKETS]
        lines.append(f"| {name} | " + " | ".join(aps) + f" | {res['ab_bytes']:.0f} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", type=Path, default=Path("data/synth"))
    p.add_argument("--out", type=Path, default=Path("runs/table"))
    p.add_argument("--epochs", type=int, default=3, help="training budget per variant (passes over train)")
    p.add_argument("--variants", nargs="+", choices=VARIANTS, default=list(VARIANTS))
    p.add_argument("--threads", type=int, default=0)
    p.add_argument("--max-steps", type=int, default=0, help="stop each run at this step (a smoke test of the script)")
    p.add_argument("--shipped", type=Path, help="also score this checkpoint (no training)")
    a = p.parse_args(argv)
    rows: list[tuple[str, dict]] = []
    if a.shipped:
        rows.append((f"shipped {a.shipped.name}", score(a.shipped, a, "shipped")))
        rows.append((f"shipped {a.shipped.name}, vehicle-only fallback", score(a.shipped, a, "shipped_no_infra", "--no-infra")))
    cks = {}
    for variant in a.variants:
        ck = cks[variant] = train(variant, a)
        rows.append((variant, score(ck, a, variant)))
        if variant == "emiff":
            rows.append(("emiff, vehicle-only fallback", score(ck, a, "emiff_no_infra", "--no-infra")))
    if "veh_only" in cks and "inf_only" in cks:
        rows.append(("lf (veh_only + inf_only boxes)",
                     score(None, a, "lf", "--late-fusion", str(cks["veh_only"]), str(cks["inf_only"]))))
    text = table(rows)
    print(text)
    a.out.mkdir(parents=True, exist_ok=True)
    (a.out / "table.md").write_text(text + "\n")
    (a.out / "table.json").write_text(json.dumps(dict(rows), indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
