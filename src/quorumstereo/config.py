"""The locator's configuration: every part of the search, named, in one frozen record."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields, replace

__all__ = ["LocatorConfig", "ENGINES"]

ENGINES = ("bacteria", "scan")


@dataclass(frozen=True)
class LocatorConfig:
    """Configuration of :func:`quorumstereo.locate`.

    Search and volume
    -----------------
    engine : {'bacteria', 'scan'}
        The bacterial colony, or the sparse exhaustive scan (the yardstick).
    agents : int
        Population ``m`` (10 to 1000; for the scan engine, the number of pixels scanned).
    seed : int
        Seed of the colony's random numbers: same seed, same input, same output.
    depth_range : (float, float) or None
        Near and far depth of the search volume, metres. ``None``: from the calibration's
        disparity range when it has one, else 0.3 to 3 m.
    volume_width_m, volume_height_m : float
        The paper's box: 3 m wide, from the floor to 2 m above it. Applied when the mount
        height is known (robot mode); otherwise the volume is the view between the depths.
    floor_margin_m : float
        How far below the floor plane the volume reaches (so the floor itself is found).

    Fitness (equation 4)
    --------------------
    similarity : {'zncc', 'ssd'}
        Zero-mean normalised correlation (robust to gain and offset between the cameras), or
        the paper's sum of squared differences.
    window : int
        Correlation window at full resolution, pixels (odd, 3 to 31).
    coarse_window : int
        Correlation window at the coarser pyramid levels (odd, 3 to 15).
    texture_min : float
        Texture gate: least mean Sobel norm (grey levels) at a reported projection.
    texture_scale : float
        ``g0`` of the Sobel weight ``g / (g + g0)`` that makes uniform regions score low.
    base_levels : int
        Coarsest pyramid level (0 to 2, at most one below the top) on which a point may be
        sensed, tested and reported when the finer levels show no texture at it (a surface
        whose texture is coarse for the pixel grid: a face near the cameras, a weakly
        textured wall): its texture gate, fitness weight, final similarity and tests are taken
        on the finest level whose Sobel texture passes ``texture_min``; its full-resolution
        window must still match at its disparity (``min_similarity``), and its receptors lie
        beyond its window and match as well as a point must. 0: full resolution only. Three
        sets of 60 rendered dev scenes (seeds 97-99): boxes found 189 -> 198 of 291, acc5
        0.991 -> 0.993, bad2 0.010 -> 0.009, phantoms 7 -> 5, 7% fewer window evaluations.
    faint_texture_min : float
        Texture gate on the top pyramid level for a faint surface: one whose texture passes
        ``texture_min`` on no level up to ``base_levels`` (a weakly textured box, whose detail
        is at the level of the sensor noise on the finer levels, which the top level averages
        away). Where its top-level Sobel texture reaches this (and stays below ``texture_min``:
        more is an edge nearby that the finer levels do not see), a bacterium there is sensed,
        tested (uniqueness, left-right, receptors) and weighted on the top level, its
        texture counted in units of the gate (``faint_texture_min`` there weighs as
        ``texture_min``), and its disparity refined on the level below. Only with 3 pyramid
        levels (the paper's rig; Middlebury has 2). 0: off. Three sets of 60 rendered dev
        scenes (seeds 97-99): boxes found 191 -> 209 of 291, weakly textured 3 -> 19 of 32,
        phantoms 7 -> 3, bad2 0.009-0.014 -> 0.012-0.025.
    faint_similarity : float
        A faint surface's window one level finer than the top must match at its disparity
        at least this well (the full-resolution window sees mostly noise there), and its
        refined disparity is kept only if it does.
    repeat_budget : int
        Repeated textures (stripes, a checkerboard) match at every repeat along a ray and fail
        the uniqueness test everywhere. A bacterium whose whole-ray sensing shows three peaks
        or more on a grid walks the row with all of them at once: the surface's peak matches
        furthest on both sides of a face of finite width, a repeat ``k`` periods away ends
        ``k`` periods short on one side. The right pixel's ray, resolved the same way, must
        come back; bacteria it recruits take its disparity and are checked likewise. This is
        how many rays a colony run tries to resolve (0: none; none without a pyramid,
        ``levels=0``, whose full-resolution peaks are too close). Three sets of 60 rendered
        dev scenes (seeds 97-99): boxes found 209 of 291 either way (striped 3 -> 5 of 23,
        checkered 16 -> 17 of 25, others lost to the recruits they draw), phantoms 3 -> 4,
        acc5 0.989-0.994 without, 0.990-0.994 with, time per frame 8 % more in the median,
        up to 2x on stripes from wall to wall. A checkered box at 1.5 m: 27-33 points
        instead of 0-10.

    Colony
    ------
    levels : int or None
        Pyramid levels above full resolution (0 to 3); the colony starts on the coarsest.
        ``None``: the fewest levels (1 to 3) whose coarsest scans at most 24 disparities
        along a ray (3 on the paper's rig at 0.3-3 m, 2 on Middlebury's scenes).
    iterations : int
        Most rounds of quorum sensing, group attraction and tumbling (the stopping rule also
        ends the run when at most ``stop_fraction`` of the bacteria are still slow).
    stream_iterations : int or None
        The same for a frame of a stream (:meth:`Locator.update`), where the colony carried over
        has gathered on the frames before; ``None``: ``iterations``. 1 by default: on the four
        rendered dev sequences of seeds 2-9 the second round changed no tracking target (new
        obstacles found within 2 frames, ids kept in every frame, distance error 0.02-0.09%,
        velocity error 0.01-0.04 m/s) and cost 0.15-0.35 ms a frame (session 21; the third
        round, session 7, changed nothing either and cost 0.2-0.3 ms).
    settle_fitness : float
        Fitness at which a bacterium has settled (stays where it is).
    quorum_radius_m : float
        ``h``: neighbours are counted within ``h / 2``; the region within ``h`` of a quorum
        bacterium becomes more attractive.
    quorum_threshold : int
        ``T``: a bacterium with more than ``T`` neighbours forms a quorum.
    quorum_share : float
        Probability that a slow bacterium moves to a large group (a quorum bacterium).
    recruit_share : float
        Probability that it answers a settled bacterium's call instead, chosen with weight
        ``1 / (1 + neighbours)`` so that pioneers on small obstacles recruit; otherwise it
        tumbles to a random place (immigration).
    edge_recruitment : bool
        With ``flat_receptor_std > 0`` (it defines "flat"), a recruiting pioneer on a lone
        straight edge between flat regions (a crease between two plain faces of a box, a pole
        before a plain wall) calls recruits along the edge, where the only texture is,
        instead of anywhere around it.
    silhouette_sides : bool
        A reported point whose window holds a vertical grey step with a flat side (a box's
        silhouette before a plain floor or wall) matches at the disparity of the surface the
        step bounds, but may lie a few pixels on the farther side of it: it moves to the side
        where the nearest other point at its disparity lies
        (:func:`quorumstereo.colony._own_silhouettes`). Three sets of 60 rendered dev scenes
        (seeds 97-99): acc5 0.9900 -> 0.9902, 0.9912 -> 0.9917, 0.9938 -> 0.9940, bad2
        0.0228 -> 0.0226, 0.0174 -> 0.0169, 0.0116 -> 0.0114, the same boxes found and
        phantoms (session 21).
    avoid_floor : bool
        In robot mode (mount height known), a bacterium resting on the floor counts as slow
        and moves on: the floor is no obstacle, so the colony gathers on what is.
    floor_skip_similarity : float or None
        In robot mode, a random pixel whose window matches the floor's own disparity (a
        window sheared along the known floor plane) with at least this similarity is not
        where a bacterium starts: it would only find the floor. ``None``: start anywhere.
    barren_repulsion : float
        ``a``: a bacterium that senses a clear surface beyond the volume (a far wall) leaves a
        repellent in its cell of a 32x24 grid over the image; an immigrant drawn in a cell
        marked ``k`` times goes elsewhere with probability ``a k / (1 + a k)``. 0: no repellent.
    quorum_bonus : float
        Relative rise of the fitness of a bacterium near a quorum.
    immigration : float
        In a stream (:meth:`Locator.update`), the share of the population that starts fresh
        each frame; the others start where the last frame's settled bacteria were.
    entry_immigration : float
        In a stream, the share of the immigrants (fresh and tumbling bacteria) that start in the
        strips where obstacles enter the stereo view: the right image's left strip (the right
        pixel senses its ray to find where to start in the left image) and the left image's
        right strip. Half of them start closer to the border than the coarsest level's window
        reaches; those sense on level 1, and their final checks step down to the levels whose
        windows fit.
    entry_strip_px : int
        Width of those strips, pixels, beyond the colony's border margin (18 px on the paper's
        rig). Narrow, so that the entry immigrants crowd where an obstacle is in its first
        frames: a box crossing the view at 1.5 m shows 8, 14, 20, 26 px of itself in its first
        four frames. On rendered crossing sequences (dev seeds 2-9) the frames until the box's
        track is confirmed were at most 4 (median 2) with 48 px, at most 2 with 32, all 1 with
        24 and at most 2 with 16.
    refine_radius_px : int
        Half-length of the chemotaxis scan along the ray at finer levels, pixels of that level.
    tumble_tries : int
        A bacterium that lands on a uniform region (Sobel texture below ``texture_min``)
        senses it at once and tumbles again, up to this many times.
    stop_fraction : float

    Acceptance of a point
    ---------------------
    min_similarity : float
        Least final similarity at full resolution.
    uniqueness : float
        Ratio test on the cost ``1 - similarity`` of the best and the second-best peak along
        the ray (lower is stricter).
    uniqueness_span_px : int or None
        Before a point is reported, its ray is scanned again ``+-uniqueness_span_px`` (full
        resolution pixels) around its disparity one pyramid level finer than the coarsest
        (at most level 2) and must pass the uniqueness test there too: the coarsest level
        can alias a repeated texture into one clear peak. ``None``: the whole ray (a checker
        or stripes repeat with periods of tens of pixels, so a repeat may lie anywhere along
        it). 0 turns it off.
    lr_tolerance_px : float
        Left-right consistency tolerance, pixels.
    consistency_px : int or None
        Offset of the four receptor windows (left, right, above, below) that must agree with
        a point's disparity; ``None`` is half the window, 0 turns the test off.
    receptor_tolerance_px : float
        How far (pixels of the check level) the mean of two opposite receptors' disparities
        may lie from the centre's.
    flat_receptor_std : float
        A pair of opposite receptors whose windows both have a standard deviation below this
        (grey levels, on the check level) is skipped: flat on both sides, as across a crease
        between two plain faces or a thin pole, it can say nothing about planarity. The other
        pair must then pass, and a side textured one level coarser must lie at the point's depth
        (a weakly textured wall behind the silhouette of a plain box). 0 (the default): every
        receptor must find its own match. About 3 finds plain boxes by their creases (with
        ``edge_recruitment``; three sets of 60 rendered dev scenes, seeds 97-99: 214 of 291
        boxes found instead of 189, acc5 0.981 instead of 0.991, no floor phantom) but also
        accepts points astride a silhouette between two flat regions at the nearer surface's
        depth, a pixel or two on the farther side. On the 60 evaluation scenes of "How good is
        it" (seed 1) that cost more than the dev scenes showed: boxes found 58 -> 67 of 98 but
        acc5 0.984 -> 0.958, bad2 0.017 -> 0.048 and 2 -> 7 phantoms, 2 of them on the floor
        (pixels beside a plain box's silhouette); on Middlebury, mean acc5 0.970 -> 0.969.
    track_tolerance_px : float
        In a stream, a carried-over bacterium whose climb ends within this many pixels of its
        predicted disparity, still matching, keeps its point without the left-right and
        receptor tests it passed on the frame before.
    track_local_px : float
        In a stream, a carried-over bacterium whose climb ends further than
        ``track_tolerance_px`` but within this many pixels of its predicted disparity (its
        surface moved) runs the local final tests only (similarity, texture, the fine
        left-right test and the receptors), not the whole-ray ones (uniqueness, the coarse
        left-right test) it passed where it came from; 0 runs them all.
    tracked_neighbour_px : float
        In a stream, a fresh bacterium (an immigrant, or one that moved to a group) that settles
        within this many pixels (in both image directions) of a carried-over point already
        reported this frame, at its disparity within 1 px, is on that point's surface: it runs
        the local final tests only, as ``track_local_px`` does, not the whole-ray ones that
        surface passed where the point was first found. 0 runs them all. Single pairs
        (:func:`quorumstereo.locate`) have no carried-over points and are not affected.
    side_probes : int
        Slanted searches a frame for side faces (the bacteria engine; 0, the default: none): from
        the reported points, probes to the left and right try windows stretched along a
        vertical plane whose disparity changes along the row, and a face that matches grows
        across (:func:`quorumstereo.colony._side_faces`). The sides of boxes seen obliquely and
        the walls the robot drives along change their disparity by up to a pixel per column,
        which no upright window matches. Each new face costs one search (a face grows on at
        most ``4 side_probes`` narrower ones); the nearest points are tried first. 8 finds the
        oblique side of the box in ``tests/test_side_faces.py`` (31 points there instead of 2,
        none more than 1 px off) at about 0.15 ms a frame in a stream; off by default, as the
        closed loop on the dev rooms did no better with it (seed 100: 16 goals and 1 room with a
        contact either way; seed 101: 14 goals, 1 contact room instead of 0). Middlebury's scenes
        face the cameras: on their ten, 400 searches a frame found 3 points in all.
    side_similarity : float
        Least similarity of a side-face point's slanted window (it takes no whole-ray test).
    check_level : int
        Pyramid level of the left-right and receptor tests (capped by ``levels``; the scan
        engine, which has no pyramid, tests at full resolution).
    vertical_offset_px : int or "auto"
        Residual vertical offset of the right image (``v_right = v_left + dv``) that the
        fitness tolerates: a rig knocked after calibration. ``"auto"`` measures it on the
        first frame (:func:`quorumstereo.locator.estimate_vertical_offset`, which costs one
        extra colony run) and keeps it for the stream.
    max_vertical_offset_px : int
        Largest offset ``"auto"`` considers.

    Obstacles
    ---------
    floor_tolerance_m, link_radius_m, min_obstacle_points : float, float, int
    """

    engine: str = "bacteria"
    agents: int = 300
    seed: int = 0
    depth_range: tuple[float, float] | None = None
    volume_width_m: float = 3.0
    volume_height_m: float = 2.0
    floor_margin_m: float = 0.1
    similarity: str = "zncc"
    window: int = 9
    coarse_window: int = 5
    texture_min: float = 24.0
    texture_scale: float = 40.0
    base_levels: int = 2
    faint_texture_min: float = 3.0
    faint_similarity: float = 0.6
    repeat_budget: int = 32
    levels: int | None = None
    iterations: int = 4
    stream_iterations: int | None = 1
    settle_fitness: float = 0.4
    quorum_radius_m: float = 0.3
    quorum_threshold: int = 3
    quorum_share: float = 0.3
    recruit_share: float = 0.4
    avoid_floor: bool = True
    floor_skip_similarity: float | None = 0.8
    barren_repulsion: float = 2.0
    flat_receptor_std: float = 0.0
    edge_recruitment: bool = True
    silhouette_sides: bool = True
    quorum_bonus: float = 0.25
    immigration: float = 0.3
    entry_immigration: float = 0.2
    entry_strip_px: int = 24
    refine_radius_px: int = 2
    tumble_tries: int = 8
    stop_fraction: float = 0.05
    min_similarity: float = 0.7
    uniqueness: float = 0.8
    uniqueness_span_px: int | None = None
    lr_tolerance_px: float = 1.0
    consistency_px: int | None = 6
    check_level: int = 1
    side_probes: int = 0
    side_similarity: float = 0.85
    receptor_tolerance_px: float = 0.5
    track_tolerance_px: float = 0.5
    track_local_px: float = 2.0
    tracked_neighbour_px: float = 6.0
    vertical_offset_px: int | str = 0
    max_vertical_offset_px: int = 4
    floor_tolerance_m: float = 0.06
    link_radius_m: float = 0.25
    min_obstacle_points: int = 3

    def __post_init__(self) -> None:
        if self.engine not in ENGINES:
            raise ValueError(f"engine must be one of {', '.join(ENGINES)}; got {self.engine!r}")
        if self.similarity not in ("zncc", "ssd"):
            raise ValueError(f"similarity must be one of zncc, ssd; got {self.similarity!r}")
        _int_in("agents", self.agents, 1, 100_000)
        _int_in("seed", self.seed, 0, 2**32 - 1)
        _int_in("window", self.window, 3, 31)
        _int_in("coarse_window", self.coarse_window, 3, 15)
        if self.window % 2 == 0 or self.coarse_window % 2 == 0:
            raise ValueError(f"window sizes must be odd; got window={self.window}, coarse_window={self.coarse_window}")
        if self.levels is not None:
            _int_in("levels", self.levels, 0, 3)
        _int_in("iterations", self.iterations, 0, 1000)
        if self.stream_iterations is not None:
            _int_in("stream_iterations", self.stream_iterations, 0, 1000)
        _int_in("quorum_threshold", self.quorum_threshold, 0, 100_000)
        _int_in("refine_radius_px", self.refine_radius_px, 1, 16)
        _int_in("entry_strip_px", self.entry_strip_px, 1, 4096)
        _int_in("base_levels", self.base_levels, 0, 2)
        _int_in("tumble_tries", self.tumble_tries, 1, 1000)
        if self.uniqueness_span_px is not None:
            _int_in("uniqueness_span_px", self.uniqueness_span_px, 0, 4096)
        _int_in("check_level", self.check_level, 0, 3)
        _int_in("side_probes", self.side_probes, 0, 100_000)
        _int_in("repeat_budget", self.repeat_budget, 0, 100_000)
        if self.consistency_px is not None:
            _int_in("consistency_px", self.consistency_px, 0, 32)
        if self.vertical_offset_px != "auto":
            _int_in("vertical_offset_px", self.vertical_offset_px, -64, 64)
        _int_in("max_vertical_offset_px", self.max_vertical_offset_px, 0, 64)
        _int_in("min_obstacle_points", self.min_obstacle_points, 1, 100_000)
        for name in ("volume_width_m", "volume_height_m", "quorum_radius_m", "link_radius_m", "texture_scale"):
            _positive(name, getattr(self, name))
        for name in ("floor_margin_m", "floor_tolerance_m", "texture_min", "faint_texture_min", "lr_tolerance_px", "quorum_bonus",
                     "barren_repulsion", "receptor_tolerance_px", "track_tolerance_px",
                     "track_local_px", "tracked_neighbour_px", "flat_receptor_std"):
            _non_negative(name, getattr(self, name))
        for name in ("quorum_share", "recruit_share", "stop_fraction", "uniqueness", "immigration",
                     "entry_immigration"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and 0.0 <= v <= 1.0):
                raise ValueError(f"{name} must be in [0, 1]; got {v!r}")
        if self.floor_skip_similarity is not None:
            v = self.floor_skip_similarity
            if isinstance(v, bool) or not (isinstance(v, (int, float)) and -1.0 <= v <= 1.0):
                raise ValueError(f"floor_skip_similarity must be None or in [-1, 1]; got {v!r}")
        for name in ("min_similarity", "settle_fitness", "side_similarity", "faint_similarity"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and -1.0 <= v <= 1.0):
                raise ValueError(f"{name} must be in [-1, 1]; got {v!r}")
        if self.quorum_share + self.recruit_share > 1.0 + 1e-12:
            raise ValueError(f"quorum_share + recruit_share must be at most 1; got {self.quorum_share} + {self.recruit_share}")
        if self.depth_range is not None:
            try:
                zn, zf = (float(x) for x in self.depth_range)
            except (TypeError, ValueError):
                raise ValueError(f"depth_range must be (near, far) in metres; got {self.depth_range!r}") from None
            if not (math.isfinite(zn) and math.isfinite(zf) and 0 < zn < zf):
                raise ValueError(f"depth_range must satisfy 0 < near < far (metres); got {self.depth_range!r}")
            object.__setattr__(self, "depth_range", (zn, zf))

    def replace(self, **changes) -> "LocatorConfig":
        """A copy with some fields changed (validated)."""
        unknown = set(changes) - {f.name for f in fields(self)}
        if unknown:
            raise ValueError(f"unknown LocatorConfig fields: {', '.join(sorted(unknown))}")
        return replace(self, **changes)

    def to_dict(self) -> dict:
        d = asdict(self)
        if d["depth_range"] is not None:
            d["depth_range"] = list(d["depth_range"])
        return d


def _int_in(name: str, v, lo: int, hi: int) -> None:
    if isinstance(v, bool) or not isinstance(v, int) or not (lo <= v <= hi):
        raise ValueError(f"{name} must be an integer in [{lo}, {hi}]; got {v!r}")


def _positive(name: str, v) -> None:
    if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
        raise ValueError(f"{name} must be a positive number; got {v!r}")


def _non_negative(name: str, v) -> None:
    if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
        raise ValueError(f"{name} must be a non-negative number; got {v!r}")
