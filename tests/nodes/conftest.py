"""Session data for the node tests: a few small synthetic pairs (`emiff sample --release-quirks`) as an MCAP, a tiny checkpoint whose boxes
come out (deterministic init, classifier spread so scores differ by more than float noise), and the
offline model's detections for those pairs (emiff_core.infer: the model as trained, no ROS)."""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import pytest

from tests.nodes.harness import FRAMES_PER_SCENE, N_PAIRS, SEED

IMAGE_SIZE = (192, 108)
CLS_INIT_STD, CLS_BIAS = 30.0, -6.0             # a few boxes per frame at score_thr 0.2, well-separated scores


@dataclass
class TinySet:
    root: Path
    mcap: Path
    checkpoint: Path
    pairs: list
    _offline: dict = field(default_factory=dict)

    def pairs_of_split(self, split: str) -> list:
        from emiff_core.data import load_pairs
        return load_pairs(self.root, split=split)

    def offline(self, wire: str = "fp32", no_infra: bool = False) -> list:
        """Detections per pair (data order) of the offline model, cached per (wire, no_infra)."""
        key = (wire, no_infra)
        if key not in self._offline:
            import torch
            from emiff_core.data.pipeline import PairDataset, make_collate
            from emiff_core.infer import load_model, predict_batch
            model = load_model(self.checkpoint, torch.device("cpu"), None if wire == "fp32" else wire)
            ds, collate = PairDataset(self.pairs, model.cfg, train=False), make_collate(model.cfg.pad_divisor)
            self._offline[key] = [predict_batch(model, collate([ds[i]]), no_infra)[0][0] for i in range(len(ds))]
        return self._offline[key]


def make_tiny_checkpoint(path: Path):
    import torch
    from emiff_core.checkpoint import save_checkpoint
    from emiff_core.model.config import resolve
    from emiff_core.model.detector import EmiffDetector
    torch.manual_seed(SEED)
    cfg = resolve("tiny", score_thr=0.2)
    model = EmiffDetector(cfg)
    with torch.no_grad():  # an untrained head scores every anchor ~0.01 (bias prior): spread it out instead
        torch.nn.init.normal_(model.vehicle.head.conv_cls.weight, std=CLS_INIT_STD)
        model.vehicle.head.conv_cls.bias.fill_(CLS_BIAS)
    return save_checkpoint(path, model, cfg)


def make_lf_checkpoints(folder: Path) -> tuple[Path, Path]:
    """tiny veh_only and inf_only checkpoints for late fusion (wire boxes): FOLDER/veh_only.pt, inf_only.pt."""
    import torch
    from emiff_core.checkpoint import save_checkpoint
    from emiff_core.model.config import resolve
    from emiff_core.model.detector import EmiffDetector
    paths = []
    for variant in ("veh_only", "inf_only"):
        torch.manual_seed(5)
        cfg = resolve("tiny", variant, score_thr=0.4)   # fewer boxes near a threshold than the 0.2 of tiny_set
        model = EmiffDetector(cfg)
        with torch.no_grad():   # boxes must come out of an untrained head (as the tiny_set checkpoint)
            torch.nn.init.normal_(model.vehicle.head.conv_cls.weight, std=CLS_INIT_STD)
            model.vehicle.head.conv_cls.bias.fill_(CLS_BIAS)
        paths.append(save_checkpoint(folder / f"{variant}.pt", model, cfg))
    return paths[0], paths[1]


@pytest.fixture(scope="session")
def tiny_set(tmp_path_factory) -> TinySet:
    from emiff_core.data import load_pairs
    from replay.convert import convert
    from replay.synthetic.dataset import generate
    base = tmp_path_factory.mktemp("tiny_set")
    root = base / "dair"
    # the released files' forms, a non-rigid infrastructure camera (det 0.81) included: the nodes get it
    # over ROS as pose + CameraInfo r and must still give the offline boxes
    generate(root, N_PAIRS, SEED, IMAGE_SIZE, FRAMES_PER_SCENE, workers=1, progress=None, release_quirks=True)
    convert(root, base / "pairs.mcap", split="all", progress=False)
    pairs = load_pairs(root, split="all")
    stamps = [p.vehicle_stamp_us for p in pairs]
    assert stamps[FRAMES_PER_SCENE] - stamps[FRAMES_PER_SCENE - 1] > 10_000_000, "scenes must be far apart in time"
    ts = TinySet(root, base / "pairs.mcap", make_tiny_checkpoint(base / "tiny.pt"), pairs)
    n_boxes = [len(d) for d in ts.offline()]
    assert sum(n > 0 for n in n_boxes) >= N_PAIRS // 2, f"the tiny checkpoint gives too few boxes: {n_boxes}"
    return ts
