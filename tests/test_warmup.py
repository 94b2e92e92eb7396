"""Kernels of a control loop are compiled (or loaded from numba's cache) before the loop runs."""

import json
import subprocess
import sys

# A fresh process: make the stream's pipeline (quorumstereo run's StreamProcessor: locator,
# tracker, and the map once poses come), note which kernels are ready, run a real stream (two
# blank frames, then a box crossing the view, cut by its side border, tracked with poses), and
# list the kernels that only became ready inside the loop: numba compiled (or, with a warm
# cache, loaded) them at a frame, the stall quorumstereo.warmup exists to move out of the loop.
_SCRIPT = r"""
import json, sys
import numpy as np
from numba.core.registry import CPUDispatcher
import quorumstereo as qs
from quorumstereo import colony, kernels, obstacles, preprocess, tracking, warmup, worldmap
from quorumstereo.sequences import make_sequence
from quorumstereo.stream import StreamProcessor

MODULES = (colony, kernels, obstacles, preprocess, tracking, worldmap)

def ready():
    return {f"{m.__name__}.{k}": len(v.signatures) for m in MODULES for k, v in vars(m).items()
            if isinstance(v, CPUDispatcher) and v.__module__ == m.__name__}

if sys.argv[1] == "off":
    warmup._STATE["done"] = True  # as if warmed up already: nothing runs before the loop
    warmup.warm_up_locator = lambda rig, config=None: None
rig = qs.StereoRig.seed().scaled(320, 240)
spec = make_sequence("crossing", rig=rig, frames=14, seed=2)
proc = StreamProcessor(rig)
before = ready()
blank = np.full((240, 320, 3), 128, np.uint8)
for k, (pair, truth) in enumerate(spec.frames()):
    left, right = (blank, blank) if k < 2 else (pair.left, pair.right)
    proc.process(left, right, truth.t_ns, T_world_rig=truth.T_world_rig)
after = ready()
print(json.dumps({"before": before, "late": sorted(k for k in after if after[k] > before[k])}))
"""


def _run(mode):
    out = subprocess.run([sys.executable, "-c", _SCRIPT, mode], capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_stream_kernels_are_ready_before_the_first_frame():
    warm = _run("on")
    assert warm["late"] == []
    for k in ("_colony", "_carry_over", "_gather_group"):
        assert warm["before"][f"quorumstereo.colony.{k}"] >= 1, k
    assert warm["before"]["quorumstereo.tracking._track_frame"] >= 1
    assert warm["before"]["quorumstereo.worldmap._map_frame"] >= 1
    # without the warm-up the same stream readies them inside the loop
    cold = _run("off")
    assert {"quorumstereo.tracking._track_frame",
            "quorumstereo.worldmap._map_frame", "quorumstereo.colony._carry_over",
            "quorumstereo.colony._colony"} <= set(cold["late"])


def test_warm_up_runs_once_per_process(monkeypatch):
    from quorumstereo import warmup

    calls = []
    real = warmup._frames
    monkeypatch.setattr(warmup, "_frames", lambda: calls.append(1) or real())
    monkeypatch.setitem(warmup._STATE, "done", False)
    warmup.warm_up()
    warmup.warm_up()
    from quorumstereo.tracking import ObstacleTracker

    ObstacleTracker()
    assert calls == [1] and warmup._STATE == {"done": True, "running": False}
