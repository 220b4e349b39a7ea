"""`emiff eval --checkpoint` with VIC-Async-k and pose noise, and late fusion, on a small synthetic folder."""
import json

import numpy as np
import pytest
import torch

from emiff_cli.eval_cmd import main as eval_main
from emiff_core.checkpoint import save_checkpoint
from emiff_core.data import load_pairs
from emiff_core.model.config import resolve
from emiff_core.model.detector import EmiffDetector
from emiff_core.validate import perturb_infra_pose

# score_thr 0: an untrained model still outputs boxes, so a changed input shows in the result files
SMALL = dict(image_size=(128, 72), train_scales=((120, 68), (136, 76)), score_thr=0.0)


@pytest.fixture(scope="module")
def data_root(tmp_path_factory):
    from emiff_cli.sample_cmd import main as sample_main
    root = tmp_path_factory.mktemp("syn") / "dair"
    assert sample_main([str(root), "--pairs", "5", "--seed", "2", "--image-size", "256x144"]) == 0
    return root


def _ck(tmp_path, variant):
    torch.manual_seed(0)
    cfg = resolve("tiny", variant, **SMALL)
    return save_checkpoint(tmp_path / f"{variant}.pt", EmiffDetector(cfg), cfg)


def test_async_k_pairs_vehicle_frame_i_with_infra_frame_i_minus_k(tmp_path, data_root, capsys):
    ck = _ck(tmp_path, "emiff")
    sync = {p.vehicle_id: p.infra_id for p in load_pairs(data_root, "all")}
    out = tmp_path / "async1"
    rc = eval_main(["--checkpoint", str(ck), "--data", str(data_root), "--split", "all", "--async-k", "1",
                    "--device", "cpu", "--out", str(out), "--no-progress", "--json"])
    assert rc == 0
    pairing = json.loads((out / "pairing.json").read_text())
    assert pairing and len(pairing) < len(sync)                   # the first frame of a batch has no i-1
    for vid, used in pairing.items():
        assert int(used["infra_id"]) == int(sync[vid]) - 1
        assert used["infra_image"].endswith(f"{used['infra_id']}.jpg")
    assert sorted(p.stem for p in out.glob("[0-9]*.json")) == sorted(pairing)
    res = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert res["frames"] == len(pairing)


def test_pose_noise_moves_the_infra_pose_by_sigma():
    E = torch.eye(4).repeat(2000, 1, 1)
    E2 = perturb_infra_pose(E, 0.5, np.random.default_rng(0))
    t = E2[:, :3, 3]
    assert torch.equal(E2[:, :3, :3], E[:, :3, :3]) and torch.all(t[:, 2] == 0)
    assert abs(float(t[:, :2].std()) - 0.5) < 0.03                # N(0, 0.5^2) per axis
    p = torch.tensor([10.0, 2.0, -1.0, 1.0])
    assert torch.allclose(E2[0] @ p, p + torch.cat([t[0], torch.zeros(1)]))   # E @ T(n): points moved by n


def test_pose_noise_changes_the_fused_result_and_zero_does_not(tmp_path, data_root):
    ck = _ck(tmp_path, "emiff")
    outs = {}
    for name, sigma in (("a", 0.0), ("b", 0.0), ("c", 2.0)):
        outs[name] = tmp_path / name
        assert eval_main(["--checkpoint", str(ck), "--data", str(data_root), "--split", "all", "--device", "cpu",
                          "--pose-noise-m", str(sigma), "--out", str(outs[name]), "--no-progress"]) == 0
    files = sorted(p.name for p in outs["a"].glob("[0-9]*.json"))
    same = [(outs["a"] / f).read_text() == (outs["b"] / f).read_text() for f in files]
    moved = [(outs["a"] / f).read_text() != (outs["c"] / f).read_text() for f in files]
    assert all(same) and any(moved)
    assert eval_main(["--checkpoint", str(ck), "--data", str(data_root), "--pose-noise-m", "-1"]) == 2


def test_late_fusion_end_to_end(tmp_path, data_root, capsys):
    veh, inf = _ck(tmp_path, "veh_only"), _ck(tmp_path, "inf_only")
    out = tmp_path / "lf"
    assert eval_main(["--late-fusion", str(veh), str(inf), "--data", str(data_root), "--split", "all",
                      "--device", "cpu", "--out", str(out), "--no-progress", "--json"]) == 0
    res = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert res["ab_bytes"] >= 72
    recs = [json.loads(p.read_text()) for p in out.glob("[0-9]*.json")]
    assert all(r["ab_cost"] % 72 == 0 and r["ab_cost"] >= 72 for r in recs)
    assert eval_main(["--late-fusion", str(inf), str(veh), "--data", str(data_root), "--split", "all",
                      "--device", "cpu", "--out", str(tmp_path / "bad"), "--no-progress"]) == 1
    assert "needs a veh_only and an inf_only" in capsys.readouterr().err


def test_lf_infra_score_is_a_factor_for_late_fusion_only(tmp_path, data_root, capsys):
    veh, inf = _ck(tmp_path, "veh_only"), _ck(tmp_path, "inf_only")
    assert eval_main(["--late-fusion", str(veh), str(inf), "--data", str(data_root), "--lf-infra-score", "1.5"]) == 2
    assert "--lf-infra-score 1.5: expected a factor in [0, 1] with --late-fusion" in capsys.readouterr().err
    assert eval_main(["--checkpoint", str(veh), "--data", str(data_root), "--lf-infra-score", "1.0"]) == 2
    outs = {}
    for f in ("0.4", "1.0"):
        outs[f] = tmp_path / f
        assert eval_main(["--late-fusion", str(veh), str(inf), "--data", str(data_root), "--split", "all",
                          "--device", "cpu", "--out", str(outs[f]), "--no-progress", "--lf-infra-score", f]) == 0
    a = [json.loads(p.read_text()) for p in sorted(outs["0.4"].glob("[0-9]*.json"))]
    b = [json.loads(p.read_text()) for p in sorted(outs["1.0"].glob("[0-9]*.json"))]
    assert [len(r["scores_3d"]) for r in a] == [len(r["scores_3d"]) for r in b]
    assert any(sum(rb["scores_3d"]) > sum(ra["scores_3d"]) + 1e-6 for ra, rb in zip(a, b))
