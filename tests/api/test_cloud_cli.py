"""`cellcal cloud` and api/cloudio.py: PLY and .npz files, calibration files, exit codes.

The sweep on disk is tests/sweep_cases.py's plane, written with SweepWriter: with the truth's
calibration and offset every point read back lies on the plane.
"""

import json

import numpy as np
import plyfile
import pytest
from sweep_cases import NORMAL, X_TRUE, plane_sweep

from api.cli import main
from api.cloudio import read_calibration, read_cloud, write_cloud
from api.export import export_document
from api.store import CalibrationRecord
from cellcal.cloud import build_cloud
from cellcal.geometry import T_to_xyz_quat
from cellcal.sweep import SweepWriter, read_sweep

OFFSET_S = 0.004


def write_sweep(directory, sweep, poses=None):
    """Write a Sweep with SweepWriter; poses: (stamps, T) to write instead of the sweep's."""
    stamps, T = poses if poses is not None else (sweep.pose_stamps_s, sweep.T_base_tool)
    with SweepWriter.create(directory, {"target": {"kind": "none"}}) as w:
        for s in sweep.scans:
            w.add_scan(s.index, s.scan_stamp_s, s.scan, s.beam_dt_s)
        for t, pose in zip(stamps, T):
            w.add_pose(float(t), pose)
        w.write_truth(X_TRUE, OFFSET_S)
    return directory


def calibration_file(path, T=X_TRUE, **extra):
    xyz, q = T_to_xyz_quat(T)
    doc = {"T_tool_lidar": {"matrix": T.tolist(), "xyz_mm": xyz.tolist(), "quat_wxyz": q.tolist()}, **extra}
    path.write_text(json.dumps(doc))
    return path


@pytest.fixture(scope="module")
def sweep():
    return plane_sweep(np.random.default_rng(11), passes=2, pass_s=0.2)


@pytest.fixture(scope="module")
def sweep_dir(tmp_path_factory, sweep):
    return write_sweep(tmp_path_factory.mktemp("cloud") / "sweep", sweep)


@pytest.fixture(scope="module")
def cloud(sweep):
    return build_cloud(sweep, X_TRUE, OFFSET_S)


def run(capsys, *argv):
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


# ----------------------------------------------------------------------------- files


def test_ply_is_binary_little_endian_with_the_declared_types(tmp_path, cloud):
    path = write_cloud(tmp_path / "c.ply", cloud)
    head = path.read_bytes()[:600]
    assert head.startswith(b"ply\nformat binary_little_endian 1.0\n")
    assert f"element vertex {len(cloud)}\n".encode() in head
    ply = plyfile.PlyData.read(str(path))
    v = ply["vertex"]
    assert [(p.name, p.val_dtype) for p in v.properties] == [
        ("x", "f4"), ("y", "f4"), ("z", "f4"), ("stamp_s", "f8"),
        ("scan_index", "u4"), ("beam_index", "u2"), ("rssi", "f4")]
    xyz = np.column_stack([v["x"], v["y"], v["z"]]).astype(float)
    # float32 at |x| < 2048 mm: a step of 2^-13 mm at most, half of it by rounding.
    assert np.max(np.abs(xyz - cloud.points_mm)) <= 2.0**-14
    assert np.array_equal(v["stamp_s"], cloud.stamp_s)
    assert np.array_equal(v["scan_index"], cloud.scan_index) and np.array_equal(v["beam_index"], cloud.beam_index)
    assert np.array_equal(v["rssi"], cloud.rssi.astype(np.float32))
    assert "cellcal time_offset_s 0.004" in ply.obj_info


def test_ply_and_npz_read_back(tmp_path, cloud):
    for name in ("c.ply", "c.npz"):
        back = read_cloud(write_cloud(tmp_path / name, cloud))
        assert back.scans_used == cloud.scans_used and back.scans_dropped == cloud.scans_dropped
        assert back.time_offset_s == OFFSET_S and len(back) == len(cloud)
        assert np.array_equal(back.scan_index, cloud.scan_index) and np.array_equal(back.stamp_s, cloud.stamp_s)
        tol = 0.0 if name.endswith(".npz") else 2.0**-14
        assert np.max(np.abs(back.points_mm - cloud.points_mm)) <= tol


def test_a_foreign_ply_with_only_xyz_reads_with_unknown_fields(tmp_path):
    v = np.array([(1.0, 2.0, 3.0), (4.0, 5.0, 6.0)], dtype=[("x", "f8"), ("y", "f8"), ("z", "f8")])
    path = tmp_path / "foreign.ply"
    plyfile.PlyData([plyfile.PlyElement.describe(v, "vertex")], text=True).write(str(path))
    c = read_cloud(path)
    assert c.points_mm.tolist() == [[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]]
    assert np.all(np.isnan(c.stamp_s)) and np.all(c.scan_index == -1) and np.all(np.isnan(c.rssi))


def test_bad_cloud_files_name_the_file(tmp_path):
    (tmp_path / "junk.ply").write_bytes(b"not a ply file\n")
    with pytest.raises(ValueError, match="junk.ply: not a readable PLY file"):
        read_cloud(tmp_path / "junk.ply")
    with pytest.raises(ValueError, match=r"a cloud file ends in \.ply or \.npz, not '\.xyz'"):
        read_cloud(tmp_path / "c.xyz")
    np.savez(tmp_path / "other.npz", a=np.zeros(3))
    with pytest.raises(ValueError, match="other.npz: field 'points_mm': missing"):
        read_cloud(tmp_path / "other.npz")


# ----------------------------------------------------------------------------- calibration files


def test_calibration_as_solve_prints_it_and_as_an_export(tmp_path):
    assert np.array_equal(read_calibration(calibration_file(tmp_path / "solve.json")), X_TRUE)
    rec = CalibrationRecord(id="cal1", campaign_id="camp1", created_s=1.0, method="joint", params={},
                            T_tool_lidar=X_TRUE, result={"uncertainty": {"sd_rot_deg": [0.01] * 3}}, trusted=True,
                            untrusted_reason=None, drift=None)
    (tmp_path / "export.json").write_text(json.dumps(export_document(rec, "cell-a")))
    assert np.array_equal(read_calibration(tmp_path / "export.json"), X_TRUE)
    xyz, q = T_to_xyz_quat(X_TRUE)
    (tmp_path / "truth.json").write_text(json.dumps({"T_tool_lidar": {"xyz_mm": xyz.tolist(), "quat_wxyz": q.tolist()}}))
    assert np.allclose(read_calibration(tmp_path / "truth.json"), X_TRUE, atol=1e-12)


@pytest.mark.parametrize("doc, message", [
    ({"method": "joint"}, "field 'T_tool_lidar': missing"),
    ({"T_tool_lidar": [[1, 0, 0, 0]]}, "field 'T_tool_lidar': needs an object"),
    ({"T_tool_lidar": {"rms_mm": 1}}, "has neither matrix nor xyz_mm and quat_wxyz"),
    ({"T_tool_lidar": {"matrix": [[1, 0, 0], [0, 1, 0], [0, 0, 1]]}}, r"needs a \(4, 4\) matrix"),
    ({"T_tool_lidar": {"matrix": np.diag([2.0, 1, 1, 1]).tolist()}}, "is not a rigid transform"),
    ({"T_tool_lidar": {"matrix": [["1", 0, 0, 0]] * 4}}, "needs 4 rows of 4 numbers"),
    ({"T_tool_lidar": {"xyz_mm": [1, 2, 3]}}, "field 'T_tool_lidar.quat_wxyz': missing"),
    ({"T_tool_lidar": {"matrix": np.eye(4).tolist(), "xyz_mm": [0, 0, 1], "quat_wxyz": [1, 0, 0, 0]}},
     "matrix and xyz_mm/quat_wxyz disagree by 0 deg, 1 mm"),
    ({"trusted": False, "untrusted_reason": "sd 0.3 deg", "T_tool_lidar": {"matrix": np.eye(4).tolist()}},
     r"field 'trusted': the calibration is marked untrusted \(sd 0.3 deg\)"),
    ({"T_tool_lidar": {"matrix": [[1, 0, 0, 0]] * 3 + [[0, 0, 0]]}}, "needs 4 rows of 4 numbers"),
    ([1, 2], "needs an object, got a list"),
])
def test_bad_calibration_files_are_refused_naming_file_and_field(tmp_path, doc, message):
    path = tmp_path / "cal.json"
    path.write_text(json.dumps(doc))
    with pytest.raises(ValueError, match=message) as e:
        read_calibration(path)
    assert str(e.value).startswith(str(path))


# ----------------------------------------------------------------------------- the command


def test_cloud_command_writes_ply_and_reports_json(tmp_path, capsys, sweep_dir, cloud):
    cal = calibration_file(tmp_path / "cal.json")
    code, out, err = run(capsys, "cloud", sweep_dir, "--calibration", cal, "--time-offset-ms", "4",
                         "--out", tmp_path / "c.ply", "--json")
    assert code == 0 and err == ""
    obj = json.loads(out)
    assert obj == {"points": len(cloud), "scans_used": cloud.scans_used, "scans_dropped": {}, "time_offset_ms": 4.0,
                   "time_offset_sd_ms": None, "time_offset_source": "given",
                   "time_offset_note": "time offset 4 ms as given", "out": str(tmp_path / "c.ply"),
                   "pose_source": "stream", "png": str(tmp_path / "c.png")}
    back = read_cloud(tmp_path / "c.ply")
    # The dataset round trip and float32: every point within 3e-5 mm of the plane (measured 7e-6).
    assert np.max(np.abs(back.points_mm @ NORMAL)) < 3e-5


def test_cloud_command_text_summary_and_npz(tmp_path, capsys, sweep_dir):
    cal = calibration_file(tmp_path / "cal.json")
    code, out, _ = run(capsys, "cloud", sweep_dir, "--calibration", cal, "--out", tmp_path / "c.npz",
                       "--png", "none")
    assert code == 0 and out.startswith("wrote ") and "time offset 0 ms (given)" in out
    assert "picture" not in out and not (tmp_path / "c.png").exists()
    back = read_cloud(tmp_path / "c.npz")
    assert back.time_offset_s == 0.0
    # No offset given on data 4 ms off: the passes stand 0.5 mm off each side of the plane
    # (all but the points near the turnaround).
    assert np.percentile(np.abs(back.points_mm @ NORMAL), 10) == pytest.approx(0.5, abs=1e-6)


def test_the_picture_beside_the_cloud_shows_it(tmp_path, capsys, sweep_dir):
    import matplotlib.image

    cal = calibration_file(tmp_path / "cal.json")
    code, out, _ = run(capsys, "cloud", sweep_dir, "--calibration", cal, "--out", tmp_path / "c.ply")
    assert code == 0 and f"(picture {tmp_path / 'c.png'})" in out
    img = matplotlib.image.imread(tmp_path / "c.png")
    assert img.ndim == 3 and img.shape[0] > 300 and img.shape[1] > 600
    assert np.ptp(img[..., :3]) > 0.5  # drawn, not blank
    code, _, err = run(capsys, "cloud", sweep_dir, "--calibration", cal, "--out", tmp_path / "d.ply",
                       "--png", tmp_path / "missing" / "d.png")
    assert code == 2 and "--png" in err and "does not exist" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "d.ply").exists()


def test_dropped_scans_are_reported(tmp_path, capsys, sweep):
    keep = slice(20, None)  # the stream starts 80 ms late: the first scans are before it
    d = write_sweep(tmp_path / "late", sweep, poses=(sweep.pose_stamps_s[keep], sweep.T_base_tool[keep]))
    code, out, _ = run(capsys, "cloud", d, "--calibration", calibration_file(tmp_path / "cal.json"),
                       "--time-offset-ms", "4", "--out", tmp_path / "c.ply", "--png", "none", "--json")
    obj = json.loads(out)
    assert code == 0 and obj["scans_dropped"] == {"before_stream": 45}  # 600 Hz scans from 5 ms to 80 ms
    assert obj["scans_used"] == len(sweep.scans) - 45


def bad(capsys, *argv):
    code, out, err = run(capsys, *argv)
    assert code == 2 and out == "" and err.count("\n") == 1, (code, out, err)
    return err


def test_bad_input_exits_2_with_one_line(tmp_path, capsys, sweep_dir, sweep):
    cal = calibration_file(tmp_path / "cal.json")
    out = tmp_path / "c.ply"
    err = bad(capsys, "cloud", sweep_dir, "--calibration", cal, "--time-offset-ms", "x", "--out", out)
    assert err == "cellcal cloud: --time-offset-ms x: needs a number of ms or auto\n"
    assert "needs a number of ms or auto" in err
    assert "must be finite" in bad(capsys, "cloud", sweep_dir, "--calibration", cal, "--time-offset-ms", "inf",
                                   "--out", out)
    assert "--out c.txt: a cloud file ends in .ply or .npz" in bad(capsys, "cloud", sweep_dir, "--calibration", cal,
                                                                     "--out", "c.txt")
    assert "does not exist" in bad(capsys, "cloud", sweep_dir, "--calibration", cal, "--out", tmp_path / "no" / "c.ply")
    (tmp_path / "nocal.json").write_text('{"method": "joint"}')
    err = bad(capsys, "cloud", sweep_dir, "--calibration", tmp_path / "nocal.json", "--out", out)
    assert f"cellcal cloud: {tmp_path / 'nocal.json'}: field 'T_tool_lidar': missing" in err
    assert "nosweep" in bad(capsys, "cloud", tmp_path / "nosweep", "--calibration", cal, "--out", out)
    # A pose stream that covers none of the scans.
    late = write_sweep(tmp_path / "late", sweep, poses=(sweep.pose_stamps_s + 10.0, sweep.T_base_tool))
    err = bad(capsys, "cloud", late, "--calibration", cal, "--out", out)
    assert f"{late}: no scan lies inside the pose stream (1010.000..1010.400 s): {len(sweep.scans)} before_stream" in err
    assert not out.exists()


def test_poses_out_of_order_exit_2_naming_the_line(tmp_path, capsys, sweep_dir):
    d = tmp_path / "swapped"
    d.mkdir()
    for name in ("sweep.json", "scans.jsonl"):
        (d / name).write_bytes((sweep_dir / name).read_bytes())
    lines = (sweep_dir / "poses.jsonl").read_bytes().splitlines(keepends=True)
    lines[5], lines[6] = lines[6], lines[5]
    (d / "poses.jsonl").write_bytes(b"".join(lines))
    err = bad(capsys, "cloud", d, "--calibration", calibration_file(tmp_path / "cal.json"), "--out", tmp_path / "c.ply")
    assert "poses.jsonl:7" in err


def test_the_sweep_on_disk_is_the_sweep_in_memory(sweep_dir, sweep, cloud):
    # So the command's cloud is build_cloud's: the same points up to the pose's quaternion round trip.
    back = build_cloud(read_sweep(sweep_dir), X_TRUE, OFFSET_S)
    assert np.array_equal(back.scan_index, cloud.scan_index)
    assert np.max(np.abs(back.points_mm - cloud.points_mm)) < 1e-11  # mm; measured 0


def test_a_simulated_corner_sweep_lies_on_its_planes_with_the_true_offset(tmp_path, capsys):
    # cellcal simulate-sweep -> cellcal cloud with its truth.json as the calibration: noise-free
    # ranges, so only the simulated clock jitter (50 us at 250 mm/s) moves points off the planes.
    d = tmp_path / "corner"
    assert run(capsys, "simulate-sweep", d, "--target", "corner", "--speed", "250", "--offset-ms", "6",
               "--noise-mm", "0", "--seed", "4")[0] == 0
    planes = np.array(json.loads((d / "truth.json").read_text())["planes_base"])  # (3, 4): n, d
    spread = {}
    for offset_ms in ("6", "0"):
        code, out, _ = run(capsys, "cloud", d, "--calibration", d / "truth.json", "--time-offset-ms", offset_ms,
                           "--out", tmp_path / "c.npz", "--png", "none", "--json")
        assert code == 0 and json.loads(out)["scans_dropped"] == {}
        p = read_cloud(tmp_path / "c.npz").points_mm
        spread[offset_ms] = np.min(np.abs(p @ planes[:, :3].T - planes[:, 3]), axis=1)
    assert np.max(spread["6"]) < 0.2  # mm; measured 0.061
    assert np.median(spread["0"]) > 0.3  # mm; measured 0.42 (6 ms at 250 mm/s is 1.5 mm along the motion)


def test_auto_time_offset_recovers_the_hidden_offset_of_a_nozzle_sweep(tmp_path, capsys):
    # Two passes at 250 mm/s, 8 ms hidden: the estimate (cellcal/timeoffset.py) is within 0.085 ms
    # over 20 seeds in benchmarks/bench_time_offset.py; 0.2 ms here.
    d = tmp_path / "nozzle"
    assert run(capsys, "simulate-sweep", d, "--target", "nozzle", "--speed", "250", "--offset-ms", "8",
               "--seed", "5")[0] == 0
    code, out, _ = run(capsys, "cloud", d, "--calibration", d / "truth.json", "--time-offset-ms", "auto",
                       "--out", tmp_path / "c.npz", "--png", "none", "--json")
    assert code == 0
    obj = json.loads(out)
    assert obj["png"] is None
    assert obj["time_offset_source"] == "auto"
    assert abs(obj["time_offset_ms"] - 8.0) < 0.2
    assert 0.05 <= obj["time_offset_sd_ms"] < 0.1  # the jackknife's with the 0.05 ms floor
    assert "2 directions of motion" in obj["time_offset_note"]
    # The cloud written is built with the estimate.
    assert read_cloud(tmp_path / "c.npz").time_offset_s == pytest.approx(obj["time_offset_ms"] / 1e3, abs=1e-9)


def test_auto_time_offset_of_a_one_way_sweep_says_it_cannot_tell(tmp_path, capsys):
    d = tmp_path / "corner"
    assert run(capsys, "simulate-sweep", d, "--target", "corner", "--speed", "250", "--passes", "1",
               "--offset-ms", "6", "--seed", "2")[0] == 0
    code, out, _ = run(capsys, "cloud", d, "--calibration", d / "truth.json", "--time-offset-ms", "auto",
                       "--out", tmp_path / "c.ply", "--png", "none")
    assert code == 0
    assert "time offset 0 ms (auto-unresolved:" in out and "moves in one direction only" in out
    code, out, _ = run(capsys, "cloud", d, "--calibration", d / "truth.json", "--time-offset-ms", "auto",
                       "--out", tmp_path / "c.ply", "--png", "none", "--json")
    obj = json.loads(out)
    assert obj["time_offset_source"] == "auto-unresolved"
    assert obj["time_offset_ms"] == 0.0 and obj["time_offset_sd_ms"] is None
    assert "the offset cannot be told from it; using 0 ms" in obj["time_offset_note"]
