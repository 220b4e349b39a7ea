"""The bundled checkpoint (emiff_core/checkpoints/lite_synthetic.pt): it loads with weights_only=True and
detects cars on synthetic scenes it was not trained on, far above what an untrained model of the same
preset scores (emiff_core/checkpoints/MAKING.md says how it was made)."""
from __future__ import annotations

import torch

from emiff_core.checkpoint import DEFAULT_CHECKPOINT, load_checkpoint, save_checkpoint
from emiff_core.data import load_pairs
from emiff_core.infer import predict_split
from emiff_core.model.detector import EmiffDetector
from emiff_core.results import read_results
from emiff_cli.eval_cmd import score
from replay.synthetic.dataset import generate

# AP_BEV@0.5 overall (percent, DAIR protocol) on the 10 unseen pairs below must reach this. The shipped
# model scored 11.19 there when it was committed (40.22 on the 180-pair val split, MAKING.md; the 10 pairs
# are one scene, so the number swings between models: earlier checkpoints scored 11.91 and 19.35 here and
# 39.44 and 33.84 on val). An untrained lite model, even with every box kept (score_thr 0), scores 0.0: the
# test checks that too, so the floor is one a random model cannot reach, with room for another CPU's rounding.
FLOOR_AP_BEV = 10.0


def _ap_bev(checkpoint, root, out):
    predict_split(checkpoint, root, "all", None, out, "cpu")
    res, *_ = score(load_pairs(root, "all"), read_results(out), "dair")
    return res["bev"]["0.5"]["overall"]


def test_shipped_checkpoint_loads_weights_only_and_detects(tmp_path):
    torch.manual_seed(0)
    blob = torch.load(DEFAULT_CHECKPOINT, weights_only=True)          # plain tensors + config, nothing else
    assert blob["config"]["preset"] == "lite" and blob["config"]["variant"] == "emiff"
    cfg, state, _ = load_checkpoint()
    assert all(v.dtype != torch.float16 for v in state.values())      # stored fp16, loaded back as float32

    root = tmp_path / "unseen"
    generate(root, pairs=10, seed=31, frames_per_scene=10, progress=None)   # seed 31: not a training seed
    shipped = _ap_bev(None, root, tmp_path / "shipped")

    random_ck = tmp_path / "random.pt"
    untrained = EmiffDetector(cfg.__class__.from_dict({**cfg.to_dict(), "score_thr": 0.0}))
    save_checkpoint(random_ck, untrained, untrained.cfg)
    random = _ap_bev(random_ck, root, tmp_path / "random")

    assert random < 1.0, random
    assert shipped >= FLOOR_AP_BEV, (shipped, random)
