"""The evaluation laboratory: every method on the same scenes, the paper's experiments, reports.

``quorumstereo eval DIR`` scores a folder of Middlebury-style scenes (real Middlebury, or rendered
by ``quorumstereo render``, whose ``scene.json`` and ``labels0.png`` give each obstacle's truth)
and writes a report folder; ``quorumstereo study DIR --param P --values ...`` sweeps one
parameter; :func:`write_how_good` renders the README's scene set, evaluates every method, runs
the paper's three studies and writes ``docs/how-good.md``.

Methods (``engine`` names)
--------------------------
``bacteria``, ``scan``
    :class:`quorumstereo.Locator` with the configuration given (default :class:`LocatorConfig`).
``flies``
    The Fly Algorithm (:mod:`quorumstereo.flies`), in the same search volume.
``bm``, ``sgbm``
    OpenCV ``StereoBM`` (15x15 block) and ``StereoSGBM`` (5x5 block), as in ``quorumstereo bench``,
    with ``numDisparities`` the search's largest disparity rounded up to 16 and capped at
    ``dense_max_disparities`` (256: on the paper's rig they cannot see closer than
    ``fx b / 256 = 0.76 m``). Their points and obstacles are extracted the way ours are: the valid
    pixels whose point lies in the search volume, every k-th of them in raster order so that at
    most ``dense_samples`` remain, triangulated with the rig and grouped by
    :func:`quorumstereo.obstacles.group_obstacles` with the locator's floor and link parameters.

Every method is timed from the colour pair to its obstacles (grey conversion, matching,
triangulation, grouping), single-threaded (``cv2.setNumThreads(1)``), after one warm-up run,
as the median of ``repeats`` runs interleaved across methods, their order changing round by
round (a Williams design, :func:`quorumstereo.bench.timing_order`); StereoBM is always timed on each
scene, so every method has its ratio ``BM time / time`` (above 1: faster than StereoBM).

Scenes
------
A rendered scene (``scene.json`` of format ``quorumstereo-synth-scene``) is searched like a robot
would: the rig gets the scene's mount height (so the search volume is the paper's box and floor
points are not obstacles), and the depth range is ``depth_range`` (default 0.3 to 3 m) instead of
the ground-truth range its ``calib.txt`` states. A Middlebury scene keeps its calibration's range
and has no floor.

Metrics
-------
Points (:mod:`quorumstereo.evaluation`): each located point is compared with the ground truth at
its nearest pixel; per bin of *true* depth (0.3-0.5, 0.5-0.8, 0.8-1.2, 1.2-2.0, 2.0-3.0 m) the
median accuracy ``100 (1 - |z - z_true| / z_true)`` (the paper's measure), ``acc5`` (share within
5 %) and ``bad2`` (share off by more than 2 px). Summaries pool the points of all scenes.

Obstacles (:func:`score_obstacles`), on scenes with a label image:

* a point *supports* a surface when its depth is within ``support_tolerance`` (10 %) of the truth
  and its pixel is an obstacle or a wall (not floor, not nothing);
* a located obstacle is a **phantom** when fewer than half of its points support a surface; it is
  a *floor phantom* when most of its points' pixels are floor (the floor, seen at a wrong depth or
  above the floor tolerance, reported as an obstacle). Other phantoms lie on nothing, or float in
  front of or behind a wall or an obstacle (``on`` says which);
* a located obstacle that is not a phantom is assigned to the label most of its supporting points
  lie on: a true obstacle, or a wall (a wall inside the search volume is a real obstacle to a
  robot, neither found obstacle nor phantom);
* a true obstacle is **found** when a located obstacle assigned to it has at least
  ``min_points_on`` (3) points whose pixel carries its label. The obstacles that count are those
  covering at least ``min_pixels`` (3000) pixels seen by both cameras;
* the **nearest-distance error** of a found obstacle is that of the located obstacle with most
  points on it, relative to the truth's ``nearest_visible_z_m`` (the least depth over its pixels:
  the fair target) and to ``nearest_z_m`` (the analytic nearest point, which may be hidden).

Without labels (Middlebury) a located obstacle is a phantom when fewer than half of its points
are within the tolerance of the true depth; obstacles found are then not defined.

Runs are parallel over processes (``workers``), each scene with its own seed derived from the
base seed and the scene's name (:func:`scene_run_seed`), so the numbers do not depend on the
number of workers. Each scene's result is written as soon as it is done
(``REPORT/scenes/NAME.json``, atomically); after ``Ctrl-C`` the report is finished from the scenes
done, and a new run with the same options only computes the missing ones.
"""

from __future__ import annotations

import csv
import datetime
import hashlib
import io
import json
import math
import os
import signal
import sys
import time
import zlib
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from .config import LocatorConfig
from .evaluation import ACC_REL_TOLERANCE, BAD_THRESHOLD_PX, DEFAULT_DISTANCE_BINS_M, score_by_distance, score_points
from .rig import StereoRig, atomic_write_bytes, atomic_write_text
from .result import json_ready

__all__ = [
    "METHODS", "METHOD_NAMES", "STUDY_PARAMS", "DEFAULT_STUDY_VALUES", "TARGETS", "PAPER_ACCURACY_PCT",
    "TruthObstacle", "LocatedObstacleScore", "TruthObstacleScore", "ObstacleScores",
    "truth_obstacles", "score_obstacles", "point_errors", "pooled_point_stats",
    "points_from_disparity_map", "dense_disparities", "scene_run_seed",
    "EvalReport", "run_eval", "summarize", "check_targets", "format_summary_markdown", "figure4_data",
    "StudyReport", "run_study", "summarize_study", "Finding", "check_findings",
    "render_scene_set", "write_how_good", "update_readme_section",
    "command_eval", "command_study", "parse_set_fields",
]

#: Engines ``eval`` knows, in report order.
METHODS = ("bacteria", "scan", "flies", "bm", "sgbm")
#: How each appears in reports.
METHOD_NAMES = {"bacteria": "bacteria (ours)", "scan": "scan (ours)", "flies": "Fly Algorithm",
                "bm": "OpenCV StereoBM", "sgbm": "OpenCV StereoSGBM"}
PEERS = ("flies", "bm", "sgbm")
#: Parameters ``study`` sweeps (fields of :class:`LocatorConfig`).
STUDY_PARAMS = ("agents", "quorum_threshold", "quorum_radius_m", "window", "iterations")
DEFAULT_STUDY_VALUES = {
    "agents": (10, 30, 100, 300, 1000),
    "quorum_threshold": (0, 1, 3, 10, 30, 100, 300, 1000),
    "quorum_radius_m": (0.05, 0.1, 0.2, 0.3, 0.5, 1.0),
    "window": (3, 5, 7, 9, 13, 17, 21),
    "iterations": (0, 1, 2, 4, 8, 16, 32),
}
#: For the Fly Algorithm, the FlyConfig field a study parameter maps to.
_FLY_STUDY_FIELDS = {"agents": "population", "window": "window", "iterations": "generations"}
#: The paper's claimed accuracy (Figure 4, conclusions).
PAPER_ACCURACY_PCT = 95.0
#: Issue 3's targets on the README's scene set.
TARGETS = {
    "median_accuracy_pct_0.3-0.5": 95.0, "median_accuracy_pct_0.5-3.0": 98.0, "acc5": 0.97, "bad2": 0.05,
    "found": 0.95, "nearest_error": 0.02, "floor_phantoms": 0,
}

LABEL_NOTHING, LABEL_FLOOR, LABEL_WALL, LABEL_FIRST_OBSTACLE = 0, 1, 2, 3
_LABEL_NAMES = {LABEL_NOTHING: "nothing", LABEL_FLOOR: "floor", LABEL_WALL: "wall"}
_SCENE_FORMAT = "quorumstereo-synth-scene"
_RECORD_FORMAT = "quorumstereo-eval-scene"
_REPORT_VERSION = 1


# ============================================================================ small helpers
def _finite_or_none(x):
    if x is None:
        return None
    try:
        x = float(x)
    except (TypeError, ValueError):
        return None
    return x if math.isfinite(x) else None


_json_ready = json_ready  # the package's one JSON converter (quorumstereo.result)


def _dumps(obj, indent=1) -> str:
    return json.dumps(_json_ready(obj), indent=indent, allow_nan=False) + "\n"


def _median(xs):
    xs = [float(x) for x in xs if x is not None and math.isfinite(float(x))]
    return float(np.median(xs)) if xs else None


def _mean(xs):
    xs = [float(x) for x in xs if x is not None and math.isfinite(float(x))]
    return float(np.mean(xs)) if xs else None


def _bin_key(lo: float, hi: float) -> str:
    return f"{lo:g}-{hi:g}"


def scene_run_seed(base_seed: int, scene_name: str) -> int:
    """The seed of every engine on one scene: from the run's seed and the scene's name.

    Independent of the order and split of the work, so results do not depend on ``workers``.

    Examples
    --------
    >>> scene_run_seed(0, "scene_0001") == scene_run_seed(0, "scene_0001")
    True
    """
    if isinstance(base_seed, bool) or not isinstance(base_seed, (int, np.integer)) or base_seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {base_seed!r}")
    ss = np.random.SeedSequence([int(base_seed), zlib.crc32(str(scene_name).encode("utf-8"))])
    return int(ss.generate_state(1, dtype=np.uint32)[0])


class _Progress:
    """A one-line progress bar on stderr (a line per step when stderr is not a terminal)."""

    def __init__(self, total: int, label: str, enabled: bool = True, stream=None):
        self.total = max(int(total), 0)
        self.label = label
        self.enabled = enabled and self.total > 0
        self.stream = stream or sys.stderr
        self.done = 0
        self.t0 = time.perf_counter()
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())

    def step(self, name: str = "") -> None:
        self.done += 1
        if not self.enabled:
            return
        el = time.perf_counter() - self.t0
        left = el / self.done * (self.total - self.done)
        width = 28
        fill = int(round(width * self.done / self.total))
        bar = "#" * fill + "." * (width - fill)
        msg = (f"{self.label} [{bar}] {self.done}/{self.total} {name[:28]:<28} "
               f"{el:6.1f} s, {left:6.1f} s left")
        if self.tty:
            self.stream.write("\r" + msg)
            if self.done == self.total:
                self.stream.write("\n")
        else:
            self.stream.write(msg + "\n")
        self.stream.flush()

    def close(self) -> None:
        if self.enabled and self.tty and 0 < self.done < self.total:
            self.stream.write("\n")
            self.stream.flush()


def _worker_init() -> None:
    """Worker processes: Ctrl-C is the parent's business; OpenCV single-threaded."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    import cv2

    cv2.setNumThreads(1)


def _run_tasks(fn: Callable, tasks: list[tuple], *, workers: int, on_result: Callable) -> None:
    """Run ``fn(*task)`` for every task, in this process or over ``workers`` processes.

    ``on_result(task, result)`` is called in this process as each task finishes. On
    ``KeyboardInterrupt`` pending tasks are cancelled and the interrupt propagates.
    """
    if workers <= 1 or len(tasks) <= 1:
        import cv2

        n_threads = cv2.getNumThreads()
        cv2.setNumThreads(1)
        try:
            for t in tasks:
                on_result(t, fn(*t))
        finally:
            cv2.setNumThreads(n_threads)
        return
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait

    ex = ProcessPoolExecutor(max_workers=int(workers), initializer=_worker_init)
    try:
        pending = {ex.submit(fn, *t): t for t in tasks}
        while pending:
            done, _ = wait(list(pending), return_when=FIRST_COMPLETED)
            for f in sorted(done, key=lambda f: tasks.index(pending[f])):
                t = pending.pop(f)
                on_result(t, f.result())
    except BaseException:
        # stop now: pending tasks are cancelled, and this pool's own workers (which ignore Ctrl-C)
        # are ended rather than left to finish the scenes they hold, whose results would be lost
        procs = list((getattr(ex, "_processes", None) or {}).values())
        ex.shutdown(wait=False, cancel_futures=True)
        for p in procs:
            if p.is_alive():
                p.terminate()
        raise
    ex.shutdown(wait=True)


# ============================================================================ obstacle truth and scores
@dataclass(frozen=True)
class TruthObstacle:
    """One true obstacle of a rendered scene (from ``scene.json``).

    Attributes
    ----------
    id, label : int
        Index in the scene, and its value in ``labels0.png`` (``3 + id``).
    n_pixels, n_pixels_both : int
        Pixels in the left image, and those also seen by the right camera.
    nearest_visible_z_m : float or None
        Least depth over its left pixels (``None``: not visible).
    nearest_z_m : float or None
        Analytic least depth of its geometry (may be hidden or out of view).
    kind, texture : str
        Obstacle kind and texture kind, for breakdowns.
    """

    id: int
    label: int
    n_pixels: int
    n_pixels_both: int
    nearest_visible_z_m: float | None
    nearest_z_m: float | None
    kind: str = ""
    texture: str = ""


def truth_obstacles(meta: dict) -> list[TruthObstacle]:
    """The true obstacles of a ``scene.json`` written by :func:`quorumstereo.synth.write_scene`."""
    out = []
    specs = (meta.get("scene") or {}).get("obstacles") or []
    for o in meta.get("obstacles") or []:
        k = int(o["id"])
        tex = ""
        if k < len(specs) and isinstance(specs[k], dict):
            t = specs[k].get("texture") or specs[k].get("top_texture")
            if isinstance(t, dict):
                tex = str(t.get("kind", ""))
        out.append(TruthObstacle(
            id=k, label=int(o.get("label", LABEL_FIRST_OBSTACLE + k)), n_pixels=int(o.get("n_pixels", 0)),
            n_pixels_both=int(o.get("n_pixels_both", o.get("n_pixels", 0))),
            nearest_visible_z_m=_finite_or_none(o.get("nearest_visible_z_m")),
            nearest_z_m=_finite_or_none(o.get("nearest_z_m")), kind=str(o.get("kind", "")), texture=tex))
    return out


@dataclass(frozen=True)
class LocatedObstacleScore:
    """How one located obstacle relates to the truth.

    ``kind`` is ``"obstacle"`` (assigned to ``truth_label``), ``"wall"`` or ``"phantom"``; for a
    phantom, ``on`` names what most of its pixels see (``floor``, ``wall``, ``nothing``,
    ``obstacle`` or ``unknown``).
    """

    id: int
    n_points: int
    nearest_m: float
    kind: str
    truth_label: int | None
    on: str | None
    supported_share: float

    def to_dict(self) -> dict:
        return _json_ready(asdict(self))


@dataclass(frozen=True)
class TruthObstacleScore:
    """Whether one true obstacle was found, and how well its nearest distance was located."""

    id: int
    label: int
    eligible: bool
    found: bool
    located_id: int | None
    n_points_on: int
    nearest_m: float | None
    true_visible_m: float | None
    true_analytic_m: float | None
    error_visible: float | None
    error_analytic: float | None
    n_pixels_both: int = 0
    texture: str = ""

    def to_dict(self) -> dict:
        return _json_ready(asdict(self))


@dataclass(frozen=True)
class ObstacleScores:
    """Obstacle metrics of one result on one scene (see the module docstring)."""

    located: tuple[LocatedObstacleScore, ...]
    truths: tuple[TruthObstacleScore, ...]
    labelled: bool

    @property
    def n_located(self) -> int:
        return len(self.located)

    @property
    def n_phantom(self) -> int:
        return sum(1 for o in self.located if o.kind == "phantom")

    @property
    def n_phantom_floor(self) -> int | None:
        if not self.labelled:
            return None
        return sum(1 for o in self.located if o.kind == "phantom" and o.on == "floor")

    @property
    def n_wall(self) -> int:
        return sum(1 for o in self.located if o.kind == "wall")

    @property
    def n_eligible(self) -> int:
        return sum(1 for t in self.truths if t.eligible)

    @property
    def n_found(self) -> int:
        return sum(1 for t in self.truths if t.eligible and t.found)

    def to_dict(self) -> dict:
        return {"labelled": self.labelled, "n_located": self.n_located, "n_phantom": self.n_phantom,
                "n_phantom_floor": self.n_phantom_floor, "n_wall": self.n_wall, "n_eligible": self.n_eligible,
                "n_found": self.n_found, "located": [o.to_dict() for o in self.located],
                "truths": [t.to_dict() for t in self.truths]}


def _pixel_index(uv, shape):
    h, w = shape
    uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
    with np.errstate(invalid="ignore"):
        iu = np.floor(uv[:, 0] + 0.5)
        iv = np.floor(uv[:, 1] + 0.5)
    ok = np.isfinite(iu) & np.isfinite(iv) & (iu >= 0) & (iu <= w - 1) & (iv >= 0) & (iv <= h - 1)
    return np.where(ok, iu, 0).astype(np.intp), np.where(ok, iv, 0).astype(np.intp), ok


def point_errors(uv, disparity_px, disparity_gt, rig: StereoRig) -> dict:
    """Per-point truth of located points, by the rules of :mod:`quorumstereo.evaluation`.

    Returns
    -------
    dict
        ``index`` (K,) int: the points compared (ground truth known at their nearest pixel);
        ``z_true``, ``z`` (K,) float metres; ``d_err`` (K,) float ``|d - d_true|`` pixels;
        ``rel`` (K,) float ``|z - z_true| / z_true`` (``inf`` where ``z`` is).
    """
    gt = np.asarray(disparity_gt, dtype=np.float64)
    d = np.asarray(disparity_px, dtype=np.float64).reshape(-1)
    iu, iv, ok = _pixel_index(uv, gt.shape)
    ok &= np.isfinite(d)
    d_true = gt[iv, iu]
    z_true = rig.depth_from_disparity(d_true)
    ok &= np.isfinite(d_true) & np.isfinite(z_true)
    idx = np.flatnonzero(ok)
    z = rig.depth_from_disparity(d[idx])
    zt = z_true[idx]
    with np.errstate(invalid="ignore", over="ignore"):
        rel = np.abs(z - zt) / zt
    return {"index": idx, "z_true": zt, "z": z, "d_err": np.abs(d[idx] - d_true[idx]), "rel": rel}


def pooled_point_stats(z_true, z, d_err, *, bins_m=DEFAULT_DISTANCE_BINS_M) -> dict:
    """Median accuracy, acc5 and bad2 of pooled points, overall and per bin of true depth.

    The numbers of :func:`quorumstereo.evaluation.score_by_distance`, over points pooled from
    many scenes. Returns ``{"all": {...}, "bins": {"0.3-0.5": {...}, ...}}``, each with ``n``,
    ``median_accuracy_pct``, ``acc5``, ``bad2`` (``None`` when empty).
    """
    zt = np.asarray(z_true, dtype=np.float64).reshape(-1)
    zz = np.asarray(z, dtype=np.float64).reshape(-1)
    de = np.asarray(d_err, dtype=np.float64).reshape(-1)

    def stats(sel):
        n = int(np.count_nonzero(sel))
        if n == 0:
            return {"n": 0, "median_accuracy_pct": None, "acc5": None, "bad2": None}
        with np.errstate(invalid="ignore", over="ignore"):
            rel = np.abs(zz[sel] - zt[sel]) / zt[sel]
        med = float(np.median(100.0 * (1.0 - rel)))
        return {"n": n, "median_accuracy_pct": med if math.isfinite(med) else None,
                "acc5": float(np.mean(rel <= ACC_REL_TOLERANCE)), "bad2": float(np.mean(de[sel] > BAD_THRESHOLD_PX))}

    out = {"all": stats(np.ones(zt.shape, bool)), "bins": {}}
    for lo, hi in bins_m:
        out["bins"][_bin_key(lo, hi)] = stats((zt >= lo) & (zt < hi))
    if bins_m:
        lo = min(b[0] for b in bins_m)
        hi = max(b[1] for b in bins_m)
        out["in_range"] = stats((zt >= lo) & (zt < hi))
        out["beyond"] = stats(zt >= hi)
        out["beyond_share"] = (out["beyond"]["n"] / zt.size) if zt.size else None
    return out


def score_obstacles(uv, disparity_px, obstacle_ids, obstacles, *, disparity_gt, rig: StereoRig, labels=None,
                    truths: Sequence[TruthObstacle] = (), min_points_on: int = 3, min_pixels: int = 3000,
                    support_tolerance: float = 0.10) -> ObstacleScores:
    """Found, phantom and nearest-distance scores of located obstacles (see the module docstring).

    Parameters
    ----------
    uv : (N, 2) float ndarray
        Left pixels of the located points.
    disparity_px : (N,) float ndarray
    obstacle_ids : (N,) int ndarray
        Obstacle of each point (``-1`` none), as ``LocateResult.obstacle``.
    obstacles : sequence of Obstacle
        ``LocateResult.obstacles`` (their ``id`` indexes ``obstacle_ids``).
    disparity_gt : (H, W) float ndarray, keyword-only
        Ground truth; ``NaN``/``inf`` unknown.
    rig : StereoRig, keyword-only
    labels : (H, W) int ndarray or None, keyword-only
        0 nothing, 1 floor, 2 wall, ``3 + k`` obstacle ``k``.
    truths : sequence of TruthObstacle, keyword-only
    min_points_on : int, keyword-only
        Points on a true obstacle for it to count as found.
    min_pixels : int, keyword-only
        True obstacles covering fewer pixels (seen by both cameras) are not counted.
    support_tolerance : float, keyword-only
        Relative depth error up to which a point supports the surface at its pixel.

    Returns
    -------
    ObstacleScores
    """
    gt = np.asarray(disparity_gt, dtype=np.float64)
    ids = np.asarray(obstacle_ids, dtype=np.int64).reshape(-1)
    uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
    d = np.asarray(disparity_px, dtype=np.float64).reshape(-1)
    if not (ids.shape[0] == uv.shape[0] == d.shape[0]):
        raise ValueError(f"uv, disparity_px and obstacle_ids must have the same length, got "
                         f"{uv.shape[0]}, {d.shape[0]}, {ids.shape[0]}")
    if min_points_on < 1:
        raise ValueError(f"min_points_on must be >= 1, got {min_points_on}")
    iu, iv, inside = _pixel_index(uv, gt.shape)
    lab = np.full(ids.shape, -1, np.int64)
    labelled = labels is not None
    if labelled:
        L = np.asarray(labels)
        if L.shape != gt.shape:
            raise ValueError(f"labels must have the shape of disparity_gt {gt.shape}, got {L.shape}")
        lab = np.where(inside, L[iv, iu].astype(np.int64), -1)
    pe = point_errors(uv, d, gt, rig)
    correct = np.zeros(ids.shape, bool)
    with np.errstate(invalid="ignore"):
        correct[pe["index"]] = pe["rel"] <= support_tolerance
    supports = correct & ((lab >= LABEL_WALL) | (not labelled))

    located = []
    for ob in obstacles:
        sel = ids == ob.id
        n = int(np.count_nonzero(sel))
        share = float(np.mean(supports[sel])) if n else 0.0
        lab_g = lab[sel]
        if share < 0.5:
            if not labelled:
                on = "unknown"
            else:
                vals, counts = np.unique(lab_g, return_counts=True)
                top = int(vals[np.argmax(counts)]) if vals.size else -1
                on = _LABEL_NAMES.get(top, "obstacle" if top >= LABEL_FIRST_OBSTACLE else "unknown")
            located.append(LocatedObstacleScore(id=int(ob.id), n_points=n, nearest_m=float(ob.nearest_distance),
                                                kind="phantom", truth_label=None, on=on, supported_share=share))
            continue
        if not labelled:
            located.append(LocatedObstacleScore(id=int(ob.id), n_points=n, nearest_m=float(ob.nearest_distance),
                                                kind="obstacle", truth_label=None, on=None, supported_share=share))
            continue
        sup_lab = lab[sel & supports]
        vals, counts = np.unique(sup_lab, return_counts=True)
        top = int(vals[np.argmax(counts)])
        kind = "obstacle" if top >= LABEL_FIRST_OBSTACLE else "wall"
        located.append(LocatedObstacleScore(id=int(ob.id), n_points=n, nearest_m=float(ob.nearest_distance),
                                            kind=kind, truth_label=top if kind == "obstacle" else None, on=None,
                                            supported_share=share))

    scored = []
    for t in truths:
        eligible = t.n_pixels_both >= min_pixels
        best = None
        best_n = 0
        for lo in located:
            if lo.kind != "obstacle" or lo.truth_label != t.label:
                continue
            n_on = int(np.count_nonzero((ids == lo.id) & (lab == t.label)))
            if n_on > best_n:
                best, best_n = lo, n_on
        found = best is not None and best_n >= min_points_on
        near = best.nearest_m if found else None
        ev = abs(near - t.nearest_visible_z_m) / t.nearest_visible_z_m if (
            found and t.nearest_visible_z_m and t.nearest_visible_z_m > 0) else None
        ea = abs(near - t.nearest_z_m) / t.nearest_z_m if (found and t.nearest_z_m and t.nearest_z_m > 0) else None
        scored.append(TruthObstacleScore(
            id=t.id, label=t.label, eligible=bool(eligible), found=bool(found),
            located_id=best.id if found else None, n_points_on=best_n, nearest_m=near,
            true_visible_m=t.nearest_visible_z_m, true_analytic_m=t.nearest_z_m, error_visible=ev,
            error_analytic=ea, n_pixels_both=t.n_pixels_both, texture=t.texture))
    return ObstacleScores(located=tuple(located), truths=tuple(scored), labelled=labelled)


# ============================================================================ dense peers
def dense_disparities(rig: StereoRig, config: LocatorConfig, *, cap: int = 256) -> int:
    """``numDisparities`` of the OpenCV matchers: the search's largest disparity, rounded up to 16, capped."""
    from .locator import search_volume

    vol = search_volume(rig, config)
    d_max = rig.focal_baseline / vol.z_m[0] - rig.doffs
    if rig.disparity_range_px is not None and config.depth_range is None:
        d_max = min(d_max, rig.disparity_range_px[1])
    n = int(16 * math.ceil(max(d_max, 1.0) / 16.0))
    n = min(n, int(cap), 16 * ((rig.width - 1) // 16))
    return max(16, n)


def _make_dense_matcher(kind: str, ndisp: int):
    import cv2

    if kind == "bm":
        return cv2.StereoBM_create(numDisparities=int(ndisp), blockSize=15)
    return cv2.StereoSGBM_create(minDisparity=0, numDisparities=int(ndisp), blockSize=5, P1=8 * 25, P2=32 * 25,
                                 uniquenessRatio=10, speckleWindowSize=100, speckleRange=2, disp12MaxDiff=1)


def points_from_disparity_map(disparity_map, rig: StereoRig, *, config: LocatorConfig | None = None,
                              samples: int = 3000, engine: str = "dense", timing_ms: dict | None = None,
                              stats: dict | None = None):
    """Points and obstacles from a dense disparity map, extracted the way :func:`quorumstereo.locate` forms them.

    The valid pixels (finite, positive disparity) whose 3D point lies in the search volume of
    ``config`` (:func:`quorumstereo.locator.search_volume`), every k-th in raster order so that
    at most ``samples`` remain, triangulated with ``rig`` and grouped by
    :func:`quorumstereo.obstacles.group_obstacles` with the floor tolerance, link radius and
    minimum size of ``config``. Their fitness is 1.

    Parameters
    ----------
    disparity_map : (H, W) float ndarray
        Pixels; OpenCV output divided by 16 (invalid pixels are negative).
    rig : StereoRig
    config : LocatorConfig, keyword-only
    samples : int, keyword-only
    engine : str, keyword-only
        Name stored in the result.

    Returns
    -------
    LocateResult
    """
    from .locator import search_volume
    from .obstacles import group_obstacles
    from .result import LocateResult

    cfg = config or LocatorConfig()
    if samples < 1:
        raise ValueError(f"samples must be >= 1, got {samples}")
    dm = np.asarray(disparity_map, dtype=np.float64)
    if dm.shape != (rig.height, rig.width):
        raise ValueError(f"disparity_map is {dm.shape[1]}x{dm.shape[0]} but the rig is for {rig.width}x{rig.height}")
    vol = search_volume(rig, cfg)
    with np.errstate(invalid="ignore"):
        valid = np.isfinite(dm) & (dm > 0)
    v, u = np.nonzero(valid)
    uv = np.stack([u, v], axis=1).astype(np.float64)
    disp = dm[v, u]
    pts = rig.triangulate(uv, disp)
    inside = np.isfinite(pts).all(axis=1) & (pts[:, 2] >= vol.z_m[0]) & (pts[:, 2] <= vol.z_m[1])
    if vol.x_m is not None:
        inside &= (pts[:, 0] >= vol.x_m[0]) & (pts[:, 0] <= vol.x_m[1])
    if vol.y_m is not None:
        inside &= (pts[:, 1] >= vol.y_m[0]) & (pts[:, 1] <= vol.y_m[1])
    idx = np.flatnonzero(inside)
    k = max(1, int(math.ceil(idx.size / float(samples))))
    idx = idx[::k]
    uv, disp, pts = uv[idx], disp[idx], pts[idx]
    fit = np.ones(idx.size)
    ids, obstacles, on_floor = group_obstacles(pts, uv, fit, mount_height_m=rig.mount_height_m,
                                               floor_tolerance_m=cfg.floor_tolerance_m,
                                               link_radius_m=cfg.link_radius_m, min_points=cfg.min_obstacle_points)
    st = {"valid_pixels": int(valid.sum()), "in_volume": int(inside.sum()), "sample_step": k,
          "points": int(idx.size)}
    st.update(stats or {})
    return LocateResult(points=pts, uv=uv, disparity=disp, fitness=fit, obstacle=ids, obstacles=obstacles, rig=rig,
                        volume=vol, config={"engine": engine, "samples": int(samples)}, timing_ms=dict(timing_ms or {}),
                        engine=engine, stats=st, on_floor=on_floor)


# ============================================================================ one scene
@dataclass(frozen=True)
class _EvalOptions:
    """Everything a worker needs (picklable); its ``key`` identifies comparable results."""

    methods: tuple[str, ...]
    seed: int
    repeats: int
    config: dict
    fly_config: dict
    depth_range: tuple[float, float]
    dense_max_disparities: int
    dense_samples: int
    min_points_on: int
    min_pixels: int
    support_tolerance: float
    bins: tuple[tuple[float, float], ...]
    keep_points: bool = True

    def key(self) -> str:
        """Options (but ``repeats``) and the package's source: only such results are comparable."""
        d = asdict(self)
        d.pop("repeats")
        d["source"] = _source_digest()
        return _digest(d)


def _scene_setup(scene, opts: _EvalOptions):
    """Rig and locator configuration for a scene, its truth, labels and preset."""
    meta = (scene.extras or {}).get("scene") if scene.extras else None
    rendered = isinstance(meta, dict) and meta.get("format") == _SCENE_FORMAT
    cfg = LocatorConfig(**opts.config)
    rig = scene.rig
    if rendered:
        rig = replace(rig, disparity_range_px=None)
        mh = _finite_or_none(meta.get("mount_height_m"))
        if mh is not None and mh > 0:
            rig = rig.with_mount_height(mh)
        if cfg.depth_range is None:
            cfg = cfg.replace(depth_range=tuple(opts.depth_range))
    truths = truth_obstacles(meta) if rendered else []
    labels = (scene.extras or {}).get("labels") if rendered else None
    preset = meta.get("preset") if rendered else None
    return rig, cfg, truths, labels, preset, rendered


def _runners(scene, rig, cfg: LocatorConfig, opts: _EvalOptions, seed: int, methods) -> tuple[dict, dict]:
    import cv2

    from .flies import FlyConfig, FlyLocator
    from .locator import Locator

    left, right = scene.left, scene.right
    runners, info = {}, {}
    ndisp = dense_disparities(rig, cfg, cap=opts.dense_max_disparities)
    for m in methods:
        if m in ("bacteria", "scan"):
            loc = Locator(rig, cfg.replace(engine=m, seed=seed))
            runners[m] = (lambda loc=loc: loc.locate(left, right))
        elif m == "flies":
            floc = FlyLocator(rig, FlyConfig(**opts.fly_config).replace(seed=seed), cfg)
            runners[m] = (lambda floc=floc: floc.locate(left, right))
        elif m in ("bm", "sgbm"):
            matcher = _make_dense_matcher(m, ndisp)
            near = rig.focal_baseline / (ndisp + rig.doffs) if ndisp + rig.doffs > 0 else None
            info[m] = {"num_disparities": ndisp, "min_depth_m": near,
                       "block_size": 15 if m == "bm" else 5}

            def run_dense(matcher=matcher, m=m):
                t0 = time.perf_counter()
                gl = cv2.cvtColor(left, cv2.COLOR_BGR2GRAY) if left.ndim == 3 else left
                gr = cv2.cvtColor(right, cv2.COLOR_BGR2GRAY) if right.ndim == 3 else right
                dm = matcher.compute(gl, gr).astype(np.float32) / 16.0
                t1 = time.perf_counter()
                res = points_from_disparity_map(dm, rig, config=cfg, samples=opts.dense_samples, engine=m,
                                                stats={"num_disparities": ndisp})
                t2 = time.perf_counter()
                res.timing_ms.update({"match": 1e3 * (t1 - t0), "obstacles": 1e3 * (t2 - t1),
                                      "total": 1e3 * (t2 - t0)})
                return res

            runners[m] = run_dense
        else:
            raise ValueError(f"unknown method {m!r}; choose from {', '.join(METHODS)}")
    return runners, info


def _score_method(res, scene, rig, truths, labels, opts: _EvalOptions) -> dict:
    gt = scene.disparity_gt
    sp = score_points(res.uv, res.disparity, gt, rig)
    bins = score_by_distance(res.uv, res.disparity, gt, rig, bins_m=opts.bins)
    obs = score_obstacles(res.uv, res.disparity, res.obstacle, res.obstacles, disparity_gt=gt, rig=rig,
                          labels=labels, truths=truths, min_points_on=opts.min_points_on,
                          min_pixels=opts.min_pixels, support_tolerance=opts.support_tolerance)
    pe = point_errors(res.uv, res.disparity, gt, rig)
    on_obstacle = None if labels is None else 0
    if labels is not None and pe["index"].size:
        iu, iv, inside = _pixel_index(res.uv[pe["index"]], gt.shape)
        lab = np.where(inside, np.asarray(labels)[iv, iu], -1)
        on_obstacle = int(np.count_nonzero((lab >= LABEL_FIRST_OBSTACLE) & (pe["rel"] <= ACC_REL_TOLERANCE)))
    rec = {"points": sp.to_dict(), "bins": {_bin_key(b.near_m, b.far_m): b.to_dict() for b in bins},
           "obstacles": obs.to_dict(), "correct_points_on_obstacles": on_obstacle,
           "stats": _json_ready(res.stats)}
    if opts.keep_points:
        rec["pts"] = {"z_true": np.round(pe["z_true"], 6).tolist(), "z": np.round(pe["z"], 6).tolist(),
                      "d_err": np.round(pe["d_err"], 4).tolist()}
    return rec


def _eval_scene(path: str, index: int, opts: _EvalOptions) -> dict:
    """Worker: load one scene, run every method, score it; returns a JSON-ready record."""
    from .bench import timing_order
    from .datasets import load_scene

    name = Path(path).name
    try:
        scene = load_scene(path)
        name = scene.name
        seed = scene_run_seed(opts.seed, name)
        rig, cfg, truths, labels, preset, rendered = _scene_setup(scene, opts)
        timed = list(opts.methods) + ([] if "bm" in opts.methods else ["bm"])
        runners, info = _runners(scene, rig, cfg, opts, seed, timed)
        results = {m: runners[m]() for m in timed}  # warm-up runs: the results scored
        times = {m: [] for m in timed}
        for k in range(opts.repeats):
            for m in timing_order(timed, k):
                t0 = time.perf_counter()
                runners[m]()
                times[m].append(1e3 * (time.perf_counter() - t0))
        bm_ms = float(np.median(times["bm"]))
        methods = {}
        for m in opts.methods:
            rec = _score_method(results[m], scene, rig, truths, labels, opts)
            ms = float(np.median(times[m]))
            rec.update({"ms": ms, "ms_runs": times[m], "ratio_to_bm": bm_ms / ms if ms > 0 else None,
                        "info": info.get(m, {})})
            methods[m] = rec
        return _json_ready({
            "format": _RECORD_FORMAT, "version": _REPORT_VERSION, "key": opts.key(), "scene": name,
            "index": index, "path": str(path), "seed": seed, "preset": preset, "rendered": rendered,
            "size": [rig.width, rig.height], "mount_height_m": rig.mount_height_m,
            "depth_range_m": list(cfg.depth_range) if cfg.depth_range else None, "bm_ms": bm_ms,
            "truth": [asdict(t) for t in truths], "methods": methods})
    except Exception as exc:  # a broken scene is reported, the others go on
        return {"format": _RECORD_FORMAT, "version": _REPORT_VERSION, "key": opts.key(), "scene": name,
                "index": index, "path": str(path), "error": f"{type(exc).__name__}: {exc}"}


# ============================================================================ summaries
def _records_for(records, preset=None):
    return [r for r in records if "error" not in r and (preset is None or r.get("preset") == preset)]


def summarize(records: list[dict], *, methods: Sequence[str] | None = None,
              bins_m=DEFAULT_DISTANCE_BINS_M, preset: str | None = None) -> dict:
    """Per-method summary over scene records (points pooled over scenes).

    Returns ``{"scenes": n, "methods": {m: {...}}}`` with, per method: ``bins`` (pooled
    ``n``, ``median_accuracy_pct``, ``acc5``, ``bad2`` per distance bin), ``all`` (pooled over
    every point), ``eligible``, ``found``, ``found_share``, ``nearest_error_visible_median``,
    ``nearest_error_analytic_median``, ``phantoms``, ``floor_phantoms``, ``walls``,
    ``located``, ``phantoms_per_frame``, ``ms_median``, ``ratio_to_bm_median``,
    ``points_per_frame``, ``correct_points_on_obstacles_per_frame``, ``iterations_median``,
    ``window_evaluations_median``.
    """
    recs = _records_for(records, preset)
    if methods is None:
        seen = []
        for r in recs:
            for m in r["methods"]:
                if m not in seen:
                    seen.append(m)
        methods = [m for m in METHODS if m in seen] + [m for m in seen if m not in METHODS]
    out = {"scenes": len(recs), "preset": preset, "methods": {}}
    for m in methods:
        rs = [r["methods"][m] for r in recs if m in r["methods"]]
        zt, zz, de = [], [], []
        for r in rs:
            p = r.get("pts")
            if p:
                zt += p["z_true"]
                zz += [np.inf if v is None else v for v in p["z"]]
                de += p["d_err"]
        pooled = pooled_point_stats(zt, zz, de, bins_m=bins_m)
        truths = [t for r in rs for t in r["obstacles"]["truths"] if t["eligible"]]
        labelled = any(r["obstacles"]["labelled"] for r in rs)
        n_found = sum(1 for t in truths if t["found"])
        ev = [t["error_visible"] for t in truths if t["found"]]
        ea = [t["error_analytic"] for t in truths if t["found"]]
        phantoms = sum(r["obstacles"]["n_phantom"] for r in rs)
        floor_ph = sum(r["obstacles"]["n_phantom_floor"] or 0 for r in rs) if labelled else None
        info = rs[0].get("info", {}) if rs else {}
        out["methods"][m] = _json_ready({
            "name": METHOD_NAMES.get(m, m), "scenes": len(rs), "bins": pooled["bins"], "all": pooled["all"],
            "in_range": pooled.get("in_range"), "beyond_share": pooled.get("beyond_share"),
            "labelled": labelled, "eligible": len(truths) if labelled else None,
            "found": n_found if labelled else None,
            "found_share": (n_found / len(truths)) if (labelled and truths) else None,
            "nearest_error_visible_median": _median(ev), "nearest_error_analytic_median": _median(ea),
            "nearest_error_visible_mean": _mean(ev),
            "phantoms": phantoms, "floor_phantoms": floor_ph,
            "phantoms_per_frame": phantoms / len(rs) if rs else None,
            "walls": sum(r["obstacles"]["n_wall"] for r in rs),
            "located": sum(r["obstacles"]["n_located"] for r in rs),
            "ms_median": _median(r["ms"] for r in rs), "ratio_to_bm_median": _median(r["ratio_to_bm"] for r in rs),
            "points_per_frame": _mean(r["points"]["n_points"] for r in rs),
            "correct_points_on_obstacles_per_frame": _mean(r.get("correct_points_on_obstacles") for r in rs),
            "iterations_median": _median(r["stats"].get("iterations") for r in rs),
            "window_evaluations_median": _median(r["stats"].get("window_evaluations") for r in rs),
            "info": info,
            "found_by_texture": _found_by_texture(truths) if labelled else None,
        })
    return out


def _found_by_texture(truths):
    out = {}
    for t in truths:
        k = t.get("texture") or "?"
        e = out.setdefault(k, [0, 0])
        e[1] += 1
        e[0] += 1 if t["found"] else 0
    return {k: {"found": v[0], "eligible": v[1]} for k, v in sorted(out.items())}


def _better(a, b, higher: bool) -> bool:
    """``a`` strictly better than ``b`` (a missing value is the worst)."""
    if a is None:
        return False
    if b is None:
        return True
    return a > b if higher else a < b


def check_targets(summary: dict, *, ours: str = "bacteria", peers: Sequence[str] = PEERS,
                  bins_m=DEFAULT_DISTANCE_BINS_M) -> list[dict]:
    """Issue 3's targets against a summary: one row per target, with the peers' best value.

    Each row: ``target``, ``value``, ``goal``, ``met`` (bool or None), ``margin`` (value minus goal,
    in the direction where positive is good), ``best_peer``, ``best_peer_value``,
    ``beats_peers`` (better than every peer present).
    """
    ms = summary["methods"]
    if ours not in ms:
        return []
    peers = [p for p in peers if p in ms]
    rows = []

    def row(name, getter, goal, higher, unit=""):
        v = getter(ms[ours])
        pv = {p: getter(ms[p]) for p in peers}
        cand = [(p, x) for p, x in pv.items() if x is not None]
        best = (max if higher else min)(cand, key=lambda t: t[1]) if cand else (None, None)
        met = None if (v is None or goal is None) else (v >= goal if higher else v <= goal)
        margin = None if (v is None or goal is None) else ((v - goal) if higher else (goal - v))
        beats = all(_better(v, x, higher) for x in pv.values()) if peers else None
        tie = bool(peers) and not beats and v is not None and all(
            x is None or not _better(x, v, higher) for x in pv.values())
        rows.append({"target": name, "value": v, "goal": goal, "higher_is_better": higher, "met": met,
                     "margin": margin, "best_peer": best[0], "best_peer_value": best[1], "beats_peers": beats,
                     "ties_peers": tie,
                     "unit": unit})

    for lo, hi in bins_m:
        k = _bin_key(lo, hi)
        goal = TARGETS["median_accuracy_pct_0.3-0.5"] if lo < 0.5 else TARGETS["median_accuracy_pct_0.5-3.0"]
        row(f"median accuracy {k} m (%)", lambda s, k=k: s["bins"][k]["median_accuracy_pct"], goal, True, "%")
    row("acc5", lambda s: s["all"]["acc5"], TARGETS["acc5"], True)
    row("bad2", lambda s: s["all"]["bad2"], TARGETS["bad2"], False)
    row("obstacles found (>= 3000 px)", lambda s: s["found_share"], TARGETS["found"], True)
    row("median nearest-distance error", lambda s: s["nearest_error_visible_median"], TARGETS["nearest_error"], False)
    row("phantom obstacles on the floor", lambda s: s["floor_phantoms"], TARGETS["floor_phantoms"], False)
    row("phantom obstacles (all)", lambda s: s["phantoms"], None, False)
    row("ms per frame", lambda s: s["ms_median"], None, False)
    return rows


def _f(x, fmt=".1f", pct=False):
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "-"
    return format(100.0 * x if pct else x, fmt)


def format_summary_markdown(summary: dict, *, bins_m=DEFAULT_DISTANCE_BINS_M, details: bool = True) -> str:
    """The one table of every method (accuracy per bin, obstacles, phantoms, time), then details."""
    ms = summary["methods"]
    bk = [_bin_key(lo, hi) for lo, hi in bins_m]
    head = ("| method | " + " | ".join(f"{k} m" for k in bk) + " | acc5 | bad2 | obstacles found | "
            "nearest error | phantoms (floor) | ms/frame | BM time / time |")
    lines = [head, "|---|" + "---:|" * (len(bk) + 7)]
    for m, s in ms.items():
        cells = [_f(s["bins"][k]["median_accuracy_pct"], ".1f") for k in bk]
        found = ("-" if s["found"] is None else
                 f"{s['found']}/{s['eligible']} ({_f(s['found_share'], '.0f', pct=True)}%)")
        ph = f"{s['phantoms']}" + ("" if s["floor_phantoms"] is None else f" ({s['floor_phantoms']})")
        near = _f(s["nearest_error_visible_median"], ".1f", pct=True)
        near = near + " %" if near != "-" else near
        lines.append(f"| {s['name']} | " + " | ".join(cells) + f" | {_f(s['all']['acc5'], '.3f')} | "
                     f"{_f(s['all']['bad2'], '.3f')} | {found} | {near} | {ph} | {_f(s['ms_median'], '.2f')} | "
                     f"{_f(s['ratio_to_bm_median'], '.2f')} |")
    out = "\n".join(lines) + "\n"
    if details:
        lines = ["", "Per distance bin (true depth): points scored, acc5, bad2", "",
                 "| method | " + " | ".join(f"{k} m" for k in bk) + " |", "|---|" + "---:|" * len(bk)]
        for m, s in ms.items():
            cells = []
            for k in bk:
                b = s["bins"][k]
                cells.append("-" if not b["n"] else f"{b['n']}, {_f(b['acc5'], '.3f')}, {_f(b['bad2'], '.3f')}")
            lines.append(f"| {s['name']} | " + " | ".join(cells) + " |")
        far = max(b[1] for b in bins_m)
        lines += ["", f"| method | points/frame | truth beyond {far:g} m | acc5, bad2 of the others | "
                  "correct points on obstacles/frame | located obstacles | walls | "
                  "nearest error vs analytic nearest | iterations | window evaluations |",
                  "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
        for m, s in ms.items():
            na = _f(s["nearest_error_analytic_median"], ".1f", pct=True)
            ir = s.get("in_range") or {}
            lines.append(f"| {s['name']} | {_f(s['points_per_frame'], '.0f')} | "
                         f"{_f(s.get('beyond_share'), '.1f', pct=True)} % | "
                         f"{_f(ir.get('acc5'), '.3f')}, {_f(ir.get('bad2'), '.3f')} | "
                         f"{_f(s['correct_points_on_obstacles_per_frame'], '.1f')} | {s['located']} | {s['walls']} | "
                         f"{na + ' %' if na != '-' else na} | {_f(s['iterations_median'], '.0f')} | "
                         f"{_f(s['window_evaluations_median'], '.0f')} |")
        out += "\n".join(lines) + "\n"
    return out


def _dense_range_note(summary: dict) -> str:
    notes = []
    for m in ("bm", "sgbm"):
        s = summary["methods"].get(m)
        if not s or not s.get("info"):
            continue
        i = s["info"]
        near = i.get("min_depth_m")
        notes.append(f"{s['name']} searched disparities 0 to {i.get('num_disparities')} px "
                     f"({i.get('block_size')}x{i.get('block_size')} block)"
                     + (f", so it cannot see closer than {near:.2f} m" if near else "")
                     + f" and leaves the left {i.get('num_disparities')} columns of the image blank")
    return ("; ".join(notes) + ".") if notes else ""


# ============================================================================ plots
def _pyplot():
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except Exception:  # matplotlib missing or broken: no plots
        return None
    return plt


def _save_fig(fig, path: Path) -> None:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110, bbox_inches="tight")
    atomic_write_bytes(path, buf.getvalue())


def _plot_accuracy_by_distance(summary, path: Path, bins_m=DEFAULT_DISTANCE_BINS_M) -> bool:
    plt = _pyplot()
    if plt is None:
        return False
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    xs = [0.5 * (lo + hi) for lo, hi in bins_m]
    for m, s in summary["methods"].items():
        ys = [s["bins"][_bin_key(lo, hi)]["median_accuracy_pct"] for lo, hi in bins_m]
        ys = [np.nan if y is None else y for y in ys]
        a5 = [s["bins"][_bin_key(lo, hi)]["acc5"] for lo, hi in bins_m]
        a5 = [np.nan if y is None else y for y in a5]
        axes[0].plot(xs, ys, "o-", label=s["name"])
        axes[1].plot(xs, a5, "o-", label=s["name"])
    axes[0].axhline(PAPER_ACCURACY_PCT, color="k", ls="--", lw=1, label="paper: 95 %")
    axes[0].set_ylim(max(0.0, min(80.0, axes[0].get_ylim()[0])), 100.5)
    axes[0].set_xlabel("true depth (m)")
    axes[0].set_ylabel("median accuracy (%)")
    axes[1].set_xlabel("true depth (m)")
    axes[1].set_ylabel("acc5 (share within 5 %)")
    axes[1].set_ylim(0, 1.02)
    for ax in axes:
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.suptitle(f"Accuracy by distance, {summary['scenes']} scenes")
    _save_fig(fig, path)
    plt.close(fig)
    return True


def _plot_obstacles_and_time(summary, path: Path) -> bool:
    plt = _pyplot()
    if plt is None:
        return False
    ms = summary["methods"]
    names = [s["name"].replace("OpenCV ", "") for s in ms.values()]
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.8))
    fs = [np.nan if s["found_share"] is None else 100 * s["found_share"] for s in ms.values()]
    ph = [np.nan if s["phantoms_per_frame"] is None else s["phantoms_per_frame"] for s in ms.values()]
    tt = [np.nan if s["ms_median"] is None else s["ms_median"] for s in ms.values()]
    x = np.arange(len(names))
    axes[0].bar(x, fs, color="tab:green")
    axes[0].set_ylabel("obstacles found (%)")
    axes[0].axhline(95, color="k", ls="--", lw=1)
    axes[1].bar(x, ph, color="tab:red")
    axes[1].set_ylabel("phantom obstacles per frame")
    axes[2].bar(x, tt, color="tab:blue")
    axes[2].set_yscale("log")
    axes[2].set_ylabel("ms per frame (median)")
    for ax in axes:
        ax.set_xticks(x)
        ax.set_xticklabels(names, rotation=25, ha="right", fontsize=8)
        ax.grid(alpha=0.3, axis="y")
    _save_fig(fig, path)
    plt.close(fig)
    return True


def figure4_data(records: list[dict], *, method: str = "bacteria", z_range=(0.3, 2.0), step: float = 0.1) -> dict:
    """The data of the paper's Figure 4 from eval records.

    Returns ``{"obstacles": {preset: [(true_m, accuracy_pct), ...]}, "points": {preset:
    {"centres": [...], "median_accuracy_pct": [...], "n": [...]}}, "truths": {preset: n},
    "tests": n, "scenes": n}`` for scenes with a preset: the found obstacles whose true nearest
    visible distance lies in ``z_range`` (``truths``: how many such obstacles that count there
    are, found or not), and the points binned by true depth every ``step`` metres. ``tests``
    counts the scenes holding such an obstacle (the paper's laboratory tests), ``scenes`` those
    that gave data.
    """
    edges = np.arange(z_range[0], z_range[1] + 1e-9, step)
    out = {"obstacles": {}, "points": {}, "scenes": 0, "tests": 0, "method": method, "truths": {}}
    scenes = set()
    tests = set()
    for r in _records_for(records):
        pr = r.get("preset")
        if pr is None or method not in r["methods"]:
            continue
        mr = r["methods"][method]
        in_range = [t for t in mr["obstacles"]["truths"] if t["eligible"] and t["true_visible_m"] is not None
                    and z_range[0] <= t["true_visible_m"] <= z_range[1]]
        if in_range:
            tests.add(r["scene"])
            out["truths"][pr] = out["truths"].get(pr, 0) + len(in_range)
        for t in mr["obstacles"]["truths"]:
            zt = t["true_visible_m"]
            if t["eligible"] and t["found"] and zt is not None and z_range[0] <= zt <= z_range[1]:
                out["obstacles"].setdefault(pr, []).append((zt, 100.0 * (1.0 - t["error_visible"])))
                scenes.add(r["scene"])
        p = mr.get("pts")
        if p:
            acc = out["points"].setdefault(pr, {"z": [], "a": []})
            zt = np.asarray(p["z_true"], float)
            z = np.asarray([np.inf if v is None else v for v in p["z"]], float)
            sel = (zt >= z_range[0]) & (zt < z_range[1])
            if sel.any():
                scenes.add(r["scene"])
            with np.errstate(invalid="ignore", over="ignore"):
                acc["z"] += zt[sel].tolist()
                acc["a"] += (100.0 * (1.0 - np.abs(z[sel] - zt[sel]) / zt[sel])).tolist()
    for pr, acc in list(out["points"].items()):
        z = np.asarray(acc["z"])
        a = np.asarray(acc["a"])
        cen, med, n = [], [], []
        for lo, hi in zip(edges[:-1], edges[1:]):
            sel = (z >= lo) & (z < hi)
            cen.append(0.5 * (lo + hi))
            n.append(int(sel.sum()))
            med.append(float(np.median(a[sel])) if sel.any() else None)
        out["points"][pr] = {"centres": cen, "median_accuracy_pct": med, "n": n}
    out["scenes"] = len(scenes)
    out["tests"] = len(tests)
    return out


def _plot_figure4(records, path: Path, *, peers=("flies", "bm", "sgbm")) -> dict | None:
    plt = _pyplot()
    if plt is None:
        return None
    data = figure4_data(records)
    if not data["points"] and not data["obstacles"]:
        return None
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.4))
    colours = {"day": "tab:orange", "night": "tab:blue"}
    for pr, pts in sorted(data["obstacles"].items()):
        z, a = zip(*pts)
        a = [max(x, 50.0) for x in a]
        axes[0].scatter(z, a, s=14, alpha=0.7, color=colours.get(pr), label=f"{pr} ({len(z)} obstacles)")
    axes[0].set_title("nearest distance of each found obstacle")
    floor_pct = 50.0
    for pr, d in sorted(data["points"].items()):
        y = [np.nan if v is None else max(v, floor_pct) for v in d["median_accuracy_pct"]]
        axes[1].plot(d["centres"], y, "o-", color=colours.get(pr), label=f"bacteria, {pr}")
    for m, ls in zip(peers, (":", "--", "-.")):
        dm = figure4_data(records, method=m)
        for pr, d in sorted(dm["points"].items()):
            y = [np.nan if v is None else max(v, floor_pct) for v in d["median_accuracy_pct"]]
            axes[1].plot(d["centres"], y, ls, color=colours.get(pr), alpha=0.55, lw=1,
                         label=f"{METHOD_NAMES[m].replace('OpenCV ', '')}, {pr}")
    axes[1].set_title("located points: median per 0.1 m of true depth (below 50 % drawn at 50)", fontsize=10)
    for ax in axes:
        ax.axhline(PAPER_ACCURACY_PCT, color="k", ls="--", lw=1.2, label="paper: 95 %")
        ax.set_xlabel("true distance (m)")
        ax.set_ylabel("accuracy (%)")
        ax.set_xlim(0.25, 2.05)
        lo = ax.get_ylim()[0]
        ax.set_ylim(max(lo, floor_pct - 1.0), 100.5)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, loc="lower left")
    fig.suptitle(f"Figure 4 reproduced: accuracy against distance, {data['tests']} rendered scenes with obstacles "
                 "at 0.3 to 2 m")
    _save_fig(fig, path)
    plt.close(fig)
    return data


# ============================================================================ eval
@dataclass
class EvalReport:
    """What :func:`run_eval` did: the report folder, the scene records, the summaries."""

    out_dir: Path
    records: list[dict]
    summary: dict
    by_preset: dict
    targets: list[dict]
    interrupted: bool = False
    n_scenes: int = 0
    failed: list[dict] = field(default_factory=list)
    plots: dict = field(default_factory=dict)
    options: dict = field(default_factory=dict)


def _eval_options(methods, seed, repeats, config, fly_config, depth_range, dense_max_disparities, dense_samples,
                  min_points_on, min_pixels, support_tolerance, bins_m) -> _EvalOptions:
    from .flies import FlyConfig

    methods = tuple(methods)
    bad = [m for m in methods if m not in METHODS]
    if bad or not methods:
        raise ValueError(f"unknown engine(s) {', '.join(bad) or '(none)'}; choose from {', '.join(METHODS)}")
    if len(set(methods)) != len(methods):
        raise ValueError(f"engines repeated: {', '.join(methods)}")
    if isinstance(repeats, bool) or not isinstance(repeats, int) or repeats < 1:
        raise ValueError(f"repeats must be a positive integer, got {repeats!r}")
    scene_run_seed(seed, "")
    cfg = config or LocatorConfig()
    if not isinstance(cfg, LocatorConfig):
        raise ValueError("config must be a LocatorConfig")
    fcfg = fly_config or FlyConfig()
    zr = tuple(float(x) for x in depth_range)
    if not (len(zr) == 2 and 0 < zr[0] < zr[1] and all(math.isfinite(x) for x in zr)):
        raise ValueError(f"depth_range must be (near, far) with 0 < near < far, got {depth_range!r}")
    if dense_samples < 1 or dense_max_disparities < 16:
        raise ValueError("dense_samples must be >= 1 and dense_max_disparities >= 16")
    return _EvalOptions(methods=methods, seed=int(seed), repeats=int(repeats), config=_config_dict(cfg),
                        fly_config=fcfg.to_dict(),
                        depth_range=zr, dense_max_disparities=int(dense_max_disparities),
                        dense_samples=int(dense_samples), min_points_on=int(min_points_on),
                        min_pixels=int(min_pixels), support_tolerance=float(support_tolerance),
                        bins=tuple((float(a), float(b)) for a, b in bins_m))


def _config_dict(cfg: LocatorConfig) -> dict:
    d = asdict(cfg)
    if d.get("depth_range") is not None:
        d["depth_range"] = tuple(d["depth_range"])
    return d


def _load_record(path: Path, key: str) -> dict | None:
    try:
        r = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    if not isinstance(r, dict) or r.get("format") != _RECORD_FORMAT or r.get("key") != key or "error" in r:
        return None
    return r


def _scene_paths(root, limit):
    from .datasets import find_scenes

    paths = find_scenes(root)
    if not paths:
        raise ValueError(f"no scenes (folders with im0.png and calib.txt) under {root}")
    return paths[:limit] if limit else paths


def run_eval(root, *, out_dir, methods: Sequence[str] = METHODS, workers: int = 1, seed: int = 0,
             repeats: int = 3, config: LocatorConfig | None = None, fly_config=None,
             depth_range=(0.3, 3.0), dense_max_disparities: int = 256, dense_samples: int = 3000,
             min_points_on: int = 3, min_pixels: int = 3000, support_tolerance: float = 0.10,
             bins_m=DEFAULT_DISTANCE_BINS_M, limit: int | None = None, progress: bool = True,
             resume: bool = True, title: str | None = None, plots: bool = True,
             _after_scene: Callable | None = None) -> EvalReport:
    """Evaluate methods on a folder of scenes and write the report folder.

    Parameters
    ----------
    root : path
        A scene folder or a folder of scene folders (:func:`quorumstereo.datasets.find_scenes`).
    out_dir : path, keyword-only
        Report folder: ``summary.md``, ``results.json``, ``results.csv``, plots, ``scenes/``.
    methods : sequence of str, keyword-only
        Among :data:`METHODS`.
    workers : int, keyword-only
        Processes; the numbers (but the times) do not depend on it.
    seed : int, keyword-only
        Base seed; scene ``NAME`` runs with :func:`scene_run_seed` ``(seed, NAME)``.
    repeats : int, keyword-only
        Timed runs per method and scene (median), after one untimed run whose result is scored.
    config : LocatorConfig, keyword-only
        For ``bacteria`` and ``scan`` (engine and seed are set per run), and the search volume and
        obstacle grouping of every method.
    fly_config : FlyConfig, keyword-only
    depth_range : (float, float), keyword-only
        Search depth range on rendered scenes (unless ``config.depth_range`` is set).
    dense_max_disparities, dense_samples : int, keyword-only
        Cap of OpenCV's ``numDisparities``; points sampled from a dense map.
    min_points_on, min_pixels, support_tolerance : keyword-only
        See :func:`score_obstacles`.
    limit : int, keyword-only
        Only the first ``limit`` scenes.
    progress : bool, keyword-only
        A progress bar on stderr.
    resume : bool, keyword-only
        Reuse the scene results already in ``out_dir/scenes`` that were made with the same
        options.

    Returns
    -------
    EvalReport

    Raises
    ------
    KeyboardInterrupt
        After writing the report from the scenes done.
    """
    opts = _eval_options(methods, seed, repeats, config, fly_config, depth_range, dense_max_disparities,
                         dense_samples, min_points_on, min_pixels, support_tolerance, bins_m)
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ValueError(f"workers must be a positive integer, got {workers!r}")
    paths = _scene_paths(root, limit)
    out = Path(out_dir)
    sdir = out / "scenes"
    sdir.mkdir(parents=True, exist_ok=True)
    key = opts.key()
    records: dict[int, dict] = {}
    tasks = []
    for i, p in enumerate(paths):
        rec = _load_record(sdir / f"{p.name}.json", key) if resume else None
        if rec is not None:
            rec["index"] = i
            records[i] = rec
        else:
            tasks.append((str(p), i, opts))
    bar = _Progress(len(paths), "eval", progress)
    for _ in records:
        bar.step("(done before)")

    def on_result(task, rec):
        records[task[1]] = rec
        atomic_write_text(sdir / f"{Path(task[0]).name}.json", _dumps(rec, indent=None))
        bar.step(rec.get("scene", ""))
        if _after_scene is not None:
            _after_scene(rec)

    interrupted = False
    try:
        _run_tasks(_eval_scene, tasks, workers=workers, on_result=on_result)
    except KeyboardInterrupt:
        interrupted = True
    finally:
        bar.close()
    report = _finish_eval(out, [records[i] for i in sorted(records)], opts, n_scenes=len(paths), root=root,
                          interrupted=interrupted, title=title, plots=plots)
    if interrupted:
        raise KeyboardInterrupt
    return report


def _csv_rows(records, bins_m):
    bk = [_bin_key(lo, hi) for lo, hi in bins_m]
    header = ["scene", "preset", "method", "ms", "ratio_to_bm", "points", "scored", "acc5", "bad2",
              "median_accuracy_pct", "coverage"]
    for k in bk:
        header += [f"n_{k}", f"median_accuracy_pct_{k}", f"acc5_{k}", f"bad2_{k}"]
    header += ["located", "phantoms", "floor_phantoms", "walls", "eligible", "found", "nearest_error_visible_median",
               "nearest_error_analytic_median", "correct_points_on_obstacles", "iterations", "window_evaluations"]
    rows = [header]
    for r in _records_for(records):
        for m, mr in r["methods"].items():
            p = mr["points"]
            ob = mr["obstacles"]
            found = [t for t in ob["truths"] if t["eligible"] and t["found"]]
            row = [r["scene"], r.get("preset") or "", m, mr["ms"], mr["ratio_to_bm"], p["n_points"], p["n_scored"],
                   p["acc5"], p["bad2"], p["median_accuracy_pct"], p["coverage"]]
            for k in bk:
                b = mr["bins"][k]
                row += [b["n"], b["median_accuracy_pct"], b["acc5"], b["bad2"]]
            row += [ob["n_located"], ob["n_phantom"], ob["n_phantom_floor"], ob["n_wall"],
                    ob["n_eligible"] if ob["labelled"] else None, ob["n_found"] if ob["labelled"] else None,
                    _median(t["error_visible"] for t in found), _median(t["error_analytic"] for t in found),
                    mr.get("correct_points_on_obstacles"), mr["stats"].get("iterations"),
                    mr["stats"].get("window_evaluations")]
            rows.append(["" if v is None else (f"{v:.6g}" if isinstance(v, float) else v) for v in row])
    buf = io.StringIO()
    csv.writer(buf, lineterminator="\n").writerows(rows)
    return buf.getvalue()


def _strip_points(rec: dict) -> dict:
    r = dict(rec)
    if "methods" in r:
        r["methods"] = {m: {k: v for k, v in mr.items() if k != "pts"} for m, mr in r["methods"].items()}
    return r


def _finish_eval(out: Path, records, opts: _EvalOptions, *, n_scenes, root, interrupted, title, plots) -> EvalReport:
    ok = _records_for(records)
    failed = [r for r in records if "error" in r]
    summary = summarize(ok, methods=list(opts.methods), bins_m=opts.bins)
    presets = sorted({r.get("preset") for r in ok if r.get("preset")})
    by_preset = {p: summarize(ok, methods=list(opts.methods), bins_m=opts.bins, preset=p) for p in presets}
    targets = check_targets(summary, bins_m=opts.bins) if summary["methods"].get("bacteria", {}).get("labelled") else []
    made = {}
    if plots and ok:
        if _pyplot() is None:
            made["note"] = "matplotlib is not installed: no plots (pip install 'quorumstereo[plots]')"
        else:
            if _plot_accuracy_by_distance(summary, out / "accuracy_by_distance.png", opts.bins):
                made["accuracy_by_distance"] = "accuracy_by_distance.png"
            if _plot_obstacles_and_time(summary, out / "obstacles_and_time.png"):
                made["obstacles_and_time"] = "obstacles_and_time.png"
            if "bacteria" in opts.methods and presets:
                f4 = _plot_figure4(ok, out / "figure4.png")
                if f4 is not None:
                    made["figure4"] = "figure4.png"
    meta = {"format": "quorumstereo-eval", "version": _REPORT_VERSION, "title": title, "root": str(root),
            "date": datetime.date.today().isoformat(), "machine": _machine(), "n_scenes": n_scenes,
            "n_done": len(ok), "n_failed": len(failed), "interrupted": interrupted, "options": asdict(opts),
            "key": opts.key()}
    doc = {"meta": meta, "summary": summary, "by_preset": by_preset, "targets": targets, "plots": made,
           "failed": failed, "scenes": [_strip_points(r) for r in ok]}
    atomic_write_text(out / "results.json", _dumps(doc))
    atomic_write_text(out / "results.csv", _csv_rows(ok, opts.bins))
    atomic_write_text(out / "summary.md", _summary_md(summary, by_preset, targets, meta, made, failed, opts))
    return EvalReport(out_dir=out, records=records, summary=summary, by_preset=by_preset, targets=targets,
                      interrupted=interrupted, n_scenes=n_scenes, failed=failed, plots=made, options=asdict(opts))


def _machine() -> str:
    try:
        from .bench import machine_description

        return machine_description()
    except Exception:
        import platform

        return platform.platform()


def _targets_md(targets: list[dict]) -> str:
    if not targets:
        return ""
    lines = ["| target | goal | bacteria (ours) | met | by | best peer | peer value | better than every peer |",
             "|---|---:|---:|:---:|---:|---|---:|:---:|"]
    for t in targets:
        pct = t["target"].startswith(("acc5", "bad2", "obstacles found", "median nearest"))

        def fmt(v):
            if v is None:
                return "-"
            if isinstance(v, int) or float(v).is_integer() and not pct:
                return f"{v:g}" if not pct else f"{100 * v:.1f} %"
            return f"{100 * v:.1f} %" if pct else f"{v:.2f}"

        goal = "-" if t["goal"] is None else (("≥ " if t["higher_is_better"] else "≤ ") + fmt(t["goal"]))
        met = "-" if t["met"] is None else ("yes" if t["met"] else "**no**")
        by = "-" if t["margin"] is None else (f"{100 * t['margin']:+.1f} pt" if pct else f"{t['margin']:+.2f}")
        peer = METHOD_NAMES.get(t["best_peer"], "-") if t["best_peer"] else "-"
        beats = "-" if t["beats_peers"] is None else (
            "yes" if t["beats_peers"] else ("tie" if t.get("ties_peers") else "**no**"))
        lines.append(f"| {t['target']} | {goal} | {fmt(t['value'])} | {met} | {by} | {peer} | "
                     f"{fmt(t['best_peer_value'])} | {beats} |")
    return "\n".join(lines) + "\n"


def _summary_md(summary, by_preset, targets, meta, plots, failed, opts) -> str:
    lines = [f"# {meta['title'] or 'quorumstereo eval'}", ""]
    state = (f"**Interrupted**: {meta['n_done']} of {meta['n_scenes']} scenes done; run the same command again "
             "to finish." if meta["interrupted"] else f"{meta['n_done']} of {meta['n_scenes']} scenes.")
    lines += [f"Scenes: `{meta['root']}`. {state} {meta['date']}, {meta['machine']}. Seed {opts.seed}; "
              f"times are medians of {opts.repeats} single-threaded runs from the colour pair to the obstacles.", ""]
    lines += [format_summary_markdown(summary, bins_m=opts.bins)]
    lines += ["Columns: median accuracy `100 (1 - |z - z_true| / z_true)` of the points per bin of true depth; "
              "acc5 and bad2 over every point; obstacles found among those covering at least "
              f"{opts.min_pixels} px seen by both cameras ({opts.min_points_on}+ points on them); nearest error: "
              "median relative error of a found obstacle's nearest distance (truth: nearest visible depth); "
              "phantoms: located obstacles where there is none (in brackets: on the floor); BM time / time above 1 "
              "is faster than StereoBM.", ""]
    note = _dense_range_note(summary)
    if note:
        lines += [note, ""]
    for p, s in by_preset.items():
        lines += [f"## {p} ({s['scenes']} scenes)", "", format_summary_markdown(s, bins_m=opts.bins, details=False)]
    if targets:
        lines += ["## Targets (issue 3)", "", _targets_md(targets)]
    if plots:
        lines += ["## Plots", ""]
        for k, v in plots.items():
            lines += [f"{v}" if k == "note" else f"![{k}]({v})", ""]
    if failed:
        lines += ["## Failed scenes", ""] + [f"- {r['scene']}: {r['error']}" for r in failed] + [""]
    return "\n".join(lines)


# ============================================================================ study
@dataclass
class StudyReport:
    """What :func:`run_study` did."""

    out_dir: Path
    param: str
    engine: str
    values: list
    rows: list[dict]
    records: list[dict]
    interrupted: bool = False
    plot: str | None = None


def _study_scene(path: str, index: int, engine: str, param: str, values: tuple, base: dict, fly_base: dict,
                 opts: _EvalOptions) -> dict:
    """Worker: one scene, every value of the parameter."""
    from .datasets import load_scene
    from .flies import FlyConfig, FlyLocator
    from .locator import Locator

    name = Path(path).name
    try:
        scene = load_scene(path)
        name = scene.name
        seed = scene_run_seed(opts.seed, name)
        rig, cfg0, truths, labels, preset, rendered = _scene_setup(scene, opts)
        per_value = {}
        for v in values:
            if engine == "flies":
                cfg = cfg0
                fcfg = FlyConfig(**fly_base).replace(seed=seed, **({_FLY_STUDY_FIELDS[param]: v}
                                                                   if param in _FLY_STUDY_FIELDS else {}))
                if param not in _FLY_STUDY_FIELDS:
                    cfg = cfg0.replace(**{param: v})
                loc = FlyLocator(rig, fcfg, cfg)
            else:
                cfg = cfg0.replace(engine=engine, seed=seed, **{param: v})
                loc = Locator(rig, cfg)
            res = loc.locate(scene.left, scene.right)
            times = []
            for _ in range(opts.repeats):
                t0 = time.perf_counter()
                loc.locate(scene.left, scene.right)
                times.append(1e3 * (time.perf_counter() - t0))
            rec = _score_method(res, scene, rig, truths, labels, opts)
            rec["ms"] = float(np.median(times)) if times else None
            rec["ms_runs"] = times
            rec["ratio_to_bm"] = None
            per_value[_value_key(v)] = rec
        return _json_ready({"format": _RECORD_FORMAT + "-study", "key": opts.key(), "scene": name, "index": index,
                            "seed": seed, "preset": preset, "rendered": rendered, "param": param,
                            "engine": engine, "values": per_value})
    except Exception as exc:
        return {"scene": name, "index": index, "error": f"{type(exc).__name__}: {exc}"}


def _value_key(v) -> str:
    return f"{v:g}" if isinstance(v, float) else str(v)


def _parse_value(param: str, text):
    if param in ("quorum_radius_m",):
        return float(text)
    v = float(text)
    if not v.is_integer():
        raise ValueError(f"{param} takes integers, got {text!r}")
    return int(v)


def summarize_study(records: list[dict], values: Sequence, *, bins_m=DEFAULT_DISTANCE_BINS_M) -> list[dict]:
    """One row per value: pooled accuracy, obstacles, time and convergence over the scenes."""
    rows = []
    for v in values:
        k = _value_key(v)
        recs = [{"scene": r["scene"], "preset": r.get("preset"), "methods": {"x": r["values"][k]}}
                for r in records if "error" not in r and k in r.get("values", {})]
        s = summarize(recs, methods=["x"], bins_m=bins_m)["methods"]["x"] if recs else None
        if s is None:
            rows.append({"value": v, "scenes": 0})
            continue
        rows.append(_json_ready({
            "value": v, "scenes": s["scenes"], "acc5": s["all"]["acc5"], "bad2": s["all"]["bad2"],
            "median_accuracy_pct": s["all"]["median_accuracy_pct"], "bins": s["bins"],
            "found_share": s["found_share"], "found": s["found"], "eligible": s["eligible"],
            "phantoms": s["phantoms"], "floor_phantoms": s["floor_phantoms"],
            "nearest_error_visible_median": s["nearest_error_visible_median"],
            "points_per_frame": s["points_per_frame"],
            "correct_points_on_obstacles_per_frame": s["correct_points_on_obstacles_per_frame"],
            "ms_median": s["ms_median"], "iterations_median": s["iterations_median"],
            "iterations_mean": _mean(r["methods"]["x"]["stats"].get("iterations") for r in recs),
            "window_evaluations_median": s["window_evaluations_median"],
            "window_evaluations_mean": _mean(r["methods"]["x"]["stats"].get("window_evaluations") for r in recs)}))
    return rows


def _plot_study(rows, param, engine, path: Path) -> bool:
    plt = _pyplot()
    if plt is None:
        return False
    rows = [r for r in rows if r.get("scenes")]
    if not rows:
        return False
    x = np.array([float(r["value"]) for r in rows])
    ncol = 4 if param in ("quorum_threshold", "iterations") else 3
    fig, axes = plt.subplots(1, ncol, figsize=(4.2 * ncol, 3.6))

    def arr(k, scale=1.0):
        return np.array([np.nan if r.get(k) is None else scale * r[k] for r in rows], float)

    axes[0].plot(x, arr("acc5"), "o-", label="acc5")
    axes[0].plot(x, 1 - arr("bad2"), "s--", label="1 - bad2")
    axes[0].set_ylabel("share of points")
    axes[0].legend(fontsize=8)
    ax = axes[1]
    ax.plot(x, arr("correct_points_on_obstacles_per_frame"), "o-", color="tab:green")
    ax.set_ylabel("correct points on obstacles / frame", color="tab:green")
    ax2 = ax.twinx()
    ax2.plot(x, arr("found_share", 100.0), "s--", color="tab:purple")
    ax2.set_ylabel("obstacles found (%)", color="tab:purple")
    axes[2].plot(x, arr("ms_median"), "o-", color="tab:blue")
    axes[2].set_ylabel("ms per frame (median)")
    if ncol == 4:
        axes[3].plot(x, arr("iterations_mean"), "o-", color="tab:red")
        axes[3].set_ylabel("rounds to convergence (mean)", color="tab:red")
        a3 = axes[3].twinx()
        a3.plot(x, arr("window_evaluations_mean", 1e-3), "s--", color="tab:gray")
        a3.set_ylabel("window evaluations (thousands)", color="tab:gray")
    for a in axes:
        a.set_xlabel(param)
        if (x > 0).any() and x.min() >= 0 and x.max() / x[x > 0].min() > 20:
            if x.min() > 0:
                a.set_xscale("log")
            else:
                a.set_xscale("symlog", linthresh=float(x[x > 0].min()))
        a.grid(alpha=0.3)
    fig.suptitle(f"{METHOD_NAMES.get(engine, engine)}: {param} sweep, {rows[0]['scenes']} scenes")
    fig.tight_layout()
    _save_fig(fig, path)
    plt.close(fig)
    return True


def run_study(root, *, param: str, values: Sequence | None = None, out_dir, engine: str = "bacteria",
              workers: int = 1, seed: int = 0, repeats: int = 3, config: LocatorConfig | None = None,
              fly_config=None, set_fields: dict | None = None, depth_range=(0.3, 3.0), limit: int | None = None,
              progress: bool = True, min_pixels: int = 3000) -> StudyReport:
    """Sweep one parameter of an engine over a folder of scenes; writes ``study_PARAM.{md,json,csv,png}``.

    Parameters
    ----------
    root : path
    param : {'agents', 'quorum_threshold', 'quorum_radius_m', 'window', 'iterations'}, keyword-only
        A :class:`LocatorConfig` field (for ``engine='flies'``, ``agents``, ``window`` and
        ``iterations`` are the population, window and generations).
    values : sequence, keyword-only
        Default :data:`DEFAULT_STUDY_VALUES`.
    out_dir : path, keyword-only
    engine : {'bacteria', 'scan', 'flies'}, keyword-only
    set_fields : dict, keyword-only
        Other :class:`LocatorConfig` fields fixed for the whole sweep (e.g. ``{"iterations": 30}``).
    workers, seed, repeats, config, fly_config, depth_range, limit, progress : keyword-only
        As in :func:`run_eval`.

    Returns
    -------
    StudyReport

    Raises
    ------
    KeyboardInterrupt
        After writing the study from the scenes done.
    """
    from .flies import FlyConfig

    if param not in STUDY_PARAMS:
        raise ValueError(f"param must be one of {', '.join(STUDY_PARAMS)}; got {param!r}")
    if engine not in ("bacteria", "scan", "flies"):
        raise ValueError(f"engine must be one of bacteria, scan, flies; got {engine!r}")
    vals = tuple(_parse_value(param, v) for v in (values if values is not None else DEFAULT_STUDY_VALUES[param]))
    if not vals:
        raise ValueError("values must not be empty")
    cfg = (config or LocatorConfig()).replace(**(set_fields or {}))
    fcfg = fly_config or FlyConfig()
    for v in vals:  # validate every value before any work
        if engine == "flies" and param in _FLY_STUDY_FIELDS:
            fcfg.replace(**{_FLY_STUDY_FIELDS[param]: v})
        else:
            cfg.replace(**{param: v})
    opts = _eval_options((engine,), seed, repeats, cfg, fcfg, depth_range, 256, 3000, 3, min_pixels, 0.10,
                         DEFAULT_DISTANCE_BINS_M)
    opts = replace(opts, keep_points=True)
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ValueError(f"workers must be a positive integer, got {workers!r}")
    paths = _scene_paths(root, limit)
    out = Path(out_dir)
    rdir = out / f"study_{param}"
    rdir.mkdir(parents=True, exist_ok=True)
    records: dict[int, dict] = {}
    skey = json.dumps([opts.key(), engine, param, [_value_key(v) for v in vals]])
    skey = hashlib.sha256(skey.encode()).hexdigest()[:16]
    tasks = []
    for i, p in enumerate(paths):
        f = rdir / f"{p.name}.json"
        rec = None
        try:
            rec = json.loads(f.read_text(encoding="utf-8"))
            if rec.get("study_key") != skey or "error" in rec:
                rec = None
        except (OSError, ValueError):
            rec = None
        if rec is not None:
            records[i] = rec
        else:
            tasks.append((str(p), i, engine, param, vals, _config_dict(cfg), fcfg.to_dict(), opts))
    bar = _Progress(len(paths), f"study {param}", progress)
    for _ in records:
        bar.step("(done before)")

    def on_result(task, rec):
        rec["study_key"] = skey
        records[task[1]] = rec
        atomic_write_text(rdir / f"{Path(task[0]).name}.json", _dumps(rec, indent=None))
        bar.step(rec.get("scene", ""))

    interrupted = False
    try:
        _run_tasks(_study_scene, tasks, workers=workers, on_result=on_result)
    except KeyboardInterrupt:
        interrupted = True
    finally:
        bar.close()
    recs = [records[i] for i in sorted(records)]
    rows = summarize_study(recs, vals)
    plot = f"study_{param}.png" if _plot_study(rows, param, engine, out / f"study_{param}.png") else None
    doc = {"format": "quorumstereo-study", "version": _REPORT_VERSION, "param": param, "engine": engine,
           "values": list(vals), "fixed": set_fields or {}, "seed": seed, "root": str(root),
           "n_scenes": len(paths), "n_done": len(_records_for_study(recs)), "interrupted": interrupted,
           "date": datetime.date.today().isoformat(), "machine": _machine(), "rows": rows, "plot": plot}
    atomic_write_text(out / f"study_{param}.json", _dumps(doc))
    atomic_write_text(out / f"study_{param}.csv", _study_csv(rows))
    atomic_write_text(out / f"study_{param}.md", _study_md(doc))
    rep = StudyReport(out_dir=out, param=param, engine=engine, values=list(vals), rows=rows, records=recs,
                      interrupted=interrupted, plot=plot)
    if interrupted:
        raise KeyboardInterrupt
    return rep


def _records_for_study(recs):
    return [r for r in recs if "error" not in r]


_STUDY_COLUMNS = ("value", "scenes", "acc5", "bad2", "median_accuracy_pct", "found_share", "phantoms",
                  "nearest_error_visible_median", "points_per_frame", "correct_points_on_obstacles_per_frame",
                  "ms_median", "iterations_mean", "window_evaluations_mean")


def _study_csv(rows) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(_STUDY_COLUMNS)
    for r in rows:
        w.writerow(["" if r.get(c) is None else (f"{r[c]:.6g}" if isinstance(r[c], float) else r[c])
                    for c in _STUDY_COLUMNS])
    return buf.getvalue()


def _study_table(rows, param) -> str:
    lines = [f"| {param} | acc5 | bad2 | median acc. (%) | obstacles found | phantoms | correct points on "
             "obstacles/frame | ms/frame | rounds | window evaluations |",
             "|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        if not r.get("scenes"):
            lines.append(f"| {_value_key(r['value'])} | - | - | - | - | - | - | - | - | - |")
            continue
        lines.append(f"| {_value_key(r['value'])} | {_f(r['acc5'], '.3f')} | {_f(r['bad2'], '.3f')} | "
                     f"{_f(r['median_accuracy_pct'], '.2f')} | {_f(r['found_share'], '.0f', pct=True)}% | "
                     f"{r['phantoms']} | {_f(r['correct_points_on_obstacles_per_frame'], '.1f')} | "
                     f"{_f(r['ms_median'], '.2f')} | {_f(r['iterations_mean'], '.1f')} | "
                     f"{_f(r['window_evaluations_mean'], '.0f')} |")
    return "\n".join(lines) + "\n"


def _study_md(doc) -> str:
    fixed = ", ".join(f"{k}={v}" for k, v in (doc["fixed"] or {}).items()) or "none"
    head = (f"# Study: {doc['param']} ({METHOD_NAMES.get(doc['engine'], doc['engine'])})\n\n"
            f"{doc['n_done']} of {doc['n_scenes']} scenes of `{doc['root']}`"
            + (" (**interrupted**)" if doc["interrupted"] else "")
            + f"; other fields fixed: {fixed}; seed {doc['seed']}; {doc['date']}, {doc['machine']}.\n\n")
    plot = f"\n![{doc['param']}]({doc['plot']})\n" if doc["plot"] else ""
    return head + _study_table(doc["rows"], doc["param"]) + plot


# ============================================================================ the paper's findings
@dataclass(frozen=True)
class Finding:
    """One of the paper's findings, tested: ``holds`` is True, False, or None (not tested)."""

    name: str
    claim: str
    holds: bool | None
    sentence: str
    plot: str | None = None


def _row_at(rows, v):
    for r in rows:
        if r["value"] == v:
            return r
    return None


def check_findings(studies: dict) -> list[Finding]:
    """Test the paper's three findings on study rows.

    Parameters
    ----------
    studies : dict
        ``param -> rows`` (:func:`summarize_study`), or ``param -> StudyReport``, for any of
        ``agents``, ``quorum_threshold``, ``window`` (and optionally the others, which enter the
        comparison of effect sizes).

    Returns
    -------
    list of Finding
        Population, quorum threshold, correlation window (in that order; those whose study is
        missing have ``holds=None``).

    Rules
    -----
    * *Population* holds when, from the least to the largest ``agents``, the correct points on
      obstacles per frame rise and the share of obstacles found does not fall, while the time
      per frame at most doubles ("without significantly influencing the computational cost").
    * *Quorum threshold* holds when the convergence (mean rounds, and window evaluations) at some
      ``T <= 100`` is at least 10 % shorter than at the largest ``T`` swept, and varies by less
      than 10 % among the values ``T >= 100``.
    * *Correlation window* holds when the window's spread of acc5 (max - min over the sweep) and
      of time (max / min) are both the largest among the parameters swept, and the largest
      window is more accurate and slower than the smallest.
    """
    rows = {k: (v.rows if isinstance(v, StudyReport) else v) for k, v in studies.items()}
    rows = {k: [r for r in v if r.get("scenes")] for k, v in rows.items()}
    out = []

    # population
    claim = ("A larger number of bacteria reconstructs larger portions of the obstacles without significantly "
             "influencing the computational cost (m from 10 to 1000).")
    r = rows.get("agents")
    if r and len(r) >= 2:
        lo, hi = min(r, key=lambda x: x["value"]), max(r, key=lambda x: x["value"])
        more = (lo["correct_points_on_obstacles_per_frame"] or 0) < (hi["correct_points_on_obstacles_per_frame"] or 0)
        found_ok = (hi["found_share"] or 0) >= (lo["found_share"] or 0)
        cost = (hi["ms_median"] / lo["ms_median"]) if lo["ms_median"] and hi["ms_median"] else None
        cheap = cost is not None and cost <= 2.0
        holds = bool(more and found_ok and cheap)
        part = "holds" if holds else ("holds for the reconstruction but not for the cost" if (more and found_ok)
                                      else "does not hold")
        s = (f"Population: {part}. From m = {lo['value']} to m = {hi['value']} the correct points on obstacles per "
             f"frame go from {_f(lo['correct_points_on_obstacles_per_frame'])} to "
             f"{_f(hi['correct_points_on_obstacles_per_frame'])} and the obstacles found from "
             f"{_f(lo['found_share'], '.0f', pct=True)} % to {_f(hi['found_share'], '.0f', pct=True)} %, while the "
             f"time per frame goes from {_f(lo['ms_median'], '.2f')} to {_f(hi['ms_median'], '.2f')} ms "
             f"(x{_f(cost, '.1f')} for x{hi['value'] / max(lo['value'], 1):g} bacteria; the rule: at most x2).")
        out.append(Finding("population", claim, holds, s, "study_agents.png"))
    else:
        out.append(Finding("population", claim, None, "Population: not tested (no agents study)."))

    # quorum threshold
    claim = ("The quorum threshold T reduces the convergence time when it does not exceed about 100; above this "
             "value it has no significant effect.")
    r = rows.get("quorum_threshold")
    if r and len(r) >= 2:
        top = max(r, key=lambda x: x["value"])
        below = [x for x in r if x["value"] <= 100]
        above = [x for x in r if x["value"] >= 100]

        def conv(x):
            return x["iterations_mean"], x["window_evaluations_mean"]

        best = min(below, key=lambda x: (x["window_evaluations_mean"] or math.inf)) if below else None
        shorter = False
        if best is not None and top["iterations_mean"] and top["window_evaluations_mean"]:
            shorter = ((best["window_evaluations_mean"] <= 0.9 * top["window_evaluations_mean"])
                       or (best["iterations_mean"] <= 0.9 * top["iterations_mean"]))
        ev_above = [x["window_evaluations_mean"] for x in above if x["window_evaluations_mean"]]
        flat = bool(ev_above) and (max(ev_above) <= 1.1 * min(ev_above))
        holds = bool(shorter and flat)
        it = ", ".join(f"T={x['value']}: {_f(x['iterations_mean'], '.1f')} rounds / "
                       f"{_f(x['window_evaluations_mean'] / 1e3 if x['window_evaluations_mean'] else None, '.0f')}k "
                       "evaluations" for x in r)
        verdict = "holds" if holds else ("does not hold" if not flat and not shorter else
                                         ("holds only in part: T above 100 changes little, but no T <= 100 "
                                          "converges 10 % faster" if flat else
                                          "holds only in part: a T <= 100 converges faster, but T above 100 "
                                          "still matters"))
        s = f"Quorum threshold: {verdict}. Convergence (mean over scenes): {it}."
        out.append(Finding("quorum_threshold", claim, holds, s, "study_quorum_threshold.png"))
    else:
        out.append(Finding("quorum_threshold", claim, None,
                           "Quorum threshold: not tested (no quorum_threshold study)."))

    # window
    claim = ("The size of the correlation window has the largest effect: large windows improve the location of the "
             "obstacle but considerably increase the computational cost.")
    r = rows.get("window")
    if r and len(r) >= 2:
        def spread(rs):
            a = [x["acc5"] for x in rs if x["acc5"] is not None]
            t = [x["ms_median"] for x in rs if x["ms_median"]]
            return ((max(a) - min(a)) if a else 0.0), ((max(t) / min(t)) if t else 1.0)

        eff = {k: spread(v) for k, v in rows.items() if len(v) >= 2}
        wa, wt = eff["window"]
        largest_acc = all(wa >= a for k, (a, _) in eff.items())
        largest_t = all(wt >= t for k, (_, t) in eff.items())
        lo, hi = min(r, key=lambda x: x["value"]), max(r, key=lambda x: x["value"])
        improves = _better(hi["acc5"], lo["acc5"], True)
        costlier = _better(hi["ms_median"], lo["ms_median"], True)
        holds = bool(largest_acc and largest_t and improves and costlier)
        others = "; ".join(f"{k}: {a:.3f} and x{t:.1f}" for k, (a, t) in eff.items() if k != "window")
        s = (f"Correlation window: {'holds' if holds else 'does not hold'}"
             + ("" if holds else " in full") + f". From {lo['value']} to {hi['value']} px, acc5 goes from "
             f"{_f(lo['acc5'], '.3f')} to {_f(hi['acc5'], '.3f')}, obstacles found from "
             f"{_f(lo['found_share'], '.0f', pct=True)} % to {_f(hi['found_share'], '.0f', pct=True)} % and the time "
             f"from {_f(lo['ms_median'], '.2f')} to {_f(hi['ms_median'], '.2f')} ms; its spread of acc5 "
             f"({wa:.3f}) is {'the' if largest_acc else 'not the'} largest and its spread of time (x{wt:.1f}) "
             f"{'the' if largest_t else 'not the'} largest of the sweeps (others: {others or 'none'}).")
        out.append(Finding("window", claim, holds, s, "study_window.png"))
    else:
        out.append(Finding("window", claim, None, "Correlation window: not tested (no window study)."))
    return out




# ============================================================================ the README's scene set
_RENDER_KEY = "render_key.txt"


def _digest(obj) -> str:
    return hashlib.sha256(json.dumps(_json_ready(obj), sort_keys=True).encode()).hexdigest()[:16]


_SOURCE_DIGESTS: dict = {}


def _source_digest(names=None) -> str:
    """Digest of the package's source files (``names``, or all): results made by other code are not reused."""
    key = tuple(names) if names else None
    if key not in _SOURCE_DIGESTS:
        here = Path(__file__).resolve().parent
        files = [here / n for n in names] if names else sorted(here.glob("*.py"))
        h = hashlib.sha256()
        for f in files:
            try:
                h.update(f.name.encode() + b"\0" + f.read_bytes())
            except OSError:
                pass
        _SOURCE_DIGESTS[key] = h.hexdigest()[:12]
    return _SOURCE_DIGESTS[key]


def _render_one(out: str, index: int, preset: str, seed: int, rig: StereoRig, kinds, z_range, n_obstacles,
                keep_depth: bool = True) -> str:
    from .synth import preset_effects, random_scene, render_pair, scene_seed, write_scene

    name = f"{preset}_{index:03d}"
    d = Path(out) / name
    key = _digest([index, preset, seed, rig.to_dict(), list(kinds), list(z_range), list(n_obstacles),
                   bool(keep_depth), _source_digest(("synth.py", "rig.py", "pfm.py"))])
    try:
        if (d / "scene.json").is_file() and (d / _RENDER_KEY).read_text(encoding="utf-8").strip() == key:
            return name
    except OSError:
        pass
    s = scene_seed(seed, index)
    rng = np.random.default_rng(s)
    scene = replace(random_scene(rng, rig, kinds=kinds, z_range_m=z_range, n_obstacles=n_obstacles), name=name)
    el, er = preset_effects(preset, rng=rng)
    pair = render_pair(scene, rig, effects_left=el, effects_right=er, preset=preset, seed=s)
    write_scene(d, pair, name=name)
    if not keep_depth:
        (d / "depth0GT.pfm").unlink(missing_ok=True)  # eval does not need it: a third of the folder
    atomic_write_text(d / _RENDER_KEY, key + "\n")
    return name


def render_scene_set(out_dir, *, n_day: int = 30, n_night: int = 30, seed: int = 1, rig: StereoRig | None = None,
                     kinds=("box",), z_range_m=(0.3, 3.0), n_obstacles=(1, 3), workers: int = 1,
                     progress: bool = True, keep_depth: bool = True) -> list[Path]:
    """Render the README's scene set: ``n_day`` then ``n_night`` random rooms of boxes.

    Scene ``i`` (``day_000`` ... then ``night_030`` ...) is :func:`quorumstereo.synth.random_scene`
    seeded ``scene_seed(seed, i)`` with obstacles of ``kinds`` whose nearest distance lies in
    ``z_range_m``, the preset's camera effects and lighting; a scene already in ``out_dir`` is
    kept when its ``render_key.txt`` says it was made with these parameters by the current renderer.
    ``keep_depth=False`` drops ``depth0GT.pfm`` (which :func:`run_eval` does not use) to save space.

    Returns
    -------
    list of Path
        The scene folders, in order.
    """
    from .rig import StereoRig as _Rig

    rig = rig or _Rig.seed()
    if rig.mount_height_m is None:
        raise ValueError("render_scene_set needs a rig with a mount height")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    tasks = [(str(out), i, "day" if i < n_day else "night", int(seed), rig, tuple(kinds), tuple(z_range_m),
              tuple(n_obstacles), bool(keep_depth)) for i in range(n_day + n_night)]
    bar = _Progress(len(tasks), "render", progress)
    try:
        _run_tasks(_render_one, tasks, workers=workers, on_result=lambda t, r: bar.step(r))
    finally:
        bar.close()
    manifest = {"format": "quorumstereo-synth-set", "version": 1, "n_day": n_day, "n_night": n_night, "seed": seed,
                "kinds": list(kinds), "z_range_m": list(z_range_m), "n_obstacles": list(n_obstacles),
                "rig": rig.to_dict()}
    atomic_write_text(out / "render.json", _dumps(manifest))
    return [out / f"{t[2]}_{t[1]:03d}" for t in tasks]


_README_START = "<!-- how-good:start -->"
_README_END = "<!-- how-good:end -->"


def update_readme_section(readme_path, text: str) -> bool:
    """Replace what lies between ``<!-- how-good:start -->`` and ``<!-- how-good:end -->`` in a README.

    Returns ``False`` (and changes nothing) when the markers are not both there.
    """
    p = Path(readme_path)
    try:
        src = p.read_text(encoding="utf-8")
    except OSError:
        return False
    a, b = src.find(_README_START), src.find(_README_END)
    if a < 0 or b < a:
        return False
    new = src[: a + len(_README_START)] + "\n" + text.rstrip() + "\n" + src[b:]
    if new != src:
        atomic_write_text(p, new)
    return True


def write_how_good(out_md="docs/how-good.md", *, cache_dir=None, n_day: int = 30, n_night: int = 30, seed: int = 1,
                   workers: int = 2, repeats: int = 3, study_scenes: int = 20, readme=None,
                   progress: bool = True) -> dict:
    """Render the README's 60 scenes, evaluate every method, test the findings, write ``docs/how-good.md``.

    Parameters
    ----------
    out_md : path
        The Markdown page; its plots go to ``<stem>/`` beside it (``docs/how-good/``), with
        ``summary.json`` (every aggregate number).
    cache_dir : path, keyword-only
        Where the scenes and the full eval and study reports go (default
        ``$XDG_CACHE_HOME/quorumstereo/how-good-seed<seed>``, about 450 MB); kept, so a second run
        (or one after ``Ctrl-C``) reuses what is done with the same code.
    n_day, n_night, seed : keyword-only
        The scene set (:func:`render_scene_set`: rooms of 1 to 3 boxes at 0.3 to 3 m).
    workers, repeats : keyword-only
    study_scenes : int, keyword-only
        Scenes of each study (the first half day, half night); 0 skips the studies.
    readme : path, keyword-only
        Also replace the README's section between ``<!-- how-good:start -->`` and
        ``<!-- how-good:end -->`` with the short version (always written to
        ``<stem>/readme-section.md``), when the markers are there.

    Returns
    -------
    dict
        ``summary``, ``targets``, ``findings`` (dicts), ``seconds``, ``paths``.
    """
    t0 = time.perf_counter()
    out_md = Path(out_md)
    if cache_dir is None:
        base = Path(os.environ.get("XDG_CACHE_HOME") or (Path.home() / ".cache"))
        cache_dir = base / "quorumstereo" / f"how-good-seed{seed}"
    cache = Path(cache_dir)
    scenes_dir = cache / "scenes"
    paths = render_scene_set(scenes_dir, n_day=n_day, n_night=n_night, seed=seed, workers=workers, progress=progress,
                             keep_depth=False)
    rep = run_eval(scenes_dir, out_dir=cache / "eval", workers=workers, seed=seed, repeats=repeats, progress=progress,
                   title="How good is it: every method on the README's scene set")
    # the paper's Figure 4: its own set, every obstacle at 0.3 to 2 m (times are not used: one run)
    f4_dir = cache / "figure4-scenes"
    render_scene_set(f4_dir, n_day=n_day, n_night=n_night, seed=seed + 1, z_range_m=(0.3, 2.0), workers=workers,
                     progress=progress, keep_depth=False)
    rep4 = run_eval(f4_dir, out_dir=cache / "figure4-eval", workers=workers, seed=seed, repeats=1, progress=progress,
                    title="The paper's Figure 4: obstacles at 0.3 to 2 m")
    figs = out_md.parent / out_md.stem
    figs.mkdir(parents=True, exist_ok=True)
    studies = {}
    if study_scenes > 0:
        sub = cache / "study-scenes"
        sub.mkdir(parents=True, exist_ok=True)
        half = study_scenes // 2
        chosen = [p for p in paths if p.name.startswith("day")][:study_scenes - half] + \
                 [p for p in paths if p.name.startswith("night")][:half]
        for p in chosen:
            link = sub / p.name
            if not link.exists():
                os.symlink(p.resolve(), link, target_is_directory=True)
        specs = [("agents", DEFAULT_STUDY_VALUES["agents"], None),
                 ("quorum_threshold", DEFAULT_STUDY_VALUES["quorum_threshold"], {"iterations": 30}),
                 ("window", DEFAULT_STUDY_VALUES["window"], None)]
        for param, vals, fixed in specs:
            studies[param] = run_study(sub, param=param, values=vals, out_dir=cache / "studies", workers=workers,
                                       seed=seed, repeats=repeats, set_fields=fixed, progress=progress)
    findings = check_findings(studies) if studies else []
    plots = {}
    f4 = cache / "figure4-eval" / "figure4.png"
    if f4.is_file():
        atomic_write_bytes(figs / "figure4.png", f4.read_bytes())
        plots["figure4.png"] = f"{figs.name}/figure4.png"
    for name in ("accuracy_by_distance.png", "obstacles_and_time.png"):
        src = cache / "eval" / name
        if src.is_file():
            atomic_write_bytes(figs / name, src.read_bytes())
            plots[name] = f"{figs.name}/{name}"
    for param, st in studies.items():
        if st.plot:
            atomic_write_bytes(figs / st.plot, (cache / "studies" / st.plot).read_bytes())
            plots[st.plot] = f"{figs.name}/{st.plot}"
    seconds = time.perf_counter() - t0
    doc = {"summary": rep.summary, "by_preset": rep.by_preset, "targets": rep.targets,
           "findings": [asdict(f) for f in findings],
           "studies": {k: {"rows": v.rows, "fixed": ({"iterations": 30} if k == "quorum_threshold" else {})}
                       for k, v in studies.items()},
           "figure4": _figure4_brief(rep4.records), "figure4_summary": rep4.summary, "seconds": seconds,
           "date": datetime.date.today().isoformat(),
           "machine": _machine(), "n_day": n_day, "n_night": n_night, "seed": seed, "workers": workers,
           "repeats": repeats}
    atomic_write_text(figs / "summary.json", _dumps(doc))
    md = _how_good_md(doc, rep, findings, studies, plots, out_md, seed, n_day, n_night, workers)
    atomic_write_text(out_md, md)
    section = _how_good_readme(doc, rep, findings, out_md)
    atomic_write_text(figs / "readme-section.md", section + "\n")
    if readme is not None and not update_readme_section(readme, section):
        print(f"quorumstereo: {readme} has no {_README_START} ... {_README_END} markers; its section is in "
              f"{figs / 'readme-section.md'}", file=sys.stderr)
    return {"summary": rep.summary, "targets": rep.targets, "findings": [asdict(f) for f in findings],
            "seconds": seconds, "paths": {"markdown": str(out_md), "figures": str(figs), "cache": str(cache)}}


def _figure4_brief(records) -> dict:
    d = figure4_data(records)
    out = {"scenes": d["scenes"], "tests": d["tests"], "truths": d["truths"], "points": d["points"]}
    def brief(pairs):
        a = [x[1] for x in pairs]
        return {"n": len(a), "median_accuracy_pct": _median(a),
                "share_at_least_95": float(np.mean(np.array(a) >= 95.0)) if a else None}

    allp = []
    for pr, pts in d["obstacles"].items():
        out.setdefault("obstacles", {})[pr] = brief(pts)
        allp += pts
    out["near"] = brief([x for x in allp if x[0] < 0.8])     # the paper: very high errors below 0.8 m
    out["far"] = brief([x for x in allp if x[0] >= 0.8])     # the paper: 95 % between 0.8 and 2 m
    return out


def _target_sentences(targets) -> list[str]:
    missed = [t for t in targets if t["met"] is False]
    lost = [t for t in targets if t["beats_peers"] is False and not t.get("ties_peers")]
    tied = [t for t in targets if t.get("ties_peers")]
    out = []
    if not missed:
        out.append("Every numeric target is met.")
    else:
        parts = []
        for t in missed:
            pct = t["target"].startswith(("acc5", "bad2", "obstacles found", "median nearest"))
            by = f"{abs(100 * t['margin']):.1f} points" if pct else f"{abs(t['margin']):.2f}"
            parts.append(f"{t['target']} (missed by {by})")
        out.append("Missed: " + "; ".join(parts) + ".")
    if lost:
        out.append("Not better than every peer on: " + "; ".join(
            f"{t['target']} ({METHOD_NAMES.get(t['best_peer'], t['best_peer'])} is at least as good)"
            for t in lost) + ".")
    else:
        out.append("Better than the Fly Algorithm and both OpenCV matchers on every column"
                   + (" (tied on " + ", ".join(t["target"] for t in tied) + ")" if tied else "") + ".")
    return out


def _how_good_md(doc, rep, findings, studies, plots, out_md, seed, n_day, n_night, workers) -> str:
    s = rep.summary
    lines = ["# How good is it", "",
             f"Generated by `quorumstereo eval --how-good` ({doc['date']}, {doc['machine']}; {doc['seconds']:.0f} s "
             f"with {workers} workers). Do not edit by hand.", "",
             f"**Scenes**: {n_day} day and {n_night} night rooms rendered by `quorumstereo.synth` for the paper's rig "
             "(800x600, 0.28 m baseline, 0.5 m above the floor, 60 degree field of view), each with 1 to 3 boxes "
             "whose nearest face is 0.3 to 3 m away, random photographic, noise, weak, plain, striped or checkered "
             "textures, per-camera gain, offset, white balance, noise, blur and vignetting (night: dimmer and noisier "
             f"under a headlight), seed {seed}. Every method searches 0.3 to 3 m in the paper's 3 m x 2 m box; times "
             f"are single-threaded medians of {doc['repeats']} runs from the colour pair to the obstacles.", "",
             format_summary_markdown(s, details=True),
             "Accuracy columns: median of `100 (1 - |z - z_true| / z_true)` over the points whose true depth lies in "
             "the bin (the paper's measure). Obstacles found: boxes covering at least 3000 px seen by both cameras "
             "with 3 or more located points on them in a located obstacle; nearest error: median relative error of "
             "its nearest distance against the nearest visible depth; phantoms: located obstacles where there is "
             "no obstacle (in brackets: on the floor). BM time / time above 1 is faster than StereoBM.", ""]
    note = _dense_range_note(s)
    if note:
        lines += [note + " The Fly Algorithm and the bacteria search the whole 0.3 to 3 m range.", ""]
    for p, sp in rep.by_preset.items():
        lines += [f"### {p} ({sp['scenes']} scenes)", "", format_summary_markdown(sp, details=False)]
    if rep.targets:
        lines += ["## Targets", "", _targets_md(rep.targets)] + _target_sentences(rep.targets) + [""]
        by_tex = {m: ms.get("found_by_texture") for m, ms in s["methods"].items() if ms.get("found_by_texture")}
        if by_tex:
            kinds = sorted({k for ft in by_tex.values() for k in ft})
            lines += ["Obstacles found, by texture of the box (a plain box shows no texture but its edges and the "
                      "crease between its faces):", "",
                      "| method | " + " | ".join(kinds) + " |", "|---|" + "---:|" * len(kinds)]
            for m, ft in by_tex.items():
                cells = [f"{ft[k]['found']}/{ft[k]['eligible']}" if k in ft else "-" for k in kinds]
                lines.append(f"| {METHOD_NAMES.get(m, m)} | " + " | ".join(cells) + " |")
            lines.append("")
    f4 = doc["figure4"]
    lines += ["## The paper's Figure 4", ""]
    if "figure4.png" in plots:
        lines += [f"![Figure 4]({plots['figure4.png']})", ""]
    ob = f4.get("obstacles") or {}
    brief = "; ".join(f"{pr}: {v['n']} obstacles, median accuracy {_f(v['median_accuracy_pct'], '.1f')} %, "
                      f"{_f(v['share_at_least_95'], '.0f', pct=True)} % of them at 95 % or better"
                      for pr, v in sorted(ob.items()))
    n_truth = sum((f4.get("truths") or {}).values())
    near, far = f4.get("near") or {}, f4.get("far") or {}
    holds = far.get("median_accuracy_pct") is not None and far["median_accuracy_pct"] >= PAPER_ACCURACY_PCT
    lines += [f"A set of its own: {n_day} day and {n_night} night rooms (seed {seed + 1}) of 1 to 3 boxes whose "
              f"nearest face is 0.3 to 2 m away, as in the paper's laboratory tests; {f4['tests']} scenes with "
              f"{n_truth} boxes covering 3000 px or more, of which the bacteria found "
              f"{sum(v['n'] for v in ob.values())} ({brief}). The "
              "paper reports at least 95 % between 0.8 and 2 m and very high errors below 0.8 m. For us the "
              f"nearest distance of a found box is {_f(far.get('median_accuracy_pct'), '.1f')} % accurate "
              f"(median; {_f(far.get('share_at_least_95'), '.0f', pct=True)} % of boxes at 95 % or better) at "
              f"0.8 to 2 m and {_f(near.get('median_accuracy_pct'), '.1f')} % "
              f"({_f(near.get('share_at_least_95'), '.0f', pct=True)} %) below 0.8 m: the 95 % line "
              + ("holds, and the short range is not worse." if holds and (near.get("median_accuracy_pct") or 0) >= 95
                 else ("holds at 0.8 to 2 m." if holds else "does not hold.")), ""]
    f4s = doc.get("figure4_summary")
    if f4s:
        lines += ["Every method on the Figure 4 set:", "", format_summary_markdown(f4s, details=False)]
    lines += ["## The paper's findings, tested", ""]
    for f in findings:
        lines += [f"- *{f.claim}* **{f.sentence}**"]
        if f.plot and f.plot in plots:
            lines += ["", f"  ![{f.name}]({plots[f.plot]})"]
        lines += [""]
    for k, st in studies.items():
        fixed = " (iterations up to 30, so the stopping rule decides)" if k == "quorum_threshold" else ""
        lines += [f"### {k} sweep{fixed}", "", _study_table(st.rows, k)]
    lines += ["## Other plots", ""]
    for name in ("accuracy_by_distance.png", "obstacles_and_time.png"):
        if name in plots:
            lines += [f"![{name}]({plots[name]})", ""]
    lines += [f"Every number is in [`{Path(out_md.stem) / 'summary.json'}`]({out_md.stem}/summary.json); the full "
              "per-scene report (`results.csv`, `results.json`, `scenes/`) is written to the cache folder.", ""]
    return "\n".join(lines)


def _how_good_readme(doc, rep, findings, out_md) -> str:
    s = rep.summary
    lines = [format_summary_markdown(s, details=False), ""]
    lines += _target_sentences(rep.targets) + [""]
    for f in findings:
        lines.append(f"- {f.sentence}")
    lines += ["", f"Details, plots and the Figure 4 reproduction: [{out_md.as_posix()}]({out_md.as_posix()}) "
              "(regenerate with `quorumstereo eval --how-good`)."]
    return "\n".join(lines)


# ============================================================================ commands
def command_eval(root: str | None = None, *, engines: Sequence[str] | None = None, out: str | None = None,
                 workers: int = 1, seed: int | None = None, repeats: int = 3, config: LocatorConfig | None = None,
                 depth_range=None, limit: int | None = None, progress: bool = True, resume: bool = True,
                 how_good: bool = False, how_good_md: str = "docs/how-good.md", cache_dir: str | None = None,
                 readme: str | None = None, dense_samples: int = 3000, dense_max_disparities: int = 256) -> int:
    """``quorumstereo eval``: score a folder of scenes (or, ``how_good``, regenerate ``docs/how-good.md``).

    Returns 0, or 130 when interrupted (the report then holds the scenes done).
    """
    try:
        if how_good:
            res = write_how_good(how_good_md, cache_dir=cache_dir, seed=1 if seed is None else seed, workers=workers,
                                 repeats=repeats, readme=readme, progress=progress)
            print(f"wrote {res['paths']['markdown']} and {res['paths']['figures']}/ in {res['seconds']:.0f} s "
                  f"(scenes and full reports in {res['paths']['cache']})")
            return 0
        if root is None:
            raise ValueError("eval needs a folder of scenes (or --how-good)")
        out = out or str(Path(root).resolve().parent / (Path(root).resolve().name + "-eval"))
        rep = run_eval(root, out_dir=out, methods=tuple(engines or METHODS), workers=workers,
                       seed=0 if seed is None else seed,
                       repeats=repeats, config=config, depth_range=tuple(depth_range or (0.3, 3.0)), limit=limit,
                       progress=progress, resume=resume, dense_samples=dense_samples,
                       dense_max_disparities=dense_max_disparities)
    except KeyboardInterrupt:
        print("quorumstereo: interrupted; the report holds the scenes done (run again to finish)", file=sys.stderr)
        return 130
    print(format_summary_markdown(rep.summary, details=False))
    n_ok = len(_records_for(rep.records))
    print(f"{n_ok} of {rep.n_scenes} scenes; report in {rep.out_dir}"
          + (f"; {len(rep.failed)} failed (see summary.md)" if rep.failed else ""))
    return 0


def command_study(root: str, *, param: str, values: Sequence | None = None, engine: str = "bacteria",
                  out: str | None = None, workers: int = 1, seed: int = 0, repeats: int = 3,
                  config: LocatorConfig | None = None, set_fields: dict | None = None, limit: int | None = None,
                  progress: bool = True) -> int:
    """``quorumstereo study``: sweep one parameter; returns 0, or 130 when interrupted."""
    out = out or str(Path(root).resolve().parent / (Path(root).resolve().name + "-study"))
    try:
        rep = run_study(root, param=param, values=values, out_dir=out, engine=engine, workers=workers, seed=seed,
                        repeats=repeats, config=config, set_fields=set_fields, limit=limit, progress=progress)
    except KeyboardInterrupt:
        print("quorumstereo: interrupted; the study holds the scenes done", file=sys.stderr)
        return 130
    print(_study_table(rep.rows, param))
    print(f"report: {Path(out) / ('study_' + param + '.md')}")
    return 0


def parse_set_fields(items: Sequence[str]) -> dict:
    """``["iterations=30", "quorum_radius_m=0.2"]`` -> LocatorConfig changes (validated by name)."""
    from dataclasses import fields as dc_fields

    known = {f.name: f for f in dc_fields(LocatorConfig)}
    out = {}
    for it in items or ():
        if "=" not in it:
            raise ValueError(f"--set takes FIELD=VALUE, got {it!r}")
        k, v = it.split("=", 1)
        k = k.strip().replace("-", "_")
        if k not in known:
            raise ValueError(f"unknown LocatorConfig field {k!r}")
        default = getattr(LocatorConfig(), k)
        if isinstance(default, bool):
            out[k] = v.strip().lower() in ("1", "true", "yes", "on")
        elif isinstance(default, int):
            out[k] = int(v)
        elif isinstance(default, float):
            out[k] = float(v)
        else:
            out[k] = v
    LocatorConfig().replace(**out)
    return out
