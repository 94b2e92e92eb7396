"""Benchmark: quorumstereo's engines against OpenCV's block matchers, on the same pairs, in one run.

For each Middlebury-style scene the benchmark runs, single-threaded and in the same process,
interleaving the methods repetition by repetition so that a noisy shared machine affects
them alike:

* ``bacteria``: :func:`quorumstereo.locate` with the default configuration;
* ``scan``: the sparse exhaustive scan engine, same population;
* ``scan@equal-time``: the scan engine with as many pixels as it can scan in the bacteria
  engine's time (measured on the scene first), the comparison at equal cost;
* ``StereoBM``: OpenCV block matching, 15x15 block, ``numDisparities`` the scene's ``ndisp``
  rounded up to a multiple of 16 (256 on the paper's rig);
* ``StereoSGBM``: OpenCV semi-global matching, 5x5 block, same range.

Every method is timed from the colour pair to its result (the grey conversion is included for
all). Reported per scene and in median: ms per frame, the ratio of StereoBM's time to the
method's, points reported (valid pixels for the dense matchers), ``acc5``, ``bad2`` and the
share of an 8x8 grid of the image holding a correct point (see :mod:`quorumstereo.evaluation`).
"""

from __future__ import annotations

import json
import math
import platform
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from .config import LocatorConfig
from .datasets import Scene
from .evaluation import score_disparity_map, score_points
from .locator import Locator

__all__ = ["BenchRow", "bench_scene", "run_bench", "format_markdown", "METHODS"]

METHODS = ("bacteria", "scan", "scan@equal-time", "StereoBM", "StereoSGBM")


@dataclass(frozen=True)
class BenchRow:
    scene: str
    method: str
    ms: float
    ratio_to_bm: float
    points: int
    acc5: float | None
    bad2: float | None
    coverage: float
    size: str

    def to_dict(self) -> dict:
        d = dict(self.__dict__)
        for k, v in d.items():
            if isinstance(v, float) and not math.isfinite(v):
                d[k] = None
        return d


def _bm_disparities(rig) -> int:
    hi = rig.disparity_range_px[1] if rig.disparity_range_px is not None else 256
    return int(max(16, math.ceil(hi / 16.0) * 16))


def timing_order(methods, k: int) -> list:
    """The methods in the order of timing round ``k``: row ``k`` of a Williams design.

    A method timed right after a heavy one runs slower (measured on Motorcycle: ``locate``
    takes 1.4 ms after nothing, 1.55 ms after the scan, 1.7 ms after StereoBM and 2.1 ms after
    StereoSGBM, whose long vectorised run leaves the core slower and the caches cold). In a
    Williams design (a balanced Latin square: ``n`` rows for ``n`` methods, ``2n`` if ``n`` is
    odd) every method follows every other one equally often, so none always takes the place
    after the heaviest one, as a fixed order or a mere rotation of it would.
    """
    order = list(methods)
    n = len(order)
    if n < 2:
        return order
    first = [0]
    lo, hi = 1, n - 1
    while len(first) < n:
        first.append(lo)
        lo += 1
        if len(first) < n:
            first.append(hi)
            hi -= 1
    rows = [[(f + r) % n for f in first] for r in range(n)]
    if n % 2:
        rows += [row[::-1] for row in rows]
    return [order[i] for i in rows[k % len(rows)]]


def _median_ms(samples: list[float]) -> float:
    return float(np.median(samples)) * 1e3


def bench_scene(scene: Scene, *, repeats: int = 10, config: LocatorConfig | None = None,
                methods=METHODS) -> list[BenchRow]:
    """Benchmark the methods on one scene; returns one row per method."""
    unknown = set(methods) - set(METHODS)
    if unknown:
        raise ValueError(f"unknown methods {sorted(unknown)}; choose from {', '.join(METHODS)}")
    if repeats < 1:
        raise ValueError(f"repeats must be >= 1, got {repeats}")
    cv2.setNumThreads(1)
    cfg = config or LocatorConfig()
    rig = scene.rig
    left, right = scene.left, scene.right
    gt = scene.disparity_gt
    ndisp = _bm_disparities(rig)
    bm = cv2.StereoBM_create(numDisparities=ndisp, blockSize=15)
    sgbm = cv2.StereoSGBM_create(minDisparity=0, numDisparities=ndisp, blockSize=5,
                                 P1=8 * 25, P2=32 * 25, uniquenessRatio=10, speckleWindowSize=100,
                                 speckleRange=2, disp12MaxDiff=1)

    def grey(img):
        return cv2.cvtColor(img, cv2.COLOR_BGR2GRAY) if img.ndim == 3 else img

    def run_dense(matcher):
        gl, gr = grey(left), grey(right)
        return matcher.compute(gl, gr).astype(np.float32) / 16.0

    loc_b = Locator(rig, cfg.replace(engine="bacteria"))
    loc_s = Locator(rig, cfg.replace(engine="scan"))
    # warm up (compilation, caches) and size the equal-time scan
    loc_b.locate(left, right)
    loc_s.locate(left, right)
    tb, ts = [], []
    for _ in range(3):
        t = time.perf_counter()
        loc_b.locate(left, right)
        tb.append(time.perf_counter() - t)
        t = time.perf_counter()
        loc_s.locate(left, right)
        ts.append(time.perf_counter() - t)
    eq_agents = int(np.clip(round(cfg.agents * np.median(tb) / max(np.median(ts), 1e-9)), 10, 100_000))
    loc_e = Locator(rig, cfg.replace(engine="scan", agents=eq_agents))
    loc_e.locate(left, right)
    runners = {
        "bacteria": lambda: loc_b.locate(left, right),
        "scan": lambda: loc_s.locate(left, right),
        "scan@equal-time": lambda: loc_e.locate(left, right),
        "StereoBM": lambda: run_dense(bm),
        "StereoSGBM": lambda: run_dense(sgbm),
    }
    times = {m: [] for m in methods}
    last = {}
    for k in range(repeats):
        for m in timing_order(methods, k):
            t = time.perf_counter()
            last[m] = runners[m]()
            times[m].append(time.perf_counter() - t)
    bm_ms = _median_ms(times["StereoBM"]) if "StereoBM" in methods else _median_ms(
        [_time_once(lambda: run_dense(bm)) for _ in range(repeats)])
    rows = []
    size = f"{rig.width}x{rig.height}"
    for m in methods:
        out = last[m]
        if m in ("StereoBM", "StereoSGBM"):
            sc = score_disparity_map(out, gt, rig, min_disparity_px=0.0)
        else:
            sc = score_points(out.uv, out.disparity, gt, rig)
        ms = _median_ms(times[m])
        name = m if m != "scan@equal-time" else f"scan@equal-time ({eq_agents} px)"
        rows.append(BenchRow(scene=scene.name, method=name, ms=ms, ratio_to_bm=bm_ms / ms if ms > 0 else math.nan,
                             points=int(sc.n_points), acc5=sc.acc5, bad2=sc.bad2, coverage=float(sc.coverage),
                             size=size))
    return rows


def _time_once(fn) -> float:
    t = time.perf_counter()
    fn()
    return time.perf_counter() - t


def _method_key(name: str) -> str:
    return "scan@equal-time" if name.startswith("scan@equal-time") else name


def summarize(rows: list[BenchRow]) -> list[dict]:
    """Median (and mean, for the accuracy figures) over scenes, per method."""
    out = []
    for m in METHODS:
        rs = [r for r in rows if _method_key(r.method) == m]
        if not rs:
            continue

        def vals(attr):
            return [getattr(r, attr) for r in rs if getattr(r, attr) is not None]

        out.append({
            "method": m, "scenes": len(rs),
            "ms_median": float(np.median(vals("ms"))),
            "ratio_to_bm_median": float(np.median(vals("ratio_to_bm"))),
            "points_median": float(np.median(vals("points"))),
            "acc5_mean": float(np.mean(vals("acc5"))) if vals("acc5") else None,
            "acc5_min": float(np.min(vals("acc5"))) if vals("acc5") else None,
            "bad2_mean": float(np.mean(vals("bad2"))) if vals("bad2") else None,
            "coverage_mean": float(np.mean(vals("coverage"))),
        })
    return out


def _f(x, fmt):
    return "-" if x is None or (isinstance(x, float) and not math.isfinite(x)) else format(x, fmt)


def format_markdown(rows: list[BenchRow], summary: list[dict], *, header: str = "") -> str:
    """The benchmark as Markdown tables (per scene, then the summary)."""
    lines = []
    if header:
        lines += [header, ""]
    lines += ["| scene | method | ms/frame | BM time / time | points | acc5 | bad2 | grid coverage |",
              "|---|---|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        lines.append(f"| {r.scene} | {r.method} | {_f(r.ms, '.2f')} | {_f(r.ratio_to_bm, '.1f')} | {r.points} | "
                     f"{_f(r.acc5, '.3f')} | {_f(r.bad2, '.3f')} | {_f(r.coverage, '.2f')} |")
    lines += ["", "| method | scenes | median ms | median BM/time | median points | mean acc5 | min acc5 | "
              "mean bad2 | mean coverage |", "|---|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for s in summary:
        lines.append(f"| {s['method']} | {s['scenes']} | {_f(s['ms_median'], '.2f')} | "
                     f"{_f(s['ratio_to_bm_median'], '.1f')} | {_f(s['points_median'], '.0f')} | "
                     f"{_f(s['acc5_mean'], '.3f')} | {_f(s['acc5_min'], '.3f')} | {_f(s['bad2_mean'], '.3f')} | "
                     f"{_f(s['coverage_mean'], '.2f')} |")
    return "\n".join(lines) + "\n"


def machine_description() -> str:
    import numba

    return (f"{platform.machine()} {platform.processor() or ''} {_cpu_name()}, "
            f"Python {platform.python_version()}, numpy {np.__version__}, numba {numba.__version__}, "
            f"OpenCV {cv2.__version__}").replace("  ", " ")


def _cpu_name() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return ""


def benchmark_scene(*, box_z_m: float = 1.5, seed: int = 7) -> Scene:
    """A rendered 800x600 scene of the paper's rig: a textured box before a wall, on a floor.

    The rig (:meth:`StereoRig.seed`) has no disparity range, so StereoBM runs with 256
    disparities and the bacteria search 0.3 to 3 m.
    """
    from .rig import StereoRig
    from .synth import box_scene, render_pair

    rig = StereoRig.seed()
    pair = render_pair(box_scene(rig, box_z_m=box_z_m, box_x_m=0.1), rig, preset="day", seed=seed)
    gt = np.where(np.isfinite(pair.disparity_px), pair.disparity_px, np.nan)
    return Scene(name=f"paper rig, rendered box at {box_z_m:g} m", path=Path("."), left=pair.left,
                 right=pair.right, rig=rig, disparity_gt=gt, mask_nocc=None, extras=None)


def run_bench(scenes: list[Scene], *, repeats: int = 10, config: LocatorConfig | None = None,
              progress=None) -> tuple[list[BenchRow], list[dict]]:
    """Benchmark every scene; returns the rows and the per-method summary."""
    rows = []
    for k, sc in enumerate(scenes):
        rows += bench_scene(sc, repeats=repeats, config=config)
        if progress is not None:
            progress(k + 1, len(scenes), sc.name)
    return rows, summarize(rows)


def write_outputs(rows, summary, *, json_path=None, markdown_path=None, header: str = "") -> None:
    from .rig import atomic_write_text

    if json_path:
        doc = {"header": header, "rows": [r.to_dict() for r in rows], "summary": summary}
        atomic_write_text(json_path, json.dumps(doc, indent=2, allow_nan=False) + "\n")
    if markdown_path:
        atomic_write_text(markdown_path, format_markdown(rows, summary, header=header))
