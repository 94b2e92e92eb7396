"""The ``quorumstereo`` command line.

``main()`` parses the arguments, then calls a typed ``command_*(...) -> int`` function; heavy
modules are imported inside the commands. Bad input (unreadable or mismatched images, a broken
calibration, an impossible parameter) ends with exit code 2 and a one-line message.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from .config import LocatorConfig

__all__ = ["main", "command_locate", "command_demo", "command_bench"]

EXIT_OK = 0
EXIT_BAD_INPUT = 2


class UsageError(ValueError):
    """A command-line argument that cannot be used."""


def _config_from_args(args) -> LocatorConfig:
    from .config import LocatorConfig

    changes = {}
    for name in ("agents", "seed", "engine", "window", "similarity", "levels", "iterations",
                 "quorum_threshold", "quorum_radius_m", "side_probes"):
        v = getattr(args, name, None)
        if v is not None:
            changes[name] = v
    if getattr(args, "depth_range", None):
        changes["depth_range"] = tuple(args.depth_range)
    vo = getattr(args, "vertical_offset", None)
    if vo is not None:
        changes["vertical_offset_px"] = vo
    return LocatorConfig(**changes)


def _load_rig(path: str, mount_height: float | None):
    """The rectified rig of a calibration file, and its rectifier when the file has one."""
    from .calibration import load_rig_and_rectifier

    rig, rectifier = load_rig_and_rectifier(path, mount_height_m=mount_height)
    if mount_height is not None:
        rig = rig.with_mount_height(mount_height)
    return rig, rectifier


def _write_json(doc: dict, dest: str) -> None:
    from .rig import atomic_write_text

    text = json.dumps(doc, indent=1, allow_nan=False) + "\n"
    if dest == "-":
        sys.stdout.write(text)
        sys.stdout.flush()
    else:
        atomic_write_text(dest, text)


def command_locate(left: str, right: str, *, calib: str, json_out: str | None = None,
                   overlay: str | None = None, top_view: str | None = None, config=None,
                   mount_height: float | None = None, resize: bool = False, quiet: bool = False) -> int:
    """Locate obstacles in one pair and write the JSON and pictures asked for."""
    from .config import LocatorConfig
    from .locator import Locator
    from .preprocess import read_image

    rig, rectifier = _load_rig(calib, mount_height)
    img_l = read_image(left)
    img_r = read_image(right)
    if rectifier is not None:  # raw frames: rectify first (maps computed once per rig file)
        img_l, img_r = rectifier.rectify(img_l, img_r)
    loc = Locator(rig, config or LocatorConfig(), resize=resize)
    res = loc.locate(img_l, img_r)
    if json_out:
        _write_json(res.to_json_dict(), json_out)
    if overlay or top_view:
        from .viz import draw_overlay, draw_top_view, save_image

        if overlay:
            save_image(overlay, draw_overlay(img_l, res))
        if top_view:
            save_image(top_view, draw_top_view(res))
    if not quiet and json_out != "-":
        print(_summary_line(res))
        for ob in res.obstacles[:10]:
            print(f"  obstacle {ob.id}: nearest {ob.nearest_distance:.2f} m, {ob.n_points} points, "
                  f"centre x={ob.centroid[0]:+.2f} y={ob.centroid[1]:+.2f} z={ob.centroid[2]:.2f} m")
    return EXIT_OK


def _summary_line(res) -> str:
    return (f"{len(res)} points, {len(res.obstacles)} obstacles "
            f"({res.engine}, {res.timing_ms['total']:.2f} ms)")


def command_demo(*, out: str = "demo-output", config=None) -> int:
    """Run locate on the pair shipped with the package and write the JSON and both pictures."""
    from .datasets import load_scene, shipped_scene_path
    from .evaluation import score_points
    from .locator import Locator
    from .viz import draw_overlay, draw_top_view, save_image

    scene = load_scene(shipped_scene_path())
    outdir = Path(out)
    outdir.mkdir(parents=True, exist_ok=True)
    loc = Locator(scene.rig, config)
    res = loc.locate(scene.left, scene.right)  # first call compiles (or loads numba's cache)
    res = loc.locate(scene.left, scene.right)
    _write_json(res.to_json_dict(), str(outdir / "result.json"))
    save_image(outdir / "overlay.png", draw_overlay(scene.left, res))
    save_image(outdir / "top_view.png", draw_top_view(res))
    sc = score_points(res.uv, res.disparity, scene.disparity_gt, scene.rig)
    print(f"scene {scene.name} (Middlebury 2014, Scharstein et al., GCPR 2014), {scene.image_size[0]}x"
          f"{scene.image_size[1]}")
    print(_summary_line(res))
    acc = "-" if sc.acc5 is None else f"{sc.acc5:.3f}"
    bad = "-" if sc.bad2 is None else f"{sc.bad2:.3f}"
    print(f"against ground truth: acc5 {acc}, bad2 {bad}, grid coverage {sc.coverage:.2f}")
    print(f"wrote {outdir / 'result.json'}, {outdir / 'overlay.png'}, {outdir / 'top_view.png'}")
    return EXIT_OK


def command_bench(root: str | None = None, *, repeats: int = 10, json_out: str | None = None,
                  markdown_out: str | None = None, config=None, synthetic: bool = True,
                  limit: int | None = None) -> int:
    """Benchmark the engines against OpenCV on a folder of scenes (and the paper's rig)."""
    import datetime

    from .bench import format_markdown, machine_description, run_bench, write_outputs
    from .datasets import default_benchmark_root, find_scenes, load_scene, shipped_scene_path

    if root is None:
        base = default_benchmark_root()
        paths = find_scenes(base) if base is not None else [shipped_scene_path()]
    else:
        paths = find_scenes(root)
        if not paths:
            raise UsageError(f"no scenes (folders with im0.png and calib.txt) under {root}")
    if limit is not None:
        paths = paths[:limit]
    scenes = [load_scene(p) for p in paths]
    if synthetic:
        from .bench import benchmark_scene

        scenes.append(benchmark_scene())

    def progress(k, n, name):
        print(f"  [{k}/{n}] {name}", file=sys.stderr, flush=True)

    rows, summary = run_bench(scenes, repeats=repeats, config=config, progress=progress)
    header = (f"quorumstereo bench, {datetime.date.today().isoformat()}, {machine_description()}, "
              f"single-threaded, median of {repeats} interleaved runs in the orders of a Williams design")
    print(format_markdown(rows, summary, header=header))
    write_outputs(rows, summary, json_path=json_out, markdown_path=markdown_out, header=header)
    return EXIT_OK


def _positive_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if v <= 0:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}")
    return v


def _float(text: str) -> float:
    import math

    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not math.isfinite(v):
        raise argparse.ArgumentTypeError(f"expected a finite number, got {text!r}")
    return v


def _offset(text: str):
    if text == "auto":
        return "auto"
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer number of pixels or 'auto', got {text!r}") from None


def _add_search_options(p: argparse.ArgumentParser, *, basic: bool = True) -> None:
    g = p.add_argument_group("search")
    g.add_argument("--agents", type=_positive_int, help="population m (default 300)")
    if basic:
        g.add_argument("--seed", type=int, help="random seed (default 0)")
        g.add_argument("--engine", choices=("bacteria", "scan"), help="search engine (default bacteria)")
        g.add_argument("--depth-range", nargs=2, type=_float, metavar=("ZMIN", "ZMAX"),
                       help="depth range of the search, metres")
    g.add_argument("--window", type=_positive_int, help="correlation window, pixels (odd)")
    g.add_argument("--similarity", choices=("zncc", "ssd"), help="window similarity (default zncc)")
    g.add_argument("--levels", type=int, help="pyramid levels (0-3)")
    g.add_argument("--iterations", type=int, help="most colony rounds")
    g.add_argument("--quorum-threshold", type=int, dest="quorum_threshold", help="quorum threshold T")
    g.add_argument("--quorum-radius", type=_float, dest="quorum_radius_m", help="quorum radius h, metres")
    g.add_argument("--side-probes", type=int, dest="side_probes", metavar="N",
                   help="slanted searches a frame for obliquely seen sides of obstacles (default 0: none; 8 is plenty)")
    g.add_argument("--vertical-offset", type=_offset, metavar="PX|auto",
                   help="vertical offset of the right image the matching tolerates ('auto' measures it)")


def build_parser() -> argparse.ArgumentParser:
    from . import __version__

    parser = argparse.ArgumentParser(
        prog="quorumstereo",
        description="Locate obstacles with two cameras and a bacterial quorum-sensing search.")
    parser.add_argument("--version", action="version", version=f"quorumstereo {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True

    p = sub.add_parser("locate", help="locate obstacles in one rectified pair")
    p.add_argument("left")
    p.add_argument("right")
    p.add_argument("--calib", required=True, help="Middlebury calib.txt or a quorumstereo rig file")
    p.add_argument("--json", dest="json_out", metavar="PATH", help="write the result as JSON ('-' for stdout)")
    p.add_argument("--overlay", metavar="PNG", help="write the paper's Figure 3: bacteria over the left image")
    p.add_argument("--top-view", metavar="PNG", help="write the top view (Figure 1 seen from above)")
    p.add_argument("--mount-height", type=_float, metavar="M", help="rig height above the floor, metres")
    p.add_argument("--resize", action="store_true", help="accept images of another size, scaling the intrinsics")
    p.add_argument("--quiet", action="store_true")
    _add_search_options(p)

    p = sub.add_parser("demo", help="run locate on the pair shipped with the package")
    p.add_argument("--out", default="demo-output", help="output folder (default demo-output)")

    p = sub.add_parser("bench", help="benchmark the engines against OpenCV StereoBM and StereoSGBM")
    p.add_argument("root", nargs="?", help="folder of Middlebury-style scenes (default ../shared/data/middlebury)")
    p.add_argument("--repeats", type=_positive_int, default=10, help="timing rounds (10: a complete Williams design of the five methods)")
    p.add_argument("--json", dest="json_out", metavar="PATH")
    p.add_argument("--markdown", dest="markdown_out", metavar="PATH")
    p.add_argument("--no-synthetic", action="store_true", help="skip the rendered 800x600 scene of the paper's rig")
    p.add_argument("--limit", type=_positive_int, help="only the first N scenes")
    p.add_argument("--stream", action="store_true",
                   help="steady-state ms per frame of a rendered stream against StereoBM instead")
    p.add_argument("--sequence", default="approach",
                   help="with --stream: approach, crossing, drive_past, appear, a comma list, or all")
    p.add_argument("--frames", type=_positive_int, default=60, help="with --stream: frames rendered")
    p.add_argument("--size", default="800x600", help="with --stream: WxH")
    p.add_argument("--warmup", type=int, default=10, help="with --stream: frames before steady state")
    p.add_argument("--sequence-seed", type=int, default=1, metavar="S",
                   help="with --stream: the rendered sequences' seed (1, the default, is the one the README reports)")
    _add_search_options(p)

    p = sub.add_parser("run", help="process a live or recorded stream: tracked obstacles as JSON lines")
    p.add_argument("source", help="cam:0,2 | sbs:DEV_OR_VIDEO | video:L,R | dir:PATH | synth:NAME[?fps=..&frames=..]")
    p.add_argument("--calib", help="calibration (a synth: source carries its own rig)")
    p.add_argument("--jsonl", metavar="OUT", help="one JSON line per frame ('-' for stdout), flushed per line")
    p.add_argument("--record", metavar="DIR", help="save the raw pairs for a bit-identical replay")
    p.add_argument("--video", metavar="OUT", help="write the overlay as a video (.avi MJPG or .mp4)")
    p.add_argument("--pose", metavar="FILE", help="odometry (CSV or JSON lines; '-' stdin; 'source' for synth:)")
    p.add_argument("--max-frames", type=_positive_int)
    p.add_argument("--mount-height", type=_float, metavar="M")
    p.add_argument("--no-status", action="store_true", help="no live status line on stderr")
    p.add_argument("--points", action="store_true", help="include the points in the JSON lines")
    p.add_argument("--ply-dir", metavar="DIR", help="write each frame's points as PLY")
    p.add_argument("--mcap", metavar="OUT", help="record to MCAP for Foxglove (extra: foxglove)")
    p.add_argument("--foxglove", nargs="?", const=True, metavar="HOST:PORT",
                   help="live Foxglove view (extra: foxglove); binds to 127.0.0.1 unless given")
    _add_search_options(p)

    p = sub.add_parser("eval", help="score every method on a folder of scenes; writes a report folder")
    p.add_argument("root", nargs="?", help="folder of Middlebury-style scenes (real or rendered)")
    p.add_argument("--engine", dest="engines", nargs="+", choices=("bacteria", "scan", "flies", "bm", "sgbm"),
                   help="methods to run (default all)")
    p.add_argument("--out", help="report folder (default ROOT-eval)")
    p.add_argument("--workers", type=_positive_int, default=1, help="processes (the numbers do not depend on it)")
    p.add_argument("--seed", type=int, help="base seed (default 0; 1 for --how-good)")
    p.add_argument("--repeats", type=_positive_int, default=3, help="timed runs per method and scene")
    p.add_argument("--limit", type=_positive_int, help="only the first N scenes")
    p.add_argument("--depth-range", nargs=2, type=_float, metavar=("ZMIN", "ZMAX"), help="default 0.3 3")
    p.add_argument("--dense-samples", type=_positive_int, default=3000, help="points taken from a dense map")
    p.add_argument("--dense-disparities", type=_positive_int, default=256, help="StereoBM/SGBM range cap")
    p.add_argument("--fresh", action="store_true", help="ignore results already in the report folder")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--how-good", action="store_true", help="render the README's scene set and regenerate docs/how-good.md")
    p.add_argument("--markdown", dest="how_good_md", default="docs/how-good.md")
    p.add_argument("--cache", dest="cache_dir", help="where --how-good keeps its rendered scenes")
    p.add_argument("--readme", help="also replace the README's 'How good is it' section")
    _add_search_options(p, basic=False)

    p = sub.add_parser("study", help="sweep one parameter; accuracy and time against it")
    p.add_argument("root")
    p.add_argument("--param", required=True, choices=("agents", "quorum_threshold", "quorum_radius_m", "window",
                                                       "iterations"))
    p.add_argument("--values", nargs="+")
    p.add_argument("--engine", default="bacteria", choices=("bacteria", "scan", "flies"))
    p.add_argument("--set", dest="set_fields", action="append", default=[], metavar="FIELD=VALUE",
                   help="fix another configuration field")
    p.add_argument("--out")
    p.add_argument("--workers", type=_positive_int, default=1)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--repeats", type=_positive_int, default=3)
    p.add_argument("--limit", type=_positive_int)
    p.add_argument("--no-progress", action="store_true")

    p = sub.add_parser("render", help="render synthetic scenes with ground truth (Middlebury-style folders)")
    p.add_argument("outdir")
    p.add_argument("--n", type=_positive_int, default=60)
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--preset", default="day", help="lighting: day or night")
    p.add_argument("--rig", dest="rig_path", help="rig file (default: the paper's rig)")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--workers", type=_positive_int, default=1, help="processes (the output does not depend on it)")

    p = sub.add_parser("simulate", help="drive a simulated robot through rendered rooms (closed loop)")
    p.add_argument("--rooms", type=_positive_int, default=50)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--moving", type=int, default=2, help="most moving obstacles per room")
    p.add_argument("--static", nargs=2, type=int, default=(3, 8), metavar=("MIN", "MAX"),
                   help="static obstacles per room")
    p.add_argument("--video", metavar="OUT", help="top-down animation of the first room(s) (.mp4, .avi, .gif)")
    p.add_argument("--video-rooms", type=int, default=1)
    p.add_argument("--engine", choices=("bacteria", "scan", "stereobm", "truth"), default="bacteria",
                   help="obstacle detector; truth: the rendered exact depth (perfect perception, for comparison)")
    p.add_argument("--compare-stereobm", action="store_true", help="also drive the rooms with StereoBM")
    p.add_argument("--rig", help="rig file with a mount height (default: the paper's rig)")
    p.add_argument("--size", help="render and process at WxH")
    p.add_argument("--max-steps", type=_positive_int, default=600)
    p.add_argument("--workers", type=_positive_int, default=1)
    p.add_argument("--agents", type=_positive_int)
    p.add_argument("--side-probes", type=int, dest="side_probes", metavar="N",
                   help="slanted searches a frame for obliquely seen sides of obstacles (default 0: none)")
    p.add_argument("--controller", default="headings", metavar="headings|arcs",
                   help="the policy's controller: corridor headings (default) or sampled arcs scored by the route")
    p.add_argument("--look-first", action="store_true", dest="look_first",
                   help="arcs only: drive only over ground the cameras have looked at (turn to look first)")
    p.add_argument("--unseen-cost", type=_float, default=1.0, dest="unseen_cost", metavar="X",
                   help="the route's cost of ground the cameras have not looked at, times that of seen ground "
                        "(>= 1; default 1: the same)")
    p.add_argument("--json", dest="json_out", metavar="PATH")
    p.add_argument("--quiet", action="store_true")

    p = sub.add_parser("calibrate", help="stereo calibration and rectification from checkerboard pairs")
    p.add_argument("pairs_dir")
    p.add_argument("--board", default="9x6", help="inner corners COLSxROWS (default 9x6)")
    p.add_argument("--square", type=_float, default=0.025, help="square side, metres (default 0.025)")
    p.add_argument("--charuco", help="ChArUco dictionary, e.g. DICT_4X4_50[:MARKER_M][:legacy]")
    p.add_argument("--out", default="rig.toml", help="rig file to write (default rig.toml)")
    p.add_argument("--report-dir", help="folder for the report (default next to --out)")
    p.add_argument("--mount-height", type=_float, help="rig height above the floor, metres")
    p.add_argument("--alpha", type=_float, default=0.0, help="rectification scaling, 0 (crop) to 1 (keep all)")
    p.add_argument("--distortion", choices=("k2", "k3", "rational"), default="k2")
    p.add_argument("--min-pairs", type=_positive_int, default=5)
    p.add_argument("--no-progress", action="store_true")

    p = sub.add_parser("rectify", help="rectify a raw pair with a calibrated rig file")
    p.add_argument("left")
    p.add_argument("right")
    p.add_argument("--rig", required=True)
    p.add_argument("--out", required=True, help="output folder")

    p = sub.add_parser("rig", help="calibration file tools")
    rsub = p.add_subparsers(dest="rig_command", metavar="ACTION")
    rsub.required = True
    c = rsub.add_parser("convert", help="convert between rig file, Middlebury, OpenCV YAML and ROS camera_info")
    c.add_argument("src", help="file, folder, or 'a,b' for two-file formats")
    c.add_argument("dst")
    c.add_argument("--from", dest="src_format", choices=("rig", "middlebury", "opencv", "ros"))
    c.add_argument("--to", choices=("rig", "middlebury", "opencv", "ros"))
    c.add_argument("--image-size", help="WxH, for OpenCV files that do not store it")
    c.add_argument("--t-unit", choices=("m", "cm", "mm"), default="m", help="unit of OpenCV's T (default m)")
    c.add_argument("--mount-height", type=_float)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return _dispatch(args)
    except KeyboardInterrupt:
        print("quorumstereo: interrupted", file=sys.stderr)
        return 130
    except (ValueError, OSError) as exc:  # CalibrationError, ImageError, DatasetError... are ValueErrors
        msg = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        print(f"quorumstereo: error: {msg}", file=sys.stderr)
        return EXIT_BAD_INPUT


def _dispatch(args) -> int:
    cmd = args.command
    if cmd == "locate":
        return command_locate(args.left, args.right, calib=args.calib, json_out=args.json_out,
                              overlay=args.overlay, top_view=args.top_view, config=_config_from_args(args),
                              mount_height=args.mount_height, resize=args.resize, quiet=args.quiet)
    if cmd == "demo":
        return command_demo(out=args.out)
    if cmd == "bench" and args.stream:
        from .stream import command_bench_stream

        try:
            w, h = (int(x) for x in args.size.lower().split("x"))
        except ValueError:
            raise UsageError(f"--size must be WxH, got {args.size!r}") from None
        return command_bench_stream(sequence=args.sequence, frames=args.frames, size=(w, h), warmup=args.warmup,
                                    json_out=args.json_out, config=_config_from_args(args), seed=args.sequence_seed)
    if cmd == "run":
        from .stream import command_run

        return command_run(args.source, calib=args.calib, jsonl=args.jsonl, record=args.record, video=args.video,
                           pose=args.pose, max_frames=args.max_frames, config=_config_from_args(args),
                           mount_height=args.mount_height, status=not args.no_status, ply_dir=args.ply_dir,
                           points=args.points, mcap=args.mcap, foxglove=args.foxglove)
    if cmd == "bench":
        return command_bench(args.root, repeats=args.repeats, json_out=args.json_out,
                             markdown_out=args.markdown_out, config=_config_from_args(args),
                             synthetic=not args.no_synthetic, limit=args.limit)
    if cmd == "eval":
        from .experiments import command_eval

        return command_eval(args.root, engines=args.engines, out=args.out, workers=args.workers, seed=args.seed,
                            repeats=args.repeats, config=_config_from_args(args), depth_range=args.depth_range,
                            limit=args.limit, progress=not args.no_progress, resume=not args.fresh,
                            how_good=args.how_good, how_good_md=args.how_good_md, cache_dir=args.cache_dir,
                            readme=args.readme, dense_samples=args.dense_samples,
                            dense_max_disparities=args.dense_disparities)
    if cmd == "study":
        from .experiments import command_study, parse_set_fields

        return command_study(args.root, param=args.param, values=args.values, engine=args.engine, out=args.out,
                             workers=args.workers, seed=args.seed, repeats=args.repeats,
                             set_fields=parse_set_fields(args.set_fields), limit=args.limit,
                             progress=not args.no_progress)
    if cmd == "render":
        from .synth import command_render

        return command_render(args.outdir, n=args.n, seed=args.seed, preset=args.preset,
                              rig_path=args.rig_path, progress=not args.no_progress, workers=args.workers)
    if cmd == "simulate":
        from .simulate import command_simulate

        return command_simulate(rooms=args.rooms, seed=args.seed, moving=args.moving, video=args.video,
                                engine=args.engine, rig=args.rig, max_steps=args.max_steps, size=args.size,
                                workers=args.workers, compare_stereobm=args.compare_stereobm,
                                static=tuple(args.static), agents=args.agents, side_probes=args.side_probes,
                                video_rooms=args.video_rooms, controller=args.controller,
                                look_first=args.look_first, unseen_cost=args.unseen_cost,
                                json_out=args.json_out, quiet=args.quiet)
    if cmd == "calibrate":
        from .calibration import command_calibrate

        return command_calibrate(args.pairs_dir, board=args.board, square=args.square, charuco=args.charuco,
                                 out=args.out, report_dir=args.report_dir, progress=not args.no_progress,
                                 mount_height_m=args.mount_height, alpha=args.alpha,
                                 distortion=args.distortion, min_pairs=args.min_pairs)
    if cmd == "rectify":
        from .calibration import command_rectify

        return command_rectify(args.left, args.right, rig=args.rig, out_dir=args.out)
    if cmd == "rig":
        from .rigformats import command_rig_convert

        return command_rig_convert(args.src, args.dst, to=args.to, src_format=args.src_format,
                                   image_size=args.image_size, t_unit=args.t_unit,
                                   mount_height_m=args.mount_height)
    raise UsageError(f"unknown command {cmd!r}")


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
