"""`emiff model` and `emiff checkpoint`: the command-line shells in emiff_cli over emiff_core's functions."""
import json

from emiff_cli.main import main


def test_model_prints_the_table_and_json(capsys):
    assert main(["model", "--preset", "tiny", "--json"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[0].startswith("EMIFF preset tiny, variant emiff")
    last = json.loads(out[-1])
    assert last["transmitted_shape"] == [1, 1, 16, 24] and last["transmitted_bytes"] == 16 * 24 * 4


def test_checkpoint_show_and_a_missing_file(capsys, tmp_path):
    from emiff_core.checkpoint import DEFAULT_CHECKPOINT
    assert main(["checkpoint", "show", str(DEFAULT_CHECKPOINT)]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["config"]["preset"] == "lite" and info["tensors"] > 100
    assert main(["checkpoint", "show", str(tmp_path / "none.pt")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("emiff checkpoint:") and "none.pt" in err[0]
