"""The run command: JSON lines, recording and replay, video, PLY, MCAP, signals, failing cameras."""

import io
import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

import quorumstereo as qs
from quorumstereo.sequences import make_sequence, write_sequence
from quorumstereo.sources import SourceError
from quorumstereo.stream import bench_stream, command_run, strip_timing

RIG = qs.StereoRig.seed().scaled(320, 240)


@pytest.fixture(autouse=True)
def _registry_left_as_it_was(monkeypatch):
    """``run`` registers ``synth:``; keep that out of the other tests' registry."""
    from quorumstereo import sources

    monkeypatch.setattr(sources, "_SCHEMES", dict(sources._SCHEMES))


def strict_lines(path):
    """Every line of a JSON-lines file, parsed strictly (no NaN, no infinity)."""
    def no_constant(c):
        raise ValueError(f"non-finite number {c} in JSON")
    text = Path(path).read_text()
    assert text == "" or text.endswith("\n")
    return [json.loads(line, parse_constant=no_constant) for line in text.splitlines()]


@pytest.fixture(scope="module")
def seq_dir(tmp_path_factory):
    """Six frames of the robot driving past obstacles, as a folder (pairs, poses.csv, rig.toml)."""
    spec = make_sequence("drive_past", rig=RIG, frames=6)
    return write_sequence(tmp_path_factory.mktemp("seq") / "drive", spec)


def test_run_writes_json_lines_video_and_ply(tmp_path, capsys):
    out = tmp_path / "run.jsonl"
    rc = command_run("synth:approach?frames=6&size=320x240", jsonl=str(out), video=str(tmp_path / "ov.mp4"),
                     ply_dir=str(tmp_path / "ply"), status=False)
    assert rc == 0
    lines = strict_lines(out)
    assert [d["frame"] for d in lines] == list(range(6))
    assert [d["t_ns"] for d in lines] == [round(k * 1e9 / 30) for k in range(6)]
    for d in lines:
        assert set(d) >= {"frame", "t_ns", "skew_ns", "pose", "obstacles", "n_points", "n_located_obstacles",
                          "timing_ms"}
        assert d["pose"] is None and "map" not in d
        assert {"locate", "track", "total", "latency"} <= set(d["timing_ms"])
    ids = [[o["id"] for o in d["obstacles"]] for d in lines]
    assert all(i == [0] for i in ids)  # a strong first sight: confirmed at the first frame, one id
    ob = lines[-1]["obstacles"][0]
    assert ob["state"] == "confirmed" and 2.3 < ob["nearest_distance"] < 2.7 and ob["frame"] == "rig"
    err = capsys.readouterr().err
    assert "run: done: 6 frames" in err
    cap = cv2.VideoCapture(str(tmp_path / "ov.mp4"))
    n = 0
    while cap.read()[0]:
        n += 1
    assert n == 6
    from quorumstereo.export import read_ply

    plys = sorted((tmp_path / "ply").glob("*.ply"))
    assert [p.name for p in plys] == [f"frame_{k:06d}.ply" for k in range(6)]
    d = read_ply(plys[-1])
    assert d["x"].size == lines[-1]["n_points"] and "rig frame" in d["comments"][0]
    assert set(np.unique(d["track"])) <= {-1, 0}


def test_record_then_replay_gives_the_same_lines(tmp_path):
    a, b, rec = tmp_path / "a.jsonl", tmp_path / "b.jsonl", tmp_path / "rec"
    assert command_run("synth:drive_past?frames=6&size=320x240", jsonl=str(a), record=str(rec), pose="source",
                       status=False) == 0
    assert (rec / "rig.toml").is_file() and (rec / "poses.jsonl").is_file()
    assert command_run(f"dir:{rec}", calib=str(rec / "rig.toml"), jsonl=str(b), pose=str(rec / "poses.jsonl"),
                       status=False) == 0
    la, lb = strict_lines(a), strict_lines(b)
    assert len(la) == 6 and [strip_timing(x) for x in la] == [strip_timing(x) for x in lb]
    assert all("map" in x and x["pose"] is not None for x in la)
    assert any(o["frame"] == "world" for x in la for o in x["obstacles"])


def test_odometry_file_gives_the_world_frame(seq_dir, tmp_path):
    out = tmp_path / "o.jsonl"
    assert command_run(str(seq_dir), calib=str(seq_dir / "rig.toml"), jsonl=str(out), pose=str(seq_dir / "poses.csv"),
                       points=True, status=False) == 0
    from quorumstereo.sequences import read_truth

    truth = read_truth(seq_dir)
    for d, t in zip(strict_lines(out), truth):
        np.testing.assert_allclose(d["pose"]["T_world_rig"], t.T_world_rig, atol=1e-12)
        pts = d["points"]
        T = np.asarray(t.T_world_rig)
        np.testing.assert_allclose(np.asarray(pts["world"]), np.asarray(pts["rig"]) @ T[:3, :3].T + T[:3, 3],
                                   atol=2e-5)
        assert len(pts["track"]) == d["n_points"]
    assert d["map"]["occupied"] > 0


def test_calibration_with_rectification_rectifies_every_frame(seq_dir, tmp_path, monkeypatch):
    from quorumstereo import calibration

    cal = calibration.StereoCalibration.from_rig(RIG)
    calib = tmp_path / "calibrated.toml"
    calibration.save_calibration(calib, cal, mount_height_m=RIG.mount_height_m)
    calls = []
    orig = calibration.Rectifier.rectify

    def counting(self, left, right):
        calls.append(left.shape)
        return orig(self, left, right)

    monkeypatch.setattr(calibration.Rectifier, "rectify", counting)
    out = tmp_path / "r.jsonl"
    assert command_run(f"dir:{seq_dir}", calib=str(calib), jsonl=str(out), max_frames=4, status=False) == 0
    assert len(calls) == 4 and len(strict_lines(out)) == 4


class _Cam:
    """A camera that plays images and then stops delivering (and will not reopen)."""

    def __init__(self, images, fail_after):
        self.images, self.fail_after, self.n = images, fail_after, 0

    def isOpened(self):
        return self.n < self.fail_after

    def grab(self):
        self.n += 1
        return self.n <= self.fail_after

    def retrieve(self):
        return True, self.images[(self.n - 1) % len(self.images)]

    def set(self, prop, value):
        return True

    def get(self, prop):
        return {cv2.CAP_PROP_FRAME_WIDTH: 320.0, cv2.CAP_PROP_FRAME_HEIGHT: 240.0}.get(prop, 0.0)

    def release(self):
        pass


def test_a_camera_that_fails_mid_run_ends_it_with_exit_2(seq_dir, tmp_path, capsys):
    from quorumstereo.sources import open_source

    with open_source(f"dir:{seq_dir}") as src:
        frames = list(src)
    cams = {0: _Cam([f.left for f in frames], 3), 2: _Cam([f.right for f in frames], 10)}
    opts = dict(capture_factory=lambda dev: cams[dev], max_retries=2, backoff_s=0.001, max_wait_s=0.5)
    out = tmp_path / "cam.jsonl"
    rc = command_run("cam:0,2", calib=str(seq_dir / "rig.toml"), jsonl=str(out), video=str(tmp_path / "v.avi"),
                     source_options=opts, status=False)
    assert rc == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("quorumstereo: error: cam:0,2: left camera 0 failed and did not come back")
    assert err[-2].startswith("run: failed: 3 frames")
    lines = strict_lines(out)
    assert [d["frame"] for d in lines] == [0, 1, 2]  # what it printed before the failure is kept
    assert (tmp_path / "v.avi").stat().st_size > 0


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_signals_end_the_run_cleanly(tmp_path, sig):
    out = tmp_path / "s.jsonl"
    code = ("import sys; from quorumstereo.stream import command_run; "
            f"sys.exit(command_run('synth:approach?frames=3000&size=160x120', jsonl={str(out)!r}, "
            "status=True))")
    p = subprocess.Popen([sys.executable, "-c", code], stderr=subprocess.PIPE, text=True)
    try:
        t0 = time.monotonic()
        while time.monotonic() - t0 < 45:
            if out.exists() and out.read_text().count("\n") >= 3:
                break
            time.sleep(0.05)
        # lines are flushed one by one: what is there now is complete
        mid = strict_lines(out)
        assert len(mid) >= 3
        p.send_signal(sig)
        _, err = p.communicate(timeout=30)
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == 0, err
    assert f"stopped by {sig.name}" in err
    lines = strict_lines(out)
    assert len(lines) >= len(mid) and lines[: len(mid)] == mid
    assert [d["frame"] for d in lines] == list(range(len(lines)))


def test_max_frames_and_bad_arguments(tmp_path):
    out = tmp_path / "m.jsonl"
    assert command_run("synth:crossing?frames=10&size=160x120", jsonl=str(out), max_frames=3, status=False) == 0
    assert len(strict_lines(out)) == 3
    with pytest.raises(ValueError, match="max_frames must be a positive integer"):
        command_run("synth:crossing?frames=2&size=160x120", max_frames=0)
    with pytest.raises(SourceError, match="no such file or folder"):
        command_run(str(tmp_path / "missing"), calib="x")
    empty = tmp_path / "pairs"
    (empty / "pair_000000").mkdir(parents=True)
    for n in ("im0.png", "im1.png"):
        cv2.imwrite(str(empty / "pair_000000" / n), np.zeros((240, 320, 3), np.uint8))
    with pytest.raises(ValueError, match="a calibration is needed"):
        command_run(f"dir:{empty}")


def test_frames_without_poses(seq_dir, tmp_path, capsys):
    bad = tmp_path / "p.csv"
    bad.write_text("t_ns,x,z,yaw\n0,0,0,0\n")  # ends at t = 0: later frames have no pose
    rc = command_run(f"dir:{seq_dir}", calib=str(seq_dir / "rig.toml"), pose=str(bad), status=False)
    assert rc == 0  # a frame without a pose is processed without one
    rc = command_run(f"dir:{seq_dir}", calib=str(seq_dir / "rig.toml"), pose="source", status=False)
    assert rc == 2
    assert "carries no pose" in capsys.readouterr().err.strip().splitlines()[-1]


def test_mcap_recording(tmp_path):
    pytest.importorskip("foxglove")
    path = tmp_path / "run.mcap"
    assert command_run("synth:drive_past?frames=3&size=160x120", mcap=str(path), pose="source", status=False) == 0
    data = path.read_bytes()
    assert data[:8] == b"\x89MCAP0\r\n" and data[-8:] == b"\x89MCAP0\r\n"
    try:
        from mcap.reader import make_reader
    except ImportError:
        return
    with open(path, "rb") as f:
        counts = {}
        for schema, channel, message in make_reader(f).iter_messages():
            counts[(channel.topic, schema.name)] = counts.get((channel.topic, schema.name), 0) + 1
            if channel.topic == "/points":
                assert message.log_time in (0, 33_333_333, 66_666_667)
    assert counts == {("/camera/left/image", "foxglove.CompressedImage"): 3,
                      ("/camera/left/calibration", "foxglove.CameraCalibration"): 3,
                      ("/points", "foxglove.PointCloud"): 3, ("/obstacles", "foxglove.SceneUpdate"): 3,
                      ("/map", "foxglove.SceneUpdate"): 3, ("/tf", "foxglove.FrameTransform"): 3}


def test_foxglove_live_server_binds_locally():
    pytest.importorskip("foxglove")
    from quorumstereo.export import FoxgloveSink

    import socket

    with FoxgloveSink(server=True, port=0) as sink:
        assert sink.port and sink.port > 0
        with socket.create_connection(("127.0.0.1", sink.port), timeout=5):
            pass
    with pytest.raises(ValueError, match="needs an MCAP path or server=True"):
        FoxgloveSink()


def test_ply_round_trip(tmp_path):
    from quorumstereo.export import read_ply, write_ply

    pts = np.array([[0.0, 1.0, 2.0], [np.nan, 0, 0], [1.5, -0.5, 3.25]])
    for binary in (True, False):
        p = write_ply(tmp_path / f"p{binary}.ply", pts, colors_bgr=np.array([[1, 2, 3], [0, 0, 0], [4, 5, 6]]),
                      scalars={"track": np.array([3, -1, -1]), "fitness": np.array([0.5, 0.1, 1.0])},
                      comments=["hello"], binary=binary)
        d = read_ply(p)
        np.testing.assert_allclose(np.stack([d["x"], d["y"], d["z"]], 1), pts[[0, 2]])
        assert d["red"].tolist() == [3, 6] and d["blue"].tolist() == [1, 4]
        assert d["track"].tolist() == [3, -1] and d["comments"] == ["hello"]
    with pytest.raises(ValueError, match="bad PLY property name"):
        write_ply(tmp_path / "x.ply", pts, scalars={"x": np.zeros(3)})


def test_bench_stream_reports_medians():
    spec = make_sequence("approach", rig=qs.StereoRig.seed().scaled(160, 120), frames=4)
    frames = [(p.left, p.right, t.t_ns, None) for p, t in spec.frames()]
    r = bench_stream(frames, spec.rig, warmup=1, repeats=2)
    assert r["samples"] == 6 and r["frames"] == 4 and r["size"] == "160x120"
    assert r["stereo_bm"] == {"num_disparities": 256, "block_size": 15}
    assert r["bm_over_stream"] == pytest.approx(r["stereo_bm_ms"] / r["stream_ms"])
    al = r["alone"]  # each method by itself, frame after frame
    assert al["stream_ms"] >= al["locate_ms"] > 0 and al["stereo_bm_ms"] > 0
    assert al["bm_over_locate"] == pytest.approx(al["stereo_bm_ms"] / al["locate_ms"])
    # the tracker without the map (none here: no poses), frame by frame
    assert r["locate_ms"] > 0 and r["tracked_ms"] > 0 and al["stream_ms"] >= al["tracked_ms"] >= al["locate_ms"]
    assert r["bm_over_tracked"] == pytest.approx(r["stereo_bm_ms"] / r["tracked_ms"])
    json.dumps(r, allow_nan=False)
    with pytest.raises(ValueError, match="no steady-state frames"):
        bench_stream(frames, spec.rig, warmup=10)


def test_bench_stream_scores_the_tracks_against_the_truth(tmp_path):
    spec = make_sequence("approach", rig=qs.StereoRig.seed().scaled(160, 120), frames=4)
    frames, truths = [], []
    for p, t in spec.frames():
        frames.append((p.left, p.right, t.t_ns, None))
        truths.append(t)
    r = bench_stream(frames, spec.rig, warmup=1, repeats=1, truths=truths)
    sc = r["tracking"]
    assert sc["frames"] == 4 and set(sc["latency_frames"]) <= {"0"}
    assert {"id_persistence", "distance_error_median", "matched_lost", "latency_censored"} <= set(sc)
    json.dumps(r, allow_nan=False)
    with pytest.raises(ValueError, match="truths: one per frame"):
        bench_stream(frames, spec.rig, warmup=1, truths=truths[:2])


def test_command_bench_stream_several_sequences(tmp_path):
    from quorumstereo.stream import command_bench_stream

    out, err = io.StringIO(), io.StringIO()
    path = tmp_path / "b.json"
    assert command_bench_stream(sequence="approach,appear", frames=3, size=(160, 120), warmup=1, repeats=1,
                                json_out=str(path), stdout=out, stderr=err) == 0
    text = out.getvalue()
    assert text.count("| id persistence |") == 2 and "tracking, appear (seed 1" in text
    doc = json.loads(path.read_text())
    assert [d["sequence"] for d in doc["sequences"]] == ["approach", "appear"]
    assert all("tracking" in d for d in doc["sequences"])
    with pytest.raises(ValueError, match="unknown sequence nope; choices: approach"):
        command_bench_stream(sequence="approach,nope", frames=3, size=(160, 120), stdout=out, stderr=err)


def test_cli_bench_stream_sequence_seed(tmp_path, capsys):
    from quorumstereo.cli import main

    path = tmp_path / "b.json"
    args = ["bench", "--stream", "--sequence", "appear", "--frames", "3", "--size", "160x120", "--warmup", "1",
            "--json", str(path)]
    assert main(args + ["--sequence-seed", "4"]) == 0
    assert json.loads(path.read_text())["seed"] == 4 and "tracking, appear (seed 4" in capsys.readouterr().out
    assert main(args) == 0
    assert json.loads(path.read_text())["seed"] == 1
