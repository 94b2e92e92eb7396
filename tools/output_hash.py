"""Hash of the located points on fixed inputs: a pure speed-up must not change it.

    .venv/bin/python tools/output_hash.py

Runs ``locate`` (both engines, three seeds) on the shipped Middlebury pair and on the rendered
benchmark scene of the paper's rig, and ``Locator.update`` on a rendered stream of that rig (robot mode: approach,
seed 2, 20 frames), and prints one SHA-1 of every point array. Clear numba's cache first
(``make clean-cache``) when a kernel file changed: a cached caller keeps the old kernels.
"""

import hashlib

import quorumstereo as qs
from quorumstereo.bench import benchmark_scene
from quorumstereo.datasets import load_scene, shipped_scene_path
from quorumstereo.sequences import make_sequence


def main() -> None:
    h = hashlib.sha1()
    for scene in (load_scene(shipped_scene_path()), benchmark_scene()):
        for engine in ("bacteria", "scan"):
            for seed in range(3):
                r = qs.locate(scene.left, scene.right, scene.rig, seed=seed, engine=engine)
                h.update(r.points.tobytes())
    rig = qs.StereoRig.seed()
    loc = qs.Locator(rig)
    for pair, truth in make_sequence("approach", rig=rig, frames=20, seed=2).frames():
        h.update(loc.update(pair.left, pair.right, truth.t_ns).points.tobytes())
    print(h.hexdigest())


if __name__ == "__main__":
    main()
