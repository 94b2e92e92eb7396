"""Motion policy: from located obstacles to a command for a differential-drive robot.

The paper's third element (its Figure 5): "application of motion policies according to the
information feedback". :func:`decide` is a reactive policy: it turns the obstacles of the
current frame (and, when there is one, a recent obstacle map) into a linear and an angular
velocity plus a discrete action for robots that only know a few moves, and says why.

Conventions, stated once
------------------------
Everything is in the **rig frame** (metres, ``x`` right, ``y`` up, ``z`` forward, see
:mod:`quorumstereo.rig`); the robot is assumed to turn about the rig origin (put the rig above
the axle's midpoint, or accept the difference as part of the margin). A **heading** or
**bearing** ``theta`` is an angle in the horizontal plane, measured from the forward axis,
**positive to the left** (counter-clockwise seen from above); the direction of heading
``theta`` is ``(x, z) = (-sin theta, cos theta)``. The **angular velocity** is positive for a
turn to the left (counter-clockwise seen from above), the convention of ROS's ``Twist``
(REP 103); the linear velocity is positive forward. Units: m, m/s, rad, rad/s; time in integer
nanoseconds.

How it decides
--------------
The robot's **corridor** is the strip ``|lateral| <= robot_width_m / 2 + safety_margin_m``
along a heading. Obstacles (their points when given, else their box footprints) inside the
height band that matters (between ``floor_tolerance_m`` above the floor and ``robot_height_m +
overhead_margin_m``: a table top just above the robot blocks it too, as its thin legs may go
unseen) become 2D points ``(x, z)``. The candidate headings are a fan every
``heading_step_deg`` round the circle (fixed in the world when the pose is known, so that a
turn of a few degrees does not move them), straight ahead, and the goal's own bearing. For each
the free distance is how far along it the corridor is empty. The policy takes, among the headings free at least
``admit_distance_m`` (or to the goal), the one that best trades the angle to the goal's bearing
against falling short of ``lookahead_m``, with a little hysteresis; with none, it searches again
with the narrower ``narrow_margin_m`` (a gap the robot still fits through), and with none still,
the most open heading, turning in place. The speed falls smoothly from ``max_linear_mps`` at
``slow_distance_m`` to zero at ``stop_distance_m``, over the fan of headings between the present
and the chosen one, and also near obstacles just beside the corridor. The command is then
checked along the arc it drives over ``arc_horizon_s``: the speed is cut until no known point
comes nearer the robot's centre than its radius plus ``arc_margin_m`` (turning in place stays
allowed). A last, separate guard makes the forward speed zero whenever anything lies in the
straight corridor within ``stop_distance_m``: the policy never drives forward into an obstacle it
knows of. :class:`MotionPolicy`, given poses and times, also notices when the robot makes no
progress to its goal for ``stuck_time_s`` and escapes to a side for a while.

With a pose and a goal point, :class:`MotionPolicy` steers by the goal's straight bearing until
it has made no progress for ``plan_when_stuck_s``, and from then on by a route: every
``plan_every_s`` it searches a path to the goal on a grid of all
the points it knows (this frame's and the map's, in the world frame; unknown space is free) with
:class:`quorumstereo.planner.GridPlanner`, and steers at the path's next point (up to
``plan_lookahead_m`` ahead). The heading search above then runs about that bearing, so what is
in view still decides the way; the command's :attr:`Reason.route` says what the route bends
round (or that there is none: the known points close the way, and the straight bearing is used).

:func:`safety_status` is the stop/go output alone (danger within ``danger_distance_m`` in the
corridor, and separately in a zone on each side), for robots that only need a brake.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields, replace
from typing import Sequence

import numpy as np

from .obstacles import Obstacle

__all__ = ["PolicyConfig", "Command", "Reason", "SafetyStatus", "MotionPolicy", "decide", "safety_status",
           "obstacle_points_xz", "goal_bearing", "SeenGround", "ACTIONS", "REASONS"]

#: Discrete actions, for robots that only know a few moves.
ACTIONS = ("forward", "turn_left", "turn_right", "stop", "back_off")
#: How :class:`MotionPolicy` picks its command with a pose and a goal point: ``headings`` (the
#: corridor search of :func:`decide`, steered by the goal's bearing or the route's next point)
#: or ``arcs`` (the sampled arcs of :func:`_arc_decide`, scored by the route's cost to go).
CONTROLLERS = ("headings", "arcs")
#: Kinds of :class:`Reason`.
REASONS = ("goal_reached", "clear", "slow", "avoid", "blocked", "stop", "back_off")

#: Escapes steer this far to the side of the goal's bearing (sideways, a little forward: not back
#: into what the robot saw long ago).
_ESCAPE_RAD = math.radians(80.0)
#: Tags of 2D points that are not an obstacle's: a point of the map, a located point outside any obstacle.
TAG_MAP = -1
TAG_POINT = -2


def _num(name: str, v, *, lo: float | None = None, positive: bool = False) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)) or not math.isfinite(v):
        raise ValueError(f"{name} must be a finite number; got {v!r}")
    v = float(v)
    if positive and v <= 0:
        raise ValueError(f"{name} must be positive; got {v!r}")
    if lo is not None and v < lo:
        raise ValueError(f"{name} must be >= {lo}; got {v!r}")
    return v


@dataclass(frozen=True)
class PolicyConfig:
    """Configuration of the motion policy (metres, m/s, rad, rad/s).

    Robot
    -----
    robot_width_m : float
        Width of the robot (its footprint fits in a circle of this diameter about the rig).
    robot_height_m : float
        Height of the robot above the floor: anything entirely higher than this plus
        ``overhead_margin_m`` is ignored (a shelf high above it).
    overhead_margin_m : float
        What hangs less than this above the robot's top still blocks its way: a table top the
        robot would fit under stands on legs too thin to be relied on (stereo often misses
        them), so the robot goes round the table rather than under it. 0: drive under anything
        higher than the robot.
    mount_height_m : float
        Height of the rig above the floor (the rig frame's ``y = -mount_height_m`` is the floor).
    floor_tolerance_m : float
        Anything entirely lower than this above the floor is floor, not an obstacle.
    safety_margin_m : float
        Added to half the width on each side: the corridor's half-width.

    Speeds and distances
    --------------------
    max_linear_mps, max_angular_rps : float
    stop_distance_m : float
        Nothing in the straight corridor within this forward distance lets the robot move forward.
    slow_distance_m : float
        Beyond it, full speed; between stop and slow, the speed falls linearly.
    danger_distance_m : float
        Reach of the stop/go safety output (:func:`safety_status`).
    side_zone_m : float
        Width of the zones left and right of the corridor, for the safety output and the
        slow-down near obstacles just beside the path.
    back_off_distance_m : float
        Something in the corridor nearer than this: back off (if nothing known lies behind).
    back_off_mps : float
        Speed of backing off (positive number; the command's velocity is negative).

    Goal
    ----
    goal_bearing_rad : float
        Bearing of the goal in the rig frame (positive left) when no goal point is given.
    goal_xz_m : (float, float) or None
        Goal point ``(x, z)`` in the world frame (the frame of ``T_world_rig``, whose ``x-z``
        plane is the floor's); with a pose, the policy steers to it and stops there.
    goal_tolerance_m : float
        Distance at which the goal point is reached (by the pose given: aim tighter than the
        tolerance a judge of the true position allows, for the odometry drifts).

    Search over headings
    --------------------
    heading_step_deg : float
        Spacing of the candidate headings (a full turn is searched; with a pose the fan is
        fixed in the world); straight ahead and the goal's bearing are candidates too.
    lookahead_m : float
        A heading is clear when its corridor is free this far (or to the goal).
    admit_distance_m : float
        Headings free at least this far (or to the goal) may be chosen; among them the cost is
        the angle to the goal plus ``shortfall_weight`` (rad) times the share of ``lookahead_m``
        they fall short of.
    shortfall_weight : float
    turn_gain : float
        Angular velocity per radian of heading error (1/s).
    turn_in_place_deg : float
        Beyond this heading error, the robot turns in place. Keep it inside the cameras' half
        field of view, so that the robot only drives towards what it has seen.
    hysteresis_deg : float
        A new heading must be this much nearer the goal than the previous one to be taken.
    forward_action_deg : float
        Below this heading error (and moving), the discrete action is ``forward``.

    Safety along the path
    ---------------------
    narrow_margin_m : float
        When no heading is clear with ``safety_margin_m``, the headings are searched again with
        this smaller margin (a narrow gap the robot still fits through); the stop guard then
        uses the same, narrower corridor. So too when a route is followed (see ``plan_every_s``)
        and its next point's bearing is free with this margin only: the planner keeps that
        clearance, and a wider way elsewhere would leave the route (rendered rooms, dev seed
        101 #6: a row of boxes with 0.65 m gaps, the robot turned to and fro at a gap's mouth).
    arc_horizon_s : float
        The command is checked along the arc the robot would drive in this time: no known
        point may come nearer the robot's centre than ``robot_width_m / 2 + arc_margin_m``
        (nor nearer than it already is, for one that is nearer already); the speed is cut
        until the arc is clear (turning in place is always allowed: the footprint is a circle
        about the rig).
    arc_margin_m : float

    Getting unstuck (:class:`MotionPolicy` with a pose, a goal point and times)
    ---------------------------------------------------------------------------
    stuck_time_s : float
        No progress of ``stuck_progress_m`` towards the goal in this time: the robot escapes
        (0: never). It then steers for ``escape_time_s`` (longer each time) to a heading 80
        degrees to the side of the goal's, the more open side first, then alternating.
    stuck_progress_m, escape_time_s : float

    Route (:class:`MotionPolicy` with a pose and a goal point)
    ---------------------------------------------------------
    plan_every_s : float
        Every this often a path to the goal is searched on a grid of the known points
        (:class:`quorumstereo.planner.GridPlanner`, unknown space free), and the policy steers
        by the bearing of a point of that path instead of the goal's straight bearing (0: never,
        straight bearing only). Without a path (the known points close the way), the straight
        bearing, and the command says so.
    plan_when_stuck_s : float
        The route is followed only once the robot has made no progress towards the goal (by
        ``stuck_progress_m``) for this long, and from then on until the goal; before, the
        straight bearing, whose reactive layer threads narrower gaps than the route's
        clearance admits (0: the route from the start). Rendered rooms, dev seed 100: with the
        route from the start an easy room whose straight way passes a 0.5 m gap turned into a
        detour and a dead end; the route is for what the reactive layer cannot get out of.
    plan_clearance_m : float
        The path keeps the robot's centre at least this far from every known point. Keep it
        at least ``robot_width_m / 2 + narrow_margin_m``, the narrowest corridor the reactive
        layer drives through: a route through a gap the reactive layer refuses leaves the robot
        turning to and fro in front of it.
    plan_comfort_m : float
        Paths prefer to keep this far from points (between the two, cells cost more).
    plan_unseen_cost : float
        Each cell of ground the cameras have not looked at (:class:`SeenGround`) costs the
        planner this many times as much (1: no difference, unknown ground is as good as seen
        ground). The ground behind a wall is never seen, so a route round the far end of the
        part of a wall seen so far costs more than one through the room: without it the route
        often left the room through unknown ground beyond a wall, and the robot drove back
        and forth towards the wall's end (rendered room 103 #12, dev, perfect perception).
    plan_lookahead_m : float
        The point steered at lies up to this far from the robot: among the points a straight
        segment reaches without entering the clearance, the one of least length plus cost to
        go (:meth:`quorumstereo.planner.Plan.carrot`); a heading then need only be free to that
        point (at least 0.5 m) to be admitted.
    controller : {"headings", "arcs"}
        How :class:`MotionPolicy` picks its command when it has a pose and a goal point.
        ``"headings"`` (the default): the corridor search of :func:`decide`, steered by the
        goal's straight bearing, or by the route once ``plan_when_stuck_s`` has passed.
        ``"arcs"``: the route is planned from the start, and a fan of arcs (speed, turn rate)
        is scored by the route's cost to go at their ends (:func:`_arc_decide`, which keeps the
        stop rule); the escape rule stays, and without a route it falls back to the headings.

    Looking first (the arc controller)
    ----------------------------------
    look_first : bool
        An arc that moves must keep the robot's footprint on ground the cameras have looked at
        (:class:`SeenGround`: in the view of both cameras, within ``view_range_m``, not hidden
        behind a located point; or near the robot, or near where it started). Turning in place
        is always allowed, and held back by unseen ground the robot turns rather than waits, so
        it looks before it drives. The rig sees 30 degrees either side and both cameras together
        even less near it: without this, an arc that curves round a corner drives into ground
        that was never in view (rendered room 101 #16, dev: a box beside the path was never in
        both views within 3 m, and the robot grazed it).
    view_half_angle_deg, view_baseline_m : float
        The cameras' half field of view less a border the matching windows cannot use (the
        paper's rig: 30 - 2 degrees), and their baseline. :func:`quorumstereo.simulate.simulate_room`
        sets both from its rig.
    view_range_m : (float, float)
        Near and far limit (metres) of the ground the cameras are trusted to have seen: the
        locator's nearest depth, and a distance at which obstacles are found in a frame or two.
    start_free_m : float
        The robot starts on free ground: this far round its first pose counts as seen.
    """

    robot_width_m: float = 0.40
    robot_height_m: float = 0.60
    overhead_margin_m: float = 0.40
    mount_height_m: float = 0.50
    floor_tolerance_m: float = 0.06
    safety_margin_m: float = 0.10
    max_linear_mps: float = 0.50
    max_angular_rps: float = 1.50
    stop_distance_m: float = 0.40
    slow_distance_m: float = 1.20
    danger_distance_m: float = 0.60
    side_zone_m: float = 0.30
    back_off_distance_m: float = 0.26
    back_off_mps: float = 0.10
    goal_bearing_rad: float = 0.0
    goal_xz_m: tuple[float, float] | None = None
    goal_tolerance_m: float = 0.15
    heading_step_deg: float = 5.0
    lookahead_m: float = 1.8
    admit_distance_m: float = 1.0
    shortfall_weight: float = 1.0
    turn_gain: float = 2.0
    turn_in_place_deg: float = 25.0
    hysteresis_deg: float = 10.0
    forward_action_deg: float = 15.0
    narrow_margin_m: float = 0.05
    arc_horizon_s: float = 1.0
    arc_margin_m: float = 0.06
    stuck_time_s: float = 10.0
    stuck_progress_m: float = 0.3
    escape_time_s: float = 5.0
    plan_every_s: float = 0.2
    plan_when_stuck_s: float = 4.0
    plan_clearance_m: float = 0.25
    plan_comfort_m: float = 0.45
    plan_lookahead_m: float = 1.2
    plan_unseen_cost: float = 1.0
    controller: str = "headings"
    look_first: bool = False
    view_half_angle_deg: float = 28.0
    view_baseline_m: float = 0.28
    view_range_m: tuple[float, float] = (0.3, 2.0)
    start_free_m: float = 0.45

    def __post_init__(self) -> None:
        if self.controller not in CONTROLLERS:
            raise ValueError(f"controller must be one of {', '.join(CONTROLLERS)}; got {self.controller!r}")
        for f in fields(self):
            if f.name in ("goal_xz_m", "controller", "look_first", "view_range_m"):
                continue
            positive = f.name not in ("goal_bearing_rad", "floor_tolerance_m", "safety_margin_m", "shortfall_weight",
                                      "hysteresis_deg", "back_off_distance_m", "side_zone_m", "narrow_margin_m",
                                      "arc_horizon_s", "arc_margin_m", "stuck_time_s", "overhead_margin_m",
                                      "plan_every_s", "plan_when_stuck_s", "view_baseline_m", "start_free_m")
            lo = None if f.name == "goal_bearing_rad" else 0.0
            object.__setattr__(self, f.name, _num(f.name, getattr(self, f.name), lo=lo, positive=positive))
        if self.goal_xz_m is not None:
            try:
                gx, gz = (float(v) for v in self.goal_xz_m)
            except (TypeError, ValueError):
                raise ValueError(f"goal_xz_m must be (x, z) in metres or None; got {self.goal_xz_m!r}") from None
            if not (math.isfinite(gx) and math.isfinite(gz)):
                raise ValueError(f"goal_xz_m must be finite; got {self.goal_xz_m!r}")
            object.__setattr__(self, "goal_xz_m", (gx, gz))
        if self.stop_distance_m >= self.slow_distance_m:
            raise ValueError(f"stop_distance_m ({self.stop_distance_m}) must be smaller than "
                             f"slow_distance_m ({self.slow_distance_m})")
        if self.floor_tolerance_m >= self.robot_height_m:
            raise ValueError("floor_tolerance_m must be smaller than robot_height_m")
        if self.heading_step_deg > 45:
            raise ValueError(f"heading_step_deg must be in (0, 45]; got {self.heading_step_deg}")
        if self.plan_comfort_m < self.plan_clearance_m:
            raise ValueError(f"plan_comfort_m ({self.plan_comfort_m}) must not be smaller than plan_clearance_m "
                             f"({self.plan_clearance_m})")
        if self.plan_unseen_cost < 1.0:
            raise ValueError(f"plan_unseen_cost must be at least 1 (1: unseen ground costs what seen ground "
                             f"does); got {self.plan_unseen_cost}")
        if not isinstance(self.look_first, (bool, np.bool_)):
            raise ValueError(f"look_first must be True or False; got {self.look_first!r}")
        object.__setattr__(self, "look_first", bool(self.look_first))
        vr = self.view_range_m
        if isinstance(vr, (str, bytes)) or not hasattr(vr, "__len__") or len(vr) != 2:
            raise ValueError(f"view_range_m must be (near, far) in metres; got {vr!r}")
        near, far = (_num("view_range_m", v, lo=0.0) for v in vr)
        if not near < far:
            raise ValueError(f"view_range_m must be (near, far) with near < far; got {self.view_range_m!r}")
        object.__setattr__(self, "view_range_m", (near, far))
        if self.view_half_angle_deg >= 90:
            raise ValueError(f"view_half_angle_deg must be in (0, 90); got {self.view_half_angle_deg}")
        if self.narrow_margin_m > self.safety_margin_m:
            raise ValueError(f"narrow_margin_m ({self.narrow_margin_m}) must not exceed safety_margin_m "
                             f"({self.safety_margin_m})")

    @property
    def band_top_m(self) -> float:
        """Top of the height band that blocks the robot, above the floor: ``robot_height_m +
        overhead_margin_m``."""
        return self.robot_height_m + self.overhead_margin_m

    @property
    def corridor_half_width_m(self) -> float:
        """``robot_width_m / 2 + safety_margin_m``."""
        return 0.5 * self.robot_width_m + self.safety_margin_m

    def replace(self, **changes) -> "PolicyConfig":
        """A copy with some fields changed (validated)."""
        unknown = set(changes) - {f.name for f in fields(self)}
        if unknown:
            raise ValueError(f"unknown PolicyConfig fields: {', '.join(sorted(unknown))}")
        return replace(self, **changes)

    def to_dict(self) -> dict:
        d = asdict(self)
        if d["goal_xz_m"] is not None:
            d["goal_xz_m"] = list(d["goal_xz_m"])
        return d


def _fin(x) -> float | None:
    if x is None:
        return None
    x = float(x)
    return x if math.isfinite(x) else None


@dataclass(frozen=True)
class Reason:
    """Why a command was given, as data and as a short sentence.

    Attributes
    ----------
    kind : str
        One of :data:`REASONS`.
    text : str
        A short human sentence.
    obstacle_id : int or None
        The obstacle (its ``Obstacle.id`` this frame) that caused it, if one did.
    source : str or None
        What the cause is: ``"obstacle"``, ``"map"`` (a point of the recent map), ``"point"``
        (a located point outside any obstacle), or ``None``.
    distance_m : float or None
        Forward distance of the cause (along the heading concerned).
    heading_rad : float
        The heading chosen (rig frame, positive left).
    gap_rad : (float, float) or None
        The run of clear headings the chosen one belongs to, ``(right end, left end)``.
    goal_bearing_rad : float
        The bearing steered by: the goal's, or that of the planned route's next point.
    route : str or None
        The planned route behind ``goal_bearing_rad``, when there is one (its length, the
        obstacle it bends around), or why there is none.
    """

    kind: str
    text: str
    obstacle_id: int | None = None
    source: str | None = None
    distance_m: float | None = None
    heading_rad: float = 0.0
    gap_rad: tuple[float, float] | None = None
    goal_bearing_rad: float = 0.0
    route: str | None = None

    def to_dict(self) -> dict:
        return {"kind": self.kind, "text": self.text, "route": self.route,
                "obstacle_id": None if self.obstacle_id is None else int(self.obstacle_id),
                "source": self.source, "distance_m": _fin(self.distance_m),
                "heading_rad": _fin(self.heading_rad) or 0.0,
                "gap_rad": None if self.gap_rad is None else [_fin(self.gap_rad[0]), _fin(self.gap_rad[1])],
                "goal_bearing_rad": _fin(self.goal_bearing_rad) or 0.0}


@dataclass(frozen=True)
class SafetyStatus:
    """Stop/go output: is anything dangerously near in the corridor, or beside it?

    Attributes
    ----------
    go : bool
        Nothing within ``danger_distance_m`` in the corridor.
    danger, left_danger, right_danger : bool
        Something within ``danger_distance_m`` in the corridor, in the left zone, in the right
        zone (zones: ``side_zone_m`` wide, beside the corridor).
    nearest_m, nearest_left_m, nearest_right_m : float or None
        Nearest forward distance in each (within ``lookahead_m``; ``None``: nothing).
    obstacle_id : int or None
        The obstacle nearest in the corridor, if it is one.
    danger_distance_m : float
    """

    go: bool
    danger: bool
    left_danger: bool
    right_danger: bool
    nearest_m: float | None
    nearest_left_m: float | None
    nearest_right_m: float | None
    obstacle_id: int | None
    danger_distance_m: float

    def to_dict(self) -> dict:
        return {"go": bool(self.go), "danger": bool(self.danger), "left_danger": bool(self.left_danger),
                "right_danger": bool(self.right_danger), "nearest_m": _fin(self.nearest_m),
                "nearest_left_m": _fin(self.nearest_left_m), "nearest_right_m": _fin(self.nearest_right_m),
                "obstacle_id": None if self.obstacle_id is None else int(self.obstacle_id),
                "danger_distance_m": float(self.danger_distance_m)}


@dataclass(frozen=True)
class Command:
    """A command for a differential-drive robot.

    Attributes
    ----------
    linear_mps : float
        Forward velocity (negative: backwards).
    angular_rps : float
        Turn rate, positive to the left (counter-clockwise seen from above).
    action : str
        One of :data:`ACTIONS`.
    reason : Reason
    safety : SafetyStatus
    heading_rad : float
        Heading the policy steers to (rig frame, positive left).
    t_ns : int or None
        Time of the frame it answers, integer nanoseconds.
    """

    linear_mps: float
    angular_rps: float
    action: str
    reason: Reason
    safety: SafetyStatus
    heading_rad: float = 0.0
    t_ns: int | None = None

    def to_dict(self) -> dict:
        """JSON-ready (no NaN or infinity)."""
        return {"t_ns": None if self.t_ns is None else int(self.t_ns),
                "linear_mps": _fin(self.linear_mps) or 0.0, "angular_rps": _fin(self.angular_rps) or 0.0,
                "action": self.action, "heading_rad": _fin(self.heading_rad) or 0.0,
                "reason": self.reason.to_dict(), "safety": self.safety.to_dict()}


# ------------------------------------------------------------------ inputs to 2D points
def goal_bearing(goal_xz_m, T_world_rig) -> tuple[float, float]:
    """Bearing (rad, rig frame, positive left) and distance (m) of a world goal point ``(x, z)``.

    Parameters
    ----------
    goal_xz_m : (2,) float
        Goal in the world frame, on the floor plane ``x-z``.
    T_world_rig : (4, 4) float ndarray
        Pose of the rig in the world.
    """
    T = np.asarray(T_world_rig, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise ValueError(f"T_world_rig must be a finite (4, 4) matrix; got shape {T.shape}")
    g = np.array([goal_xz_m[0], T[1, 3], goal_xz_m[1]], float)
    p = T[:3, :3].T @ (g - T[:3, 3])
    return math.atan2(-p[0], p[2]), math.hypot(p[0], p[2])


def _in_band_y(y_lo, y_hi, config: PolicyConfig):
    """Whether a vertical extent (rig ``y``) overlaps the band that matters (from the floor
    tolerance to the robot's height plus the overhead margin)."""
    floor = -config.mount_height_m
    return (y_hi >= floor + config.floor_tolerance_m) & (y_lo <= floor + config.band_top_m)


def obstacle_points_xz(obstacles: Sequence[Obstacle] = (), *, points=None, point_obstacle=None, map_xz=None,
                       config: PolicyConfig | None = None, spacing_m: float = 0.05) -> tuple[np.ndarray, np.ndarray]:
    """The 2D points ``(x, z)`` (rig frame) the policy steers by, each with its tag.

    Parameters
    ----------
    obstacles : sequence of Obstacle
        Obstacles whose points are not given are represented by their box's footprint
        (the rectangle from ``bbox_min`` to ``bbox_max`` in ``x``, ``nearest_distance`` to
        ``bbox_max`` in ``z``), sampled every ``spacing_m``, if their box meets the height band.
    points : (N, 3) float ndarray, optional
        Located points (rig frame); only those inside the height band are kept.
    point_obstacle : (N,) int ndarray, optional
        Obstacle id of each point (``-1`` none), as ``LocateResult.obstacle``. Without it,
        every point is tagged :data:`TAG_POINT`.
    map_xz : (M, 2) float ndarray, optional
        A recent obstacle map, ``(x, z)`` rig frame (already in the band), tagged :data:`TAG_MAP`.
    config : PolicyConfig, optional

    Returns
    -------
    xz : (K, 2) float64 ndarray
    tag : (K,) int64 ndarray
        Obstacle id, :data:`TAG_MAP` or :data:`TAG_POINT`.
    """
    cfg = config or PolicyConfig()
    xs, tags = [], []
    with_points: set[int] = set()
    if points is not None:
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        if point_obstacle is None:
            ids = np.full(p.shape[0], TAG_POINT, np.int64)
        else:
            ids = np.asarray(point_obstacle, dtype=np.int64).reshape(-1)
            if ids.shape[0] != p.shape[0]:
                raise ValueError(f"point_obstacle has {ids.shape[0]} ids for {p.shape[0]} points")
            ids = np.where(ids >= 0, ids, TAG_POINT)
        ok = np.all(np.isfinite(p), axis=1) & _in_band_y(p[:, 1], p[:, 1], cfg)
        xs.append(p[ok][:, [0, 2]])
        tags.append(ids[ok])
        with_points = {int(i) for i in np.unique(ids) if i >= 0}
    for ob in obstacles:
        if int(ob.id) in with_points:
            continue
        lo, hi = np.asarray(ob.bbox_min, float), np.asarray(ob.bbox_max, float)
        if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
            continue
        if not bool(_in_band_y(lo[1], hi[1], cfg)):
            continue
        z0 = float(ob.nearest_distance) if math.isfinite(ob.nearest_distance) else float(lo[2])
        z0 = min(max(z0, lo[2]), hi[2])
        x = np.linspace(lo[0], hi[0], max(2, int(math.ceil((hi[0] - lo[0]) / spacing_m)) + 1))
        z = np.linspace(z0, hi[2], max(2, int(math.ceil((hi[2] - z0) / spacing_m)) + 1))
        edge = np.vstack([np.c_[x, np.full_like(x, z0)], np.c_[x, np.full_like(x, hi[2])],
                          np.c_[np.full_like(z, lo[0]), z], np.c_[np.full_like(z, hi[0]), z]])
        xs.append(edge)
        tags.append(np.full(edge.shape[0], int(ob.id), np.int64))
    if map_xz is not None:
        m = np.asarray(map_xz, dtype=np.float64).reshape(-1, 2)
        m = m[np.all(np.isfinite(m), axis=1)]
        xs.append(m)
        tags.append(np.full(m.shape[0], TAG_MAP, np.int64))
    if not xs:
        return np.zeros((0, 2)), np.zeros(0, np.int64)
    return np.vstack(xs), np.concatenate(tags)


def _source(tag: int) -> str:
    return "obstacle" if tag >= 0 else ("map" if tag == TAG_MAP else "point")


def _what(tag: int) -> str:
    return f"obstacle {tag}" if tag >= 0 else ("a mapped obstacle" if tag == TAG_MAP else "a located point")


def _wrap(a):
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def _deg(a: float) -> str:
    return f"{math.degrees(a):+.0f} deg"


# ------------------------------------------------------------------ safety
def _safety_from_xz(xz: np.ndarray, tag: np.ndarray, cfg: PolicyConfig) -> SafetyStatus:
    c = cfg.corridor_half_width_m
    x, z = xz[:, 0], xz[:, 1]
    ahead = (z > 0) & (z <= cfg.lookahead_m)
    zones = {"mid": ahead & (np.abs(x) <= c), "left": ahead & (x < -c) & (x >= -c - cfg.side_zone_m),
             "right": ahead & (x > c) & (x <= c + cfg.side_zone_m)}
    near, oid = {}, None
    for k, m in zones.items():
        if m.any():
            i = np.flatnonzero(m)[np.argmin(z[m])]
            near[k] = float(z[i])
            if k == "mid" and tag[i] >= 0:
                oid = int(tag[i])
        else:
            near[k] = None
    dd = cfg.danger_distance_m

    def danger(v):
        return v is not None and v <= dd

    return SafetyStatus(go=not danger(near["mid"]), danger=danger(near["mid"]), left_danger=danger(near["left"]),
                        right_danger=danger(near["right"]), nearest_m=near["mid"], nearest_left_m=near["left"],
                        nearest_right_m=near["right"], obstacle_id=oid, danger_distance_m=dd)


def safety_status(obstacles: Sequence[Obstacle] = (), *, points=None, point_obstacle=None, map_xz=None,
                  config: PolicyConfig | None = None) -> SafetyStatus:
    """Stop/go: is anything within ``danger_distance_m`` in the corridor, or in a side zone?

    Same inputs as :func:`decide`. The corridor is ``|x| <= robot_width_m / 2 +
    safety_margin_m``, straight ahead; the left zone is the ``side_zone_m`` beyond its left
    edge (``x < 0``), the right zone beyond its right edge.
    """
    cfg = config or PolicyConfig()
    xz, tag = obstacle_points_xz(obstacles, points=points, point_obstacle=point_obstacle, map_xz=map_xz, config=cfg)
    return _safety_from_xz(xz, tag, cfg)


# ------------------------------------------------------------------ the policy
def _free_distances(xz: np.ndarray, headings: np.ndarray, c: float, cap: float) -> tuple[np.ndarray, np.ndarray]:
    """Free distance along each heading's corridor (capped), and the index of the limiting point (-1 none)."""
    n_h = headings.size
    if xz.shape[0] == 0:
        return np.full(n_h, cap), np.full(n_h, -1, np.int64)
    sn, cs = np.sin(headings)[:, None], np.cos(headings)[:, None]
    x, z = xz[None, :, 0], xz[None, :, 1]
    s = -x * sn + z * cs           # along the heading
    lat = x * cs + z * sn          # to its right
    blocked = (np.abs(lat) <= c) & (s > 0) & (s < cap)
    s = np.where(blocked, s, np.inf)
    idx = np.argmin(s, axis=1)
    f = s[np.arange(n_h), idx]
    idx = np.where(np.isfinite(f), idx, -1)
    return np.minimum(f, cap), idx


def _arc_points(v: float, w: float, ts: np.ndarray) -> np.ndarray:
    """Rig-frame ``(x, z)`` of the robot's centre after ``ts`` seconds at ``(v, w)`` (unicycle)."""
    if abs(w) < 1e-9:
        return np.c_[np.zeros_like(ts), v * ts]
    phi = w * ts
    rad = v / w
    return np.c_[-rad * (1.0 - np.cos(phi)), rad * np.sin(phi)]


def _arc_safe_speed(xz: np.ndarray, v: float, w: float, cfg: PolicyConfig) -> tuple[float, int]:
    """The largest of a few fractions of ``v`` whose arc over ``arc_horizon_s`` keeps clear.

    Clear: no point comes nearer the centre than ``keep = robot_width_m / 2 + arc_margin_m``,
    nor, for a point nearer than that already, nearer than it is. Returns the speed and the
    index of the point that limited it (-1: none).
    """
    if v <= 0 or cfg.arc_horizon_s <= 0 or xz.shape[0] == 0:
        return v, -1
    keep = 0.5 * cfg.robot_width_m + cfg.arc_margin_m
    d0 = np.hypot(xz[:, 0], xz[:, 1])
    near = np.flatnonzero(d0 < v * cfg.arc_horizon_s + keep)
    if near.size == 0:
        return v, -1
    P = xz[near]
    allowed = np.minimum(d0[near], keep) - 1e-3
    ts = np.linspace(cfg.arc_horizon_s / 10, cfg.arc_horizon_s, 10)
    first_bad = -1
    for f in (1.0, 0.7, 0.45, 0.25, 0.1):
        C = _arc_points(v * f, w, ts)
        d = np.hypot(C[:, None, 0] - P[None, :, 0], C[:, None, 1] - P[None, :, 1])
        bad = d < allowed[None, :]
        if not bad.any():
            return v * f, first_bad
        if first_bad < 0:
            k = np.flatnonzero(bad.any(axis=0))
            first_bad = int(near[k[np.argmin(d0[near][k])]])
    return 0.0, first_bad


def _action(v: float, w: float, turn_rad: float, cfg: PolicyConfig) -> str:
    """The discrete action of a command ``(v, w)`` that turns by ``turn_rad`` (the heading it steers
    to, or the turn over its arc): :data:`ACTIONS`."""
    if v < 0:
        return "back_off"
    if v > 0 and abs(turn_rad) < math.radians(cfg.forward_action_deg):
        return "forward"
    if abs(w) > 1e-9:
        return "turn_left" if w > 0 else "turn_right"
    return "stop"


def _goal_reached(goal_dist: float, theta_goal: float, safety: SafetyStatus, t_ns) -> Command:
    """The command at the goal: stop, and say so."""
    r = Reason("goal_reached", f"goal reached ({goal_dist:.2f} m away)", heading_rad=0.0,
               goal_bearing_rad=theta_goal, distance_m=goal_dist)
    return Command(0.0, 0.0, "stop", r, safety, 0.0, t_ns)


#: Forward speeds (shares of ``max_linear_mps``) and turn rates (shares of ``max_angular_rps``)
#: the arc controller samples: every pair is one arc.
_ARC_V = (0.0, 0.25, 0.5, 0.75, 1.0)
_ARC_W = tuple(np.linspace(-1.0, 1.0, 13))
#: Cost of the arc controller, in metres of route: per radian between an arc's final heading
#: and the bearing from its end of the route's point :data:`_ARC_HEADING_NEAR_M` further on
#: (in full when that point lies that far from the end, less when nearer), per m/s of forward
#: speed (a gain: moving on beats waiting where the route's field is flat), and for turning the
#: other way than the last command.
_ARC_HEADING_M = 0.3
_ARC_HEADING_NEAR_M = 0.5
_ARC_SPEED_S = 0.2
_ARC_FLIP_M = 0.05
#: Cost to go of an arc that ends where the route has none (deep in the clearance of a known
#: point, or off its grid): worse than any route, less so the further from the points it ends.
_ARC_NO_ROUTE = 1e3
#: How far (cells) and at what cost per cell (cell lengths) :func:`_arc_field` carries the
#: route's cost to go into its lethal zone.
_ARC_LETHAL_CELLS = 6
_ARC_LETHAL_STEP = 5.0


def _arc_field(plan) -> np.ndarray:
    """The route's cost to go in metres (the plan's field counts cell lengths), carried into the
    lethal zone around the known points: a cell there costs what its cheapest neighbour costs plus
    :data:`_ARC_LETHAL_STEP` cell lengths, up to :data:`_ARC_LETHAL_CELLS` cells deep; ``inf``
    beyond and where the goal cannot be reached.

    The arcs keep their own clearance (:func:`_arc_decide`); the route's lethal zone is a grid's
    (cell centres, a few centimetres off the points), so an arc that keeps clear may end in it, and
    a robot that stands near something stands in it: there the field still leads out and on.
    """
    import cv2

    c = plan._cell
    f = np.where(np.isfinite(plan._field), plan._field * c, 1e9).astype(np.float32)
    kernel = np.ones((3, 3), np.uint8)
    for _ in range(_ARC_LETHAL_CELLS):
        f = np.minimum(f, cv2.erode(f, kernel) + np.float32(_ARC_LETHAL_STEP * c))
    return np.where(f < 1e8, f.astype(np.float64), np.inf)


def _field_at(field_m: np.ndarray, plan, world_xz: np.ndarray) -> float:
    """``field_m`` (:func:`_arc_field`) at a world point ``(x, z)``; ``inf`` off the plan's grid."""
    nx, nz = field_m.shape
    i = int(math.floor((world_xz[0] - plan._origin[0]) / plan._cell))
    j = int(math.floor((world_xz[1] - plan._origin[1]) / plan._cell))
    if i < 0 or j < 0 or i >= nx or j >= nz:
        return math.inf
    return float(field_m[i, j])


def _segment_clear(xz: np.ndarray, bearing: float, length: float, keep: float) -> bool:
    """Whether the segment from the rig origin along ``bearing`` (rig frame) for ``length`` keeps
    ``keep`` from every point of ``xz``."""
    if xz.shape[0] == 0:
        return True
    d = np.array([-math.sin(bearing), math.cos(bearing)])
    t = np.clip(xz @ d, 0.0, length)
    return bool(np.hypot(xz[:, 0] - t * d[0], xz[:, 1] - t * d[1]).min() >= keep)


#: Angles (radians, left of the heading) of the points of the robot's footprint circle that
#: :func:`_arc_decide` checks against :class:`SeenGround` at every sample of an arc.
_LOOK_PROBES = np.radians((-90.0, -45.0, 0.0, 45.0, 90.0))
#: Bearing bins (radians) of the occlusion test of :meth:`SeenGround.observe`, and how far
#: behind a located point (metres) the ground it hides begins.
_SEEN_BIN_RAD = math.radians(2.0)
_SEEN_BEHIND_M = 0.1


def _footprint_probes(v: float, w: float, ts: np.ndarray, radius: float) -> np.ndarray:
    """Rig-frame ``(x, z)`` ``(len(ts) * 5, 2)`` of the :data:`_LOOK_PROBES` on the footprint circle
    of ``radius`` about the robot's centre after ``ts`` seconds at ``(v, w)`` (:func:`_arc_points`)."""
    C = _arc_points(v, w, ts)
    a = (w * ts)[:, None] + _LOOK_PROBES[None, :]
    return np.c_[(C[:, 0:1] - radius * np.sin(a)).ravel(), (C[:, 1:2] + radius * np.cos(a)).ravel()]


class SeenGround:
    """The ground (world ``x``, ``z``) the robot's cameras have looked at, on a grid.

    A cell is *seen* once its centre was in the view of both cameras (within
    ``view_half_angle_deg`` of each optical axis, the two axes ``view_baseline_m`` apart), at a
    depth within ``view_range_m``, and not more than a few centimetres behind a point located
    in the same frame at about its bearing; or under the robot's footprint or nearer it than
    the nearest depth of ``view_range_m``; or within ``start_free_m`` of the first pose.

    Both cameras, as only there can the locator find anything (rendered room 101 #16, dev: a
    box seen by the right camera alone was never located). The two views of the paper's rig
    (0.28 m apart, 60 degrees) overlap by less than the robot's width up to 0.64 m ahead, so
    the ground just before a robot that has turned in place is seen only if it was seen from
    further away before, or as the turn swept the middle of the views over it. Seen is not
    free: obstacles seen there are known by their points; ground not seen is ground the
    locator has had no chance to find anything on. :class:`MotionPolicy` keeps one when
    ``PolicyConfig.look_first`` is set, or ``plan_unseen_cost`` is above 1.

    Parameters
    ----------
    config : PolicyConfig
    resolution_m, size_m : float, keyword-only
        Cell size, and the side of the square grid (it follows the robot).

    Examples
    --------
    >>> import numpy as np
    >>> from quorumstereo.worldmap import pose_matrix
    >>> g = SeenGround(PolicyConfig(robot_width_m=0.4))
    >>> g.observe(pose_matrix(0.0, 0.0, 0.0), np.zeros((0, 2)))
    >>> g.seen_at(np.array([[0.0, 1.0], [0.0, 2.5], [1.5, 1.0]])).tolist()  # ahead; too far; aside
    [True, False, False]
    """

    def __init__(self, config: PolicyConfig, *, resolution_m: float = 0.05, size_m: float = 16.0):
        self.config = config
        self.resolution_m = float(resolution_m)
        self._n = int(round(size_m / resolution_m))
        self._seen = np.zeros((self._n, self._n), bool)  # [iz, ix]
        self._origin = None  # world (x, z) of the corner of cell (0, 0)

    def _follow(self, pos: np.ndarray) -> None:
        """Put the robot in the middle of the grid when it nears an edge (what leaves is forgotten)."""
        half = 0.5 * self._n * self.resolution_m
        if self._origin is None:
            self._origin = pos - half
            return
        rel = (pos - self._origin) / self.resolution_m
        edge = (self._n * 0.25)
        if rel.min() >= edge and rel.max() <= self._n - edge:
            return
        from .worldmap import _shift_grid

        shift = np.round((pos - half - self._origin) / self.resolution_m).astype(int)  # cells (x, z)
        _shift_grid(self._seen, int(shift[0]), int(shift[1]))
        self._origin = self._origin + shift * self.resolution_m

    def _cells(self, centre: np.ndarray, radius: float):
        """Index ranges and world centres of the cells of the square about ``centre``."""
        r = self.resolution_m
        lo = np.floor((centre - radius - self._origin) / r).astype(int)
        hi = np.ceil((centre + radius - self._origin) / r).astype(int)
        lo, hi = np.clip(lo, 0, self._n), np.clip(hi, 0, self._n)
        cx = self._origin[0] + (np.arange(lo[0], hi[0]) + 0.5) * r
        cz = self._origin[1] + (np.arange(lo[1], hi[1]) + 0.5) * r
        return lo, hi, cx[None, :], cz[:, None]

    def _disc(self, centre: np.ndarray, radius: float) -> None:
        lo, hi, cx, cz = self._cells(centre, radius)
        inside = (cx - centre[0]) ** 2 + (cz - centre[1]) ** 2 <= radius * radius
        self._seen[lo[1]:hi[1], lo[0]:hi[0]] |= inside

    def observe(self, T_world_rig: np.ndarray, points_xz: np.ndarray) -> None:
        """Add what a frame shows from pose ``T_world_rig``; ``points_xz`` ``(N, 2)``: the points
        located in it, ``(x, z)`` rig frame (they hide the ground behind them)."""
        cfg = self.config
        T = np.asarray(T_world_rig, dtype=np.float64)
        pos = T[[0, 2], 3]
        first = self._origin is None
        self._follow(pos)
        if first:
            self._disc(pos, cfg.start_free_m)
        near, far = cfg.view_range_m
        # under the footprint, and the ring about it nearer than the cameras' nearest depth (an
        # obstacle there, so near, was in view before or is touching already)
        self._disc(pos, max(0.5 * cfg.robot_width_m + self.resolution_m, near))
        lo, hi, cx, cz = self._cells(pos, far + 0.5 * cfg.view_baseline_m)
        dx, dz = cx - pos[0], cz - pos[1]
        ex, ez = T[[0, 2], 0], T[[0, 2], 2]
        x = dx * ex[0] + dz * ex[1]  # rig frame
        z = dx * ez[0] + dz * ez[1]
        tan_a = math.tan(math.radians(cfg.view_half_angle_deg))
        vis = (z >= near) & (z <= far) & (np.abs(x) + 0.5 * cfg.view_baseline_m <= z * tan_a)
        p = np.asarray(points_xz, dtype=np.float64).reshape(-1, 2)
        p = p[np.isfinite(p).all(axis=1) & (p[:, 1] > 0)]
        if p.shape[0]:
            nb = int(math.ceil(math.pi / _SEEN_BIN_RAD)) + 3
            occ = np.full(nb, np.inf)
            b = np.floor((np.arctan2(p[:, 0], p[:, 1]) + 0.5 * math.pi) / _SEEN_BIN_RAD).astype(int) + 1
            rho = np.hypot(p[:, 0], p[:, 1])
            for k in (-1, 0, 1):  # a point hides its bin and the two beside it
                np.minimum.at(occ, np.clip(b + k, 0, nb - 1), rho)
            bc = np.floor((np.arctan2(x, z) + 0.5 * math.pi) / _SEEN_BIN_RAD).astype(int) + 1
            vis &= np.hypot(x, z) <= occ[np.clip(bc, 0, nb - 1)] + _SEEN_BEHIND_M
        self._seen[lo[1]:hi[1], lo[0]:hi[0]] |= vis

    def seen_at(self, world_xz: np.ndarray) -> np.ndarray:
        """``(N,)`` bool: whether each world ``(x, z)`` has been seen (off the grid: not)."""
        q = np.asarray(world_xz, dtype=np.float64).reshape(-1, 2)
        if self._origin is None:
            return np.zeros(q.shape[0], bool)
        ij = np.floor((q - self._origin) / self.resolution_m).astype(np.int64)
        ok = (ij >= 0).all(axis=1) & (ij < self._n).all(axis=1)
        out = np.zeros(q.shape[0], bool)
        out[ok] = self._seen[ij[ok, 1], ij[ok, 0]]
        return out


def _arc_decide(xz: np.ndarray, tag: np.ndarray, cfg: PolicyConfig, plan, T: np.ndarray, *,
                field_m: np.ndarray | None = None, previous_w: float | None = None, t_ns: int | None = None,
                route_note: str | None = None, seen: SeenGround | None = None) -> Command | None:
    """The arc controller: the best of a fan of arcs ``(v, w)``, scored by the route's cost to go.

    Each pair of :data:`_ARC_V` x :data:`_ARC_W` is driven (in thought) for ``arc_horizon_s``.
    An arc that moves is out when a known point lies within ``stop_distance_m`` and within the
    robot's half-width of its mean heading (it would drive into it: the stop rule of
    :func:`decide`); when it comes nearer a known point than ``robot_width_m / 2 +
    arc_margin_m`` (or nearer than it is already, for a point nearer than that); or when it is
    faster than the clearance it keeps allows (full speed ``side_zone_m`` clear of that
    distance, 40 % at it: the slow-down of :func:`decide`). The others cost the route's cost to
    go at their end (:func:`_arc_field`: metres of path to the goal, more near obstacles; in the
    goal's disc, the straight distance to the goal), plus :data:`_ARC_HEADING_M` per radian
    between their final heading and the bearing, from their end, of the route's point
    :data:`_ARC_HEADING_NEAR_M` further on than the path point nearest their end (the goal itself
    when it is within ``plan_lookahead_m`` and the way there is clear), less
    :data:`_ARC_SPEED_S` per m/s, plus :data:`_ARC_FLIP_M` for turning the other way than the
    last command: the cheapest is driven. With ``seen`` (``PolicyConfig.look_first``), an arc
    that moves is also out when the robot's footprint along it leaves the ground seen.
    Turning in place costs the cost to go where the robot stands, so it wins when no arc that
    moves leads nearer the goal, and it turns the robot towards the way the route goes: a
    differential drive lines up with a gap before it enters it. Returns ``None`` when the plan
    has no route (the caller falls back to :func:`decide`).
    """
    if plan is None or not plan.found or plan._field is None or cfg.goal_xz_m is None:
        return None
    if field_m is None:
        field_m = _arc_field(plan)
    safety = _safety_from_xz(xz, tag, cfg)
    theta_goal, goal_dist = goal_bearing(cfg.goal_xz_m, T)
    if goal_dist <= cfg.goal_tolerance_m:
        return _goal_reached(goal_dist, theta_goal, safety, t_ns)
    pos = T[[0, 2], 3]
    ex, ez = T[[0, 2], 0], T[[0, 2], 2]  # the rig's x and z axes in the world's (x, z)
    goal = np.asarray(cfg.goal_xz_m, dtype=np.float64)
    tol = max(cfg.goal_tolerance_m, plan._cell)
    keep = 0.5 * cfg.robot_width_m + cfg.arc_margin_m
    carrot = plan.carrot(pos, cfg.plan_lookahead_m)
    direct = goal_dist <= cfg.plan_lookahead_m and _segment_clear(xz, theta_goal, goal_dist, keep)
    if direct:
        carrot = goal  # in reach, and the way there is clear: the goal itself
    path = plan.path_xz
    along = np.r_[0.0, np.cumsum(np.hypot(*np.diff(path, axis=0).T))] if path.shape[0] > 1 else np.zeros(path.shape[0])
    horizon = cfg.arc_horizon_s if cfg.arc_horizon_s > 0 else 1.0
    ts = np.linspace(horizon / 10, horizon, 10)
    vmax, wmax = cfg.max_linear_mps, cfg.max_angular_rps
    d0 = np.hypot(xz[:, 0], xz[:, 1]) if xz.shape[0] else np.zeros(0)
    near = np.flatnonzero(d0 < vmax * horizon + keep + cfg.side_zone_m)
    P = xz[near]
    allowed = np.minimum(d0[near], keep) - 1e-3
    here = float(d0.min()) - keep if d0.size else math.inf
    zone = max(cfg.side_zone_m, 1e-6)
    # the stop rule of decide: nothing within stop_distance_m in the robot's own width along the
    # arc's mean heading lets it move forward (into it); beside that, the arc's clearance decides
    r_foot = 0.5 * cfg.robot_width_m
    free_stop, _ = _free_distances(xz, 0.5 * horizon * wmax * np.asarray(_ARC_W), r_foot, cfg.stop_distance_m)
    best = spin = None  # the cheapest arc; the cheapest turning in place
    unseen = 0  # arcs that were out only for leaving the ground seen
    for vs in _ARC_V:
        for k_w, ws in enumerate(_ARC_W):
            v, w = vs * vmax, ws * wmax
            if v > 0:
                if free_stop[k_w] < cfg.stop_distance_m - 1e-9:
                    continue
                C = _arc_points(v, w, ts)
                if P.shape[0]:
                    d = np.hypot(C[:, None, 0] - P[None, :, 0], C[:, None, 1] - P[None, :, 1])
                    if (d < allowed[None, :]).any():
                        continue
                    dmin = d.min(axis=0)
                    j = int(np.argmin(dmin))
                    clr, j_lim = float(dmin[j]) - keep, int(near[j])
                else:
                    clr, j_lim = math.inf, -1
                if v > vmax * (0.4 + 0.6 * min(1.0, max(0.0, clr / zone))) + 1e-9:
                    continue
                if seen is not None:
                    q = _footprint_probes(v, w, ts, r_foot)
                    if not seen.seen_at(pos[None, :] + q[:, 0:1] * ex[None, :] + q[:, 1:2] * ez[None, :]).all():
                        unseen += 1
                        continue
                end = C[-1]
            else:
                end = np.zeros(2)
                clr = here
                j_lim = int(np.argmin(d0)) if d0.size else -1
            phi = w * horizon
            end_w = pos + end[0] * ex + end[1] * ez
            f_end = _field_at(field_m, plan, end_w)
            if not math.isfinite(f_end):
                f_end = _ARC_NO_ROUTE - min(clr, 1.0)
            else:
                # the field is 0 all over the planner's goal disc: there the straight distance to
                # the goal point decides (beyond it, a constant)
                f_end += min(float(math.hypot(*(goal - end_w))), tol)
            # where the route goes from the arc's end: its point _ARC_HEADING_NEAR_M further on
            # from the path point nearest the end (the goal itself when it is in clear reach)
            if direct or path.shape[0] < 2:
                aim = carrot
            else:
                k = int(np.argmin(np.hypot(path[:, 0] - end_w[0], path[:, 1] - end_w[1])))
                m = min(int(np.searchsorted(along, along[k] + _ARC_HEADING_NEAR_M)), path.shape[0] - 1)
                aim = path[m]
            rel = aim - end_w
            dist = float(math.hypot(*rel))
            b = math.atan2(-(rel @ ex), rel @ ez) if dist > 1e-9 else phi
            err = abs(float(_wrap(b - phi)))
            cost = f_end + _ARC_HEADING_M * err * min(1.0, dist / _ARC_HEADING_NEAR_M) ** 2 - _ARC_SPEED_S * v
            if previous_w is not None and w * previous_w < 0:
                cost += _ARC_FLIP_M
            if best is None or cost < best[0] - 1e-12:
                best = (cost, v, w, clr, j_lim, f_end)
            if v == 0 and w != 0 and (spin is None or cost < spin[0] - 1e-12):
                spin = (cost, v, w, clr, j_lim, f_end)
    if unseen and best[1] == 0 and best[2] == 0:
        best = spin  # held back by ground not seen: waiting shows nothing new, turning does
    cost, v, w, clr, j_lim, f_end = best
    f_here = _field_at(field_m, plan, pos)
    b_carrot, _ = goal_bearing(carrot, T)
    action = _action(v, w, w * horizon, cfg)
    t = int(tag[j_lim]) if j_lim >= 0 and math.isfinite(clr) else None
    near_txt = "" if t is None else f"; {_what(t)} {max(clr + keep, 0.0):.2f} m away"
    to_go = f"{f_here:.2f}" if math.isfinite(f_here) else "-"
    arc = f"arc {v:.2f} m/s, {w:+.2f} rad/s: route {to_go} -> {f_end:.2f} m to go"
    if v <= 0:
        kind = "stop"
        turn = f"turning {'left' if w > 0 else 'right'} in place" if abs(w) > 1e-12 else "waiting"
        why = "no arc that moves leads nearer the goal"
        if unseen:
            why += f" ({unseen} would leave the ground seen: looking first)"
        text = f"{turn} (route {_deg(b_carrot)}): {why}" + near_txt
    elif v < vmax - 1e-9:
        kind = "slow"
        text = f"slowing to {100 * v / vmax:.0f}%: {arc}" + near_txt
    else:
        kind = "avoid" if plan.detour else "clear"
        text = arc + near_txt
    reason = Reason(kind, text, obstacle_id=t if t is not None and t >= 0 else None,
                    source=None if t is None else _source(t),
                    distance_m=None if t is None else float(clr + keep), heading_rad=float(b_carrot),
                    goal_bearing_rad=float(b_carrot), route=route_note)
    if route_note is not None:
        reason = replace(reason, text=f"{route_note}; {reason.text}")
    return Command(float(v), float(w), action, reason, safety, float(b_carrot), t_ns)


def decide(obstacles: Sequence[Obstacle] = (), *, points=None, point_obstacle=None, map_xz=None,
           config: PolicyConfig | None = None, goal_bearing_rad: float | None = None, T_world_rig=None,
           previous_heading_rad: float | None = None, t_ns: int | None = None) -> Command:
    """One command from the obstacles of one frame (reactive; see the module's docstring).

    Parameters
    ----------
    obstacles : sequence of Obstacle
        Obstacles of the current frame, rig frame.
    points : (N, 3) float ndarray, optional, keyword-only
        The located points (rig frame); obstacles with points are represented by them.
    point_obstacle : (N,) int ndarray, optional
        Obstacle id of each point, ``-1`` none (``LocateResult.obstacle``).
    map_xz : (M, 2) float ndarray, optional
        A recent obstacle map, ``(x, z)`` in the rig frame.
    config : PolicyConfig, optional
    goal_bearing_rad : float, optional
        Overrides the goal direction for this call (rig frame, positive left).
    T_world_rig : (4, 4) float ndarray, optional
        Pose of the rig; with ``config.goal_xz_m``, steers to that world point.
    previous_heading_rad : float, optional
        The heading chosen last time, in this frame (for hysteresis).
    t_ns : int, optional
        Time of the frame (integer nanoseconds), carried to the command.

    Returns
    -------
    Command
    """
    cfg = config or PolicyConfig()
    xz, tag = obstacle_points_xz(obstacles, points=points, point_obstacle=point_obstacle, map_xz=map_xz, config=cfg)
    return _decide_xz(xz, tag, cfg, goal_bearing_rad=goal_bearing_rad, T_world_rig=T_world_rig,
                      previous_heading_rad=previous_heading_rad, t_ns=t_ns)


def _rig_yaw(T_world_rig) -> float:
    """Heading of the rig in the world (radians, positive left), from ``T_world_rig``."""
    T = np.asarray(T_world_rig, dtype=np.float64)
    return math.atan2(-T[0, 2], T[2, 2])


def _candidate_headings(cfg: PolicyConfig, T_world_rig, theta_goal: float) -> np.ndarray:
    """The headings the policy weighs (rig frame, sorted, in ``[-pi, pi)``): a fan every
    ``heading_step_deg`` round the circle, straight ahead, and the goal's own bearing.

    With a pose the fan is fixed in the world, not to the rig, so that a turn of a few degrees
    leaves every candidate's corridor, and its free distance, where it was. A fan fixed to the
    rig moved with each turn, and the goal's nearest candidate could switch between blocked
    and clear from one frame to the next: the robot turned back and forth on the spot
    (rendered room 24 of the evaluation run, session 15: 3.5 s of it).
    """
    n = int(round(math.pi / math.radians(cfg.heading_step_deg)))
    fan = np.arange(-n, n) * (math.pi / n)  # -pi .. pi (exclusive)
    if T_world_rig is not None:
        fan = fan - _rig_yaw(T_world_rig)
    fan = _wrap(np.append(fan, (0.0, theta_goal)))
    return np.unique(np.round(fan, 9))  # sorted; the goal or ahead on the fan counted once


def _decide_xz(xz, tag, cfg: PolicyConfig, *, goal_bearing_rad=None, T_world_rig=None,
               previous_heading_rad=None, t_ns=None, route=None) -> Command:
    """The policy on 2D points. ``route``: ``(bearing rad, note, distance m)`` of the planned
    route's next point, steered by instead of the goal's straight bearing (the goal point still
    decides when it is reached); a heading need only be free to that point (at least 0.5 m) to
    be admitted. A bearing of ``None``: no route (the note says why)."""
    safety = _safety_from_xz(xz, tag, cfg)
    goal_dist = None
    route_note = None
    on_route = False  # steering by the route's next point
    admit = cfg.admit_distance_m
    if goal_bearing_rad is not None:
        theta_goal = float(_num("goal_bearing_rad", goal_bearing_rad))
    elif cfg.goal_xz_m is not None and T_world_rig is not None:
        theta_goal, goal_dist = goal_bearing(cfg.goal_xz_m, T_world_rig)
        if route is not None and goal_dist > cfg.goal_tolerance_m:
            if route[0] is not None:
                theta_goal = float(route[0])
                on_route = True
                # the planner found the straight way to its next point free (with the narrow
                # margin): a heading need only be free that far to be admitted
                admit = min(admit, max(0.5, float(route[2])))
            route_note = route[1]
    else:
        theta_goal = cfg.goal_bearing_rad
    theta_goal = float(_wrap(theta_goal))
    if t_ns is not None:
        t_ns = int(t_ns)

    if goal_dist is not None and goal_dist <= cfg.goal_tolerance_m:
        return _goal_reached(goal_dist, theta_goal, safety, t_ns)

    c = cfg.corridor_half_width_m
    headings = _candidate_headings(cfg, T_world_rig, theta_goal)
    need = cfg.lookahead_m if goal_dist is None else min(cfg.lookahead_m, goal_dist + 0.05)
    if on_route:
        # steering by a route: a heading is fully clear when it is free to the route's next
        # point (the route goes on from there)
        need = min(need, admit)
    cap = max(cfg.lookahead_m, cfg.slow_distance_m)
    free, lim = _free_distances(xz, headings, c, cap)
    clear = free >= min(need, admit) - 1e-9  # admissible headings
    narrow = False
    err = np.abs(_wrap(headings - theta_goal))
    i_goal = int(np.argmin(err))
    route_blocked = on_route and not clear[i_goal]
    if (route_blocked or not clear.any()) and cfg.narrow_margin_m < cfg.safety_margin_m:
        # the narrow corridor (the robot still fits): taken when no heading is clear with the full
        # margin, or when the route's own way is free with the narrow margin only (the planner
        # keeps that clearance; a wider way would lead elsewhere)
        c_n = 0.5 * cfg.robot_width_m + cfg.narrow_margin_m
        free_n, lim_n = _free_distances(xz, headings, c_n, cap)
        clear_n = free_n >= min(need, admit) - 1e-9
        if (route_blocked and clear_n[i_goal]) or (not clear.any() and clear_n.any()):
            c, free, lim, clear, narrow = c_n, free_n, lim_n, clear_n, True
    full = free >= need - 1e-9

    def tag_of(i_heading):
        j = lim[i_heading]
        return None if j < 0 else int(tag[j])

    if clear.any():
        cost = err + cfg.shortfall_weight * np.clip((need - free) / need, 0.0, 1.0)
        cost = np.where(clear, cost, np.inf)
        i_best = int(np.argmin(cost))
        if previous_heading_rad is not None:
            i_prev = int(np.argmin(np.abs(_wrap(headings - previous_heading_rad))))
            if clear[i_prev] and cost[i_prev] <= cost[i_best] + math.radians(cfg.hysteresis_deg):
                i_best = i_prev
        kind = "clear" if full[i_goal] and full[i_best] else "avoid"
    else:
        # nothing clear: the most open heading, nearest the goal among equals
        best = free.max()
        cand = np.flatnonzero(free >= best - 0.05)
        i_best = int(cand[np.argmin(err[cand])])
        kind = "blocked"
    theta = float(headings[i_best])

    # speed: the fan of headings swept while turning from 0 to theta
    i0 = int(np.argmin(np.abs(headings)))
    lo_i, hi_i = sorted((i0, i_best))
    fan = np.arange(lo_i, hi_i + 1)
    j_fan = fan[int(np.argmin(free[fan]))]
    d_eff = float(free[j_fan])
    span = cfg.slow_distance_m - cfg.stop_distance_m
    factor = min(1.0, max(0.0, (d_eff - cfg.stop_distance_m) / span))
    limiter = tag_of(j_fan) if factor < 1.0 else None
    # near obstacles just beside the corridor: slow down to 40 % at the corridor's edge
    if xz.shape[0] and cfg.side_zone_m > 0:
        x, z = xz[:, 0], xz[:, 1]
        side = (z > 0) & (z < cfg.slow_distance_m) & (np.abs(x) > c) & (np.abs(x) < c + cfg.side_zone_m)
        if side.any():
            k = np.flatnonzero(side)
            closeness = (np.abs(x[k]) - c) / cfg.side_zone_m
            depth = np.clip((z[k] - cfg.stop_distance_m) / span, 0.0, 1.0)
            f_side = 0.4 + 0.6 * np.maximum(closeness, depth)
            m = int(np.argmin(f_side))
            if f_side[m] < factor:
                factor = float(f_side[m])
                limiter = int(tag[k[m]])
    turn_factor = max(0.0, math.cos(theta)) if abs(theta) < math.radians(cfg.turn_in_place_deg) else 0.0
    v = cfg.max_linear_mps * factor * turn_factor
    w = float(np.clip(cfg.turn_gain * theta, -cfg.max_angular_rps, cfg.max_angular_rps))
    if kind == "blocked" and abs(w) < 0.3 * cfg.max_angular_rps:
        w = math.copysign(0.3 * cfg.max_angular_rps, theta if theta != 0 else (theta_goal or 1.0))
    if (previous_heading_rad is not None and abs(theta) > math.radians(135) and abs(previous_heading_rad) > math.pi / 2
            and theta * previous_heading_rad < 0):
        w = -w  # a heading behind, just across +-180 deg from the last one: keep turning the same way
    # the arc the command drives must keep clear of every known point
    v_arc, j_arc = _arc_safe_speed(xz, v, w, cfg)
    arc_cause = None
    if v_arc < v - 1e-12:
        w_min = 0.3 * cfg.max_angular_rps
        w_asked = w
        if v_arc <= 0 and j_arc >= 0 and abs(w) < w_min:
            # held back by a point beside it and not turning: such a command neither moves nor turns
            # the robot, and the next frame gives it again (dev room 103 #12: 15 s standing still in a
            # 0.63 m passage, a mapped point 0.26 m to its left). Curve away from the point instead,
            # as gently as keeps the arc clear, else turn away from it in place
            away = 1.0 if xz[j_arc, 0] >= 0 else -1.0  # a point on the right (x > 0): turn left
            for share in (0.3, 0.6, 1.0):
                v_try, _ = _arc_safe_speed(xz, v, away * share * cfg.max_angular_rps, cfg)
                if v_try > 0:
                    v_arc, w = v_try, away * share * cfg.max_angular_rps
                    break
            else:
                w = away * w_min
        arc_cause = (int(tag[j_arc]) if j_arc >= 0 else TAG_POINT,
                     float(math.hypot(*xz[j_arc])) if j_arc >= 0 else 0.0, v_arc, v, w != w_asked)
        v = v_arc

    # the guard: nothing in the straight corridor within the stop distance lets it move forward
    nearest = safety.nearest_m
    stop_cause = None
    if xz.shape[0]:
        x, z = xz[:, 0], xz[:, 1]
        in_c = (np.abs(x) <= c) & (z > 0) & (z <= cfg.stop_distance_m)
        if in_c.any():
            k = np.flatnonzero(in_c)
            j = int(k[np.argmin(z[k])])
            stop_cause = (int(tag[j]), float(z[j]))
            v = min(v, 0.0)
    backing = False
    if stop_cause is not None and stop_cause[1] < cfg.back_off_distance_m and cfg.back_off_mps > 0:
        i_back = int(np.argmin(np.abs(_wrap(headings - math.pi))))
        if free[i_back] >= min(cfg.lookahead_m, 2 * cfg.back_off_distance_m):
            v = -cfg.back_off_mps
            backing = True

    # gap of the chosen heading (run of clear headings around it, on the circle)
    gap = None
    if clear[i_best]:
        a = b = i_best
        while a > 0 and clear[a - 1]:
            a -= 1
        while b < headings.size - 1 and clear[b + 1]:
            b += 1
        gap = (float(headings[a]), float(headings[b]))

    action = _action(v, w, theta, cfg)  # the discrete action

    # explanation
    side_word = "left" if theta > 0 else "right"
    if backing:
        t, d = stop_cause
        reason = Reason("back_off", f"backing off: {_what(t)} at {d:.2f} m in the corridor",
                        obstacle_id=t if t >= 0 else None, source=_source(t), distance_m=d, heading_rad=theta,
                        gap_rad=gap, goal_bearing_rad=theta_goal)
    elif stop_cause is not None:
        t, d = stop_cause
        then = (f"turning {side_word} to heading {_deg(theta)}" if abs(w) > 1e-9 else "waiting")
        reason = Reason("stop", f"stop: {_what(t)} at {d:.2f} m in the corridor; {then}",
                        obstacle_id=t if t >= 0 else None, source=_source(t), distance_m=d, heading_rad=theta,
                        gap_rad=gap, goal_bearing_rad=theta_goal)
    elif arc_cause is not None:
        t, d, va, v0, away = arc_cause
        what = "stopping, turning in place" if va <= 0 else f"slowing to {100 * va / max(v0, 1e-9):.0f}%"
        if away:
            what += f" and {'curving' if va > 0 else 'turning'} {'left' if w > 0 else 'right'} away from it"
        reason = Reason("slow" if va > 0 else "stop",
                        f"{what}: the arc to heading {_deg(theta)} passes too near {_what(t)} ({d:.2f} m away)",
                        obstacle_id=t if t >= 0 else None, source=_source(t), distance_m=d, heading_rad=theta,
                        gap_rad=gap, goal_bearing_rad=theta_goal)
    elif kind == "blocked":
        t = tag_of(i_best)
        reason = Reason("blocked", f"no clear heading: turning {side_word} to the most open one, {_deg(theta)} "
                        f"({free[i_best]:.2f} m free)", obstacle_id=t if t is not None and t >= 0 else None,
                        source=None if t is None else _source(t), distance_m=float(free[i_best]), heading_rad=theta,
                        gap_rad=None, goal_bearing_rad=theta_goal)
    elif kind == "avoid":
        t = tag_of(i_goal)
        what = ("the goal heading is blocked" if t is None
                else f"{_what(t)} blocks the goal heading at {free[i_goal]:.2f} m")
        reason = Reason("avoid", f"turning {side_word} to the {'narrow ' if narrow else ''}gap {_deg(gap[0])} to "
                        f"{_deg(gap[1])}: {what}",
                        obstacle_id=t if t is not None and t >= 0 else None, source=None if t is None else _source(t),
                        distance_m=float(free[i_goal]), heading_rad=theta, gap_rad=gap, goal_bearing_rad=theta_goal)
    elif factor < 1.0 and limiter is not None:
        reason = Reason("slow", f"slowing to {100 * factor:.0f}%: {_what(limiter)} near the path "
                        f"({d_eff:.2f} m free ahead{', a narrow gap' if narrow else ''})",
                        obstacle_id=limiter if limiter >= 0 else None,
                        source=_source(limiter), distance_m=d_eff, heading_rad=theta, gap_rad=gap,
                        goal_bearing_rad=theta_goal)
    else:
        reason = Reason("clear", f"path to the goal clear (heading {_deg(theta)}{', a narrow gap' if narrow else ''})",
                        heading_rad=theta, gap_rad=gap,
                        goal_bearing_rad=theta_goal, distance_m=None if nearest is None else nearest)
    if route_note is not None:
        reason = replace(reason, text=f"{route_note}; {reason.text}", route=route_note)
    return Command(float(v), float(w), action, reason, safety, theta, t_ns)


class MotionPolicy:
    """The policy with a memory of its last heading (hysteresis against dithering).

    Parameters
    ----------
    config : PolicyConfig, optional

    Examples
    --------
    >>> import numpy as np
    >>> from quorumstereo.obstacles import Obstacle
    >>> wall = Obstacle(0, 0.5, np.array([0., 0., 0.5]), np.array([-1.5, -0.5, 0.5]), np.array([1.5, 0.5, 0.6]), 50)
    >>> MotionPolicy().command([wall]).linear_mps <= 0
    True
    """

    def __init__(self, config: PolicyConfig | None = None):
        self.config = PolicyConfig() if config is None else config
        if not isinstance(self.config, PolicyConfig):
            raise TypeError(f"config must be a PolicyConfig, got {type(self.config).__name__}")
        self._planner = None
        cfg = self.config
        if cfg.plan_every_s > 0 and cfg.goal_xz_m is not None:  # it may plan (see _route)
            from .planner import GridPlanner

            # made now, not at the first route: its kernels would stall the loop there (planner.warm_up)
            self._planner = GridPlanner(clearance_m=cfg.plan_clearance_m, comfort_m=cfg.plan_comfort_m)
        self.reset()

    def reset(self) -> None:
        """Forget the last heading and the progress made."""
        self._prev_world = None  # (heading as world yaw, or rig heading), with or without a pose
        self._prev_rig = None
        self._prev_cmd = None
        self._prev_t = None
        self._best = None  # (nearest distance to the goal so far, time it was reached)
        self._best_measure = None  # what that distance is: "straight", or along the "route"
        self._escape = None  # (world heading, until time s, side)
        self._escapes = 0
        self._last_side = 0
        self._plan = None  # the last route (quorumstereo.planner.Plan), and when it was planned
        self._plan_t = None
        self._route_on = False  # following a route (after no progress by the straight bearing)
        self._progress = None  # (least straight distance to the goal so far, time it was reached)
        self._arc_field = (None, None)  # (the plan, its cost to go for the arcs: _arc_field)
        self._seen = None  # SeenGround, with look_first or plan_unseen_cost

    @property
    def seen(self) -> "SeenGround | None":
        """The ground seen so far (:class:`SeenGround`, with ``look_first`` and the arcs, or with
        ``plan_unseen_cost`` above 1), or ``None``."""
        return self._seen

    @property
    def plan(self):
        """The last planned route (:class:`quorumstereo.planner.Plan`, world frame), or ``None``."""
        return self._plan

    def _route(self, xz: np.ndarray, tag: np.ndarray, T: np.ndarray, t_s: float | None):
        """``(bearing in the rig frame, note, distance)`` of the next point of a path to the goal, or
        ``None`` (no planning, or not yet: see ``plan_when_stuck_s``)."""
        cfg = self.config
        if cfg.plan_every_s <= 0 or cfg.goal_xz_m is None:
            return None
        if not self._route_on:
            if cfg.plan_when_stuck_s <= 0 or t_s is None:
                self._route_on = cfg.plan_when_stuck_s <= 0
            else:
                _, dist = goal_bearing(cfg.goal_xz_m, T)
                if self._progress is None or dist < self._progress[0] - cfg.stuck_progress_m or t_s < self._progress[1]:
                    self._progress = (dist, t_s)
                self._route_on = t_s - self._progress[1] > cfg.plan_when_stuck_s
            if not self._route_on:
                return None
        pos = T[[0, 2], 3]
        if (self._plan is None or t_s is None or self._plan_t is None or t_s - self._plan_t >= cfg.plan_every_s - 1e-9
                or t_s < self._plan_t):
            world = xz[:, 0:1] * T[[0, 2], 0][None, :] + xz[:, 1:2] * T[[0, 2], 2][None, :] + pos[None, :]
            self._plan = self._planner.plan(world, pos, cfg.goal_xz_m, previous=self._plan,
                                            seen=self._seen if cfg.plan_unseen_cost > 1.0 else None,
                                            unseen_cost=cfg.plan_unseen_cost)
            self._plan_t = t_s
        plan = self._plan
        if not plan.found:
            return None, f"{plan.reason}: steering by the goal's bearing", None
        carrot = plan.carrot(pos, cfg.plan_lookahead_m)
        bearing, dist = goal_bearing(carrot, T)
        if not plan.detour:
            return bearing, None, dist
        note = plan.reason
        if plan.nearest_xz is not None:
            # what the route bends around: the nearest known point, and what it is
            rel = plan.nearest_xz - pos
            loc = np.array([rel @ T[[0, 2], 0], rel @ T[[0, 2], 2]])  # in the rig frame
            k = int(np.argmin(np.hypot(xz[:, 0] - loc[0], xz[:, 1] - loc[1]))) if xz.shape[0] else -1
            what = _what(int(tag[k])) if k >= 0 else "a known point"
            note += f", passing {plan.nearest_m:.2f} m from {what} at ({loc[0]:+.2f}, {loc[1]:.2f}) m"
        return bearing, note + f", steering to {_deg(bearing)}", dist

    def _escape_bearing(self, xz, T: np.ndarray, yaw: float, t_s: float,
                        route_bearing: float | None = None) -> tuple[float, str] | None:
        """The goal bearing to steer by while escaping (rig frame), or ``None``: not stuck.

        Progress is measured along the planned route when there is one (a detour that leads
        away from the goal is progress), else as the straight distance; the escape heads to a
        side of the route's bearing (else the goal's)."""
        cfg = self.config
        theta_goal, dist = goal_bearing(cfg.goal_xz_m, T)
        if dist <= cfg.goal_tolerance_m or cfg.stuck_time_s <= 0:
            self._escape = None
            return None
        measure = "straight"
        if self._plan is not None and self._plan.found:
            dist = self._plan.length_m
            measure = "route"
        if route_bearing is not None:
            theta_goal = route_bearing
        if self._best is not None and measure != self._best_measure:
            # the measure changed (the straight distance, the route's length): the same place is
            # neither progress nor a step back; the time since the last progress runs on
            self._best = (dist, self._best[1])
        self._best_measure = measure
        if self._best is None or dist < self._best[0] - cfg.stuck_progress_m:
            self._best = (dist, t_s)
        if self._escape is not None and t_s >= self._escape[1]:
            self._escape = None
            self._best = (dist, t_s)  # watch the progress afresh
        if self._escape is None and t_s - self._best[1] > cfg.stuck_time_s:
            if self._last_side == 0:  # first escape: the more open side
                c = cfg.corridor_half_width_m
                sides = np.array([theta_goal + _ESCAPE_RAD, theta_goal - _ESCAPE_RAD])
                free, _ = _free_distances(xz, sides, c, cfg.lookahead_m)
                side = 1 if free[0] >= free[1] else -1
            else:
                side = -self._last_side
            self._last_side = side
            self._escapes += 1
            until = t_s + cfg.escape_time_s * (1.0 + 0.5 * (self._escapes - 1))
            self._escape = (yaw + theta_goal + side * _ESCAPE_RAD, until, side)
        if self._escape is None:
            return None
        head, until, side = self._escape
        why = (f"escaping to the {'left' if side > 0 else 'right'} (no progress to the goal for "
               f"{cfg.stuck_time_s:.0f} s, {until - t_s:.1f} s left): ")
        return float(_wrap(head - yaw)), why

    def command(self, obstacles: Sequence[Obstacle] = (), *, points=None, point_obstacle=None, map_xz=None,
                goal_bearing_rad: float | None = None, T_world_rig=None, t_ns: int | None = None) -> Command:
        """The next command (see :func:`decide` for the parameters)."""
        prev = None
        yaw = None
        if T_world_rig is not None:
            T = np.asarray(T_world_rig, dtype=np.float64)
            yaw = _rig_yaw(T)
            if self._prev_world is not None:
                prev = float(_wrap(self._prev_world - yaw))
        elif self._prev_rig is not None:
            prev = self._prev_rig
            if self._prev_cmd is not None and t_ns is not None and self._prev_t is not None:
                prev -= self._prev_cmd.angular_rps * max(0, int(t_ns) - self._prev_t) * 1e-9
        escape = None
        route = None
        cfg = self.config
        xz, tag = obstacle_points_xz(obstacles, points=points, point_obstacle=point_obstacle, map_xz=map_xz,
                                     config=cfg)
        arcs = False
        if yaw is not None and goal_bearing_rad is None and cfg.goal_xz_m is not None:
            t_s = None if t_ns is None else int(t_ns) * 1e-9
            arcs = cfg.controller == "arcs"
            if arcs:
                self._route_on = True  # the arcs are scored by the route's cost to go: from the start
            if (arcs and cfg.look_first) or cfg.plan_unseen_cost > 1.0:
                # the ground seen so far, this frame's view included: for the arcs (look_first)
                # and for the planner's cost of unseen ground
                if self._seen is None:
                    self._seen = SeenGround(cfg)
                self._seen.observe(T, xz[tag != TAG_MAP])
            route = self._route(xz, tag, T, t_s)
            if t_s is not None and cfg.stuck_time_s > 0:
                escape = self._escape_bearing(xz, T, yaw, t_s, None if route is None else route[0])
        cmd = None
        if escape is None and arcs and self._plan is not None and self._plan.found:
            if self._arc_field[0] is not self._plan:
                self._arc_field = (self._plan, _arc_field(self._plan))
            cmd = _arc_decide(xz, tag, cfg, self._plan, T, field_m=self._arc_field[1], t_ns=t_ns,
                              previous_w=None if self._prev_cmd is None else self._prev_cmd.angular_rps,
                              route_note=None if route is None else route[1],
                              seen=self._seen if cfg.look_first else None)
        if cmd is None and escape is None:
            cmd = _decide_xz(xz, tag, cfg, goal_bearing_rad=goal_bearing_rad, T_world_rig=T_world_rig,
                             previous_heading_rad=prev, t_ns=t_ns, route=route)
        elif cmd is None:
            cmd = _decide_xz(xz, tag, cfg.replace(goal_xz_m=None), goal_bearing_rad=escape[0],
                             T_world_rig=T_world_rig, previous_heading_rad=prev, t_ns=t_ns)
            cmd = replace(cmd, reason=replace(cmd.reason, text=escape[1] + cmd.reason.text))
        last = self._prev_cmd
        if (last is not None and last.linear_mps == 0.0 and cmd.linear_mps == 0.0 and abs(last.angular_rps) > 0
                and cmd.angular_rps * last.angular_rps < 0 and abs(cmd.heading_rad) > math.pi / 2):
            # turning in place and told to turn back towards a heading behind: keep turning the way it
            # was (the sweep shows what lies there too), rather than dither from side to side
            cmd = replace(cmd, angular_rps=-cmd.angular_rps,
                          action="turn_left" if cmd.angular_rps < 0 else "turn_right",
                          reason=replace(cmd.reason, text=cmd.reason.text + " (keeps turning "
                                         + ("left" if last.angular_rps > 0 else "right") + ": the heading is behind)"))
        self._prev_rig = cmd.heading_rad
        self._prev_world = None if yaw is None else yaw + cmd.heading_rad
        self._prev_cmd = cmd
        self._prev_t = None if t_ns is None else int(t_ns)
        return cmd

    def command_from_result(self, result, *, map_xz=None, goal_bearing_rad: float | None = None,
                            T_world_rig=None, t_ns: int | None = None) -> Command:
        """The next command from a :class:`~quorumstereo.result.LocateResult` (its points and obstacles)."""
        pts = result.points
        ids = result.obstacle
        if result.on_floor is not None:
            keep = ~np.asarray(result.on_floor, bool)
            pts, ids = pts[keep], ids[keep]
        return self.command(result.obstacles, points=pts, point_obstacle=ids, map_xz=map_xz,
                            goal_bearing_rad=goal_bearing_rad, T_world_rig=T_world_rig, t_ns=t_ns)
