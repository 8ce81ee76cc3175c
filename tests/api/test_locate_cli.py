"""`cellcal locate` (api/cli_locate.py) end to end: simulate-sweep -> cloud -> locate, and the
exit 2 cases (no nozzle, bad files, bad options), each with one line on stderr.

One sweep for the module: the nozzle at 250 mm/s, two passes of the default 300 mm path, built
with the truth's calibration and clock offset. The centre's tolerance is test_nozzle.py's
(0.05 mm, about 3x the errors measured there); float32 PLY coordinates add at most 0.0002 mm.
"""

from __future__ import annotations

import json

import matplotlib.image as mpimg
import numpy as np
import pytest

from api.cli import main

OFFSET_MS = 6.0


def run(capsys, *argv):
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


@pytest.fixture(scope="module")
def made(tmp_path_factory):
    root = tmp_path_factory.mktemp("locate")
    sweep = root / "sweep"
    assert main(["simulate-sweep", str(sweep), "--target", "nozzle", "--speed", "250", "--passes", "2",
                 "--offset-ms", str(OFFSET_MS), "--seed", "4"]) == 0
    truth = json.loads((sweep / "truth.json").read_text())
    for name in ("c.ply", "n.npz"):
        assert main(["cloud", str(sweep), "--calibration", str(sweep / "truth.json"),
                     "--time-offset-ms", str(OFFSET_MS), "--out", str(root / name), "--png", "none"]) == 0
    return root, truth


def test_locate_json_finds_the_centre_and_draws_the_picture(made, capsys):
    root, truth = made
    code, out, err = run(capsys, "locate", root / "c.ply", "--target", "nozzle", "--diameter-mm", "120", "--json")
    assert code == 0, err
    doc = json.loads(out)
    assert set(doc) >= {"center_mm", "axis", "center_sd_mm", "axis_sd_deg", "radius_mm", "bottom_points",
                        "side_points", "rms_mm", "cloud", "points", "cloud_time_offset_ms", "png"}
    assert np.all(np.abs(np.array(doc["center_mm"]) - truth["center_mm"]) <= 0.05)
    assert np.degrees(np.arccos(min(1.0, np.dot(doc["axis"], truth["axis"])))) <= 0.012
    assert doc["cloud"] == str(root / "c.ply") and doc["points"] > 100_000
    assert doc["cloud_time_offset_ms"] == pytest.approx(OFFSET_MS, abs=1e-9)  # from the PLY's header
    assert doc["png"] == str(root / "c.png")
    image = mpimg.imread(root / "c.png")
    assert image.shape == (550, 1200, 4) and float(image[..., :3].std()) > 0.04


def test_locate_text_npz_and_png_options(made, capsys, tmp_path):
    root, truth = made
    code, out, _ = run(capsys, "locate", root / "n.npz", "--diameter-mm", "120", "--png", tmp_path / "p.png")
    assert code == 0
    assert out.count("\n") == 1 and out.startswith("nozzle bottom centre ") and f"picture {tmp_path / 'p.png'}" in out
    assert "cloud built with a clock offset of 6 ms" in out
    centre = np.array(out.split("centre ")[1].split(" mm")[0].split(), dtype=float)
    assert np.all(np.abs(centre - truth["center_mm"]) <= 0.05)  # printed to 0.01 mm
    assert (tmp_path / "p.png").is_file() and not (root / "n.npz").with_suffix(".png").exists()
    code, out, _ = run(capsys, "locate", root / "n.npz", "--diameter-mm", "120", "--png", "none", "--json")
    assert code == 0 and json.loads(out)["png"] is None


def test_no_nozzle_exits_2_naming_the_cloud_and_still_draws_it(made, capsys, tmp_path):
    root, _ = made
    png = tmp_path / "wide.png"
    code, out, err = run(capsys, "locate", root / "c.ply", "--diameter-mm", "240", "--png", png)
    assert code == 2 and out == ""
    assert err.count("\n") == 1
    assert err.startswith(f"cellcal locate: {root / 'c.ply'}: no nozzle of 240 mm among ")
    assert "no horizontal disc of 240 mm" in err and f"(picture: {png})" in err
    assert png.is_file()


def test_bad_files_and_options_exit_2(made, capsys, tmp_path):
    root, _ = made
    garbage = tmp_path / "bad.ply"
    garbage.write_bytes(b"ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nend_header\n1\n")
    cases = [
        ([garbage, "--diameter-mm", "120"], str(garbage)),
        ([tmp_path / "missing.npz", "--diameter-mm", "120"], "missing.npz: missing (not a file)"),
        ([tmp_path / "cloud.txt", "--diameter-mm", "120"], "a cloud file ends in .ply or .npz"),
        ([root / "c.ply", "--diameter-mm", "-5"], "--diameter-mm -5: must be a diameter > 0 mm"),
        ([root / "c.ply", "--diameter-mm", "120", "--png", tmp_path / "nowhere" / "p.png"], "does not exist"),
    ]
    for argv, words in cases:
        code, out, err = run(capsys, "locate", *argv)
        assert code == 2 and out == "", argv
        assert err.count("\n") == 1 and words in err, err
    assert not (tmp_path / "bad.png").exists()


def test_target_takes_nozzle_only(capsys, tmp_path):
    with pytest.raises(SystemExit) as e:
        main(["locate", str(tmp_path / "c.ply"), "--target", "corner", "--diameter-mm", "120"])
    assert e.value.code == 2
    assert "invalid choice: 'corner'" in capsys.readouterr().err
