"""`emiff train`: train a preset/variant on a DAIR-V2X-C folder, on CPU, one GPU (AMP) or many (torchrun DDP).

Defaults are the official schedule (docs/model.md#input-and-schedule): AdamW lr 1e-4, weight decay 1e-4, backbone
lr x0.1, grad clip L2 35, step LR x0.1 at epochs 8 and 11 of 12 (no warmup), RepeatDataset x3, batch 1 per
GPU, multi-scale resize + synchronised flip, filter_empty_gt redraws. Shorter runs scale the milestones
(8/12 and 11/12 of --epochs).

Determinism: model init from --seed (identical on every rank, and DDP broadcasts rank 0 anyway);
augmentation keyed by (seed, epoch, index) in the dataset; the global RNGs reseeded at every step from
(seed, rank, step). A run stopped at any step (--max-steps) and resumed with --resume therefore follows
the same loss curve as an uninterrupted one.

    emiff train --preset lite --data DAIR_ROOT --out runs/lite
    python -m torch.distributed.run --nproc_per_node 4 -m emiff_cli.train --preset paper --data DAIR_ROOT

The options are parsed in emiff_cli/train.py; `prepare(args)` takes its argparse namespace.
"""
from __future__ import annotations

import hashlib
import json
import math
import os
import random
import shutil
import signal
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
from torch import nn
from torch.utils.data import DataLoader, DistributedSampler

from emiff_core.checkpoint import load_checkpoint, save_checkpoint
from emiff_core.data.pipeline import PairDataset, make_collate
from emiff_core.device import autocast, make_grad_scaler, pick_device, resolve_amp
from emiff_core.model.config import ModelConfig, parse_overrides, resolve
from emiff_core.train_loop import Progress, forward_loss, make_model, make_optimizer, milestones

DEFAULT_EPOCHS = 12


# ---------------------------------------------------------------- distributed (nanoGPT style)
def setup_distributed(device_name: str) -> tuple[int, int, torch.device]:
    """(rank, world_size, device). torchrun sets RANK/WORLD_SIZE/LOCAL_RANK; nccl on GPU, gloo on CPU."""
    if int(os.environ.get("WORLD_SIZE", "1")) == 1:
        return 0, 1, pick_device(device_name)
    local_rank = int(os.environ["LOCAL_RANK"])
    device = pick_device(device_name, local_rank)
    if device.type == "cuda":
        torch.cuda.set_device(device)
    dist.init_process_group(backend="nccl" if device.type == "cuda" else "gloo")
    return dist.get_rank(), dist.get_world_size(), device


def reduce_mean(values: dict[str, float], world: int, device: torch.device) -> dict[str, float]:
    """All-reduce the logged losses so rank 0 logs the mean over ranks."""
    if world == 1:
        return values
    t = torch.tensor(list(values.values()), dtype=torch.float64, device=device)
    dist.all_reduce(t)
    return dict(zip(values, (t / world).tolist()))


def sync_buffers(model: nn.Module, world: int) -> None:
    """BN running stats: every rank takes rank 0's (DDP does this at each forward; we also do it before a save)."""
    if world > 1:
        for b in model.buffers():
            dist.broadcast(b.data, 0)


# ---------------------------------------------------------------- seeding
def reseed(seed: int, rank: int, step: int) -> None:
    """Reseed the global RNGs (infra dropout etc.) from (seed, rank, step): resuming at any step is exact."""
    s = int(np.random.SeedSequence([seed, rank, step]).generate_state(1)[0])
    torch.manual_seed(s)
    np.random.seed(s)
    random.seed(s)


def worker_init(worker_id: int) -> None:
    """Seed each DataLoader worker from torch's per-worker seed (itself from seed, rank and epoch)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the main process's to handle (StopFlag)
    s = torch.initial_seed() % 2**32
    np.random.seed(s)
    random.seed(s)


def epoch_loader(ds: PairDataset, args, rank: int, world: int, epoch: int, skip_batches: int) -> DataLoader:
    """This rank's batches of `epoch`, the first `skip_batches` left out (resume mid-epoch)."""
    ds.set_epoch(epoch)
    sampler = DistributedSampler(ds, num_replicas=world, rank=rank, shuffle=True, seed=args.seed)
    sampler.set_epoch(epoch)
    indices = list(sampler)[skip_batches * args.batch_size:]
    g = torch.Generator().manual_seed(args.seed * 100_003 + rank * 1009 + epoch)
    return DataLoader(ds, batch_size=args.batch_size, sampler=indices, num_workers=args.workers,
                      collate_fn=make_collate(ds.cfg.pad_divisor), worker_init_fn=worker_init, generator=g,
                      pin_memory=torch.cuda.is_available())


# ---------------------------------------------------------------- checkpoints of a run
def train_state(r: "Run", step: int, epoch: int, batch_in_epoch: int) -> dict:
    """What --resume needs besides the weights. The global RNGs are reseeded from (seed, rank, step) at
    every step, so (seed, step) is their whole state; data augmentation is keyed by (seed, epoch, index)."""
    return {"optimizer": r.opt.state_dict(), "scheduler": r.sched.state_dict(),
            "scaler": r.scaler.state_dict() if r.scaler is not None else None,
            "step": step, "epoch": epoch, "batch_in_epoch": batch_in_epoch,
            "rng": {"scheme": "SeedSequence([seed, rank, step]) per step", "seed": r.args.seed, "world_size": r.world},
            "args": vars(r.args)}


def state_hash(model: nn.Module) -> str:
    h = hashlib.sha256()
    for k, v in sorted(model.state_dict().items()):
        h.update(k.encode())
        h.update(v.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()


def resume_from(r: "Run") -> tuple[int, int, int]:
    """Load OUT/last.pt into model/optimizer/scheduler/scaler -> (step, epoch, batch_in_epoch)."""
    path = r.out / "last.pt"
    ck_cfg, state, extra = load_checkpoint(path)
    if ck_cfg != r.cfg:
        diff = sorted(k for k, v in ck_cfg.to_dict().items() if r.cfg.to_dict()[k] != v)
        raise ValueError(f"{path}: config differs from this run's in {diff}; resume with the same --preset/--variant/--set")
    r.model.load_state_dict(state)
    saved = [g.get("name") for g in extra["optimizer"]["param_groups"]]
    here = [g["name"] for g in r.opt.param_groups]
    if saved != here:
        raise ValueError(f"{path}: its optimizer has parameter groups {saved}, this run {here} (checkpoints from "
                         "before the DCN offset group cannot be resumed); start a new --out")
    r.opt.load_state_dict(extra["optimizer"])
    r.sched.load_state_dict(extra["scheduler"])
    if r.scaler is not None and extra.get("scaler"):
        r.scaler.load_state_dict(extra["scaler"])
    return int(extra["step"]), int(extra["epoch"]), int(extra["batch_in_epoch"])


# ---------------------------------------------------------------- the loop
@dataclass
class Run:
    """Everything one training process holds (no state that changes per step)."""
    args: Any   # the argparse.Namespace of emiff_cli/train.py (its options, by attribute)
    cfg: ModelConfig
    ds: PairDataset
    model: nn.Module          # the bare model (checkpoints, loss, hashes)
    ddp: nn.Module            # what forward goes through: the model, or its DDP wrapper
    opt: torch.optim.Optimizer
    sched: torch.optim.lr_scheduler.MultiStepLR
    scaler: object            # GradScaler for CUDA fp16, else None
    device: torch.device
    amp: bool
    rank: int
    world: int
    out: Path
    steps_per_epoch: int
    total_steps: int


def train_step(r: Run, batch) -> dict[str, float]:
    """One optimizer step -> logged values (losses, grad_norm)."""
    batch = batch.to(r.device)
    with autocast(r.device, r.amp):
        losses = forward_loss(r.ddp, r.model, batch)
    r.opt.zero_grad(set_to_none=True)
    if r.scaler is not None:
        r.scaler.scale(losses["loss"]).backward()
        r.scaler.unscale_(r.opt)  # clip the true gradient
    else:
        losses["loss"].backward()
    params = [p for g in r.opt.param_groups for p in g["params"]]
    grad_norm = torch.nn.utils.clip_grad_norm_(params, r.args.clip)
    if r.scaler is not None:
        r.scaler.step(r.opt)
        r.scaler.update()
    else:
        r.opt.step()
    logged = {k: float(v.detach()) for k, v in losses.items()}
    logged["grad_norm"] = float(grad_norm)
    return logged


def apply_recipe_defaults(args) -> None:
    """Flags left unset take the preset's recipe: the paper presets train as the official run (batch 2,
    validation every epoch); the small presets keep batch 1 and no validation unless asked."""
    paper = args.preset.startswith("paper")
    if args.batch_size is None:
        args.batch_size = 2 if paper else 1
    if args.val_every is None:
        args.val_every = 1 if paper else 0
    if args.val_every < 0:
        raise ValueError(f"--val-every {args.val_every}: expected an integer >= 0 (0 = never)")


def load_backbones(model: nn.Module, path: str) -> int:
    """Load a torchvision ResNet file into every backbone of the model -> how many; one-line errors."""
    import pickle

    from emiff_core.model.backbone import ResNet, load_backbone_weights
    if not Path(path).is_file():
        raise ValueError(f"--backbone-weights {path}: no such file")
    nets = [m for m in model.modules() if isinstance(m, ResNet)]
    for net in nets:
        try:
            load_backbone_weights(net, path)
        except (RuntimeError, pickle.UnpicklingError, EOFError) as e:
            first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
            raise ValueError(f"--backbone-weights {path}: not a torch state dict file loadable with "
                             f"weights_only=True ({first[:160]})") from None
    return len(nets)


def init_from(model: nn.Module, path: str) -> tuple[int, int]:
    """Warm start: every tensor of an EMIFF checkpoint whose name and shape match the model is copied in
    (a compression sweep point keeps the trained backbone, MCA, CCM, neck and head, and starts its own FC);
    -> (tensors copied, model tensors left at their init). One-line errors."""
    from emiff_core.checkpoint import CheckpointError, load_checkpoint
    try:
        _, state, _ = load_checkpoint(path)
    except CheckpointError as e:
        raise ValueError(f"--init-from {e}") from None
    own = model.state_dict()
    take = {k: v for k, v in state.items() if k in own and own[k].shape == v.shape}
    if not take:
        raise ValueError(f"--init-from {path}: no tensor of it matches this model (another preset?)")
    own.update({k: v.to(own[k].dtype) for k, v in take.items()})
    model.load_state_dict(own)
    return len(take), len(own) - len(take)


def setup_run(args) -> tuple[Run, int]:
    """Build the process's Run; -> (run, number of pairs)."""
    apply_recipe_defaults(args)
    rank, world, device = setup_distributed(args.device)
    amp = resolve_amp(args.amp, device)
    cfg = resolve(args.preset, args.variant, **parse_overrides(args.overrides))
    from emiff_core.data import load_pairs  # the reader (imported late: `emiff train --help` stays fast)
    pairs = load_pairs(args.data, split=args.split, split_file=args.split_file, limit=args.limit)
    ds = PairDataset(pairs, cfg, train=True, seed=args.seed, repeat=args.repeat)
    steps_per_epoch = math.ceil(math.ceil(len(ds) / world) / args.batch_size)
    total = steps_per_epoch * args.epochs
    torch.manual_seed(args.seed)  # identical init on every rank
    model = make_model(cfg, args.wire)
    if args.backbone_weights and not args.resume:
        load_backbones(model, args.backbone_weights)
    if getattr(args, "init_from", None) and not args.resume:
        copied, fresh = init_from(model, args.init_from)
        if rank == 0:
            print(f"--init-from {args.init_from}: {copied} tensors copied, {fresh} left at their init", flush=True)
    model = model.to(device)
    ddp = model
    if world > 1:  # find_unused_parameters as the official config (docs/model.md#input-and-schedule)
        ddp = nn.parallel.DistributedDataParallel(model, device_ids=[device.index] if device.type == "cuda" else None,
                                                  find_unused_parameters=True)
    opt = make_optimizer(model, args.lr, args.weight_decay, args.backbone_lr_mult, args.dcn_offset_lr_mult)
    sched = torch.optim.lr_scheduler.MultiStepLR(opt, milestones(args.epochs), gamma=0.1)
    return Run(args, cfg, ds, model, ddp, opt, sched, make_grad_scaler(device, amp), device, amp, rank, world,
               Path(args.out), steps_per_epoch, total if args.max_steps is None else min(args.max_steps, total)), len(pairs)


def check_ranks_agree(r: Run) -> str:
    """After a multi-rank run: every rank's weights and buffers hash the same (DDP kept them in step), else
    RuntimeError. -> the hash, which rank 0 prints."""
    sync_buffers(r.model, r.world)
    digest = state_hash(r.model)
    hashes: list = [None] * r.world
    dist.all_gather_object(hashes, digest)
    if len(set(hashes)) != 1:
        raise RuntimeError(f"ranks ended with different weights: {hashes}; this is a bug, please report it")
    return digest


def prepare(args) -> tuple[Run, int, tuple[int, int, int]]:
    """Everything a bad flag, file or checkpoint can fail: -> (run, number of pairs, (step, epoch, skip))."""
    if args.threads:
        torch.set_num_threads(args.threads)
    r, n_pairs = setup_run(args)
    return r, n_pairs, (resume_from(r) if args.resume else (0, 0, 0))


def run(r: Run, n_pairs: int, start: tuple[int, int, int]) -> int:
    args = r.args
    step, epoch, skip = start
    progress = log = None
    if r.rank == 0:  # only rank 0 writes
        r.out.mkdir(parents=True, exist_ok=True)
        (r.out / "config.json").write_text(json.dumps(
            {"model": r.cfg.to_dict(), "args": vars(args), "world_size": r.world, "device": str(r.device),
             "amp": r.amp, "pairs": n_pairs, "steps_per_epoch": r.steps_per_epoch,
             "milestones": milestones(args.epochs)}, indent=2))
        progress = Progress(r.total_steps, step, args.log_every)
        log = open(r.out / "metrics.jsonl", "a")
    try:
        step = _epochs(r, step, epoch, skip, progress, log)
    finally:
        if log is not None:
            log.close()
            progress.close()
            from emiff_core.curves import write_curves
            write_curves(r.out)
    if r.world > 1:
        digest = check_ranks_agree(r)
        if r.rank == 0:
            print(f"emiff train: {r.world} ranks agree after step {step}: weights sha256 {digest}", file=sys.stderr)
        dist.barrier()
        dist.destroy_process_group()
    if step < r.total_steps:   # stopped by SIGINT/SIGTERM: a script must not take the run for finished
        if r.rank == 0:
            print(f"emiff train: stopped at step {step} of {r.total_steps}; {r.out / 'last.pt'} saved, "
                  "the same command with --resume goes on", file=sys.stderr)
        return STOPPED
    return 0


STOPPED = 130     # the exit status of a run stopped by SIGINT/SIGTERM before its last step (128 + SIGINT)


class StopFlag:
    """SIGINT/SIGTERM ask the loop to stop after the current step, save OUT/last.pt and exit (then --resume)."""

    def __init__(self):
        self.stop = False
        self._old = {s: signal.signal(s, self._set) for s in (signal.SIGINT, signal.SIGTERM)}

    def _set(self, signum, frame) -> None:
        self.stop = True

    def restore(self) -> None:
        for s, h in self._old.items():
            signal.signal(s, h)


def _epochs(r: Run, step: int, epoch: int, skip: int, progress, log) -> int:
    """The epoch loop from (step, epoch, batches already done in it); returns the last global step done."""
    r.model.train()
    flag = StopFlag()
    try:
        return _epoch_loop(r, step, epoch, skip, progress, log, flag)
    finally:
        flag.restore()


def _epoch_loop(r: Run, step: int, epoch: int, skip: int, progress, log, flag: StopFlag) -> int:
    while epoch < r.args.epochs and step < r.total_steps and not flag.stop:
        b = skip
        for batch in epoch_loader(r.ds, r.args, r.rank, r.world, epoch, skip):
            reseed(r.args.seed, r.rank, step)
            t0 = time.perf_counter()
            logged = reduce_mean(train_step(r, batch), r.world, r.device)
            step, b = step + 1, b + 1
            if r.rank == 0:
                rec = {"step": step, "epoch": epoch + b / r.steps_per_epoch, **logged,
                       "lr": r.opt.param_groups[0]["lr"], "time_s": time.perf_counter() - t0}
                log.write(json.dumps(rec) + "\n")
                log.flush()
                progress.update(step, epoch, rec)
            flag.stop = _any_rank(flag.stop, r)
            if step >= r.total_steps or flag.stop:
                break
        skip = 0
        ended = b >= r.steps_per_epoch
        if ended:  # a whole epoch: next LR (step policy by epoch, docs/model.md#input-and-schedule), epoch_K.pt
            epoch, b = epoch + 1, 0
            r.sched.step()
        _save(r, step, epoch, b)
        if ended and r.args.val_every and epoch % r.args.val_every == 0:
            validate_epoch(r, epoch, step)
    return step


def validate_epoch(r: Run, epoch: int, step: int) -> None:
    """Score the model on the val split (rank 0), append OUT/val.jsonl, keep OUT/best.pt by car AP_3D@0.5
    overall (the official save_best='car_3d_0.5'), redraw OUT/curves.png."""
    if r.rank == 0:
        from emiff_core.curves import write_curves
        from emiff_core.data import load_pairs
        from emiff_core.validate import evaluate_model
        pairs = load_pairs(r.args.data, split=r.args.val_split, split_file=r.args.split_file, limit=r.args.val_limit)
        res = evaluate_model(r.model, pairs, r.device)
        rec = {"epoch": epoch, "step": step, "frames": res["frames"], "car_3d_0.5": res["3d"]["0.5"]["overall"],
               "car_bev_0.5": res["bev"]["0.5"]["overall"], "ap": {v: res[v] for v in ("3d", "bev")}}
        vals = r.out / "val.jsonl"
        prev = [json.loads(line)["car_3d_0.5"] for line in vals.read_text().splitlines()] if vals.exists() else []
        with open(vals, "a") as f:
            f.write(json.dumps(rec) + "\n")
        best = [v for v in prev if v is not None and not math.isnan(v)]
        if not math.isnan(rec["car_3d_0.5"]) and (not best or rec["car_3d_0.5"] > max(best)):
            save_checkpoint(r.out / "best.pt", r.model, r.cfg, {"epoch": epoch, "step": step, "val": rec})
        print(f"val epoch {epoch}: car AP_3D@0.5 {rec['car_3d_0.5']:.2f} AP_BEV@0.5 {rec['car_bev_0.5']:.2f} "
              f"({res['frames']} frames)", file=sys.stderr)
        write_curves(r.out)
    if r.world > 1:
        dist.barrier()


def _any_rank(stop: bool, r: Run) -> bool:
    """Stop together: one rank's signal stops every rank at the same step (else DDP would hang)."""
    if r.world == 1:
        return stop
    t = torch.tensor([float(stop)], device=r.device)
    dist.all_reduce(t)
    return bool(t.item() > 0)


def _save(r: Run, step: int, epoch: int, b: int) -> None:
    """OUT/last.pt always; at an epoch end (b == 0) also OUT/epoch_K.pt, K = epochs done."""
    sync_buffers(r.model, r.world)
    if r.rank != 0:
        return
    extra = train_state(r, step, epoch, b)
    if b != 0:
        save_checkpoint(r.out / "last.pt", r.model, r.cfg, extra)
        return
    path = save_checkpoint(r.out / f"epoch_{epoch}.pt", r.model, r.cfg, extra)
    tmp = r.out / "last.pt.tmp"  # last.pt = the same bytes: a hard link where the file system allows it
    tmp.unlink(missing_ok=True)
    try:
        os.link(path, tmp)
    except OSError:
        shutil.copyfile(path, tmp)
    tmp.replace(r.out / "last.pt")
