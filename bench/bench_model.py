"""Model bench: forward time and peak memory per module at the lite and tiny presets on this CPU, and the
paper preset's MACs per module (meta device, nothing computed). Prints markdown tables.

    .venv/bin/python bench/bench_model.py [--presets lite tiny] [--threads 2] [--repeats 5]
    .venv/bin/python bench/bench_model.py --fast [--presets lite paper] [--checkpoint CK] [--json]

Each top-level module of the two halves runs on its own, with the inputs it received in a full forward
of a batch-1 frame (eval mode, no grad): one warm-up call, then the median of --repeats calls. Peak memory
is the most CPU tensor memory allocated above the module's inputs while it runs (torch profiler memory
timeline). `vehicle.fuse` is point sampling of both sides plus the fusion (docs/model.md#voxel-fusion), not a module of its own.
A batch-2 training step (forward, loss, backward) and a batch-1 `predict` (with NMS) are timed at the end.
Timings on a shared machine vary; run it alone for numbers to quote.

--fast: the exact fast path step by step (emiff_core/model/accelerate.py): eager, + BN folding,
+ channels_last, + jit trace/freeze (oneDNN Graph), and the not-exact bf16 option on top; per half, a
batch-1 frame (vehicle: forward + predict with NMS), the variants interleaved round-robin over --repeats
rounds; median ms, speed-up over eager and the max difference from eager (infrastructure: f_T; vehicle:
boxes and scores after NMS, inf when the box count differs). Without --checkpoint a random model of the
preset with a classifier shifted so that boxes come out.
"""
from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
import warnings
from pathlib import Path

import torch
from torch.profiler import ProfilerActivity, profile

from emiff_core.model.config import resolve
from emiff_core.model.detector import EmiffDetector
from emiff_core.model.summary import example_batch, summarize


def median_s(fn, repeats: int) -> float:
    fn()
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return statistics.median(ts)


def peak_mib(fn) -> float:
    """Peak CPU tensor memory (MiB) allocated while fn runs, from the profiler's memory timeline."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")      # export_memory_timeline is deprecated but still works on CPU
        with profile(activities=[ProfilerActivity.CPU], profile_memory=True, record_shapes=True, with_stack=True) as p:
            fn()
        with tempfile.TemporaryDirectory() as d:
            p.export_memory_timeline(str(Path(d) / "m.json"), device="cpu")
            _, sizes = json.loads((Path(d) / "m.json").read_text())
    return max((sum(s) for s in sizes), default=0) / 2 ** 20


def capture(model: EmiffDetector, batch) -> dict:
    """(args, kwargs) each top-level module got in one forward."""
    got, hooks = {}, []
    for half in ("infra", "vehicle"):
        for name, m in getattr(model, half).named_children():
            hooks.append(m.register_forward_pre_hook(
                lambda mod, a, k, n=f"{half}.{name}": got.__setitem__(n, (a, k)), with_kwargs=True))
    with torch.no_grad():
        model(batch)
    for h in hooks:
        h.remove()
    return got


def bench_preset(preset: str, repeats: int) -> list[str]:
    cfg = resolve(preset)
    torch.manual_seed(0)
    model = EmiffDetector(cfg).eval()
    batch = example_batch(cfg, 1)
    inputs = capture(model, batch)
    mods = dict((f"{h}.{n}", m) for h in ("infra", "vehicle") for n, m in getattr(model, h).named_children())
    veh = model.vehicle
    with torch.no_grad():
        f_v, f_i = veh.features(batch.veh_img, batch.veh, model.infra(batch.inf_img), batch.inf)
    calls = {n: (lambda m=mods[n], a=a, k=k: m(*a, **k)) for n, (a, k) in inputs.items()}
    calls["vehicle.fuse"] = lambda: veh.fuse(f_v, batch.veh, f_i, batch.inf, None)
    tail = ["vehicle.fuse", "vehicle.neck3d", "vehicle.head"]
    order = [n for n in inputs if n not in tail] + tail
    lines = [f"### {preset}: image {cfg.image_size[0]}x{cfg.image_size[1]}, grid {cfg.n_voxels}, "
             f"{torch.get_num_threads()} threads, batch 1, eval", "",
             "| module | median ms | peak MiB |", "|---|---:|---:|"]
    with torch.no_grad():
        for n in dict.fromkeys(order):
            if n in calls:
                lines.append(f"| {n} | {median_s(calls[n], repeats) * 1e3:.1f} | {peak_mib(calls[n]):.1f} |")
        full = median_s(lambda: model(batch), repeats)
        pred = median_s(lambda: model.predict(model(batch)), repeats)
        full_peak = peak_mib(lambda: model(batch))
    lines.append(f"| **whole forward** | {full * 1e3:.1f} | {full_peak:.1f} |")
    lines.append(f"| forward + predict (NMS) | {pred * 1e3:.1f} | |")
    b2 = example_batch(cfg, 2, seed=1)
    gt = [torch.tensor([[20.0, 0.0, -0.9, 3.9, 1.6, 1.56, 0.0]])] * 2
    model.train()

    def step():
        model.zero_grad(set_to_none=True)
        sum(model.loss(model(b2), gt).values()).backward()

    lines.append(f"| training step, batch 2 (fwd+loss+bwd) | {median_s(step, max(1, repeats // 2)) * 1e3:.1f} | |")
    return lines + [""]


def paper_macs() -> list[str]:
    s = summarize(resolve("paper"))
    lines = ["### paper preset MACs per module (meta device, 960x544, batch 1)", "",
             "| module | output shape | params | GMACs |", "|---|---|---:|---:|"]
    lines += [f"| {r['module']} | {r['shape']} | {r['params']:,} | {r['macs'] / 1e9:.2f} |" for r in s["modules"]]
    lines += [f"| **total** | | {s['params_total']:,} | {s['macs_total'] / 1e9:.2f} |",
              f"| 2D part | | {s['params_2d']:,} | {s['macs_2d'] / 1e9:.2f} |", "",
              "conv/linear/deform/BN counted; grid_sample (DCN taps, voxel sampling), pooling, upsampling not.", ""]
    return lines


FAST_STEPS = ("eager", "+fold_bn", "+fold_neck", "+channels_last", "+jit", "+bf16 (not exact)")


def fast_variants():
    from emiff_core.model.accelerate import EAGER, FastOptions
    return dict(zip(FAST_STEPS, (EAGER, FastOptions(fold_neck=False, channels_last=False, jit=False),
                                 FastOptions(channels_last=False, jit=False), FastOptions(jit=False),
                                 FastOptions(), FastOptions(bf16=True))))


def det_diff(a, b) -> float:
    """Max |boxes| and |scores| difference of two Detections lists; inf when a frame's box count differs."""
    d = 0.0
    for x, y in zip(a, b):
        if len(x) != len(y):
            return float("inf")
        if len(x):
            d = max(d, float(abs(x.boxes - y.boxes).max()), float(abs(x.scores - y.scores).max()))
    return d


def bench_fast(preset: str, repeats: int, checkpoint: str | None, steps=FAST_STEPS) -> tuple[list[str], dict]:
    from emiff_core.model.accelerate import accelerate
    if checkpoint:
        from emiff_core.infer import load_model
        model = load_model(checkpoint, torch.device("cpu"))
    else:
        torch.manual_seed(0)
        model = EmiffDetector(resolve(preset, score_thr=0.2)).eval()
    cfg = model.cfg
    batch = example_batch(cfg, 1)
    with torch.no_grad():
        f_T = model.infra(batch.inf_img)
        if not checkpoint:     # shift the untrained classifier so that ~50 anchors pass score_thr
            top = model.vehicle(batch.veh_img, batch.veh, f_T, batch.inf).cls.flatten().topk(50).values[-1]
            model.vehicle.head.conv_cls.bias -= top - 1.0
        variants = {}
        for name, opts in fast_variants().items():
            if name not in steps and name != "eager":
                continue
            fi, fv = accelerate(model.infra, opts), accelerate(model.vehicle, opts)
            variants[name] = (lambda fi=fi: fi(batch.inf_img),
                              lambda fv=fv: fv.predict(batch.veh_img, batch.veh, f_T, batch.inf))
        last, ts = {}, {(n, h): [] for n in variants for h in (0, 1)}
        for n, v in variants.items():       # warm-up (makes the fast path's traces), not timed
            last[n] = [v[0](), v[1]()]
        for _ in range(repeats):
            for n, v in variants.items():
                for h in (0, 1):
                    t = time.perf_counter()
                    last[n][h] = v[h]()
                    ts[(n, h)].append(time.perf_counter() - t)
        ref_f, ref_d = last["eager"]
        diff = {n: (float((o[0] - ref_f).abs().max()), det_diff(o[1], ref_d)) for n, o in last.items()}
    med = {k: 1e3 * statistics.median(v) for k, v in ts.items()}
    lines = [f"### fast path, {preset}: {torch.get_num_threads()} threads, batch 1, {repeats} rounds interleaved, "
             f"{sum(len(d) for d in ref_d)} boxes", "",
             "| step | infra ms | x eager | max diff f_T | vehicle ms (+NMS) | x eager | max diff boxes/scores |",
             "|---|---:|---:|---:|---:|---:|---:|"]
    for n in variants:
        lines.append(f"| {n} | {med[(n, 0)]:.1f} | {med[('eager', 0)] / med[(n, 0)]:.2f} | {diff[n][0]:.2g} | "
                     f"{med[(n, 1)]:.1f} | {med[('eager', 1)] / med[(n, 1)]:.2f} | {diff[n][1]:.2g} |")
    out = {f"{preset}.{n}.{h}_ms": med[(n, i)] for n in variants for i, h in enumerate(("infra", "vehicle"))}
    out.update({f"{preset}.{n}.max_diff": max(diff[n]) for n in variants})
    return lines + [""], out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--presets", nargs="+", default=["lite", "tiny"])
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--fast", action="store_true", help="the fast path step by step instead of the module table")
    p.add_argument("--checkpoint", default=None, help="--fast: a checkpoint of the (single) preset to time")
    p.add_argument("--json", action="store_true", help="--fast: end with one JSON line")
    p.add_argument("--steps", nargs="+", default=list(FAST_STEPS), choices=FAST_STEPS,
                   help="--fast: which steps to time besides eager (paper: '+jit' '+bf16 (not exact)' keeps it short)")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    if args.fast:
        res = {"threads": args.threads}
        for preset in args.presets:
            lines, out = bench_fast(preset, args.repeats, args.checkpoint, args.steps)
            print("\n".join(lines), flush=True)
            res.update(out)
        if args.json:
            print(json.dumps(res))
        return 0
    for preset in args.presets:
        print("\n".join(bench_preset(preset, args.repeats)), flush=True)
    print("\n".join(paper_macs()))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
