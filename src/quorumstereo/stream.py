"""The ``run`` command: locate and track obstacles in a stream, and ``bench --stream``.

:class:`StreamProcessor` does one frame at a time: rectify (when the calibration holds a
rectification), :meth:`quorumstereo.Locator.update` (the colony lives on), the
:class:`~quorumstereo.tracking.ObstacleTracker` and, with poses, the
:class:`~quorumstereo.worldmap.LocalObstacleMap`; it returns the frame's JSON record.
:func:`command_run` drives it over a frame source and writes:

* one JSON line per frame (``--jsonl``, ``-`` for stdout), flushed per line so a killed run
  loses nothing it printed: ``frame``, ``t_ns``, ``skew_ns``, ``pose`` (``T_world_rig`` or
  ``null``), ``obstacles`` (tracked, with ids, distances, positions and velocities: see
  :meth:`~quorumstereo.tracking.Track.to_dict`), ``n_points``, ``n_located_obstacles``,
  ``map`` (with poses), ``points`` (with ``points=True``) and ``timing_ms``. Apart from
  ``timing_ms`` a line depends only on the frames, the poses and the configuration, so a
  replay of a recording gives the same lines;
* the raw pairs (``--record DIR``, :class:`~quorumstereo.sources.PairRecorder`; the poses used go
  to ``DIR/poses.jsonl``), which ``dir:DIR`` replays bit for bit;
* the overlay of the paper's Figure 3 as a video (``--video OUT.mp4``), obstacles labelled with
  their track ids;
* PLY files of each frame's points (``ply_dir``), an MCAP recording and a live Foxglove view
  (``mcap``, ``foxglove``: :class:`~quorumstereo.export.FoxgloveSink`).

A status line on stderr shows frames per second, latency and dropped and skipped frames.
SIGINT and SIGTERM end the run after the current frame, with writers closed and a summary
(exit code 0); a second signal stops at once. A source that fails mid-run (a camera that does
not come back) ends it with a one-line message and exit code 2.
"""

from __future__ import annotations

import collections
import json
import os
import signal
import sys
import threading
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from .result import json_ready

__all__ = ["StreamProcessor", "FrameOutput", "command_run", "command_bench_stream", "bench_stream",
           "strip_timing", "TRACKING_TARGETS"]

EXIT_OK = 0
EXIT_BAD_INPUT = 2


def strip_timing(record: dict) -> dict:
    """A frame record without its timing fields (what a replay must reproduce exactly)."""
    return {k: v for k, v in record.items() if k != "timing_ms"}


_clean = json_ready  # the package's one JSON converter (quorumstereo.result)


@dataclass
class FrameOutput:
    """What :meth:`StreamProcessor.process` gives for one frame."""

    record: dict
    result: Any
    tracks: list
    left: np.ndarray
    right: np.ndarray
    T_world_rig: np.ndarray | None


class StreamProcessor:
    """Rectify, locate, track and map, one frame at a time.

    Parameters
    ----------
    rig : StereoRig
        The rectified rig.
    rectifier : Rectifier, optional
        Applied to every frame first.
    config : LocatorConfig, optional
    tracker_config : TrackerConfig, optional
    map_config : MapConfig, optional
        The map is kept when poses are given (and the rig has a mount height).
    points : bool
        Put the points (rig frame, and world frame with a pose) in each record.
    map_cells : int
        Most occupied map cells in a record.
    """

    def __init__(self, rig, *, rectifier=None, config=None, tracker_config=None, map_config=None,
                 points: bool = False, map_cells: int = 500):
        from . import warmup
        from .config import LocatorConfig
        from .locator import Locator
        from .tracking import ObstacleTracker

        self.rig = rig
        self.rectifier = rectifier
        self.locator = Locator(rig, config or LocatorConfig())
        warmup.warm_up_locator(rig, self.locator.config)  # its kernels ready before the first frame
        self.tracker = ObstacleTracker(tracker_config)
        self.map_config = map_config
        self.map = None
        self.points = bool(points)
        self.map_cells = int(map_cells)
        self.frames = 0

    def process(self, left: np.ndarray, right: np.ndarray, t_ns: int, *, index: int | None = None,
                T_world_rig: np.ndarray | None = None, skew_ns: int = 0) -> FrameOutput:
        """Process one frame; returns its record (JSON-ready) and the intermediate results."""
        t0 = time.perf_counter()
        if self.rectifier is not None:
            left, right = self.rectifier.rectify(left, right)
        t1 = time.perf_counter()
        res = self.locator.update(left, right, t_ns, T_world_rig=T_world_rig)
        t2 = time.perf_counter()
        tracks = self.tracker.update(res, t_ns, T_world_rig=T_world_rig)
        t3 = time.perf_counter()
        map_doc = None
        if T_world_rig is not None and self.rig.mount_height_m is not None:
            if self.map is None:
                from .worldmap import LocalObstacleMap

                self.map = LocalObstacleMap(self.map_config)
            self.map.update(res, T_world_rig, t_ns)
            map_doc = self.map.to_dict(max_cells=self.map_cells)
        t4 = time.perf_counter()
        rec: dict = {"frame": int(self.frames if index is None else index), "t_ns": int(t_ns),
                     "skew_ns": int(skew_ns),
                     "pose": None if T_world_rig is None else {"T_world_rig": np.asarray(T_world_rig).tolist()},
                     "obstacles": [tr.to_dict() for tr in tracks], "n_points": int(len(res)),
                     "n_located_obstacles": len(res.obstacles)}
        if map_doc is not None:
            rec["map"] = map_doc
        if self.points:
            pts = np.asarray(res.points)
            ids = self._track_ids(res, tracks)
            rec["points"] = {"rig": np.round(pts, 5).tolist(), "fitness": np.round(res.fitness, 4).tolist(),
                             "track": ids.tolist()}
            if T_world_rig is not None:
                from .worldmap import points_to_world

                rec["points"]["world"] = np.round(points_to_world(pts, T_world_rig), 5).tolist()
        rec = _clean(rec)
        rec["timing_ms"] = {"rectify": 1e3 * (t1 - t0), "locate": 1e3 * (t2 - t1), "track": 1e3 * (t3 - t2),
                            "map": 1e3 * (t4 - t3), "total": 1e3 * (t4 - t0),
                            "search": float(res.timing_ms.get("search", 0.0))}
        self.frames += 1
        return FrameOutput(record=rec, result=res, tracks=tracks, left=left, right=right, T_world_rig=T_world_rig)

    @staticmethod
    def _track_ids(res, tracks) -> np.ndarray:
        """(N,) track id of each point of ``res`` (-1 for none)."""
        ids = np.full(len(res), -1, np.int64)
        of = {}
        for tr in tracks:
            for oid in tr.obstacles:
                of[int(oid)] = tr.id
        ob = np.asarray(res.obstacle)
        for oid, tid in of.items():
            ids[ob == oid] = tid
        return ids

    def overlay(self, out: FrameOutput) -> np.ndarray:
        """The Figure 3 overlay of a frame, obstacles labelled with their track ids."""
        from .viz import draw_overlay

        res = out.result
        by_id = {o.id: o for o in res.obstacles}
        obstacles = []
        for tr in out.tracks:
            for oid in tr.obstacles:
                ob = by_id.get(int(oid))
                if ob is not None:
                    obstacles.append(replace(ob, id=int(tr.id), nearest_distance=float(tr.nearest_distance)))
        relabelled = replace(res, obstacles=obstacles, obstacle=self._track_ids(res, out.tracks))
        return draw_overlay(out.left, relabelled)


# ---------------------------------------------------------------------- helpers of run
class _Stop:
    """SIGINT/SIGTERM handlers that ask the loop to stop after the current frame."""

    def __init__(self):
        self.reason: str | None = None
        self._old = {}

    def install(self) -> None:
        if threading.current_thread() is not threading.main_thread():
            return
        for sig in (signal.SIGINT, signal.SIGTERM):
            try:
                self._old[sig] = signal.signal(sig, self._handle)
            except (ValueError, OSError):  # pragma: no cover - not in the main thread
                pass

    def _handle(self, signum, frame):
        if self.reason is not None:  # a second signal: stop at once
            raise KeyboardInterrupt
        self.reason = signal.Signals(signum).name

    def restore(self) -> None:
        for sig, old in self._old.items():
            try:
                signal.signal(sig, old)
            except (ValueError, OSError):  # pragma: no cover
                pass
        self._old = {}


class _Status:
    def __init__(self, enabled: bool, stream=None):
        self.enabled = enabled
        self.stream = stream or sys.stderr
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.t_start = time.monotonic()
        self.last_print = 0.0
        self.times: collections.deque = collections.deque()
        self.width = 0

    def update(self, n: int, latency_ms: float, dropped: int, skipped: int, n_tracks: int) -> None:
        now = time.monotonic()
        self.times.append(now)
        while self.times and now - self.times[0] > 2.0:
            self.times.popleft()
        if not self.enabled:
            return
        period = 0.5 if self.tty else 5.0
        if now - self.last_print < period:
            return
        self.last_print = now
        recent = self.times
        fps = (len(recent) - 1) / (recent[-1] - recent[0]) if len(recent) > 1 and recent[-1] > recent[0] else 0.0
        text = (f"frame {n}  {fps:5.1f} fps  latency {latency_ms:6.1f} ms  dropped {dropped}  skipped {skipped}  "
                f"obstacles {n_tracks}")
        if self.tty:
            pad = max(0, self.width - len(text))
            self.stream.write("\r" + text + " " * pad)
            self.width = len(text)
        else:
            self.stream.write(text + "\n")
        self.stream.flush()

    def end(self) -> None:
        if self.enabled and self.tty and self.width:
            self.stream.write("\n")
            self.stream.flush()


def _video_writer(path: str, fps: float, size: tuple[int, int]):
    import cv2

    suffix = Path(path).suffix.lower()
    fourcc = {".mp4": "mp4v", ".m4v": "mp4v", ".mov": "mp4v", ".avi": "MJPG", ".mkv": "XVID"}.get(suffix)
    if fourcc is None:
        raise ValueError(f"video: unknown container {suffix!r}; choices: .mp4, .avi, .mkv, .mov")
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*fourcc), float(fps), (int(size[0]), int(size[1])))
    if not w.isOpened():
        raise ValueError(f"video: cannot write {path} (codec {fourcc})")
    return w


class _PoseProvider:
    def __init__(self, pose):
        self.kind = None
        self.track = None
        if pose is None:
            return
        if isinstance(pose, str) and pose in ("source", "truth"):
            self.kind = "source"
            return
        from .worldmap import PoseTrack, open_poses

        self.kind = "track"
        self.track = pose if isinstance(pose, PoseTrack) else open_poses(pose)

    def __call__(self, frame):
        if self.kind is None:
            return None
        if self.kind == "source":
            T = frame.meta.get("T_world_rig")
            if T is None:
                raise ValueError(f"{frame.source}: frame {frame.index} carries no pose (pose='source' needs a "
                                 "source that gives T_world_rig, such as synth:)")
            return np.asarray(T, dtype=np.float64)
        T = self.track.pose_at(frame.t_ns)
        err = getattr(self.track, "error", None)
        if T is None and err is not None:
            raise err
        return T


def _open(source, source_options):
    from .sequences import register_synth_source
    from .sources import open_source

    register_synth_source()
    if isinstance(source, (str, os.PathLike)):
        return open_source(source, **(source_options or {}))
    return source  # an already-open FrameSource


def command_run(source, *, calib: str | None = None, jsonl: str | None = None, record: str | None = None,
                video: str | None = None, pose=None, max_frames: int | None = None, config=None,
                mount_height: float | None = None, status: bool = True, foxglove: bool | str | None = None,
                mcap: str | None = None, ply_dir: str | None = None, points: bool = False,
                tracker_config=None, map_config=None, source_options: dict | None = None,
                stderr=None) -> int:
    """Run the locator and the tracker over a stream; see the module docstring.

    Parameters
    ----------
    source : str or FrameSource
        A frame-source URI (``cam:0,2``, ``sbs:...``, ``video:L,R``, ``dir:PATH``,
        ``synth:NAME?...``) or an open source.
    calib : str, optional
        Rig file or ``calib.txt``; with a ``[calibration]`` table every frame is rectified first.
        May be omitted for a source that knows its rig (``synth:``).
    jsonl : str, optional
        JSON-lines output (``-``: stdout).
    record : str, optional
        Folder for the raw pairs (and ``poses.jsonl``).
    video : str, optional
        Overlay video (``.mp4``, ``.avi``, ``.mkv``).
    pose : str or PoseTrack, optional
        Odometry file (CSV or JSON lines, ``-`` for stdin, a FIFO is followed), or ``"source"``
        for the poses the source gives (``synth:``).
    max_frames : int, optional
    config : LocatorConfig, optional
    mount_height : float, optional
        Overrides the rig's.
    status : bool
        Live status line on stderr.
    foxglove : bool or str, optional
        Serve a live Foxglove view: ``True`` for 127.0.0.1:8765, or ``"HOST:PORT"``.
    mcap : str, optional
        MCAP file to write (needs ``foxglove-sdk``).
    ply_dir : str, optional
        Folder for a PLY file of each frame's points (``frame_NNNNNN.ply``; world frame with poses).
    points : bool
        Put the points in the JSON lines.

    Returns
    -------
    int
        0, or 2 when the source fails mid-run or the input cannot be used.
    """
    from .sources import PairRecorder, SourceError

    err = stderr or sys.stderr
    if max_frames is not None and (isinstance(max_frames, bool) or not isinstance(max_frames, int) or max_frames < 1):
        raise ValueError(f"max_frames must be a positive integer, got {max_frames!r}")
    src = _open(source, source_options)
    closers: list = [src.close]
    jsonl_fh = None
    try:
        if calib is not None:
            from .calibration import load_rig_and_rectifier

            rig, rectifier = load_rig_and_rectifier(calib, mount_height_m=mount_height)
        else:
            rig = getattr(src, "rig", None)
            if rig is None:
                raise ValueError(f"{src.uri}: a calibration is needed (--calib)")
            rectifier = None
        if mount_height is not None:
            rig = rig.with_mount_height(mount_height)
        poses = _PoseProvider(pose)
        proc = StreamProcessor(rig, rectifier=rectifier, config=config, tracker_config=tracker_config,
                               map_config=map_config, points=points)
        if jsonl is not None:
            if jsonl == "-":
                jsonl_fh = sys.stdout
            else:
                Path(jsonl).parent.mkdir(parents=True, exist_ok=True)
                jsonl_fh = open(jsonl, "w", encoding="utf-8", newline="\n")
                closers.append(jsonl_fh.close)
        recorder = None
        pose_fh = None
        if record is not None:
            recorder = PairRecorder(record)
            closers.append(recorder.close)
            if calib is None:  # the source's own rig: keep it with the recording, for the replay
                rig.to_file(Path(record) / "rig.toml")
        sink = None
        if mcap is not None or foxglove:
            from .export import FoxgloveSink

            host, port = "127.0.0.1", 8765
            if isinstance(foxglove, str):
                h, _, p = foxglove.rpartition(":")
                host, port = (h or host), int(p)
            sink = FoxgloveSink(mcap, server=bool(foxglove), host=host, port=port)
            closers.append(sink.close)
            if sink.port is not None:
                print(f"foxglove: live view on ws://{host}:{sink.port}", file=err, flush=True)
        if ply_dir is not None:
            Path(ply_dir).mkdir(parents=True, exist_ok=True)
        vw = None
        stopper = _Stop()
        stopper.install()
        stat = _Status(status, err)
        n = dropped = 0
        last_index = None
        totals: list[float] = []
        t_start = time.monotonic()
        exit_code = EXIT_OK
        failure = None
        it = iter(src)
        try:
            while stopper.reason is None and (max_frames is None or n < max_frames):
                t_wait = time.perf_counter()
                try:
                    frame = next(it)
                except StopIteration:
                    break
                t_got = time.perf_counter()
                if last_index is not None and frame.index > last_index + 1:
                    dropped += frame.index - last_index - 1
                last_index = frame.index
                T = poses(frame)
                out = proc.process(frame.left, frame.right, frame.t_ns, index=frame.index, T_world_rig=T,
                                   skew_ns=frame.skew_ns)
                if recorder is not None:
                    recorder.write(frame)
                    if T is not None:
                        if pose_fh is None:
                            pose_fh = open(Path(record) / "poses.jsonl", "a", encoding="utf-8", newline="\n")
                            closers.append(pose_fh.close)
                        pose_fh.write(json.dumps({"t_ns": frame.t_ns, "T_world_rig": np.asarray(T).tolist()}) + "\n")
                        pose_fh.flush()
                if video is not None:
                    img = proc.overlay(out)
                    if vw is None:
                        vw = _video_writer(video, src.fps or 30.0, (img.shape[1], img.shape[0]))
                        closers.append(vw.release)
                    vw.write(img)
                if sink is not None:
                    sink.log_frame(frame.t_ns, out.left, out.result, out.tracks, T_world_rig=T,
                                   obstacle_map=proc.map)
                if ply_dir is not None:
                    from .export import result_to_ply

                    result_to_ply(out.result, Path(ply_dir) / f"frame_{frame.index:06d}.ply", T_world_rig=T,
                                  track_ids=proc._track_ids(out.result, out.tracks), t_ns=frame.t_ns)
                t_done = time.perf_counter()
                latency = 1e3 * (t_done - t_got)
                out.record["timing_ms"]["latency"] = latency
                out.record["timing_ms"]["wait"] = 1e3 * (t_got - t_wait)
                if frame.meta.get("clock") == "monotonic":
                    out.record["timing_ms"]["capture_to_output"] = 1e-6 * (time.monotonic_ns() - frame.t_ns)
                if jsonl_fh is not None:
                    jsonl_fh.write(json.dumps(out.record, allow_nan=False, separators=(",", ":")) + "\n")
                    jsonl_fh.flush()
                n += 1
                totals.append(out.record["timing_ms"]["total"])
                stat.update(n, latency, dropped, src.stats.frames_skipped,
                            sum(1 for tr in out.tracks if tr.state == "confirmed"))
        except SourceError as exc:
            failure = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            exit_code = EXIT_BAD_INPUT
        except ValueError as exc:  # a frame or pose that cannot be used (PoseError, ImageError...)
            failure = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            exit_code = EXIT_BAD_INPUT
        finally:
            stopper.restore()
            stat.end()
        elapsed = time.monotonic() - t_start
        fps = n / elapsed if elapsed > 0 else 0.0
        med = float(np.median(totals)) if totals else 0.0
        n_tracks = proc.tracker.ids_issued
        how = f"stopped by {stopper.reason}" if stopper.reason else ("failed" if failure else "done")
        print(f"run: {how}: {n} frames in {elapsed:.1f} s ({fps:.1f} fps), median {med:.1f} ms per frame, "
              f"dropped {dropped}, skipped {src.stats.frames_skipped}, {n_tracks} obstacles tracked", file=err,
              flush=True)
        if failure is not None:
            print(f"quorumstereo: error: {failure}", file=err, flush=True)
        return exit_code
    finally:
        for close in reversed(closers):
            try:
                close()
            except Exception:  # pragma: no cover - best effort on the way out
                pass


# ---------------------------------------------------------------------- bench --stream
def bench_stream(frames, rig, *, config=None, warmup: int = 10, repeats: int = 1, track: bool = True,
                 block_size: int = 15, num_disparities: int = 256, progress=None, truths=None) -> dict:
    """Time the stream (locator update, tracker, map) against StereoBM on the same frames.

    Single-threaded (``cv2.setNumThreads(1)``), the methods interleaved frame by frame (their
    order alternating), timed from the colour pair to the result (grey conversion included for
    both). Frames after the first ``warmup`` of each pass are the steady state.

    Parameters
    ----------
    frames : sequence of (left, right, t_ns, T_world_rig or None)
    rig : StereoRig
    truths : sequence of FrameTruth, optional
        The frames' ground truth (:mod:`quorumstereo.sequences`): the tracks of the first pass
        are scored against it (:func:`quorumstereo.tracking.score_tracking`, every frame,
        warm-up included: a new obstacle is found, or not, from the first frame on).

    Returns
    -------
    dict
        Medians (ms) of ``locate``, ``track_and_map``, ``stream`` (their sum, frame by frame),
        ``tracked`` (``locate`` and the tracker without the map, frame by frame) and
        ``stereo_bm``, the ratios ``bm_over_stream``, ``bm_over_locate``, ``bm_over_tracked`` and
        the sample counts; with ``truths``,
        ``tracking`` (:meth:`TrackingScore.to_dict`). ``alone``: the same medians from one more
        pass of each method by itself, frame after frame (the stream with nothing between its
        frames, StereoBM likewise): each method's own steady state, where the interleaved
        figures give the stream's frames the cold caches StereoBM leaves (the target is judged
        on those).
    """
    import cv2

    from .config import LocatorConfig
    from .locator import Locator
    from .tracking import ObstacleTracker
    from .worldmap import LocalObstacleMap

    cv2.setNumThreads(1)
    bm = cv2.StereoBM_create(numDisparities=int(num_disparities), blockSize=int(block_size))

    def run_bm(left, right):
        gl = cv2.cvtColor(left, cv2.COLOR_BGR2GRAY) if left.ndim == 3 else left
        gr = cv2.cvtColor(right, cv2.COLOR_BGR2GRAY) if right.ndim == 3 else right
        return bm.compute(gl, gr)

    if truths is not None and (not track or len(truths) != len(frames)):
        raise ValueError(f"truths: one per frame and track=True needed; got {len(truths)} for {len(frames)} frames")
    loc = Locator(rig, config or LocatorConfig())
    t_loc, t_trk, t_bm, t_all, pts, t_tracked = [], [], [], [], [], []
    scored: list = []
    for rep in range(int(repeats)):
        loc.reset()
        trk = ObstacleTracker()
        omap = None
        for k, (left, right, t_ns, T) in enumerate(frames):
            def stream_once():
                nonlocal omap
                a = time.perf_counter()
                res = loc.update(left, right, t_ns, T_world_rig=T)
                b = time.perf_counter()
                b2 = b
                if track:
                    tracks = trk.update(res, t_ns, T_world_rig=T)
                    b2 = time.perf_counter()
                    if truths is not None and rep == 0:
                        scored.append((tracks, truths[k]))
                    if T is not None and rig.mount_height_m is not None:
                        if omap is None:
                            omap = LocalObstacleMap()
                        omap.update(res, T, t_ns)
                c = time.perf_counter()
                return b - a, c - b, len(res), b2 - b

            def bm_once():
                a = time.perf_counter()
                run_bm(left, right)
                return time.perf_counter() - a

            if (k + rep) % 2 == 0:
                s = stream_once()
                m = bm_once()
            else:
                m = bm_once()
                s = stream_once()
            if k >= warmup:
                t_loc.append(s[0])
                t_trk.append(s[1])
                t_all.append(s[0] + s[1])
                t_tracked.append(s[0] + s[3])
                t_bm.append(m)
                pts.append(s[2])
            if progress is not None:
                progress(rep, k)
    if not t_all:
        raise ValueError(f"no steady-state frames: {len(frames)} frames and warmup {warmup}")
    # each method alone, frame after frame: the stream, then StereoBM
    loc.reset()
    trk, omap = ObstacleTracker(), None
    a_loc, a_all, a_bm, a_tracked = [], [], [], []
    for k, (left, right, t_ns, T) in enumerate(frames):
        a = time.perf_counter()
        res = loc.update(left, right, t_ns, T_world_rig=T)
        b = b2 = time.perf_counter()
        if track:
            trk.update(res, t_ns, T_world_rig=T)
            b2 = time.perf_counter()
            if T is not None and rig.mount_height_m is not None:
                omap = omap or LocalObstacleMap()
                omap.update(res, T, t_ns)
        c = time.perf_counter()
        if k >= warmup:
            a_loc.append(b - a)
            a_all.append(c - a)
            a_tracked.append(b2 - a)
    for k, (left, right, _, _) in enumerate(frames):
        a = time.perf_counter()
        run_bm(left, right)
        if k >= warmup:
            a_bm.append(time.perf_counter() - a)
    med = lambda a: float(np.median(a)) * 1e3  # noqa: E731
    out = {"frames": len(frames), "warmup": int(warmup), "repeats": int(repeats), "samples": len(t_all),
           "size": f"{rig.width}x{rig.height}", "locate_ms": med(t_loc), "track_and_map_ms": med(t_trk),
           "stream_ms": med(t_all), "stereo_bm_ms": med(t_bm), "median_points": float(np.median(pts)),
           "stereo_bm": {"num_disparities": int(num_disparities), "block_size": int(block_size)},
           "locate_p90_ms": float(np.percentile(t_loc, 90)) * 1e3, "stream_p90_ms": float(np.percentile(t_all, 90)) * 1e3}
    out["bm_over_stream"] = out["stereo_bm_ms"] / out["stream_ms"] if out["stream_ms"] > 0 else None
    out["bm_over_locate"] = out["stereo_bm_ms"] / out["locate_ms"] if out["locate_ms"] > 0 else None
    out["tracked_ms"] = med(t_tracked)
    out["bm_over_tracked"] = out["stereo_bm_ms"] / out["tracked_ms"] if out["tracked_ms"] > 0 else None
    alone = {"locate_ms": med(a_loc), "stream_ms": med(a_all), "stereo_bm_ms": med(a_bm), "tracked_ms": med(a_tracked)}
    alone["bm_over_locate"] = alone["stereo_bm_ms"] / alone["locate_ms"] if alone["locate_ms"] > 0 else None
    alone["bm_over_stream"] = alone["stereo_bm_ms"] / alone["stream_ms"] if alone["stream_ms"] > 0 else None
    alone["bm_over_tracked"] = alone["stereo_bm_ms"] / alone["tracked_ms"] if alone["tracked_ms"] > 0 else None
    out["alone"] = alone
    out["target_ratio"] = 30.0
    out["meets_target"] = bool(out["bm_over_stream"] is not None and out["bm_over_stream"] >= 30.0)
    if truths is not None:
        from .tracking import score_tracking

        out["tracking"] = score_tracking(scored, image_size=(rig.width, rig.height)).to_dict()
    return out


#: Targets of issue 4 for the tracking figures of ``bench --stream``.
TRACKING_TARGETS = {"latency_near_max": 3, "id_persistence": 0.95, "distance_error_median": 0.02,
                    "velocity_error_median": 0.1}


def _tracking_lines(sc: dict) -> list[str]:
    """The tracking figures of one sequence as markdown table rows."""
    def f(x, fmt):
        return "n/a" if x is None else format(x, fmt)

    lat = ", ".join(f"{k}: {'never' if v is None else v}" for k, v in sorted(sc["latency_frames"].items()))
    if sc["latency_censored"]:
        lat += f" (censored: {', '.join(str(i) for i in sc['latency_censored'])})"
    share_lost = sc["matched_lost"] / sc["matched"] if sc["matched"] else None
    t = TRACKING_TARGETS
    return [
        f"| new obstacle within 2 m found after (frames, worst) | {f(sc['latency_near_max'], 'd')} | "
        f"<= {t['latency_near_max']} |",
        f"| frames until found, per obstacle | {lat or 'none visible'} | |",
        f"| id persistence | {f(sc['id_persistence'], '.3f')} ({sc['id_switches']} switches) | "
        f">= {t['id_persistence']} |",
        f"| matched (obstacle, frame) pairs / visible | {sc['matched']} / {sc['visible']} "
        f"(coasting: {f(share_lost, '.0%')}) | |",
        f"| median nearest-distance error | {f(sc['distance_error_median'], '.2%')} | "
        f"<= {t['distance_error_median']:.0%} |",
        f"| median velocity error (m/s; {f(sc['velocity_scored_share'], '.0%')} of pairs settled) | "
        f"{f(sc['velocity_error_median'], '.3f')} (max {f(sc['velocity_error_max'], '.3f')}) | "
        f"<= {t['velocity_error_median']} |",
        f"| false track-frames | {f(sc['false_track_share'], '.1%')} | |",
    ]


def command_bench_stream(*, sequence: str = "approach", frames: int = 60, size: tuple[int, int] = (800, 600),
                         warmup: int = 10, repeats: int = 2, json_out: str | None = None, config=None,
                         seed: int = 1, poses: bool | None = None, stdout=None, stderr=None) -> int:
    """``quorumstereo bench --stream``: ms per frame in steady state against StereoBM (256
    disparities, 15x15), single-threaded, medians, interleaved, on a rendered sequence of the
    paper's rig (:meth:`StereoRig.seed`, scaled to ``size``), and the tracking figures of the
    issue's targets against the sequence's ground truth (:func:`bench_stream` with ``truths``).

    ``sequence``: a name of :data:`quorumstereo.sequences.SEQUENCES`, several separated by
    commas, or ``all``; the JSON file holds one result, or ``{"sequences": [...]}`` for several.
    ``poses``: feed the rig's poses to the stream (default: for sequences where the robot moves).
    ``seed``: the rendered sequences' seed (``bench --stream --sequence-seed``; the colony's own
    seed is ``config.seed``, the CLI's ``--seed``).
    """
    from .rig import atomic_write_text
    from .sequences import SEQUENCES

    names = list(SEQUENCES) if sequence == "all" else [n.strip() for n in str(sequence).split(",") if n.strip()]
    bad = [n for n in names if n not in SEQUENCES]
    if bad or not names:
        raise ValueError(f"unknown sequence {', '.join(bad) or repr(sequence)}; choices: {', '.join(SEQUENCES)}, all")
    out_fh = stdout or sys.stdout
    results = []
    for k, name in enumerate(names):
        if k:
            print("", file=out_fh)
        results.append(_bench_one_sequence(name, frames=frames, size=size, warmup=warmup, repeats=repeats,
                                           config=config, seed=seed, poses=poses, out_fh=out_fh,
                                           err=stderr or sys.stderr))
    if json_out:
        doc = results[0] if len(results) == 1 else {"sequences": results}
        atomic_write_text(json_out, json.dumps(_clean(doc), indent=1, allow_nan=False) + "\n")
    return EXIT_OK


def _bench_one_sequence(sequence: str, *, frames, size, warmup, repeats, config, seed, poses, out_fh, err) -> dict:
    import datetime

    from .bench import machine_description
    from .rig import StereoRig
    from .sequences import make_sequence

    rig = StereoRig.seed()
    if tuple(size) != (rig.width, rig.height):
        rig = rig.scaled(int(size[0]), int(size[1]))
    spec = make_sequence(sequence, rig=rig, frames=int(frames), seed=int(seed))
    use_pose = (spec.robot.speed_mps != 0 or spec.robot.yaw_rate_rad_s != 0) if poses is None else bool(poses)
    seq, truths = [], []
    t0 = time.monotonic()
    for pair, truth in spec.frames():
        seq.append((pair.left, pair.right, truth.t_ns, truth.T_world_rig if use_pose else None))
        truths.append(truth)
        if truth.index % 10 == 9:
            print(f"  rendered {truth.index + 1}/{spec.n_frames} frames ({time.monotonic() - t0:.0f} s)",
                  file=err, flush=True)
    r = bench_stream(seq, rig, config=config, warmup=warmup, repeats=repeats, truths=truths)
    r.update({"sequence": sequence, "seed": int(seed), "date": datetime.date.today().isoformat(),
              "machine": machine_description(), "poses": use_pose})
    print(f"quorumstereo bench --stream, {r['date']}, {r['machine']}, single-threaded, "
          f"sequence {sequence} ({r['size']}, {r['frames']} frames, first {warmup} of each of {repeats} passes "
          f"skipped: {r['samples']} samples), medians", file=out_fh)
    print("", file=out_fh)
    print("| method | median ms per frame | p90 ms | StereoBM time / time |", file=out_fh)
    print("|---|---:|---:|---:|", file=out_fh)
    print(f"| stream: Locator.update | {r['locate_ms']:.2f} | {r['locate_p90_ms']:.2f} | {r['bm_over_locate']:.1f} |",
          file=out_fh)
    print(f"| stream: update + tracker | {r['tracked_ms']:.2f} | | {r['bm_over_tracked']:.1f} |", file=out_fh)
    print(f"| stream: update + tracker + map | {r['stream_ms']:.2f} | {r['stream_p90_ms']:.2f} | "
          f"{r['bm_over_stream']:.1f} |", file=out_fh)
    print(f"| StereoBM (256 disparities, 15x15) | {r['stereo_bm_ms']:.2f} | | 1.0 |", file=out_fh)
    al = r["alone"]
    print(f"| each alone, frame after frame: Locator.update | {al['locate_ms']:.2f} | | "
          f"{al['bm_over_locate']:.1f} |", file=out_fh)
    print(f"| each alone: update + tracker | {al['tracked_ms']:.2f} | | {al['bm_over_tracked']:.1f} |", file=out_fh)
    print(f"| each alone: update + tracker + map | {al['stream_ms']:.2f} | | {al['bm_over_stream']:.1f} |",
          file=out_fh)
    print(f"| each alone: StereoBM | {al['stereo_bm_ms']:.2f} | | 1.0 |", file=out_fh)
    print("", file=out_fh)
    print(f"target: StereoBM / stream >= 30, interleaved: {'met' if r['meets_target'] else 'not met'} "
          f"({r['bm_over_stream']:.1f}); median {r['median_points']:.0f} points per frame", file=out_fh)
    print("", file=out_fh)
    print(f"tracking, {sequence} (seed {seed}, every frame of the first pass, "
          f"{'world' if use_pose else 'rig'} frame; obstacles visible with >= 0.3% of the image seen by both "
          "cameras, nearest visible point 0.3-3 m):", file=out_fh)
    print("", file=out_fh)
    print("| figure | value | target |", file=out_fh)
    print("|---|---|---|", file=out_fh)
    for line in _tracking_lines(r["tracking"]):
        print(line, file=out_fh)
    out_fh.flush()
    return r
