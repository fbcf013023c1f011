#!/usr/bin/env python3
"""Sample loop-closure sequence for `bpt-convert demo` (models/samples/sequence/).

    python3 models/make_sample_sequence.py --out models/samples/sequence

One drive through a small procedural town (models/benchmark.py's town, route
pieces, simulated OS1-32-like LiDAR and PointNetVLAD-style submap pipeline)
along a route that revisits itself: first a full lap around a 2 x 1 block
loop, then the first street again in the same direction, then a new street
and two streets of the first lap driven in the opposite direction.  Submaps
(20 m of trajectory, ground removed, 4096 points, zero mean, divided by
25 m) are cut every `--spacing` metres of trajectory, in driving order.

Output (compact, read by bpt-convert's demo):

    OUT/submaps.npy     (M * 4096, 3) float16, C order: submap k is rows k*4096 .. (k+1)*4096
    OUT/poses.csv       index,timestamp,easting,northing,heading   (heading in rad, world frame)
    OUT/sequence.json   counts, points per submap, generator parameters, the route

The town uses its own seed (not the benchmark's), so the sequence is never
part of any training set.  numpy only; deterministic.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)

import benchmark as B  # noqa: E402
from lidar_sim import LidarModel, RayCaster  # noqa: E402

# grid nodes (vertical street line i, horizontal street line k) of the route
ROUTE = [
    # lap around the 2 x 1 block loop (east, north, west, south)
    (1, 1), (2, 1), (3, 1), (3, 2), (2, 2), (1, 2), (1, 1),
    # first street again, same direction
    (2, 1),
    # middle street north (new), then the northern street east: opposite to the lap
    (2, 2), (3, 2), (4, 2),
    # new streets, then the southern street west: opposite to the lap
    (4, 1), (3, 1), (2, 1), (1, 1),
]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", default=os.path.join(HERE, "samples", "sequence"))
    ap.add_argument("--seed", type=int, default=7_000_001, help="town / drive seed (not the benchmark's)")
    ap.add_argument("--spacing", type=float, default=5.5, help="metres of trajectory between submaps")
    ap.add_argument("--max-submaps", type=int, default=0, help="stop after this many submaps (0 = all)")
    a = ap.parse_args(argv)

    t_start = time.time()
    P = B.Params.small()
    P.seed = a.seed
    P.n_runs = 1
    town = B.Town(P)
    ref = B.Reference(town, ROUTE)
    run = 0
    t0 = B.run_t0_us("2024-05-21-10-00-00")
    traj = B.Trajectory(ref, P, run, False, t0)
    traffic = B.Traffic(ref, town, P, run)
    run_objs = town.run_objects(run, "summer")
    caster = RayCaster(LidarModel(**P.lidar), town.terrain)
    cull = P.submap_length_m / 2 + np.sqrt(2) * P.crop_half_extent_m + 2.0
    rrng = B.rng_for(P.seed, "run", run)
    half = P.submap_length_m / 2
    centres = np.arange(half, traj.length - half, a.spacing)
    if a.max_submaps:
        centres = centres[: a.max_submaps]
    steps = rrng.uniform(*P.scan_step_m, int(traj.length / P.scan_step_m[0]) + 2)
    s_scan = np.cumsum(steps) - steps[0] * rrng.random()
    s_scan = s_scan[(s_scan >= 0) & (s_scan <= min(traj.length, centres[-1] + half))]
    stats = {k: [] for k in ("scan_points", "scan_ground_true_frac", "ground_left_frac", "object_removed_frac",
                             "ground_thr", "ground_sigma", "n_merged", "n_voxels", "voxel_m", "n_dup", "n_pruned",
                             "n_clipped", "max_abs", "extent_x", "extent_y", "extent_z")}
    cache = {}
    subs, rows = [], []
    for k, sc in enumerate(centres):
        for i in np.nonzero(np.abs(s_scan - sc) <= half)[0]:
            if i not in cache:
                cache[i] = B._simulate_scan(caster, town, traj, traffic, run_objs, float(s_scan[i]), P, run, int(i),
                                            cull, stats)
        for i in [i for i in cache if s_scan[i] < sc - half]:
            del cache[i]
        win = [cache[i] for i in sorted(cache) if abs(s_scan[i] - sc) <= half]
        x, y, h = traj.pose(sc)
        sub = B.build_submap(win, x, y, h, town.g(x, y), P, B.rng_for(P.seed, "submap", run, k), stats)
        subs.append(sub.astype(np.float16))
        ts = int(t0 + round(traj.time(sc) * 1e6))
        rows.append((k, ts, float(x), float(y), float(np.arctan2(np.sin(h), np.cos(h)))))
        if k % 25 == 0:
            print(f"submap {k}/{len(centres)} ({time.time() - t_start:.0f} s)", flush=True)

    os.makedirs(a.out, exist_ok=True)
    arr = np.ascontiguousarray(np.concatenate(subs, 0))
    np.save(os.path.join(a.out, "submaps.npy"), arr)
    with open(os.path.join(a.out, "poses.csv"), "w", newline="\n") as f:
        f.write("index,timestamp,easting,northing,heading\n")
        for k, ts, x, y, h in rows:
            f.write(f"{k},{ts},{x:.3f},{y:.3f},{h:.5f}\n")
    meta = dict(
        name="bpt-sample-sequence", generator="models/make_sample_sequence.py",
        command=f"python3 models/make_sample_sequence.py --seed {a.seed} --spacing {a.spacing}"
                + (f" --max-submaps {a.max_submaps}" if a.max_submaps else ""),
        seed=a.seed, count=len(rows), points_per_submap=P.n_points, dtype="float16",
        files=dict(submaps="submaps.npy", poses="poses.csv"),
        coords="easting = world x (m), northing = world y (m), heading = vehicle heading (rad, from +x)",
        submap="20 m of trajectory, ground removed, 4096 points, (p - mean) / 25 m, x = vehicle heading",
        spacing_m=a.spacing, trajectory_length_m=round(float(traj.length), 2),
        route_nodes=[list(p) for p in ROUTE],
        town="models/benchmark.py Params.small() town (5 x 3 blocks) with this seed",
    )
    with open(os.path.join(a.out, "sequence.json"), "w", newline="\n") as f:
        json.dump(meta, f, indent=1)
        f.write("\n")
    print(f"{len(rows)} submaps over {traj.length:.0f} m in {time.time() - t_start:.0f} s -> {a.out} "
          f"({arr.nbytes / 1e6:.1f} MB)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
