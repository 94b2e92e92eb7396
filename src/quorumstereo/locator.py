"""Orchestration: from a stereo pair to located points and obstacles.

This is the one place where the stages meet: preprocessing, the search engine, triangulation,
floor removal and grouping into obstacles.
"""

from __future__ import annotations

import math
import time

import numpy as np

from .colony import (EngineBuffers, EngineParams, carry_camera, carry_over_prepared, carry_work, colony_fixed_args,
                     colony_kernel, colony_seeds_arg, gather_obstacles, run_colony, run_scan, stats_dict)
from .config import LocatorConfig
from .kernels import SIMILARITIES
from .preprocess import checked_pair, grey_pyramid_pair, to_grey
from .result import LocateResult, SearchVolume
from .rig import StereoRig

__all__ = ["locate", "Locator", "search_volume", "DEFAULT_DEPTH_RANGE_M"]

_SEED_FIELD = EngineParams._fields.index("seed")

#: Depth range of the search when neither the call nor the calibration gives one.
DEFAULT_DEPTH_RANGE_M = (0.3, 3.0)
#: With ``levels=None``, the coarsest pyramid level scans at most this many disparities.
AUTO_LEVEL_SPAN_PX = 24.0


def search_volume(rig: StereoRig, config: LocatorConfig) -> SearchVolume:
    """The box where the bacteria live, rig frame (metres)."""
    if config.depth_range is not None:
        z = config.depth_range
    else:
        z = rig.depth_range_from_calibration() or DEFAULT_DEPTH_RANGE_M
        if not math.isfinite(z[1]):
            z = (z[0], max(DEFAULT_DEPTH_RANGE_M[1], 10.0 * z[0]))
    if rig.mount_height_m is None:
        return SearchVolume(x_m=None, y_m=None, z_m=(float(z[0]), float(z[1])))
    half = 0.5 * config.volume_width_m
    floor_y = -rig.mount_height_m
    return SearchVolume(x_m=(-half, half), y_m=(floor_y - config.floor_margin_m, floor_y + config.volume_height_m),
                        z_m=(float(z[0]), float(z[1])))


def auto_levels(disparity_span_px: float, *, target: float = AUTO_LEVEL_SPAN_PX) -> int:
    """Pyramid levels for a disparity span: the fewest (1 to 3) whose coarsest level scans at
    most ``target`` disparities along a ray (the paper's rig at 0.3-3 m: 3; Middlebury: 2)."""
    for lev in (1, 2):
        if disparity_span_px / (1 << lev) <= target:
            return lev
    return 3


def _engine_params(rig: StereoRig, config: LocatorConfig, volume: SearchVolume) -> EngineParams:
    z_lo, z_hi = volume.z_m
    d_min = rig.focal_baseline / z_hi - rig.doffs
    d_max = rig.focal_baseline / z_lo - rig.doffs
    if rig.disparity_range_px is not None and config.depth_range is None:
        d_min = max(d_min, rig.disparity_range_px[0])
        d_max = min(d_max, rig.disparity_range_px[1])
    d_max = min(d_max, rig.width - 1.0)
    if d_max <= d_min:
        raise ValueError(f"the depth range {volume.z_m} m holds no disparity the images can show "
                         f"(disparities {d_min:.1f} to {d_max:.1f} px)")
    # rays are sensed down to the disparity of a point far behind the volume (z = 10 z_far),
    # so that a wall behind it is recognised as such
    d_guard = max(min(d_min, rig.focal_baseline / (10.0 * z_hi) - rig.doffs), d_min - rig.width / 2.0)
    if rig.disparity_range_px is not None:
        d_guard = max(d_guard, min(d_min, rig.disparity_range_px[0]))
    if config.engine == "scan":
        levels = 0  # no pyramid: the scan works at full resolution only
    else:
        levels = config.levels if config.levels is not None else auto_levels(d_max - d_guard)
    check_level = min(config.check_level, levels) if config.engine == "bacteria" else 0
    use_box = volume.x_m is not None
    x_lo, x_hi = volume.x_m if use_box else (0.0, 0.0)
    y_lo, y_hi = volume.y_m if use_box else (0.0, 0.0)
    return EngineParams(
        agents=int(config.agents), levels=int(levels), r_fine=config.window // 2,
        r_coarse=config.coarse_window // 2, mode=SIMILARITIES[config.similarity],
        dv=0 if config.vertical_offset_px == "auto" else int(config.vertical_offset_px),
        d_min=float(d_min), d_max=float(d_max),
        fxb=rig.focal_baseline, doffs=rig.doffs, fx=rig.fx, fy=rig.fy, cx0=rig.cx0, cy0=rig.cy0,
        use_box=bool(use_box), x_lo=float(x_lo), x_hi=float(x_hi), y_lo=float(y_lo), y_hi=float(y_hi),
        z_lo=float(z_lo), z_hi=float(z_hi), iterations=int(config.iterations),
        settle=float(config.settle_fitness), h=float(config.quorum_radius_m), T=int(config.quorum_threshold),
        p_quorum=float(config.quorum_share), quorum_bonus=float(config.quorum_bonus),
        refine_r=int(config.refine_radius_px), uniqueness=float(config.uniqueness),
        lr_tol=float(config.lr_tolerance_px), min_similarity=float(config.min_similarity),
        texture_min=float(config.texture_min), texture_scale=float(config.texture_scale),
        stop_fraction=float(config.stop_fraction), seed=int(config.seed),
        consistency_px=int(config.window // 2 if config.consistency_px is None else config.consistency_px),
        tumble_tries=int(config.tumble_tries), check_level=int(check_level),
        receptor_half=2,
        receptor_tol=float(config.receptor_tolerance_px), track_tol=float(config.track_tolerance_px),
        track_local=float(config.track_local_px), track_near=float(config.tracked_neighbour_px),
        d_guard=float(d_guard), use_floor=bool(use_box and config.avoid_floor), floor_tol=float(config.floor_tolerance_m),
        floor_y=float(-rig.mount_height_m) if rig.mount_height_m is not None else 0.0,
        p_recruit=float(config.recruit_share), unique_half=(int(math.ceil(d_max - d_guard)) + 1 if config.uniqueness_span_px is None
                                                           else int(config.uniqueness_span_px)) if levels > 0 else 0,
        floor_skip=2.0 if config.floor_skip_similarity is None else float(config.floor_skip_similarity),
        floor_slope=float(rig.focal_baseline / (rig.fy * rig.mount_height_m)) if rig.mount_height_m else 0.0,
        repel=float(config.barren_repulsion), flat_std=float(config.flat_receptor_std),
        edge_recruit=bool(config.edge_recruitment), p_entry=0.0, entry_strip=float(config.entry_strip_px),
        receptor_half_u=3,
        base_max=int(min(config.base_levels, max(min(levels - 1, 2), 0))) if config.engine == "bacteria" else 0,
        side_probes=int(config.side_probes) if config.engine == "bacteria" else 0,
        side_similarity=float(config.side_similarity),
        faint_min=float(config.faint_texture_min) if config.engine == "bacteria" else 0.0,
        faint_similarity=float(config.faint_similarity),
        repeats=int(config.repeat_budget) if config.engine == "bacteria" else 0,
        own_edges=bool(config.silhouette_sides) and config.engine == "bacteria")


def estimate_vertical_offset(grey_left: np.ndarray, grey_right: np.ndarray, buffers: EngineBuffers,
                             params: EngineParams, *, max_offset_px: int = 4) -> int:
    """The integer vertical offset ``dv`` (``v_right = v_left + dv``) that matches best.

    For the bacteria that settled in a first run, the full-resolution similarity at their
    disparity is measured for every ``dv`` in ``[-max_offset_px, max_offset_px]`` (a short
    climb along the ray at each); the offset with the highest median similarity wins. On a
    well-rectified pair it is 0; a camera knocked after calibration shows a constant offset.
    """
    from .kernels import zncc_ray

    idx = np.flatnonzero(buffers.bstate > 0)
    if idx.size == 0:
        return 0
    idx = idx[np.argsort(-buffers.bfit[idx], kind="stable")][:48]
    r = params.r_fine
    H, W = grey_left.shape
    offsets = np.arange(-max_offset_px, max_offset_px + 1)
    med = []
    for dv in offsets:
        sims = []
        for i in idx:
            u, v, d = int(round(buffers.bu[i])), int(round(buffers.bv[i])), int(round(buffers.bd[i]))
            sc = zncc_ray(grey_left, grey_right, u, v, d - 2, d + 2, radius=r, dv=int(dv))
            sims.append(float(sc.max()))
        med.append(np.median(sims))
    return int(offsets[int(np.argmax(med))])


class Locator:
    """Locates obstacles in stereo pairs with one rig and one configuration.

    Keeps its buffers between calls, so a stream of frames allocates nothing per frame in
    the search.

    Parameters
    ----------
    rig : StereoRig
    config : LocatorConfig, optional
    resize : bool, keyword-only
        Accept images whose size differs from the rig's, scaling the intrinsics.
    """

    def __init__(self, rig: StereoRig, config: LocatorConfig | None = None, *, resize: bool = False):
        if not isinstance(rig, StereoRig):
            raise TypeError(f"rig must be a StereoRig, got {type(rig).__name__}")
        self.rig = rig
        self.config = config or LocatorConfig()
        if not isinstance(self.config, LocatorConfig):
            raise TypeError(f"config must be a LocatorConfig, got {type(self.config).__name__}")
        self._config_dict = self.config.to_dict()
        self.resize = resize
        self._buffers: EngineBuffers | None = None
        self._cache_key = None
        self._params = None
        self._volume = None
        self._dv = None if self.config.vertical_offset_px == "auto" else int(self.config.vertical_offset_px)
        self._pyr: tuple[list, list] = ([], [])  # the pyramids' arrays, reused frame after frame
        self._stream_src = self._stream_dv = None  # what the stream frames' parameters were made from
        self._stream_fields: list = []
        self._carry_cam: tuple | None = None  # the rig's numbers the carry-over kernel takes
        self._carry_rig: StereoRig | None = None  # the rig they are of
        self._carry_work: tuple | None = None  # its scratch and output (colony.carry_work)
        self._colony_key = self._colony_kernel = None  # the colony compiled for our arguments' types
        self._colony_fixed = None  # the part of its arguments kept from frame to frame (_colony_call)
        self.reset()

    def _prepare(self, rig: StereoRig):
        key = (rig,)
        if key != self._cache_key:
            self._volume = search_volume(rig, self.config)
            self._params = _engine_params(rig, self.config, self._volume)
            span = int(math.ceil(self._params.d_max - min(self._params.d_min, self._params.d_guard))) + 4
            if self._buffers is None:
                self._buffers = EngineBuffers(self.config.agents, span)
            else:
                self._buffers.ensure(self.config.agents, span)
            self._cache_key = key
        return self._params, self._volume, self._buffers

    @property
    def vertical_offset_px(self) -> int | None:
        """The vertical offset in use (``None`` until ``"auto"`` has measured it)."""
        return self._dv

    def reset(self) -> None:
        """Forget the colony carried between frames by :meth:`update`."""
        self._prev_points = None
        self._prev_fitness = None
        self._prev_dd = None
        self._prev_pose = None
        self._frame_index = -1

    def update(self, left: np.ndarray, right: np.ndarray, t_ns: int | None = None, *,
               T_world_rig: np.ndarray | None = None) -> LocateResult:
        """Locate obstacles in the next frame of a stream; the colony lives on between frames.

        Bacteria start where the last frame's settled ones were (moved by the rig's motion
        when both poses are given), check and refine their depth with a short climb along
        their ray, and a share ``immigration`` of the population immigrates fresh each frame
        so new obstacles are found.

        Parameters
        ----------
        left, right : (H, W) or (H, W, 3) uint8 ndarray
        t_ns : int, optional
            Timestamp of the frame, integer nanoseconds (kept in ``result.stats``).
        T_world_rig : (4, 4) float ndarray, optional
            Pose of the rig in the world at this frame (rigid).
        """
        if T_world_rig is not None:
            T_world_rig = np.ascontiguousarray(T_world_rig, dtype=np.float64)
            if T_world_rig.shape != (4, 4):
                raise ValueError(f"T_world_rig must be a (4, 4) matrix, got shape {T_world_rig.shape}")
        # fresh random numbers each frame (immigrants must not retrace the last frame's
        # colony), reproducible from the seed and the frame's index in the stream
        self._frame_index += 1
        res = self._run(left, right, frame_seed=(self.config.seed * 1_000_003 + self._frame_index) % 2**32,
                        T_world_rig=T_world_rig)
        self._prev_points = res.points.copy()
        self._prev_fitness = res.fitness.copy()
        self._prev_obstacle = np.asarray(res.obstacle, dtype=np.int64).copy()
        self._prev_dd = self._last_climb.copy()
        self._prev_pose = None if T_world_rig is None else T_world_rig.copy()
        if t_ns is not None:
            res.stats["t_ns"] = int(t_ns)
        return res

    def _stream_params(self, params: EngineParams, frame_seed: int) -> EngineParams:
        """``params`` for a frame of a stream: the frame's seed, the entry immigrants, the
        stream's iterations and the vertical offset once known. All but the seed are kept from
        frame to frame (a namedtuple's ``_replace`` of every field costs tens of microseconds
        on the cold caches a frame starts with)."""
        if self._stream_src is not params or self._stream_dv != self._dv:
            cfg = self.config
            iterations = cfg.iterations if cfg.stream_iterations is None else cfg.stream_iterations
            fixed = params._replace(p_entry=float(cfg.entry_immigration), iterations=int(iterations))
            if self._dv is not None:
                fixed = fixed._replace(dv=self._dv)
            self._stream_fields = list(fixed)
            self._stream_src, self._stream_dv = params, self._dv
        self._stream_fields[_SEED_FIELD] = frame_seed
        return EngineParams._make(self._stream_fields)

    def _carried(self, rig: StereoRig, T_world_rig) -> np.ndarray | None:
        """Where the last frame's bacteria start this frame (:func:`carry_over_prepared`), or
        ``None``: its points moved by the rig's motion (inside the kernel: into the world by
        the last pose, out of it by this frame's) and projected with ``rig``, this frame's
        (scaled to its size with ``resize``), on the arrays this class keeps and the rig's
        numbers kept while the rig stays (the checks and conversions of carry_over_seeds cost
        more than the kernel after StereoBM)."""
        if self._prev_points is None or not len(self._prev_points):
            return None
        if self._carry_cam is None or (rig is not self._carry_rig and rig != self._carry_rig):
            self._carry_cam, self._carry_rig = carry_camera(rig), rig
        work = self._carry_work
        if work is None or work[2].shape[0] < len(self._prev_points):
            work = self._carry_work = carry_work(max(len(self._prev_points), self.config.agents))
        n_max = int(round(self.config.agents * (1.0 - self.config.immigration)))
        return carry_over_prepared(self._prev_points, self._prev_fitness, self._prev_obstacle, self._prev_dd,
                                   self._carry_cam, n_max, T_world_rig, self._prev_pose, work=work)

    def _colony_call(self, pl, pr, params: EngineParams, buf: EngineBuffers, seeds) -> tuple:
        """The colony kernel's arguments (:func:`quorumstereo.colony.run_colony`'s): all but
        ``params`` and ``seeds`` (:func:`colony_fixed_args`) are kept while the pyramids and
        the buffers are the same arrays (a stream's frames), since building the tuple of
        twenty every frame cost about 20 us on the cold caches StereoBM leaves."""
        kept = self._colony_fixed
        if kept is None or kept[0] is not pl[0] or kept[1] is not pr[0] or kept[2] is not buf.bu:
            kept = self._colony_fixed = (pl[0], pr[0], buf.bu, *colony_fixed_args(pl, pr, params, buf))
        return kept[3] + (params, colony_seeds_arg(seeds)) + kept[4]

    def locate(self, left: np.ndarray, right: np.ndarray) -> LocateResult:
        """Locate the obstacles in one rectified pair (see :func:`quorumstereo.locate`).

        Each call is independent of the last (see :meth:`update` for streams).
        """
        return self._run(left, right)

    def _run(self, left: np.ndarray, right: np.ndarray, frame_seed: int | None = None,
             T_world_rig: np.ndarray | None = None) -> LocateResult:
        """One pair; a frame of a stream (``frame_seed`` given) starts from the bacteria the
        last frame carried over (``T_world_rig``: its pose, checked by :meth:`update`)."""
        t0 = time.perf_counter()
        il, ir, rig = checked_pair(left, right, self.rig, resize=self.resize)
        params, volume, buf = self._prepare(rig)
        cfg = self.config
        if frame_seed is not None:  # a frame of a stream: some immigrants watch where obstacles enter
            params = self._stream_params(params, int(frame_seed))
        if cfg.engine == "bacteria":
            # grey and pyramid in one pass over each image, into the arrays of the last frame
            pl, pr = grey_pyramid_pair(il, ir, params.levels, out=self._pyr)
            gl, gr = pl[0], pr[0]
            t1 = time.perf_counter()  # preprocess: checks, grey and pyramid
            seeds = None if frame_seed is None else self._carried(rig, T_world_rig)
            if self._dv is None:  # vertical_offset_px="auto": measured on the first frame
                run_colony(pl, pr, params, buf, seeds)
                self._dv = estimate_vertical_offset(gl, gr, buf, params, max_offset_px=cfg.max_vertical_offset_px)
            run_params = params if params.dv == self._dv else params._replace(dv=self._dv)
            # the colony compiled for these arguments' types, kept while they keep them (the
            # parameters they were made from, levels included, and our buffers; any image is
            # C-contiguous uint8 by now, only an unaligned one would type differently)
            aligned = bool(pl[0].flags.aligned and pr[0].flags.aligned)
            key = (self._stream_src if frame_seed is not None else params, frame_seed is None, self._dv, aligned)
            if self._colony_key != key:
                self._colony_key = key
                self._colony_kernel = colony_kernel(pl, pr, run_params, buf, seeds) if aligned else None
            if self._colony_kernel is None:
                run_colony(pl, pr, run_params, buf, seeds)
            else:
                self._colony_kernel(*self._colony_call(pl, pr, run_params, buf, seeds))
        else:
            gl = il if il.ndim == 2 else to_grey(il, name="left image")
            gr = ir if ir.ndim == 2 else to_grey(ir, name="right image")
            t1 = time.perf_counter()
            if self._dv is None:
                run_scan(gl, gr, params, buf)
                self._dv = estimate_vertical_offset(gl, gr, buf, params, max_offset_px=cfg.max_vertical_offset_px)
            run_scan(gl, gr, params._replace(dv=self._dv), buf)
        t3 = time.perf_counter()
        # several bacteria may settle on the same pixel: the fittest of each is reported
        # and grouped into obstacles, in the same compiled call
        uv, disp, fit, points, climb, ids, obstacles, on_floor = gather_obstacles(
            buf, rig.width, params, mount_height_m=rig.mount_height_m, floor_tolerance_m=cfg.floor_tolerance_m,
            link_radius_m=cfg.link_radius_m, min_points=cfg.min_obstacle_points)
        self._last_climb = climb if cfg.engine == "bacteria" else np.zeros(climb.size)
        t4 = time.perf_counter()
        timing = {"preprocess": 1e3 * (t1 - t0), "search": 1e3 * (t3 - t1),
                  "obstacles": 1e3 * (t4 - t3), "total": 1e3 * (t4 - t0)}
        stats = stats_dict(buf.stats)
        stats["points"] = int(points.shape[0])
        return LocateResult(points=points, uv=uv, disparity=disp, fitness=fit, obstacle=ids,
                            obstacles=obstacles, rig=rig, volume=volume, config=dict(self._config_dict),
                            timing_ms=timing, engine=cfg.engine, stats=stats, on_floor=on_floor)


def locate(left: np.ndarray, right: np.ndarray, rig: StereoRig, *, agents: int | None = None,
           seed: int | None = None, depth_range: tuple[float, float] | None = None,
           mount_height: float | None = None, engine: str | None = None,
           config: LocatorConfig | None = None, resize: bool = False, **options) -> LocateResult:
    """Locate obstacles in a rectified stereo pair with the bacterial quorum-sensing search.

    Parameters
    ----------
    left, right : (H, W) or (H, W, 3) uint8 ndarray
        The rectified pair, grey or BGR, as ``cv2.imread`` returns it.
    rig : StereoRig
        The pair's calibration.
    agents : int, keyword-only
        Population ``m`` (default 300).
    seed : int, keyword-only
        Seed of the colony (default 0); same seed and input give the same output.
    depth_range : (float, float), keyword-only
        Near and far depth of the search, metres; default from the calibration, else 0.3-3 m.
    mount_height : float, keyword-only
        Height of the rig above the floor (m); overrides the rig's. Floor points are then
        not obstacles, and the search volume is the paper's box.
    engine : {'bacteria', 'scan'}, keyword-only
    config : LocatorConfig, keyword-only
        Full configuration; the other keywords override its fields.
    resize : bool, keyword-only
        Scale the intrinsics to images of another size instead of raising.
    **options
        Any other :class:`LocatorConfig` field.

    Returns
    -------
    LocateResult
        ``points`` (N, 3) m, ``uv`` (N, 2) px, ``disparity`` (N,) px, ``fitness`` (N,) in [0, 1],
        ``obstacle`` (N,) ids or -1, ``obstacles``.

    Examples
    --------
    >>> import quorumstereo as qs
    >>> from quorumstereo.datasets import load_scene, shipped_scene_path
    >>> scene = load_scene(shipped_scene_path())
    >>> res = qs.locate(scene.left, scene.right, scene.rig, agents=300, seed=0)
    >>> res.points.shape[1]
    3
    """
    cfg = config or LocatorConfig()
    changes = dict(options)
    if agents is not None:
        changes["agents"] = agents
    if seed is not None:
        changes["seed"] = seed
    if depth_range is not None:
        changes["depth_range"] = tuple(depth_range)
    if engine is not None:
        changes["engine"] = engine
    if changes:
        cfg = cfg.replace(**changes)
    if mount_height is not None:
        rig = rig.with_mount_height(mount_height)
    return Locator(rig, cfg, resize=resize).locate(left, right)
