"""Training: resume continues the same loss curve, 2-process torchrun (gloo) ends with identical weights
on both ranks, and predict_split writes result files the evaluator reads. Tiny preset at a small image
size (--set) on a synthetic DAIR-V2X-C-format folder."""
from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest
import torch

from emiff_core.checkpoint import load_checkpoint, save_checkpoint
from emiff_core.infer import predict_split
from emiff_core.model.config import resolve
from emiff_cli.train import main as train_main
from emiff_core.train import state_hash
from emiff_core.train_loop import make_model, make_optimizer, milestones
from tests.core.small_train import SMALL, SMALL_CFG, sample_root, train_args


@pytest.fixture(scope="module")
def data_root(tmp_path_factory):
    return sample_root(tmp_path_factory, pairs=6, seed=1)


def _args(root, out, *extra):
    return train_args(root, out, 5, *extra)


def _losses(out):
    return [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]


def test_milestones_scale_with_epochs():
    assert milestones(12) == [8, 11] and milestones(24) == [16, 22] and milestones(2) == [1, 2]


def test_dcn_offsets_get_their_own_learning_rate():
    model = make_model(resolve("tiny"))
    opt = make_optimizer(model, lr=1e-3, weight_decay=1e-4, backbone_lr_mult=0.5, dcn_offset_lr_mult=0.1)
    groups = {g["name"]: g for g in opt.param_groups}
    assert groups["default"]["lr"] == pytest.approx(1e-3)
    assert groups["backbone"]["lr"] == pytest.approx(5e-4)
    assert groups["dcn_offset"]["lr"] == pytest.approx(1e-4)
    names = {id(p): n for n, p in model.named_parameters()}
    offset_names = sorted(names[id(p)] for p in groups["dcn_offset"]["params"])
    # 4 DCNs in each MFC (vehicle and infrastructure), a weight and a bias each
    assert len(offset_names) == 16 and all(".conv_offset." in n for n in offset_names)
    assert not any(".conv_offset." in names[id(p)] for p in groups["default"]["params"] + groups["backbone"]["params"])
    # every trainable parameter is in exactly one group
    grouped = [id(p) for g in opt.param_groups for p in g["params"]]
    assert sorted(grouped) == sorted(id(p) for p in model.parameters() if p.requires_grad)
    # emiff_b has no DCN: no empty third group, so its optimizer is the one it always had
    b_opt = make_optimizer(make_model(resolve("tiny", "emiff_b")), 1e-3, 1e-4, 0.5, 0.1)
    assert [g["name"] for g in b_opt.param_groups] == ["default", "backbone"]


def test_resume_continues_the_same_loss_curve(data_root, tmp_path):
    # 2 pairs, 2 epochs -> 4 steps scheduled, LR x0.1 from epoch 1; both runs stop at step 3
    straight, split = tmp_path / "straight", tmp_path / "split"
    assert train_main(_args(data_root, straight, "--max-steps", "3")) == 0
    assert train_main(_args(data_root, split, "--max-steps", "1")) == 0              # stop mid-epoch 0
    assert train_main(_args(data_root, split, "--resume", "--max-steps", "3")) == 0  # over the epoch boundary
    a, b = _losses(straight), _losses(split)
    assert [r["step"] for r in a] == [1, 2, 3] and [r["step"] for r in b] == [1, 2, 3]
    for ra, rb in zip(a, b):
        for k in ("loss", "loss_cls", "loss_bbox", "loss_dir", "grad_norm", "lr"):
            assert ra[k] == pytest.approx(rb[k], rel=1e-5, abs=1e-7), (ra["step"], k)
    assert a[1]["lr"] == pytest.approx(1e-4) and a[2]["lr"] == pytest.approx(1e-5)  # the epoch-1 milestone
    assert len({r["loss"] for r in a}) == 3 and any(r["loss_bbox"] > 0 for r in a)  # a real, moving curve
    _, sa, ea = load_checkpoint(straight / "last.pt")
    _, sb, eb = load_checkpoint(split / "last.pt")
    assert ea["step"] == eb["step"] == 3 and (ea["epoch"], ea["batch_in_epoch"]) == (1, 1)
    assert (straight / "epoch_1.pt").is_file() and not (straight / "epoch_2.pt").exists()
    for k in sa:
        torch.testing.assert_close(sa[k], sb[k], rtol=1e-5, atol=1e-6)
    cfg = json.loads((straight / "config.json").read_text())
    assert cfg["model"]["image_size"] == [128, 72] and cfg["milestones"] == [1, 2]
    assert train_main(_args(data_root, split, "--resume", "--set", "infra_dropout=0.5")) == 1  # other config


def test_torchrun_two_ranks_end_with_identical_weights(data_root, tmp_path):
    out = tmp_path / "ddp"
    args = ["--preset", "tiny", "--data", str(data_root), "--split", "all", "--limit", "4", "--out", str(out),
            "--epochs", "1", "--repeat", "1", "--device", "cpu", "--seed", "5", "--threads", "1", *SMALL]
    env = dict(os.environ, OMP_NUM_THREADS="1")
    r = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
                        "-m", "emiff_cli.train", *args], env=env, capture_output=True, text=True, timeout=240)
    assert r.returncode == 0, r.stderr[-3000:]
    # every rank hashes its weights at the end and rank 0 reports that they agree (train.check_ranks_agree)
    agree = [line for line in r.stderr.splitlines() if "ranks agree" in line]
    assert len(agree) == 1 and "2 ranks agree after step 2:" in agree[0], r.stderr[-3000:]   # 4 pairs / 2 ranks
    digest = agree[0].rsplit(" ", 1)[1]
    cfg, state, extra = load_checkpoint(out / "last.pt")
    model = make_model(cfg)
    model.load_state_dict(state)
    assert state_hash(model) == digest and extra["rng"]["world_size"] == 2
    torch.manual_seed(5)
    assert state_hash(make_model(cfg)) != digest                                    # it did train
    assert [json.loads(x)["step"] for x in (out / "metrics.jsonl").read_text().splitlines()] == [1, 2]


def test_predict_split_writes_results_the_evaluator_reads(data_root, tmp_path):
    from emiff_core.data import load_pairs
    from emiff_core.evaluate import Evaluator
    from emiff_core.geometry.boxes import corners_dair
    from emiff_core.results import read_results
    cfg = resolve("tiny", **SMALL_CFG)
    torch.manual_seed(0)
    model = make_model(cfg)
    torch.nn.init.constant_(model.vehicle.head.conv_cls.bias, 2.0)  # every anchor scores > score_thr
    ck = save_checkpoint(tmp_path / "ck.pt", model, cfg)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # the machine's cores are shared: one thread per test process spins least
    try:
        out = predict_split(ck, data_root, "all", None, tmp_path / "res", "cpu", limit=3)
        veh_dir = predict_split(ck, data_root, "all", None, tmp_path / "veh", "cpu", no_infra=True, limit=3)
    finally:
        torch.set_num_threads(threads)
    res = read_results(out)
    pairs = load_pairs(data_root, split="all", limit=3)
    assert sorted(res) == sorted(p.vehicle_id for p in pairs)
    # f_T of tiny at 128x72 (padded 128x96): (1, 16/16, 96/8, 128/8) fp32 -> 12*16*4 B per frame
    for corners, labels, scores, ab in res.values():
        assert ab == 12 * 16 * 4
        assert len(scores) > 0 and corners.shape[1:] == (8, 3) and set(labels.tolist()) == {2}
        assert np.all(np.diff(scores) <= 0) and scores.min() > cfg.score_thr
    ev = Evaluator("dair")
    for p in pairs:
        ev.add_frame(corners_dair(p.gt_boxes), *res[p.vehicle_id], frame_id=p.vehicle_id)
    table = ev.result()
    assert table["frames"] == 3 and table["ab_bytes"] == 12 * 16 * 4
    assert all(0.0 <= table[v][t]["overall"] <= 100.0 for v in ("3d", "bev") for t in ("0.3", "0.5", "0.7"))
    # the result files of the GT itself, through the same writer and reader, score as they do in
    # memory, and find every GT: the files carry boxes the evaluator matches, not just numbers in range
    from emiff_core.results import write_results
    ev_gt = Evaluator("dair")
    for p in pairs:
        write_results(tmp_path / "gt", p.vehicle_id, p.gt_boxes, np.ones(len(p.gt_boxes)), 0.0)
        ev_gt.add_frame(corners_dair(p.gt_boxes), *read_results(tmp_path / "gt")[p.vehicle_id], frame_id=p.vehicle_id)
    gt_table = ev_gt.result()
    ev_mem = Evaluator("dair")            # the same GT as predictions, in memory
    from emiff_core.geometry.boxes import corners_mmdet3d
    for p in pairs:
        n = len(p.gt_boxes)
        ev_mem.add_frame(corners_dair(p.gt_boxes), corners_mmdet3d(p.gt_boxes), np.full(n, 2), np.ones(n),
                         frame_id=p.vehicle_id)
    assert gt_table == ev_mem.result()
    # every GT found at IoU 0.7; the protocol's AP drops the first recall step, so it is 100 (1 - 1/num_gt)
    assert gt_table["3d"]["0.7"]["overall"] == gt_table["bev"]["0.7"]["overall"] > 98.0
    veh = read_results(veh_dir)
    assert [v[3] for v in veh.values()] == [0.0, 0.0, 0.0]
    assert any(not np.array_equal(veh[k][2], res[k][2]) for k in res)  # the infra feature mattered


def test_sigterm_saves_last_checkpoint_at_a_step(data_root, tmp_path):
    import signal
    import time
    out = tmp_path / "stop"
    proc = subprocess.Popen([sys.executable, "-m", "emiff_cli.train", *_args(data_root, out, "--epochs", "50")],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    metrics = out / "metrics.jsonl"
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and not (metrics.is_file() and metrics.read_text().strip()):
        time.sleep(0.2)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err[-2000:]     # not finished: a script calling it must not go on
    assert "stopped at step" in err and "--resume" in err
    steps = [json.loads(x)["step"] for x in metrics.read_text().splitlines()]
    _, _, extra = load_checkpoint(out / "last.pt")
    assert 1 <= extra["step"] == steps[-1] < 100 and steps == list(range(1, len(steps) + 1))


def test_resume_refuses_a_checkpoint_with_other_parameter_groups(data_root, tmp_path, capsys):
    """A run saved before the DCN offset group existed has two groups; resuming it is one clear line, and the
    checkpoint is left as it was."""
    out = tmp_path / "old"
    assert train_main(_args(data_root, out, "--max-steps", "1")) == 0
    path = out / "last.pt"
    blob = torch.load(path, weights_only=True)
    groups = blob["extra"]["optimizer"]["param_groups"]
    offset = next(g for g in groups if g["name"] == "dcn_offset")
    groups[0]["params"] += offset["params"]                      # the old layout: offsets in the default group
    groups.remove(offset)
    torch.save(blob, path)
    before = path.read_bytes()
    capsys.readouterr()
    assert train_main(_args(data_root, out, "--resume", "--max-steps", "2")) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(path) in err[0] and "'dcn_offset'" in err[0] and "new --out" in err[0], err
    assert path.read_bytes() == before


def test_init_from_warm_starts_a_run_from_a_trained_checkpoint(data_root, tmp_path, capsys):
    src = tmp_path / "src"
    assert train_main(_args(data_root, src, "--max-steps", "1")) == 0
    warm = tmp_path / "warm"
    assert train_main(_args(data_root, warm, "--max-steps", "1", "--init-from", str(src / "last.pt"))) == 0
    out = capsys.readouterr().out
    assert f"--init-from {src / 'last.pt'}:" in out and " 0 left at their init" in out   # same config: everything
    assert train_main(_args(data_root, tmp_path / "bad", "--init-from", str(tmp_path / "none.pt"))) == 1
    assert "--init-from" in capsys.readouterr().err
