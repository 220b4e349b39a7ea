"""Result files (emiff_core/results.py) and `emiff eval` (emiff_cli/eval_cmd.py) on the reader's hand-made folder."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest

from emiff_cli import eval_cmd
from emiff_core.evaluate import Evaluator
from emiff_core.geometry.boxes import corners_dair, corners_mmdet3d
from emiff_core.results import ResultsError, read_result_file, read_results, write_results
from tests.core.dair_fixture import write_dair_fixture


def test_round_trip(tmp_path):
    boxes = np.array([[10.0, 2.0, -1.0, 4.2, 1.8, 1.5, 0.3], [30.5, -4.0, -0.8, 5.0, 2.0, 2.0, -2.0]])
    path = write_results(tmp_path, "015438", boxes, np.array([0.9, 0.4]), 72)
    assert path == tmp_path / "015438.json"
    obj = json.loads(path.read_text())
    assert obj["labels_3d"] == [2, 2] and obj["ab_cost"] == 72 and set(obj) == {"boxes_3d", "labels_3d", "scores_3d", "ab_cost"}
    corners, labels, scores, ab = read_results(tmp_path)["015438"]
    np.testing.assert_array_equal(corners, corners_mmdet3d(boxes))
    np.testing.assert_array_equal(labels, [2, 2])
    np.testing.assert_array_equal(scores, [0.9, 0.4])
    assert ab == 72.0
    assert [p.name for p in tmp_path.iterdir()] == ["015438.json"]     # no temporary left behind


def test_empty_frame_writes_the_official_dummy_and_both_forms_read(tmp_path):
    write_results(tmp_path, "000001", np.zeros((0, 7)), np.zeros(0), 0)
    obj = json.loads((tmp_path / "000001.json").read_text())
    assert obj == {"boxes_3d": [[[0.0] * 3] * 8], "labels_3d": [0], "scores_3d": [0.0], "ab_cost": 0}
    (tmp_path / "000002.json").write_text(json.dumps({"boxes_3d": [], "labels_3d": [], "scores_3d": [], "ab_cost": 0}))
    res = read_results(tmp_path)
    assert res["000001"][0].shape == (1, 8, 3) and res["000002"][0].shape == (0, 8, 3)
    # the dummy (label 0) is ignored by the car evaluation: both score as no prediction
    for vid in res:
        ev = Evaluator()
        corners, labels, scores, ab = res[vid]
        ev.add_frame(corners_dair(np.array([[10, 0, -1, 4, 2, 1.5, 0.0]])), corners, labels, scores, ab)
        assert ev.result()["3d"]["0.5"]["overall"] == 0.0


@pytest.mark.parametrize("text,message", [
    ("{not json", "not valid JSON"),
    ("[1, 2]", "expected a JSON object"),
    ('{"labels_3d": [], "scores_3d": []}', "missing field 'boxes_3d'"),
    ('{"boxes_3d": [[1, 2, 3]], "labels_3d": [2], "scores_3d": [0.5]}', r"boxes_3d must have shape \(N, 8, 3\)"),
    ('{"boxes_3d": [], "labels_3d": [2], "scores_3d": []}', "expected equal counts"),
    ('{"boxes_3d": [], "labels_3d": [], "scores_3d": [], "ab_cost": "12"}', "ab_cost must be a number"),
    ('{"boxes_3d": [], "labels_3d": ["car"], "scores_3d": [1]}', "labels_3d must be a"),
    ('{"boxes_3d": [], "labels_3d": [2.5], "scores_3d": [1]}', "labels_3d must be integers"),
    ('{"boxes_3d": [], "labels_3d": [2], "scores_3d": [NaN]}', "scores_3d holds non-finite"),
])
def test_bad_files_give_one_line_errors(tmp_path, text, message):
    path = tmp_path / "000007.json"
    path.write_text(text)
    with pytest.raises(ResultsError, match=message) as e:
        read_result_file(path)
    assert "000007.json" in str(e.value) and "\n" not in str(e.value)


def test_bad_writes(tmp_path):
    with pytest.raises(ResultsError, match="6-digit"):
        write_results(tmp_path, "../x", np.zeros((0, 7)), np.zeros(0), 0)
    with pytest.raises(ResultsError, match="one score per box"):
        write_results(tmp_path, "000001", np.zeros((2, 7)), np.zeros(1), 0)
    with pytest.raises(ResultsError, match="results folder not found"):
        read_results(tmp_path / "missing")


def test_evaluator_on_written_results_equals_evaluator_on_arrays(tmp_path):
    rng = np.random.default_rng(2)
    direct, via_files = Evaluator(), Evaluator()
    for n in range(8):
        gt = np.column_stack([rng.uniform(0, 90, 12), rng.uniform(-35, 35, 12), np.full(12, -1.0),
                              rng.uniform(3.5, 5, 12), rng.uniform(1.6, 2, 12), rng.uniform(1.4, 1.8, 12),
                              rng.uniform(-3, 3, 12)])
        pred = gt[:9] + rng.normal(0, [0.3, 0.3, 0.1, 0.1, 0.05, 0.05, 0.1], (9, 7))
        scores = rng.uniform(0, 1, 9)
        vid = f"{n:06d}"
        direct.add_frame(corners_dair(gt), corners_mmdet3d(pred), np.full(9, 2), scores, 50.0 + n)
        write_results(tmp_path, vid, pred, scores, 50.0 + n)
        corners, labels, sc, ab = read_results(tmp_path)[vid]
        via_files.add_frame(corners_dair(gt), corners, labels, sc, ab)
    assert direct.raw_ap() == via_files.raw_ap()
    assert direct.result() == via_files.result() and direct.result()["ab_bytes"] == 53.5


# ---- emiff eval ------------------------------------------------------------------------------------------
@pytest.fixture
def dair(tmp_path):
    truth = write_dair_fixture(tmp_path / "dair")
    return truth


def _write_truth_results(truth, out, vids):
    for vid, score in zip(vids, (0.9, 0.8)):
        boxes = truth.boxes[vid]
        write_results(out, vid, boxes, np.linspace(score, score - 0.05, len(boxes)), 100)


def test_cli_scores_results_and_counts_missing_frames(dair, tmp_path, capsys):
    res_dir = tmp_path / "res"
    _write_truth_results(dair, res_dir, ["000010", "000011"])          # 000012 (no labels) left out
    write_results(res_dir, "999999", np.zeros((0, 7)), np.zeros(0), 0)  # not in the folder's pairs
    rc = eval_cmd.main(["--results", str(res_dir), "--data", str(dair.root), "--split", "all", "--json"])
    out = capsys.readouterr().out.strip().splitlines()
    assert rc == 0
    res = json.loads(out[-1])
    # GT: Car x=20, van x=35, Bus x=55 (l=11, spans x 50 +- : 30-50 and 50-100); exact copies, 3 TP
    # overall r 1/3 2/3 1 -> 2/3; 0-30: 1 GT -> 0 (first step); 30-50: van + bus -> 0.5; 50-100: bus -> 0
    for view in ("3d", "bev"):
        for thr in ("0.3", "0.5", "0.7"):
            assert res[view][thr] == {"overall": 66.67, "0-30": 0.0, "30-50": 50.0, "50-100": 0.0}
    assert res["frames"] == 3 and res["ab_bytes"] == pytest.approx(200 / 3)
    text = "\n".join(out)
    assert "1 of 3 split frames have none" in text and "1 files outside the split ignored" in text
    assert "overall" in text and "50-100 m" in text and "AB 66.67 bytes/frame" in text


def test_cli_val_split_and_nan_as_null(dair, tmp_path, capsys):
    res_dir = tmp_path / "res"
    res_dir.mkdir()
    # val = [000011] (the Bus at x=55): 0-30 has no GT -> NaN -> null in the JSON line
    rc = eval_cmd.main(["--results", str(res_dir), "--data", str(dair.root), "--split", "val", "--json"])
    res = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert rc == 0 and res["frames"] == 1
    assert res["3d"]["0.5"]["0-30"] is None and res["3d"]["0.5"]["overall"] == 0.0


def test_cli_bad_result_file_is_one_line(dair, tmp_path, capsys):
    res_dir = tmp_path / "res"
    res_dir.mkdir()
    (res_dir / "000010.json").write_text("{")
    rc = eval_cmd.main(["--results", str(res_dir), "--data", str(dair.root), "--split", "all"])
    err = capsys.readouterr().err.strip()
    assert rc == 1 and "000010.json" in err and len(err.splitlines()) == 1


def test_cli_mcap_source_writes_then_scores(dair, tmp_path, monkeypatch, capsys):
    calls = []

    def mcap_to_results(mcap, out_dir):     # the CLI wiring only; tests/nodes reads real recordings
        calls.append((mcap, out_dir))
        _write_truth_results(dair, out_dir, ["000010", "000011"])
        return out_dir

    import replay.record_results
    monkeypatch.setattr(replay.record_results, "mcap_to_results", mcap_to_results)
    out = tmp_path / "from_mcap"
    rc = eval_cmd.main(["--mcap", "rec.mcap", "--out", str(out), "--data", str(dair.root), "--split", "all", "--json"])
    printed = capsys.readouterr().out.strip().splitlines()
    res = json.loads(printed[-1])
    assert rc == 0 and calls == [(eval_cmd.Path("rec.mcap"), out)]
    assert res["bev"]["0.5"]["overall"] == 66.67 and not math.isnan(res["ab_bytes"])
    # only the recorded frames are scored; the split frame that was never recorded is counted, not scored
    assert res["frames"] == 2 and res["absent"] == 1
    assert "2 recorded frames of split 'all' scored; 1 split frames are not in the recording" in "\n".join(printed)


def test_result_files_are_world_readable(tmp_path):
    import stat
    path = write_results(tmp_path, "000123", np.zeros((0, 7)), np.zeros(0), 0)
    assert stat.S_IMODE(path.stat().st_mode) == 0o644
