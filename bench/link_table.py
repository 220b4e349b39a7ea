"""The README's link table: `emiff link` at several rates and wires, bytes measured on the veth (run as root).

    python bench/link_table.py --data data/synth --emiff-b runs/emiff_b_link/last.pt --out runs/link_table

For each model and wire (the shipped `emiff` lite checkpoint with fp32, fp16 and int8-per-channel+zstd; a
lite `emiff_b` checkpoint with its uncompressed fp32 P2) and each rate (1, 3, 6, 27 Mbit/s and no limit),
one `emiff link --infra precomputed` run (plus, at --qos-rates, the emiff_b feature with the writer's history
depth 1 and with a 300 ms lifespan instead of the node's KEEP_LAST 10: the QoS choice) at the replay's real 10 Hz (not lock-step) with the vehicle node's
default max_age_ms / wait_ms. `--infra precomputed`: the infrastructure node's code computes the features
once per model and wire, and they are sent at 10 Hz, `--infra-ms` after their image stamp, so a loaded CPU
does not decide what the link carries (emiff_cli/link_features.py). Each run's JSON goes to
OUT/<model>_<wire>/<rate>.json; the markdown table is printed and written to OUT/link_table.md.
--only-missing skips runs whose JSON exists (the table can be made in pieces).
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

RATES = ("1mbit", "3mbit", "6mbit", "27mbit", "none")
EMIFF_WIRES = ("fp32", "fp16", "int8-per-channel+zstd")


QOS_VARIANTS = {"depth 1": ["--feature-depth", "1"], "lifespan 300 ms": ["--feature-lifespan-ms", "300"]}


def run_one(a, model: str, checkpoint: str, wire: str, rate: str, qos: str = "") -> dict:
    out = a.out / f"{model}_{wire}"            # out/run/features.mcap: the features, computed once per model and wire
    path = out / (qos.replace(" ", "_") if qos else "") / f"{rate}.json"
    if a.only_missing and path.is_file():
        return json.loads(path.read_text())
    cmd = [sys.executable, "-m", "emiff_cli", "link", "--rate", rate, "--wire", wire, "--frames", str(a.frames),
           "--data", str(a.data), "--split", a.split, "--out", str(out / "run"), "--infra", "precomputed",
           "--infra-ms", str(a.infra_ms), "--json"]
    if checkpoint:
        cmd += ["--checkpoint", checkpoint]
    cmd += QOS_VARIANTS.get(qos, [])
    print(f"link_table: {model} {wire} {rate} {qos}", file=sys.stderr, flush=True)
    res = subprocess.run(cmd, capture_output=True, text=True)
    if res.returncode != 0:
        raise SystemExit(f"link_table: {' '.join(cmd)} failed (exit {res.returncode}):\n{res.stderr[-3000:]}")
    s = json.loads(res.stdout.strip().splitlines()[-1])
    s["qos"] = qos or "node default"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(s, indent=1))
    return s


def row(model: str, s: dict) -> str:
    lat = s["feature_latency_ms"]
    p50 = f"{lat['p50']:,.0f}" if lat else "-"
    p95 = f"{lat['p95']:,.0f}" if lat else "-"
    resent = s["capture_bytes_per_frame"].get("in/resent", 0.0)
    qos = "" if s.get("qos", "node default") == "node default" else f", {s['qos']}"
    return (f"| `{model}` {s['wire']}{qos} | {s['rate']} | {s['feature_message_bytes']:,.0f} | {s['wire_bytes_per_frame']:,.0f} "
            f"| {resent:,.0f} | {s['features_delivered']}/{s['features_sent']} | {p50} / {p95} "
            f"| {100 * s['fused'] / max(s['frames'], 1):.0f} % | {s['vehicle_waited_ms'].get('p95', 0):.0f} "
            f"| {s['ap_bev_0.5']:.2f} |")


HEAD = ("| model, wire | rate | message B | wire B/frame | resent B/frame | delivered | feature latency ms p50 / p95 "
        "| fused | vehicle wait p95 ms | AP_BEV@0.5 |\n|---|---|---|---|---|---|---|---|---|---|")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="bench/link_table.py", description=__doc__.split("\n")[0])
    p.add_argument("--data", type=Path, default=Path("data/synth"))
    p.add_argument("--split", default="val")
    p.add_argument("--frames", type=int, default=20)
    p.add_argument("--infra-ms", type=float, default=50.0)
    p.add_argument("--emiff", default="", help="emiff checkpoint (default: the shipped lite one)")
    p.add_argument("--emiff-b", default="", help="lite emiff_b checkpoint; without it the emiff_b rows are left out")
    p.add_argument("--rates", nargs="+", default=list(RATES))
    p.add_argument("--out", type=Path, default=Path("runs/link_table"))
    p.add_argument("--only-missing", action="store_true")
    p.add_argument("--qos-rates", nargs="*", default=["27mbit"],
                   help="rates at which the emiff_b feature is also sent with the writer QoS variants "
                        f"({', '.join(QOS_VARIANTS)})")
    a = p.parse_args(argv)
    combos = [("emiff", a.emiff, w) for w in EMIFF_WIRES] + ([("emiff_b", a.emiff_b, "fp32")] if a.emiff_b else [])
    lines = [HEAD]
    for model, ck, wire in combos:
        for rate in a.rates:
            lines.append(row(model, run_one(a, model, ck, wire, rate)))
            print(lines[-1], flush=True)
    for rate in (a.qos_rates if a.emiff_b else []):
        for qos in QOS_VARIANTS:
            lines.append(row("emiff_b", run_one(a, "emiff_b", a.emiff_b, "fp32", rate, qos)))
            print(lines[-1], flush=True)
    a.out.mkdir(parents=True, exist_ok=True)
    (a.out / "link_table.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
