"""Outputs for the tools robotics people already use: PLY point clouds, Foxglove and MCAP.

* :func:`write_ply` / :func:`result_to_ply`: the points of a frame as a PLY file (binary
  little-endian or ASCII, plain code, no dependency), with colours by distance, fitness and
  obstacle id; :func:`read_ply` reads back what they write.
* :class:`FoxgloveSink`: an MCAP recording and/or a live Foxglove WebSocket view, through the
  optional ``foxglove-sdk`` package (imported only when a sink is made): the left image
  (``/camera/left/image``, JPEG), its calibration, the points (``/points``, ``PointCloud`` in the
  rig frame), the tracked obstacles as scene entities (``/obstacles``: a box, a label and a
  velocity arrow each), the local map's occupied cells (``/map``) and the rig's pose
  (``/tf``: ``world`` -> ``rig``). The live server binds to 127.0.0.1 unless told otherwise.

  The package's frames (``x`` right, ``y`` up, ``z`` forward) are left-handed; Foxglove's are
  right-handed, so everything is logged with ``y`` flipped (``x`` right, ``y`` down, ``z``
  forward: the camera optical convention), which the images and their calibration share, and
  the 3D view is not mirrored.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Sequence

import numpy as np

from .rig import atomic_write_bytes

__all__ = ["write_ply", "read_ply", "result_to_ply", "FoxgloveSink", "foxglove_available", "MCAP_TOPICS"]

MCAP_TOPICS = ("/camera/left/image", "/camera/left/calibration", "/points", "/obstacles", "/map", "/tf")

_PLY_TYPES = {np.dtype("float32"): "float", np.dtype("float64"): "double", np.dtype("int32"): "int",
              np.dtype("uint8"): "uchar", np.dtype("int64"): "int", np.dtype("uint32"): "uint",
              np.dtype("int16"): "short", np.dtype("uint16"): "ushort", np.dtype("int8"): "char"}
_PLY_NUMPY = {"float": "<f4", "double": "<f8", "int": "<i4", "uchar": "u1", "uint": "<u4", "short": "<i2",
              "ushort": "<u2", "char": "i1", "float32": "<f4", "float64": "<f8", "int32": "<i4", "uint8": "u1"}


# ---------------------------------------------------------------------- PLY
def write_ply(path: str | os.PathLike, points: np.ndarray, *, colors_bgr: np.ndarray | None = None,
              scalars: dict[str, np.ndarray] | None = None, comments: Sequence[str] = (),
              binary: bool = True) -> Path:
    """Write points as a PLY file, atomically.

    Parameters
    ----------
    path : path-like
    points : (N, 3) float ndarray
        Non-finite points are dropped (with their colours and scalars).
    colors_bgr : (N, 3) uint8 ndarray, optional
        Written as ``red green blue``.
    scalars : dict of str -> (N,) ndarray, optional
        Extra per-point properties (float32, int32 or uint8 kept; other types converted).
    comments : sequence of str
        ``comment`` lines of the header (no newlines).
    binary : bool, keyword-only
        Binary little-endian (default) or ASCII.

    Returns
    -------
    Path
    """
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    keep = np.all(np.isfinite(p), axis=1)
    cols: list[tuple[str, np.ndarray]] = [(n, p[keep, i].astype(np.float32)) for i, n in enumerate("xyz")]
    if colors_bgr is not None:
        c = np.asarray(colors_bgr).reshape(-1, 3)
        if c.shape[0] != p.shape[0]:
            raise ValueError(f"colors_bgr has {c.shape[0]} rows for {p.shape[0]} points")
        c = np.clip(c, 0, 255).astype(np.uint8)[keep]
        cols += [("red", c[:, 2]), ("green", c[:, 1]), ("blue", c[:, 0])]
    for name, v in (scalars or {}).items():
        if not name.isidentifier() or name in ("x", "y", "z", "red", "green", "blue"):
            raise ValueError(f"bad PLY property name {name!r}")
        a = np.asarray(v).reshape(-1)
        if a.shape[0] != p.shape[0]:
            raise ValueError(f"scalar {name!r} has {a.shape[0]} values for {p.shape[0]} points")
        if a.dtype == np.float64 or a.dtype == np.bool_:
            a = a.astype(np.float32) if a.dtype == np.float64 else a.astype(np.uint8)
        elif a.dtype == np.int64:
            a = a.astype(np.int32)
        elif a.dtype not in _PLY_TYPES:
            a = a.astype(np.float32)
        cols.append((name, a[keep]))
    n = int(keep.sum())
    head = ["ply", f"format {'binary_little_endian' if binary else 'ascii'} 1.0"]
    for c in comments:
        if "\n" in c or "\r" in c:
            raise ValueError("PLY comments must be one line each")
        head.append(f"comment {c}")
    head.append(f"element vertex {n}")
    for name, a in cols:
        head.append(f"property {_PLY_TYPES[a.dtype]} {name}")
    head.append("end_header")
    header = ("\n".join(head) + "\n").encode("ascii")
    if binary:
        dt = np.dtype([(name, a.dtype.newbyteorder("<")) for name, a in cols])
        rec = np.empty(n, dtype=dt)
        for name, a in cols:
            rec[name] = a
        body = rec.tobytes()
    else:
        lines = []
        for i in range(n):
            lines.append(" ".join(repr(float(a[i])) if a.dtype.kind == "f" else str(int(a[i])) for _, a in cols))
        body = ("\n".join(lines) + ("\n" if lines else "")).encode("ascii")
    out = Path(path)
    atomic_write_bytes(out, header + body)
    return out


def read_ply(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """Read a PLY file with one ``vertex`` element (as :func:`write_ply` writes); returns its
    properties by name, plus ``"comments"`` (a list of str)."""
    data = Path(path).read_bytes()
    end = data.find(b"end_header\n")
    if not data.startswith(b"ply") or end < 0:
        raise ValueError(f"{path}: not a PLY file")
    header = data[:end].decode("ascii").splitlines()
    body = data[end + len(b"end_header\n"):]
    fmt, n, props, comments = None, 0, [], []
    for line in header[1:]:
        t = line.split()
        if not t:
            continue
        if t[0] == "format":
            fmt = t[1]
        elif t[0] == "comment":
            comments.append(line[len("comment "):])
        elif t[0] == "element":
            if t[1] != "vertex":
                raise ValueError(f"{path}: only a vertex element is supported, got {t[1]!r}")
            n = int(t[2])
        elif t[0] == "property":
            if t[1] == "list":
                raise ValueError(f"{path}: list properties are not supported")
            props.append((t[2], _PLY_NUMPY[t[1]]))
    out: dict = {"comments": comments}
    if fmt == "binary_little_endian":
        rec = np.frombuffer(body, dtype=np.dtype(props), count=n)
        for name, _ in props:
            out[name] = rec[name].copy()
    elif fmt == "ascii":
        rows = [r.split() for r in body.decode("ascii").splitlines() if r.strip()][:n]
        for k, (name, dt) in enumerate(props):
            out[name] = np.array([float(r[k]) for r in rows], dtype=dt) if rows else np.zeros(0, dt)
    else:
        raise ValueError(f"{path}: unsupported PLY format {fmt!r}")
    return out


def result_to_ply(result, path: str | os.PathLike, *, T_world_rig: np.ndarray | None = None,
                  track_ids: np.ndarray | None = None, binary: bool = True, t_ns: int | None = None) -> Path:
    """Write the points of one :class:`~quorumstereo.result.LocateResult` as PLY.

    Points are in the world frame when ``T_world_rig`` is given (equation (1)), else in the rig
    frame (a header comment says which), coloured by distance as in the overlay, with
    ``fitness``, ``disparity``, ``obstacle`` (the result's ids) and, if given, ``track`` (the
    tracker's ids, -1 for none) properties.
    """
    from .viz import depth_colors, depth_color_range

    pts = np.asarray(result.points, dtype=np.float64).reshape(-1, 3)
    frame = "rig"
    if T_world_rig is not None:
        from .worldmap import points_to_world

        pts = points_to_world(pts, T_world_rig)
        frame = "world"
    z = np.asarray(result.points)[:, 2] if len(result) else np.zeros(0)
    near, far = depth_color_range(result)
    colors = depth_colors(z, near_m=near, far_m=far) if len(result) else np.zeros((0, 3), np.uint8)
    scalars = {"fitness": np.asarray(result.fitness, dtype=np.float32),
               "disparity": np.asarray(result.disparity, dtype=np.float32),
               "obstacle": np.asarray(result.obstacle, dtype=np.int32)}
    if track_ids is not None:
        scalars["track"] = np.asarray(track_ids, dtype=np.int32)
    comments = [f"quorumstereo points, {frame} frame, metres (x right, y up, z forward)"]
    if t_ns is not None:
        comments.append(f"t_ns {int(t_ns)}")
    return write_ply(path, pts, colors_bgr=colors, scalars=scalars, comments=comments, binary=binary)


# ---------------------------------------------------------------------- Foxglove / MCAP
def foxglove_available() -> bool:
    """Whether the optional ``foxglove-sdk`` package can be imported."""
    import importlib.util

    return importlib.util.find_spec("foxglove") is not None


def _import_foxglove():
    try:
        import foxglove
        from foxglove import channels, messages
    except ImportError:
        raise ValueError("Foxglove and MCAP outputs need the optional package foxglove-sdk "
                         "(pip install 'quorumstereo[foxglove]')") from None
    return foxglove, channels, messages


_FLIP = np.array([1.0, -1.0, 1.0])


def _ts(messages, t_ns: int):
    t_ns = int(t_ns)
    return messages.Timestamp(t_ns // 1_000_000_000, t_ns % 1_000_000_000)


class FoxgloveSink:
    """Write frames to an MCAP file and/or serve them live to the Foxglove app.

    Parameters
    ----------
    mcap_path : path-like, optional
        MCAP file to write (replaced if it exists).
    server : bool, keyword-only
        Start a live WebSocket server.
    host, port : keyword-only
        Where the server listens (default 127.0.0.1:8765, local only).
    jpeg_quality : int, keyword-only
        Quality of the images (JPEG).
    name : str, keyword-only

    Raises
    ------
    ValueError
        If ``foxglove-sdk`` is not installed, or neither output is asked for.
    """

    def __init__(self, mcap_path: str | os.PathLike | None = None, *, server: bool = False,
                 host: str = "127.0.0.1", port: int = 8765, jpeg_quality: int = 90, name: str = "quorumstereo"):
        if mcap_path is None and not server:
            raise ValueError("FoxgloveSink needs an MCAP path or server=True")
        fg, ch, msg = _import_foxglove()
        self._fg, self._msg = fg, msg
        self.context = fg.Context()
        self.mcap_path = None if mcap_path is None else Path(mcap_path)
        self._writer = None
        self._server = None
        self.jpeg_quality = int(jpeg_quality)
        if self.mcap_path is not None:
            self.mcap_path.parent.mkdir(parents=True, exist_ok=True)
            self._writer = fg.open_mcap(str(self.mcap_path), allow_overwrite=True, context=self.context)
        if server:
            self._server = fg.start_server(name=name, host=host, port=int(port), context=self.context)
        ctx = self.context
        self._image = ch.CompressedImageChannel("/camera/left/image", context=ctx)
        self._calib = ch.CameraCalibrationChannel("/camera/left/calibration", context=ctx)
        self._points = ch.PointCloudChannel("/points", context=ctx)
        self._obstacles = ch.SceneUpdateChannel("/obstacles", context=ctx)
        self._map = ch.SceneUpdateChannel("/map", context=ctx)
        self._tf = ch.FrameTransformChannel("/tf", context=ctx)
        self.frames = 0

    @property
    def port(self) -> int | None:
        """The live server's port (``None`` without a server)."""
        return None if self._server is None else int(self._server.port)

    def __enter__(self) -> "FoxgloveSink":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        """Finish the MCAP file and stop the server (idempotent)."""
        if self._writer is not None:
            self._writer.close()
            self._writer = None
        if self._server is not None:
            self._server.stop()
            self._server = None

    def log_frame(self, t_ns: int, left_image: np.ndarray, result, tracks: Sequence = (), *,
                  T_world_rig: np.ndarray | None = None, obstacle_map=None) -> None:
        """Log one frame: image, calibration, points, obstacles, map and pose."""
        import cv2

        from .worldmap import matrix_to_quaternion

        msg = self._msg
        ts = _ts(msg, t_ns)
        log_time = int(t_ns)
        rig = result.rig
        ok, jpg = cv2.imencode(".jpg", left_image, [cv2.IMWRITE_JPEG_QUALITY, self.jpeg_quality])
        if ok:
            self._image.log(msg.CompressedImage(timestamp=ts, frame_id="rig", data=jpg.tobytes(),
                                                format="jpeg"), log_time=log_time)
        # the left camera sits at x = -b/2 in the rig frame
        K = [rig.fx, 0.0, rig.cx0, 0.0, rig.fy, rig.cy0, 0.0, 0.0, 1.0]
        tx = rig.fx * 0.5 * rig.baseline_m
        P = [rig.fx, 0.0, rig.cx0, tx, 0.0, rig.fy, rig.cy0, 0.0, 0.0, 0.0, 1.0, 0.0]
        self._calib.log(msg.CameraCalibration(timestamp=ts, frame_id="rig", width=rig.width,
                                              height=rig.height, distortion_model="", D=[], K=K,
                                              R=[1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0], P=P), log_time=log_time)
        # points, rig frame: x y z fitness (float32), obstacle (int32)
        pts = np.asarray(result.points, dtype=np.float64).reshape(-1, 3)
        keep = np.all(np.isfinite(pts), axis=1)
        rec = np.zeros(int(keep.sum()), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("fitness", "<f4"),
                                               ("obstacle", "<i4")])
        rec["x"], rec["y"], rec["z"] = pts[keep, 0], -pts[keep, 1], pts[keep, 2]
        rec["fitness"] = np.asarray(result.fitness)[keep]
        rec["obstacle"] = np.asarray(result.obstacle)[keep]
        F = msg.PackedElementFieldNumericType
        fields = [msg.PackedElementField(name=n, offset=o, type=t) for n, o, t in
                  (("x", 0, F.Float32), ("y", 4, F.Float32), ("z", 8, F.Float32), ("fitness", 12, F.Float32),
                   ("obstacle", 16, F.Int32))]
        identity = msg.Pose(position=msg.Vector3(x=0.0, y=0.0, z=0.0),
                            orientation=msg.Quaternion(x=0.0, y=0.0, z=0.0, w=1.0))
        self._points.log(msg.PointCloud(timestamp=ts, frame_id="rig", pose=identity, point_stride=20,
                                        fields=fields, data=rec.tobytes()), log_time=log_time)
        # obstacles: a box (rig frame, at the last hit) and a label each; velocity arrows
        entities = []
        for tr in tracks:
            lo, hi = np.asarray(tr.bbox_min, float), np.asarray(tr.bbox_max, float)
            if tr.state == "lost":  # the box moved with the filter
                shift = np.asarray(tr.centroid_rig) - 0.5 * (lo + hi)
                lo, hi = lo + shift, hi + shift
            c, size = _FLIP * 0.5 * (lo + hi), np.maximum(hi - lo, 0.02)
            colour = msg.Color(r=1.0, g=0.3, b=0.1, a=0.5) if tr.state == "confirmed" else \
                msg.Color(r=0.6, g=0.6, b=0.6, a=0.4)
            pose_c = msg.Pose(position=msg.Vector3(x=float(c[0]), y=float(c[1]), z=float(c[2])),
                              orientation=msg.Quaternion(x=0.0, y=0.0, z=0.0, w=1.0))
            text = f"#{tr.id} {tr.nearest_distance:.2f} m {tr.speed:.2f} m/s"
            arrows = []
            v = np.asarray(tr.velocity_world, float)
            if tr.speed > 0.05:
                # the arrow points along the velocity, drawn in the rig frame
                v_rig = v if tr.frame == "rig" or T_world_rig is None else np.asarray(T_world_rig)[:3, :3].T @ v
                d = _FLIP * v_rig / (np.linalg.norm(v_rig) + 1e-12)
                q = _quat_from_x_to(d)
                arrows.append(msg.ArrowPrimitive(
                    pose=msg.Pose(position=msg.Vector3(x=float(c[0]), y=float(c[1]), z=float(c[2])),
                                  orientation=msg.Quaternion(x=q[0], y=q[1], z=q[2], w=q[3])),
                    shaft_length=float(min(2.0, tr.speed)), shaft_diameter=0.03, head_length=0.08,
                    head_diameter=0.08, color=msg.Color(r=0.1, g=0.4, b=1.0, a=0.9)))
            entities.append(msg.SceneEntity(
                timestamp=ts, frame_id="rig", id=f"track-{tr.id}",
                cubes=[msg.CubePrimitive(pose=pose_c, size=msg.Vector3(x=float(size[0]), y=float(size[1]),
                                                                       z=float(size[2])), color=colour)],
                texts=[msg.TextPrimitive(pose=msg.Pose(position=msg.Vector3(x=float(c[0]), y=-float(hi[1]) - 0.1,
                                                                            z=float(c[2])),
                                                       orientation=msg.Quaternion(x=0.0, y=0.0, z=0.0, w=1.0)),
                                         billboard=True, font_size=14.0, scale_invariant=True,
                                         color=msg.Color(r=1.0, g=1.0, b=1.0, a=1.0), text=text)],
                arrows=arrows,
                metadata=[msg.KeyValuePair(key="state", value=tr.state)]))
        deletion = msg.SceneEntityDeletion(timestamp=ts, type=msg.SceneEntityDeletionType.All, id="")
        self._obstacles.log(msg.SceneUpdate(deletions=[deletion], entities=entities), log_time=log_time)
        if obstacle_map is not None:
            occ = obstacle_map.occupied()
            res = obstacle_map.config.resolution_m
            floor_y = 0.0
            if T_world_rig is not None and rig.mount_height_m is not None:
                floor_y = float(np.asarray(T_world_rig)[1, 3] - rig.mount_height_m)
            cubes = [msg.CubePrimitive(
                pose=msg.Pose(position=msg.Vector3(x=float(x), y=-(floor_y + 0.01), z=float(z)),
                              orientation=msg.Quaternion(x=0.0, y=0.0, z=0.0, w=1.0)),
                size=msg.Vector3(x=res, y=0.02, z=res), color=msg.Color(r=0.9, g=0.1, b=0.1, a=0.6))
                for x, z in occ[:5000]]
            ent = msg.SceneEntity(timestamp=ts, frame_id="world", id="map", cubes=cubes)
            self._map.log(msg.SceneUpdate(deletions=[msg.SceneEntityDeletion(
                timestamp=ts, type=msg.SceneEntityDeletionType.All, id="")], entities=[ent]), log_time=log_time)
        if T_world_rig is not None:
            S = np.diag([1.0, -1.0, 1.0, 1.0])
            T = S @ np.asarray(T_world_rig, dtype=np.float64) @ S  # right-handed, y down
            q = matrix_to_quaternion(T[:3, :3])
            self._tf.log(msg.FrameTransform(timestamp=ts, parent_frame_id="world", child_frame_id="rig",
                                            translation=msg.Vector3(x=float(T[0, 3]), y=float(T[1, 3]),
                                                                    z=float(T[2, 3])),
                                            rotation=msg.Quaternion(x=float(q[0]), y=float(q[1]), z=float(q[2]),
                                                                    w=float(q[3]))), log_time=log_time)
        self.frames += 1


def _quat_from_x_to(d: np.ndarray) -> tuple[float, float, float, float]:
    """Quaternion ``(x, y, z, w)`` rotating ``+x`` onto the unit vector ``d`` (arrows point along +x)."""
    a = np.array([1.0, 0.0, 0.0])
    c = float(np.dot(a, d))
    if c < -0.999999:
        return (0.0, 1.0, 0.0, 0.0)
    axis = np.cross(a, d)
    w = 1.0 + c
    q = np.array([axis[0], axis[1], axis[2], w])
    q /= np.linalg.norm(q)
    return tuple(float(v) for v in q)

