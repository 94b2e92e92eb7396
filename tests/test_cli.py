"""The command line on good and bad input: results, exit codes, one-line messages."""

import json
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from quorumstereo.cli import main

ARTL = Path(__file__).parent / "data" / "middlebury" / "ArtL"


def run(args, capsys):
    code = main([str(a) for a in args])
    out, err = capsys.readouterr()
    return code, out, err


def test_locate_writes_json_and_pictures(tmp_path, capsys):
    js, ov, tv = tmp_path / "r.json", tmp_path / "o.png", tmp_path / "t.png"
    code, out, err = run(["locate", ARTL / "im0.png", ARTL / "im1.png", "--calib", ARTL / "calib.txt",
                          "--json", js, "--overlay", ov, "--top-view", tv, "--agents", 200, "--seed", 3], capsys)
    assert code == 0, err
    doc = json.loads(js.read_text())
    assert doc["config"]["agents"] == 200 and doc["config"]["seed"] == 3
    assert len(doc["points"]) > 20 and "total" in doc["timing_ms"]
    for o in doc["obstacles"]:
        assert {"id", "nearest_distance", "centroid", "bbox_min", "bbox_max", "n_points"} <= set(o)
    img = cv2.imread(str(ov))
    assert img.shape[:2] == (277, 347)
    assert cv2.imread(str(tv)) is not None
    assert "points" in out


def test_locate_json_to_stdout(capsys):
    code, out, err = run(["locate", ARTL / "im0.png", ARTL / "im1.png", "--calib", ARTL / "calib.txt",
                          "--json", "-", "--engine", "scan"], capsys)
    assert code == 0
    assert json.loads(out)["engine"] == "scan"


@pytest.fixture
def bad_inputs(tmp_path):
    small = tmp_path / "small.png"
    cv2.imwrite(str(small), np.zeros((100, 120, 3), np.uint8))
    black0, black1 = tmp_path / "b0.png", tmp_path / "b1.png"
    for p in (black0, black1):
        cv2.imwrite(str(p), np.zeros((277, 347, 3), np.uint8))
    broken = tmp_path / "calib.txt"
    broken.write_text((ARTL / "calib.txt").read_text().replace("baseline", "basline"))
    junk = tmp_path / "junk.png"
    junk.write_bytes(b"not a png at all")
    return dict(small=small, black0=black0, black1=black1, broken=broken, junk=junk, tmp=tmp_path)


@pytest.mark.parametrize("case, match", [
    ("missing", "image not found"),
    ("sizes", "differ in size"),
    ("calib", "missing 'baseline'"),
    ("nocalib", "calibration file not found"),
    ("junk", "cannot decode image"),
    ("depth", "0 < near < far"),
    ("window", "window sizes must be odd"),
    ("side", "side_probes must be an integer"),
])
def test_bad_input_exits_2_with_one_line(bad_inputs, capsys, case, match):
    L, R, C = ARTL / "im0.png", ARTL / "im1.png", ARTL / "calib.txt"
    extra = []
    if case == "missing":
        L = bad_inputs["tmp"] / "nope.png"
    elif case == "sizes":
        R = bad_inputs["small"]
    elif case == "calib":
        C = bad_inputs["broken"]
    elif case == "nocalib":
        C = bad_inputs["tmp"] / "nope.txt"
    elif case == "junk":
        R = bad_inputs["junk"]
    elif case == "depth":
        extra = ["--depth-range", "3", "1"]
    elif case == "window":
        extra = ["--window", "8"]
    elif case == "side":
        extra = ["--side-probes", "-1"]
    code, out, err = run(["locate", L, R, "--calib", C, *extra], capsys)
    assert code == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("quorumstereo: error:")
    assert match in lines[0]
    assert "Traceback" not in err


def test_simulate_bad_controller_exits_2_with_one_line(capsys):
    code, out, err = run(["simulate", "--rooms", 1, "--controller", "dwa"], capsys)
    lines = err.strip().splitlines()
    assert code == 2 and len(lines) == 1 and "controller must be one of headings, arcs" in lines[0]



def test_simulate_unseen_cost_below_one_exits_2_with_one_line(capsys):
    code, out, err = run(["simulate", "--rooms", 1, "--unseen-cost", "0.5"], capsys)
    lines = err.strip().splitlines()
    assert code == 2 and len(lines) == 1 and "plan_unseen_cost must be at least 1" in lines[0]


def test_simulate_look_first_without_the_arcs_exits_2_with_one_line(capsys):
    code, out, err = run(["simulate", "--rooms", 1, "--look-first"], capsys)
    lines = err.strip().splitlines()
    assert code == 2 and len(lines) == 1 and "look_first needs the arc controller" in lines[0]

def test_all_black_pair_is_an_empty_result(bad_inputs, capsys, tmp_path):
    js = tmp_path / "r.json"
    code, out, err = run(["locate", bad_inputs["black0"], bad_inputs["black1"], "--calib", ARTL / "calib.txt",
                          "--json", js], capsys)
    assert code == 0
    doc = json.loads(js.read_text())
    assert doc["points"] == [] and doc["obstacles"] == []


def test_argparse_errors_exit_2(capsys):
    with pytest.raises(SystemExit) as e:
        main(["locate", "a.png"])
    assert e.value.code == 2
    with pytest.raises(SystemExit) as e:
        main(["locate", "a", "b", "--calib", "c", "--agents", "-3"])
    assert e.value.code == 2


def test_demo_writes_its_outputs(tmp_path, capsys):
    code, out, err = run(["demo", "--out", tmp_path / "demo"], capsys)
    assert code == 0
    for name in ("result.json", "overlay.png", "top_view.png"):
        assert (tmp_path / "demo" / name).is_file()
    assert "acc5" in out


def test_bench_on_one_scene(tmp_path, capsys):
    root = tmp_path / "scenes"
    shutil.copytree(ARTL, root / "ArtL")
    js, md = tmp_path / "b.json", tmp_path / "b.md"
    code, out, err = run(["bench", root, "--repeats", 1, "--no-synthetic", "--json", js, "--markdown", md], capsys)
    assert code == 0, err
    doc = json.loads(js.read_text())
    methods = {r["method"].split(" ")[0] for r in doc["rows"]}
    assert methods == {"bacteria", "scan", "scan@equal-time", "StereoBM", "StereoSGBM"}
    assert "| ArtL | bacteria |" in md.read_text()
    code, out, err = run(["bench", tmp_path / "empty"], capsys)
    assert code == 2


def test_console_script_runs():
    exe = Path(sys.executable).with_name("quorumstereo")
    if not exe.exists():
        pytest.skip("console script not installed")
    r = subprocess.run([str(exe), "locate", "x.png", "y.png", "--calib", "z.txt"], capture_output=True, text=True)
    assert r.returncode == 2
    assert r.stderr.strip().count("\n") == 0 and "Traceback" not in r.stderr


@pytest.mark.parametrize("n", [1, 2, 3, 4, 5, 6])
def test_bench_timing_order_is_a_williams_design(n):
    """Over a full cycle every method follows every other one equally often."""
    from collections import Counter

    from quorumstereo.bench import timing_order

    methods = [f"m{i}" for i in range(n)]
    cycle = n if n % 2 == 0 else 2 * n
    rows = [timing_order(methods, k) for k in range(cycle)]
    assert all(sorted(r) == methods for r in rows)
    assert timing_order(methods, cycle) == rows[0]
    pairs = Counter((r[i], r[i + 1]) for r in rows for i in range(n - 1))
    if n > 1:
        assert len(pairs) == n * (n - 1) and len(set(pairs.values())) == 1
