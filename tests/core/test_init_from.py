"""`emiff train --init-from CK`: a warm start copies the tensors whose names and shapes match, keeps the rest."""
from __future__ import annotations

import pytest
import torch

from emiff_core.checkpoint import save_checkpoint
from emiff_core.model.config import resolve
from emiff_core.model.detector import EmiffDetector
from emiff_core.train import init_from


def test_copies_matching_tensors_and_keeps_the_new_compressor(tmp_path):
    torch.manual_seed(0)
    src_cfg = resolve("tiny", "emiff")
    src = EmiffDetector(src_cfg)
    ck = save_checkpoint(tmp_path / "src.pt", src, src_cfg)
    torch.manual_seed(1)
    dst = EmiffDetector(resolve("tiny", "emiff", scr=src_cfg.scr * 4))      # another compression point
    before = {k: v.clone() for k, v in dst.state_dict().items()}
    copied, fresh = init_from(dst, str(ck))
    s, d = src.state_dict(), dst.state_dict()
    same = [k for k in d if k in s and s[k].shape == d[k].shape]
    assert copied == len(same) and fresh == len(d) - len(same) and fresh > 0
    for k in same:
        assert torch.equal(d[k], s[k]), k
    for k in set(d) - set(same):                                              # the FC layers SCR changed
        assert torch.equal(d[k], before[k]), k
    assert any("backbone" in k for k in same) and any("head" in k for k in same)


def test_refuses_a_file_that_is_no_checkpoint(tmp_path):
    bad = tmp_path / "x.pt"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match=r"--init-from .*x.pt"):
        init_from(EmiffDetector(resolve("tiny")), str(bad))
