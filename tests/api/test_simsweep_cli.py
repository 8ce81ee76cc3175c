"""`cellcal simulate-sweep` (api/cli.py over cellcal/simsweep.py): writes a sweep with its truth,
one summary line; bad input exits 2 with one line naming the option."""

import json

import pytest

from api.cli import main
from cellcal.sweep import read_sweep


def test_cli_writes_a_sweep_and_refuses_bad_input(tmp_path, capsys):
    out = tmp_path / "sweep"
    argv = ["simulate-sweep", str(out), "--target", "corner", "--speed", "250", "--passes", "1",
            "--offset-ms", "6", "--seed", "3"]
    assert main(argv) == 0
    line = capsys.readouterr().out.strip()
    assert line.startswith("wrote ") and "1 pass at 250 mm/s, inner-corner" in line and str(out) in line
    sweep = read_sweep(out)
    assert sweep.truth["time_offset_s"] == 0.006 and sweep.meta["seed"] == 3
    assert json.loads((out / "sweep.json").read_text())["motion"]["passes"] == 1
    assert main(argv) == 2
    assert "already holds a sweep; pass --force" in capsys.readouterr().err
    assert main([*argv, "--force"]) == 0
    capsys.readouterr()
    for bad, words in ((["--speed", "-5"], "--speed -5: must be a speed > 0"),
                       (["--passes", "0"], "--passes 0: at least 1"),
                       (["--offset-ms", "nan"], "--offset-ms nan: must be finite"),
                       (["--noise-mm", "-1"], "--noise-mm -1"),
                       (["--seed", "-2"], "--seed -2: must be >= 0")):
        assert main(["simulate-sweep", str(tmp_path / "other"), *bad]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and words in err
    assert not (tmp_path / "other").exists()


def test_cli_writes_a_planned_sweep_without_poses(tmp_path, capsys):
    out = tmp_path / "planned"
    assert main(["simulate-sweep", str(out), "--speed", "250", "--poses", "planned", "--seed", "4"]) == 0
    line = capsys.readouterr().out.strip()
    assert "the plan of 2 MoveL segments" in line and "poses (" not in line
    assert (out / "poses.jsonl").read_bytes() == b""
    sweep = read_sweep(out)
    motion = json.loads((out / "sweep.json").read_text())["motion"]
    assert motion["source"] == "planned" and len(motion["segments"]) == 2 and len(sweep.planned_motion) == 2
    with pytest.raises(SystemExit) as e:
        main(["simulate-sweep", str(tmp_path / "x"), "--poses", "guessed"])
    assert e.value.code == 2 and "--poses" in capsys.readouterr().err
