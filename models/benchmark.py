#!/usr/bin/env python3
"""Deterministic procedural LiDAR place-recognition benchmark (PointNetVLAD layout).

    python3 models/benchmark.py --out /tmp/bench           # full benchmark
    python3 models/benchmark.py --out /tmp/bench_s --small # tiny CI version

A procedural town (jittered street grid, building facades, poles, trees,
parked cars, fences/walls/hedges, squares, parks, parking lots) is scanned by
a simulated OS1-32-like spinning LiDAR on a vehicle that drives the same
route several times (both directions, different lanes, seasons, parked cars,
temporary objects and traffic).  Scans are merged along 20 m of trajectory
into PointNetVLAD-style submaps (ground removed, 4096 points, zero mean,
scaled into [-1, 1]) and written as

    OUT/benchmark.json
    OUT/RUN/pointcloud_locations_20m.csv        timestamp,northing,easting
    OUT/RUN/pointcloud_20m/TIMESTAMP.bin        4096 x 3 float64, little endian

Same seed -> same bytes (numpy only, no threads, fixed operation order).
See docs/BENCHMARK.md.  models/pnv_dataset.py reads the layout.
"""

from __future__ import annotations

import argparse
import calendar
import dataclasses
import json
import os
import shutil
import sys
import time
from dataclasses import dataclass, field

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)

from lidar_sim import LidarModel, PrimSet, RayCaster, Terrain  # noqa: E402
import pnv_dataset  # noqa: E402

GENERATOR_VERSION = 1
BENCHMARK_NAME = "bpt-proctown"

# object classes (stored with every primitive; informative only)
CLS = {
    "building": 1, "balcony": 2, "pole": 3, "sign": 4, "trunk": 5, "crown": 6,
    "parked_car": 7, "fence": 8, "wall": 9, "hedge": 10, "furniture": 11,
    "temporary": 12, "scaffolding": 13, "moving_car": 14, "pedestrian": 15,
}

# --------------------------------------------------------------------------
# parameters


@dataclass
class Params:
    seed: int = 20240611
    # town: blocks between street lines 0..n_blocks; the route uses the
    # inner street lines 1..n_blocks-1 (the outer ring gives two-sided streets)
    n_blocks_x: int = 8
    n_blocks_y: int = 7
    block_size_m: tuple = (72.0, 112.0)
    street_jitter_m: float = 6.0  # independent shift of each street end -> tilted, non-parallel streets
    road_width_m: tuple = (9.0, 14.0)
    sidewalk_m: tuple = (2.5, 4.5)
    block_types: dict = field(default_factory=lambda: {
        "dense": 0.42, "mixed": 0.26, "square": 0.10, "park": 0.11, "parking": 0.11})
    terrain_amp_m: tuple = (1.2, 0.8, 0.5)
    terrain_wavelength_m: tuple = (520.0, 330.0, 210.0)
    # route / runs
    route_length_m: float = 4000.0
    route_tries: int = 1000
    n_runs: int = 5
    run_dates: tuple = ("2023-06-14-09-12-31", "2023-09-27-15-40-05", "2023-12-12-11-03-48",
                        "2024-03-20-08-26-10", "2024-07-02-17-51-22")
    run_seasons: tuple = ("summer", "autumn", "winter", "spring", "summer")
    run_reverse: tuple = (False, True, False, True, False)
    run_wet: tuple = (False, False, True, False, False)  # higher dropouts
    lane_offset_m: float = 1.75
    lane_wander_m: float = 0.35
    speed_mps: tuple = (6.0, 11.0)
    corner_smooth_m: float = 14.0
    # sensor (OS1-32-like) and its mounting
    lidar: dict = field(default_factory=lambda: dict(
        n_beams=32, fov_down_deg=-22.5, fov_up_deg=22.5, n_cols=1024, max_range=60.0,
        min_range=1.5, range_sigma=0.02, dropout_base=0.03, dropout_far=0.12))
    wet_dropout_base: float = 0.10
    wet_range_sigma: float = 0.03
    sensor_height_m: float = 1.9
    scan_step_m: tuple = (1.2, 2.2)  # keyframe spacing along the trajectory
    pose_noise_xy_m: float = 0.04
    pose_noise_z_m: float = 0.02
    pose_noise_yaw_deg: float = 0.15
    # submaps
    submap_length_m: float = 20.0  # trajectory length merged per submap
    crop_half_extent_m: float = 20.0  # |x|,|y| <= this in the submap frame
    crop_max_height_m: float = 20.0  # above the estimated ground
    submap_frame: str = "heading"  # "heading": x = vehicle heading at the centre; "north": x = east, y = north
    voxel_fine_m: float = 0.15  # first pass; then the adaptive ladder
    voxel_ladder_m: tuple = (0.2, 0.25, 0.3, 0.35, 0.4, 0.45, 0.5, 0.6, 0.7, 0.8, 1.0)
    voxel_margin: float = 1.03  # voxels needed per output point (slack for the scale check)
    n_points: int = 4096
    scale_m: float = 25.0  # fixed divisor after zero-mean centring
    ground_cell_m: float = 2.0
    ground_grid_radius_m: float = 40.0
    ground_thr_base_m: float = 0.10
    ground_thr_sigmas: float = 4.0
    ground_thr_max_m: float = 0.5
    test_spacing_m: float = 10.0
    train_spacing_m: float = 5.0
    # split: test regions as (first, last) vertical street line, (first, last)
    # horizontal street line; the rectangle reaches half a block beyond them
    test_regions_lines: tuple = (((5, 7), (1, 3)), ((1, 2), (4, 6)))
    buffer_m: float = 40.0
    pos_radius_test_m: float = 25.0
    pos_radius_train_m: float = 10.0
    neg_radius_train_m: float = 50.0
    # dynamics / changes
    traffic_gap_m: float = 70.0
    pedestrian_gap_m: float = 22.0
    park_occupancy: float = 0.6
    lot_occupancy: tuple = (0.25, 0.95)
    pole_change_p: float = 0.03
    tree_change_p: float = 0.02
    temp_site_p: float = 0.3
    scaffold_p: float = 0.25
    market_p: float = 0.4

    @staticmethod
    def small():
        return Params(n_blocks_x=5, n_blocks_y=3, route_length_m=430.0, n_runs=2, train_spacing_m=10.0,
                      test_regions_lines=(((4, 4), (1, 2)),), route_tries=200)


SEASONS = {  # crown scale, crown mean free path (m): leafless crowns are porous
    "summer": (1.0, 0.25), "autumn": (0.95, 0.6), "winter": (0.85, 3.0), "spring": (0.95, 0.8)}

_TAGS = {"town": 1, "route": 2, "run": 3, "scan": 4, "submap": 5, "dyn": 6, "traj": 7,
         "baseline": 8, "runobj": 9}


def rng_for(seed, tag, *ints):
    return np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(_TAGS[tag],) + tuple(int(i) for i in ints)))


# --------------------------------------------------------------------------
# geometry helpers


def _unit(v):
    v = np.asarray(v, float)
    return v / np.linalg.norm(v)


def _isect(p1, u1, p2, u2):
    """Intersection of lines p1 + a u1 and p2 + b u2."""
    A = np.array([[u1[0], -u2[0]], [u1[1], -u2[1]]])
    a, _ = np.linalg.solve(A, np.asarray(p2) - np.asarray(p1))
    return np.asarray(p1) + a * np.asarray(u1)


class Line:
    def __init__(self, p0, p1, road_hw, sidewalk):
        self.p = np.asarray(p0, float)
        self.u = _unit(np.asarray(p1, float) - self.p)
        self.road_hw = road_hw
        self.sidewalk = sidewalk


# --------------------------------------------------------------------------
# the town


class Town:
    """Static world + the per-run-variable object catalogue."""

    def __init__(self, P: Params):
        self.P = P
        rng = rng_for(P.seed, "town")
        self.rng = rng
        nbx, nby = P.n_blocks_x, P.n_blocks_y
        bx = rng.uniform(*P.block_size_m, nbx)
        by = rng.uniform(*P.block_size_m, nby)
        xs = np.concatenate([[0.0], np.cumsum(bx)])
        ys = np.concatenate([[0.0], np.cumsum(by)])
        self.extent = (xs[-1], ys[-1])
        j = P.street_jitter_m
        ylo, yhi = -60.0, ys[-1] + 60.0
        xlo, xhi = -60.0, xs[-1] + 60.0
        self.V = []
        for i in range(nbx + 1):
            a, b = xs[i] + rng.normal(0, j), xs[i] + rng.normal(0, j)
            self.V.append(Line((a, ylo), (b, yhi), rng.uniform(*P.road_width_m) / 2, rng.uniform(*P.sidewalk_m)))
        self.H = []
        for k in range(nby + 1):
            a, b = ys[k] + rng.normal(0, j), ys[k] + rng.normal(0, j)
            self.H.append(Line((xlo, a), (xhi, b), rng.uniform(*P.road_width_m) / 2, rng.uniform(*P.sidewalk_m)))
        self.nodes = np.zeros((nbx + 1, nby + 1, 2))
        for i, v in enumerate(self.V):
            for k, h in enumerate(self.H):
                self.nodes[i, k] = _isect(v.p, v.u, h.p, h.u)
        amps = np.asarray(P.terrain_amp_m)
        wl = np.asarray(P.terrain_wavelength_m)
        ang = rng.uniform(0, 2 * np.pi, amps.size)
        self.terrain = Terrain(amps, 2 * np.pi / wl * np.cos(ang), 2 * np.pi / wl * np.sin(ang),
                               rng.uniform(0, 2 * np.pi, amps.size))
        self.static = PrimSet()
        # per-run variable catalogue
        self.trees = []  # (x, y, trunk_r, trunk_h, crown_rh, crown_rz, evergreen)
        self.poles = []  # (x, y, r, h, kind, arm_dx, arm_dy)  kind 0 light, 1 sign
        self.park_slots = []  # (x, y, yaw)  street kerb slots
        self.lots = []  # list of slot lists for parking lots
        self.temp_sites = []  # (x, y, yaw, length) construction sites at kerbs
        self.scaffold = []  # (cx, cy, yaw, hx, z0, z1) building fronts
        self.markets = []  # (x, y, yaw, rows, cols) stall grids in squares
        self.bins = []  # candidate positions of movable bins (x, y, yaw)
        self.block_type = {}
        types = list(P.block_types)
        probs = np.asarray([P.block_types[t] for t in types])
        probs = probs / probs.sum()
        street_attr = {}
        for kind, lines in (("V", self.V), ("H", self.H)):
            for i in range(len(lines)):
                street_attr[(kind, i)] = dict(avenue=rng.random() < 0.4,
                                              park=(rng.random() < 0.65, rng.random() < 0.65),
                                              light_gap=rng.uniform(24, 36))
        self.street_attr = street_attr
        for bi in range(nbx):
            for bj in range(nby):
                t = types[rng.choice(len(types), p=probs)]
                self.block_type[(bi, bj)] = t
                self._block(bi, bj, t, rng)
        self.static.finalize()

    # -- blocks ------------------------------------------------------------
    def g(self, x, y):
        return float(self.terrain.height(np.array(x, float), np.array(y, float)))

    def block_edges(self, bi, bj):
        Lv, Rv, Bh, Th = self.V[bi], self.V[bi + 1], self.H[bj], self.H[bj + 1]

        def nx(line):  # normal pointing to +x for a vertical street
            return np.array([line.u[1], -line.u[0]])

        def ny(line):  # normal pointing to +y for a horizontal street
            return np.array([-line.u[1], line.u[0]])

        left = (Lv.p + (Lv.road_hw + Lv.sidewalk) * nx(Lv), Lv.u)
        right = (Rv.p - (Rv.road_hw + Rv.sidewalk) * nx(Rv), Rv.u)
        bot = (Bh.p + (Bh.road_hw + Bh.sidewalk) * ny(Bh), Bh.u)
        top = (Th.p - (Th.road_hw + Th.sidewalk) * ny(Th), Th.u)
        BL = _isect(*left, *bot)
        BR = _isect(*bot, *right)
        TR = _isect(*right, *top)
        TL = _isect(*top, *left)
        corners = [BL, BR, TR, TL]
        streets = [(("H", bj), Bh), (("V", bi + 1), Rv), (("H", bj + 1), Th), (("V", bi), Lv)]
        return corners, streets

    def _block(self, bi, bj, btype, rng):
        corners, streets = self.block_edges(bi, bj)
        C = np.mean(corners, axis=0)
        S = self.static
        for e in range(4):
            A, B = corners[e], corners[(e + 1) % 4]
            key, line = streets[e]
            L = np.linalg.norm(B - A)
            u = (B - A) / L
            n = np.array([-u[1], u[0]])
            depth_max = max(6.0, 0.9 * abs(np.dot(C - A, n)))
            yaw = float(np.arctan2(u[1], u[0]))
            side_idx = 0 if e < 2 else 1
            attr = self.street_attr[key]
            sw = line.sidewalk

            def at(s, off):
                return A + u * s + n * off

            # buildings / edge content ------------------------------------
            if btype == "dense":
                hmean = rng.uniform(9, 20)
                s = rng.uniform(-3, 2)
                while s < L - 4:
                    w = rng.uniform(8, 30)
                    w = min(w, L + 2 - s)
                    sb = 0.0 if rng.random() < 0.6 else rng.uniform(1, 5)
                    dep = min(rng.uniform(10, 20), depth_max - sb)
                    h = float(np.clip(hmean + rng.uniform(-6, 6), 4, 30))
                    c = at(s + w / 2, sb + dep / 2)
                    z0 = self.g(*c) - 2.0
                    S.box(c[0], c[1], yaw, w / 2, dep / 2, z0, z0 + 2 + h, 0, CLS["building"])
                    if rng.random() < self.P.scaffold_p * 0.6 and w > 8:
                        self.scaffold.append((*at(s + w / 2, sb - 0.7), yaw, w / 2 - 0.5, z0 + 2.0, z0 + 2 + min(h, 14)))
                    if rng.random() < 0.3 and sb < 2:  # balconies
                        for fl in range(1, min(5, int(h // 3))):
                            for _ in range(rng.integers(1, 4)):
                                bw = rng.uniform(1.5, 3.0)
                                bs = rng.uniform(s + 1 + bw / 2, max(s + 1.1 + bw / 2, s + w - 1 - bw / 2))
                                cb = at(bs, sb - 0.5)
                                zb = z0 + 2 + fl * 3.0
                                S.box(cb[0], cb[1], yaw, bw / 2, 0.5, zb, zb + 1.1, 0, CLS["balcony"])
                    if rng.random() < 0.15 and sb > 2.5:  # forecourt wall
                        cw = at(s + w / 2, 0.2)
                        S.box(cw[0], cw[1], yaw, w / 2, 0.15, self.g(*cw) - 0.5, self.g(*cw) + rng.uniform(0.6, 1.4), 0, CLS["wall"])
                    s += w + (0.0 if rng.random() < 0.65 else rng.uniform(2, 12))
            elif btype == "mixed":
                s = rng.uniform(1, 6)
                fence_kind = rng.choice(3)  # 0 mesh fence, 1 low wall, 2 hedge
                while s < L - 8:
                    w = rng.uniform(8, 15)
                    sb = rng.uniform(3, 9)
                    dep = min(rng.uniform(8, 13), depth_max - sb)
                    h = rng.uniform(4, 10)
                    if s + w > L - 2:
                        break
                    c = at(s + w / 2, sb + dep / 2)
                    z0 = self.g(*c) - 1.5
                    S.box(c[0], c[1], yaw, w / 2, dep / 2, z0, z0 + 1.5 + h, 0, CLS["building"])
                    # property-line fence with a gate gap
                    gap = rng.uniform(1.0, 3.0)
                    gs = rng.uniform(s + 1, s + w - gap - 1)
                    for a0, a1 in ((s - 0.5, gs), (gs + gap, s + w + 0.5)):
                        if a1 - a0 < 0.5:
                            continue
                        cf = at((a0 + a1) / 2, 0.3)
                        gz = self.g(*cf)
                        if fence_kind == 0:
                            S.box(cf[0], cf[1], yaw, (a1 - a0) / 2, 0.03, gz - 0.3, gz + rng.uniform(1.0, 1.8), 0.08, CLS["fence"])
                        elif fence_kind == 1:
                            S.box(cf[0], cf[1], yaw, (a1 - a0) / 2, 0.15, gz - 0.3, gz + rng.uniform(0.5, 1.3), 0, CLS["wall"])
                        else:
                            S.box(cf[0], cf[1], yaw, (a1 - a0) / 2, 0.45, gz - 0.3, gz + rng.uniform(0.9, 2.0), 0.35, CLS["hedge"])
                    # garden tree / bush
                    if rng.random() < 0.6:
                        tp = at(s + rng.uniform(1, w - 1), rng.uniform(1.5, max(1.6, sb - 1)))
                        self._tree(tp, rng, small=True)
                    if rng.random() < 0.5:
                        bp = at(s + rng.uniform(0.5, w - 0.5), rng.uniform(1.0, max(1.1, sb - 0.5)))
                        r = rng.uniform(0.5, 1.2)
                        S.ell(bp[0], bp[1], self.g(*bp) + r * 0.6, r, r * 0.8, 0.3, CLS["hedge"])
                    self.bins.append((*at(s + rng.uniform(0.5, w - 0.5), -0.6), yaw))
                    s += w + rng.uniform(2, 10)
            elif btype == "square":
                for s in np.arange(rng.uniform(2, 6), L - 2, rng.uniform(2.5, 5)):
                    p = at(s, 0.3)
                    S.cyl(p[0], p[1], 0.1, self.g(*p) - 0.3, self.g(*p) + 0.9, CLS["furniture"])
                for s in np.arange(rng.uniform(4, 8), L - 4, rng.uniform(9, 14)):
                    self._tree(at(s, rng.uniform(3, 5)), rng)
                if rng.random() < 0.7:
                    bp = at(rng.uniform(5, L - 5), 6.0)
                    S.box(bp[0], bp[1], yaw, 1.0, 0.3, self.g(*bp) - 0.2, self.g(*bp) + 0.45, 0, CLS["furniture"])
            elif btype == "park":
                kind = rng.choice(2)  # mesh fence or hedge along the whole edge
                cf = at(L / 2, 0.4)
                gz = self.g(*cf)
                gate = rng.uniform(0.3, 0.7) * L
                for a0, a1 in ((0, gate - 2), (gate + 2, L)):
                    cf = at((a0 + a1) / 2, 0.4)
                    if kind == 0:
                        S.box(cf[0], cf[1], yaw, (a1 - a0) / 2, 0.03, gz - 0.5, gz + rng.uniform(1.2, 2.0), 0.1, CLS["fence"])
                    else:
                        S.box(cf[0], cf[1], yaw, (a1 - a0) / 2, 0.5, gz - 0.5, gz + rng.uniform(1.0, 1.8), 0.4, CLS["hedge"])
            elif btype == "parking":
                hw = rng.uniform(1.0, 2.2)
                gate = rng.uniform(0.3, 0.7) * L
                for a0, a1 in ((0, gate - 3.5), (gate + 3.5, L)):
                    cf = at((a0 + a1) / 2, 0.3)
                    gz = self.g(*cf)
                    S.box(cf[0], cf[1], yaw, (a1 - a0) / 2, 0.15, gz - 0.5, gz + hw, 0, CLS["wall"])
            # street furniture on the sidewalk of this edge ---------------------
            off_kerb = -sw + 0.4
            s = rng.uniform(3, attr["light_gap"])
            while s < L - 3:
                p = at(s, off_kerb)
                self.poles.append((p[0], p[1], rng.uniform(0.08, 0.13), rng.uniform(6.0, 9.0), 0, -n[0], -n[1]))
                s += attr["light_gap"] + rng.normal(0, 1.0)
            for s in rng.uniform(4, max(4.5, L - 4), rng.poisson(L / 45)):
                p = at(s, off_kerb + rng.uniform(0, 0.3))
                self.poles.append((p[0], p[1], 0.04, rng.uniform(2.2, 3.2), 1, u[0], u[1]))
            if attr["avenue"]:
                s = rng.uniform(4, 9)
                gap = rng.uniform(8, 14)
                while s < L - 4:
                    self._tree(at(s, -sw / 2), rng)
                    s += gap + rng.normal(0, 0.8)
            if rng.random() < 0.12:  # bus shelter
                bs = rng.uniform(12, max(12.5, L - 12))
                c = at(bs, -sw / 2 + 0.4)
                gz = self.g(*c)
                S.box(*at(bs, -sw / 2 + 0.9), yaw, 1.8, 0.03, gz, gz + 2.4, 0, CLS["furniture"])
                for d in (-1.75, 1.75):
                    cc = at(bs + d, -sw / 2 + 0.4)
                    S.box(cc[0], cc[1], yaw, 0.03, 0.6, gz, gz + 2.4, 0, CLS["furniture"])
                ct = at(bs, -sw / 2 + 0.4)
                S.box(ct[0], ct[1], yaw, 1.9, 0.7, gz + 2.4, gz + 2.55, 0, CLS["furniture"])
            for _ in range(rng.poisson(L / 80)):
                p = at(rng.uniform(3, max(3.5, L - 3)), -sw + 0.8)
                if rng.random() < 0.5:
                    S.box(p[0], p[1], yaw, 0.9, 0.25, self.g(*p), self.g(*p) + 0.5, 0, CLS["furniture"])
                else:
                    S.cyl(p[0], p[1], 0.3, self.g(*p) - 0.2, self.g(*p) + 1.0, CLS["furniture"])
            # kerbside parking slots
            if attr["park"][side_idx]:
                s = rng.uniform(10, 13)
                while s < L - 10:
                    self.park_slots.append((*at(s, -sw - 1.1), yaw))
                    s += rng.uniform(5.8, 6.6)
            if rng.random() < self.P.temp_site_p and L > 40:
                ts = rng.uniform(12, L - 25)
                self.temp_sites.append((*at(ts, -sw / 2), yaw, rng.uniform(8, 18), -n[0], -n[1]))
        # block interior ---------------------------------------------------
        inner = self._inner(corners, 8.0)
        if btype == "square":
            c = C
            gz = self.g(*c)
            if rng.random() < 0.6:
                S.cyl(c[0], c[1], rng.uniform(2.5, 4.5), gz - 0.5, gz + rng.uniform(0.6, 1.0), CLS["furniture"])
                S.cyl(c[0], c[1], 0.4, gz, gz + rng.uniform(2.0, 3.5), CLS["furniture"])
            else:
                S.cyl(c[0], c[1], rng.uniform(0.6, 1.2), gz - 0.5, gz + rng.uniform(1.5, 2.5), CLS["furniture"])
                S.box(c[0], c[1], rng.uniform(0, np.pi), 0.6, 0.6, gz + 2, gz + 4.0, 0, CLS["furniture"])
            for _ in range(rng.integers(1, 4)):  # kiosks
                p = self._sample_in(inner, rng)
                S.box(p[0], p[1], rng.uniform(0, np.pi), rng.uniform(1.2, 2.5), rng.uniform(1.2, 2.0),
                      self.g(*p) - 0.3, self.g(*p) + rng.uniform(2.5, 3.5), 0, CLS["furniture"])
            for _ in range(rng.integers(3, 9)):
                self._tree(self._sample_in(inner, rng), rng)
            if rng.random() < 0.8:
                p = self._sample_in(inner, rng)
                self.markets.append((p[0], p[1], rng.uniform(0, np.pi), int(rng.integers(1, 3)), int(rng.integers(3, 7))))
        elif btype == "park":
            d1, d2 = corners[2] - corners[0], corners[3] - corners[1]
            area = abs(d1[0] * d2[1] - d1[1] * d2[0]) / 2
            for _ in range(rng.poisson(area / 140)):
                self._tree(self._sample_in(inner, rng), rng)
            for _ in range(rng.poisson(area / 400)):
                p = self._sample_in(inner, rng)
                r = rng.uniform(0.6, 1.5)
                S.ell(p[0], p[1], self.g(*p) + 0.5 * r, r, 0.8 * r, 0.3, CLS["hedge"])
            if rng.random() < 0.5:
                p = self._sample_in(inner, rng)
                gz = self.g(*p)
                a = rng.uniform(0, np.pi)
                for dx, dy in ((-2, -2), (-2, 2), (2, -2), (2, 2)):
                    q = p + np.array([np.cos(a) * dx - np.sin(a) * dy, np.sin(a) * dx + np.cos(a) * dy])
                    S.cyl(q[0], q[1], 0.15, gz - 0.3, gz + 2.8, CLS["furniture"])
                S.box(p[0], p[1], a, 2.6, 2.6, gz + 2.8, gz + 3.4, 0, CLS["furniture"])
        elif btype == "parking":
            lot = []
            a = float(np.arctan2(*(corners[1] - corners[0])[::-1]))
            ua = np.array([np.cos(a), np.sin(a)])
            na = np.array([-ua[1], ua[0]])
            w = np.linalg.norm(corners[1] - corners[0]) - 16
            d = abs(np.dot(corners[3] - corners[0], na)) - 16
            o = corners[0] + ua * 8 + na * 8
            for r in np.arange(0, d, 14.0):
                for s in np.arange(0, w, 2.7):
                    for side in (0.0, 5.5):
                        if r + side < d:
                            lot.append((*(o + ua * s + na * (r + side)), a + np.pi / 2))
            self.lots.append(lot)
            for r in np.arange(10.0, d, 28.0):
                p = o + ua * (w / 2) + na * r
                self.poles.append((p[0], p[1], 0.1, 7.0, 0, ua[0], ua[1]))

    @staticmethod
    def _inner(corners, inset):
        c = np.mean(corners, axis=0)
        return [c + (q - c) * max(0.1, 1 - inset / np.linalg.norm(q - c)) for q in corners]

    @staticmethod
    def _sample_in(quad, rng):
        a, b = rng.random(2)
        p0 = quad[0] + a * (quad[1] - quad[0])
        p1 = quad[3] + a * (quad[2] - quad[3])
        return p0 + b * (p1 - p0)

    def _tree(self, p, rng, small=False):
        k = 0.7 if small else 1.0
        trunk_h = rng.uniform(1.8, 3.5) * k
        rh = rng.uniform(1.5, 3.5) * k
        rz = rh * rng.uniform(0.9, 1.5)
        self.trees.append((p[0], p[1], rng.uniform(0.12, 0.3) * k, trunk_h, rh, rz, rng.random() < 0.25))

    # -- per-run objects ---------------------------------------------------
    def run_objects(self, run_idx, season):
        P = self.P
        rng = rng_for(P.seed, "runobj", run_idx)
        S = PrimSet()
        scale, mfp = SEASONS[season]
        for (x, y, tr, th, rh, rz, ever) in self.trees:
            if rng.random() < P.tree_change_p:
                continue
            gz = self.g(x, y)
            S.cyl(x, y, tr, gz - 0.3, gz + th + 0.5 * rz, CLS["trunk"])
            sc, mf = (1.0, 0.25) if ever else (scale, mfp)
            S.ell(x, y, gz + th + rz * sc * 0.9, rh * sc, rz * sc, mf, CLS["crown"])
        for (x, y, r, h, kind, ax, ay) in self.poles:
            if rng.random() < P.pole_change_p:
                continue
            gz = self.g(x, y)
            S.cyl(x, y, r, gz - 0.3, gz + h, CLS["pole"] if kind == 0 else CLS["sign"])
            if kind == 0:
                S.box(x + ax * 0.9, y + ay * 0.9, np.arctan2(ay, ax), 0.9, 0.08, gz + h - 0.25, gz + h, 0, CLS["pole"])
            else:
                S.box(x, y, np.arctan2(ay, ax), 0.35, 0.02, gz + h - 0.7, gz + h, 0, CLS["sign"])
        for (x, y, yaw) in self.park_slots:
            if rng.random() < P.park_occupancy:
                ds = rng.uniform(-0.5, 0.5)
                self._car(S, x + np.cos(yaw) * ds, y + np.sin(yaw) * ds, yaw + rng.normal(0, 0.02), rng, CLS["parked_car"])
        for lot in self.lots:
            occ = rng.uniform(*P.lot_occupancy)
            for (x, y, yaw) in lot:
                if rng.random() < occ:
                    self._car(S, x, y, yaw + rng.normal(0, 0.03), rng, CLS["parked_car"])
        for (x, y, yaw, length, nx_, ny_) in self.temp_sites:
            if rng.random() >= P.temp_site_p:
                continue
            u = np.array([np.cos(yaw), np.sin(yaw)])
            nv = np.array([nx_, ny_])  # towards the road
            gz = self.g(x, y)
            p0 = np.array([x, y])
            c = p0 + nv * 2.2
            S.box(c[0], c[1], yaw, length / 2, 0.03, gz - 0.2, gz + 2.0, 0.12, CLS["temporary"])  # road-side mesh fence
            for sgn in (-1, 1):
                ce = p0 + u * sgn * length / 2 + nv * 0.6
                S.box(ce[0], ce[1], yaw, 0.03, 1.6, gz - 0.2, gz + 2.0, 0.12, CLS["temporary"])
            if rng.random() < 0.7:
                cc = p0 + u * rng.uniform(-length / 4, length / 4) + nv * 0.6
                S.box(cc[0], cc[1], yaw, 3.0, 1.2, gz - 0.1, gz + 2.6, 0, CLS["temporary"])
            for k in range(int(length // 2)):
                q = p0 + u * (-length / 2 + 1 + 2 * k) + nv * 3.0
                S.cyl(q[0], q[1], 0.15, gz - 0.1, gz + 0.7, CLS["temporary"])
        for (cx, cy, yaw, hx, z0, z1) in self.scaffold:
            if rng.random() < P.scaffold_p:
                S.box(cx, cy, yaw, hx, 0.7, z0, z1, 0.6, CLS["scaffolding"])
        for (x, y, yaw, rows, cols) in self.markets:
            if rng.random() >= P.market_p:
                continue
            u = np.array([np.cos(yaw), np.sin(yaw)])
            nv = np.array([-u[1], u[0]])
            for r in range(rows):
                for c in range(cols):
                    q = np.array([x, y]) + u * (c - cols / 2) * 3.4 + nv * (r - rows / 2) * 6.0
                    gz = self.g(*q)
                    S.box(q[0], q[1], yaw, 1.5, 1.2, gz + 2.2, gz + 2.6, 0, CLS["temporary"])  # roof
                    S.box(q[0], q[1], yaw, 1.5, 1.0, gz - 0.1, gz + 1.0, 0, CLS["temporary"])  # counter
        for (x, y, yaw) in self.bins:
            if rng.random() < 0.5:
                ds = rng.uniform(-3, 3)
                q = (x + np.cos(yaw) * ds, y + np.sin(yaw) * ds)
                gz = self.g(*q)
                S.box(q[0], q[1], yaw + rng.normal(0, 0.3), 0.3, 0.35, gz, gz + 1.1, 0, CLS["furniture"])
        return S.finalize()

    def _car(self, S, x, y, yaw, rng, cls):
        van = rng.random() < 0.15
        L = rng.uniform(5.0, 6.0) if van else rng.uniform(3.9, 4.9)
        W = rng.uniform(1.9, 2.1) if van else rng.uniform(1.7, 1.9)
        H = rng.uniform(2.0, 2.6) if van else rng.uniform(1.4, 1.6)
        gz = self.g(x, y)
        S.box(x, y, yaw, L / 2, W / 2, gz + 0.3, gz + (H if van else 0.95), 0, cls)
        if not van:
            c = np.array([x, y]) - 0.15 * L * np.array([np.cos(yaw), np.sin(yaw)])
            S.box(c[0], c[1], yaw, 0.27 * L, W / 2 - 0.1, gz + 0.95, gz + H, 0, cls)

    # -- split ---------------------------------------------------------------
    def test_rects(self):
        """Test regions as [x_min, x_max, y_min, y_max] (easting, northing)."""
        xs = np.array([0.5 * (self.nodes[i, 0, 0] + self.nodes[i, -1, 0]) for i in range(len(self.V))])
        ys = np.array([0.5 * (self.nodes[0, k, 1] + self.nodes[-1, k, 1]) for k in range(len(self.H))])
        out = []
        for (ix0, ix1), (iy0, iy1) in self.P.test_regions_lines:
            out.append([float(0.5 * (xs[ix0 - 1] + xs[ix0])), float(0.5 * (xs[ix1] + xs[ix1 + 1])),
                        float(0.5 * (ys[iy0 - 1] + ys[iy0])), float(0.5 * (ys[iy1] + ys[iy1 + 1]))])
        return out


# --------------------------------------------------------------------------
# route and trajectories


def plan_route(town: Town, rects):
    """Walk along inner streets without reusing a street segment.

    Deterministic search over ``route_tries`` seeded walks; of those that
    reach the target length, keep the one with the most length inside the
    test regions (ties: the first)."""
    P = town.P
    nx, ny = P.n_blocks_x, P.n_blocks_y
    nodes = [(i, k) for i in range(1, nx) for k in range(1, ny)]
    best = None
    for tr in range(P.route_tries):
        rng = rng_for(P.seed, "route", tr)
        cur = nodes[rng.integers(len(nodes))]
        prev = None
        used = set()
        path = [cur]
        length = 0.0
        while length < P.route_length_m:
            nb = []
            for di, dk in ((1, 0), (-1, 0), (0, 1), (0, -1)):
                q = (cur[0] + di, cur[1] + dk)
                if 1 <= q[0] < nx and 1 <= q[1] < ny and q != prev and frozenset((cur, q)) not in used:
                    nb.append(q)
            if not nb:
                break
            if prev is not None:  # mild preference for going straight
                straight = (2 * cur[0] - prev[0], 2 * cur[1] - prev[1])
                w = np.array([1.6 if q == straight else 1.0 for q in nb])
            else:
                w = np.ones(len(nb))
            q = nb[rng.choice(len(nb), p=w / w.sum())]
            used.add(frozenset((cur, q)))
            length += np.linalg.norm(town.nodes[q] - town.nodes[cur])
            prev, cur = cur, q
            path.append(cur)
        if length < P.route_length_m * 0.97:
            continue
        xy = np.array([town.nodes[p] for p in path])
        tl = _length_in_rects(xy, rects)
        score = round(tl, 3)
        if best is None or score > best[0]:
            best = (score, path)
    if best is None:
        raise RuntimeError("no route found; increase route_tries or lower route_length_m")
    return best[1]


def _length_in_rects(xy, rects, step=2.0):
    seg = np.diff(xy, axis=0)
    total = 0.0
    for a, d in zip(xy[:-1], seg):
        n = max(1, int(np.linalg.norm(d) / step))
        t = (np.arange(n) + 0.5) / n
        p = a + t[:, None] * d
        total += np.linalg.norm(d) / n * in_rects(p, rects).sum()
    return total


def in_rects(p, rects, margin=0.0):
    p = np.atleast_2d(p)
    m = np.zeros(len(p), bool)
    for x0, x1, y0, y1 in rects:
        m |= (p[:, 0] >= x0 - margin) & (p[:, 0] <= x1 + margin) & (p[:, 1] >= y0 - margin) & (p[:, 1] <= y1 + margin)
    return m


def dist_to_rects(p, rects):
    p = np.atleast_2d(p)
    d = np.full(len(p), np.inf)
    for x0, x1, y0, y1 in rects:
        dx = np.maximum(np.maximum(x0 - p[:, 0], p[:, 0] - x1), 0)
        dy = np.maximum(np.maximum(y0 - p[:, 1], p[:, 1] - y1), 0)
        d = np.minimum(d, np.hypot(dx, dy))
    return d


def _resample(xy, step):
    seg = np.linalg.norm(np.diff(xy, axis=0), axis=1)
    s = np.concatenate([[0], np.cumsum(seg)])
    si = np.arange(0, s[-1], step)
    return np.stack([np.interp(si, s, xy[:, 0]), np.interp(si, s, xy[:, 1])], 1), si, s


class Reference:
    """Dense, corner-smoothed street centreline of the route (0.5 m)."""

    def __init__(self, town: Town, path):
        P = town.P
        pts, hw, sw = [], [], []
        for a, b in zip(path[:-1], path[1:]):
            pa, pb = town.nodes[a], town.nodes[b]
            line = town.V[a[0]] if a[0] == b[0] else town.H[a[1]]
            n = max(2, int(np.ceil(np.linalg.norm(pb - pa) / 0.5)))
            t = np.arange(n) / n
            pts.append(pa + t[:, None] * (pb - pa))
            hw.append(np.full(n, line.road_hw))
            sw.append(np.full(n, line.sidewalk))
        pts.append(town.nodes[path[-1]][None])
        hw.append(hw[-1][-1:])
        sw.append(sw[-1][-1:])
        xy = np.concatenate(pts)
        hw = np.concatenate(hw)
        sw = np.concatenate(sw)
        xy, si, s = _resample(xy, 0.5)
        hw = np.interp(si, s, hw)
        sw = np.interp(si, s, sw)
        k = int(P.corner_smooth_m / 0.5) | 1
        pad = k // 2
        ker = np.ones(k) / k
        xs = np.convolve(np.pad(xy[:, 0], pad, mode="edge"), ker, mode="valid")
        ys = np.convolve(np.pad(xy[:, 1], pad, mode="edge"), ker, mode="valid")
        xy = np.stack([xs, ys], 1)
        self.xy, self.s, _ = _resample(xy, 0.5)
        self.hw = np.interp(self.s, si, hw)
        self.sw = np.interp(self.s, si, sw)
        d = np.gradient(self.xy, axis=0)
        self.heading = np.unwrap(np.arctan2(d[:, 1], d[:, 0]))
        self.length = self.s[-1]

    def at(self, s):
        s = np.clip(s, 0, self.length)
        x = np.interp(s, self.s, self.xy[:, 0])
        y = np.interp(s, self.s, self.xy[:, 1])
        h = np.interp(s, self.s, self.heading)
        return x, y, h


class Trajectory:
    """One run's vehicle path: lane offset, direction, speed, timestamps."""

    def __init__(self, ref: Reference, P: Params, run_idx, reverse, t0_us):
        rng = rng_for(P.seed, "traj", run_idx)
        s_ref = ref.s[::-1] if reverse else ref.s
        x, y, h = ref.at(s_ref)
        if reverse:
            h = h + np.pi
        ph = rng.uniform(0, 2 * np.pi, 2)
        wl = rng.uniform(150, 400, 2)
        u = ref.s
        lane = P.lane_offset_m + rng.normal(0, 0.1) + P.lane_wander_m * 0.5 * (
            np.sin(2 * np.pi * u / wl[0] + ph[0]) + np.sin(2 * np.pi * u / wl[1] + ph[1]))
        xo = x + lane * np.sin(h)
        yo = y - lane * np.cos(h)
        xy, si, s = _resample(np.stack([xo, yo], 1), 0.25)
        self.xy = xy
        self.s = si
        self.s_ref = np.interp(si, s, s_ref)
        d = np.gradient(xy, axis=0)
        self.heading = np.unwrap(np.arctan2(d[:, 1], d[:, 0]))
        self.length = si[-1]
        # speed: base with slow variation, slower in curves
        curv = np.abs(np.gradient(self.heading)) / 0.25
        base = rng.uniform(*P.speed_mps)
        v = base * (1 + 0.15 * np.sin(2 * np.pi * si / rng.uniform(200, 500) + rng.uniform(0, 6.3)))
        v = np.minimum(v, np.sqrt(2.5 / np.maximum(curv, 1e-6)))  # lateral accel 2.5 m/s^2
        v = np.maximum(v, 2.0)
        self.t = np.concatenate([[0], np.cumsum(0.25 / v[:-1])])
        self.t0_us = t0_us
        self.reverse = reverse

    def pose(self, s):
        x = np.interp(s, self.s, self.xy[:, 0])
        y = np.interp(s, self.s, self.xy[:, 1])
        h = np.interp(s, self.s, self.heading)
        return x, y, h

    def time(self, s):
        return np.interp(s, self.s, self.t)

    def sref(self, s):
        return np.interp(s, self.s, self.s_ref)


class Traffic:
    """Moving cars in both lanes and pedestrians on both sidewalks (per run)."""

    def __init__(self, ref: Reference, town: Town, P: Params, run_idx):
        rng = rng_for(P.seed, "dyn", run_idx)
        self.ref, self.town, self.lane = ref, town, P.lane_offset_m
        cars = []  # s0, speed, lane sign, length, width, height, van
        for lane in (1, -1):
            s = -300.0 + rng.exponential(P.traffic_gap_m)
            while s < ref.length + 300:
                van = rng.random() < 0.15
                dims = ((rng.uniform(5.0, 6.0), rng.uniform(1.9, 2.1), rng.uniform(2.0, 2.6)) if van else
                        (rng.uniform(3.9, 4.9), rng.uniform(1.7, 1.9), rng.uniform(1.4, 1.6)))
                cars.append((s, lane * rng.uniform(5, 12), lane, *dims, float(van)))
                s += rng.exponential(P.traffic_gap_m) + 8
        self.cars = np.array(cars, float).reshape(-1, 7)
        peds = []  # s0, speed, side, sidewalk fraction, radius, height
        for side in (1, -1):
            s = rng.exponential(P.pedestrian_gap_m)
            while s < ref.length:
                peds.append((s, rng.choice((-1, 1)) * rng.uniform(0.7, 1.6), side, rng.uniform(0.3, 0.7),
                             rng.uniform(0.22, 0.3), rng.uniform(1.55, 1.9)))
                s += rng.exponential(P.pedestrian_gap_m)
        self.peds = np.array(peds, float).reshape(-1, 6)

    def prims(self, t, s_ego_ref, sensor_xy, reach):
        S = PrimSet()
        ref, town = self.ref, self.town
        sc = self.cars[:, 0] + self.cars[:, 1] * t
        m = (np.abs(sc - s_ego_ref) < reach) & (sc >= 0) & (sc <= ref.length)
        if m.any():
            c = self.cars[m]
            x, y, h = ref.at(sc[m])
            off = c[:, 2] * self.lane
            x, y = x + off * np.sin(h), y - off * np.cos(h)
            gz = town.terrain.height(x, y)
            far = np.hypot(x - sensor_xy[0], y - sensor_xy[1]) >= 7.0  # else it would overlap the ego car
            for k in np.nonzero(far)[0]:
                L, W, H, van = c[k, 3:7]
                cu, su = np.cos(h[k]), np.sin(h[k])
                S.box(x[k], y[k], h[k], L / 2, W / 2, gz[k] + 0.3, gz[k] + (H if van else 0.95), 0, CLS["moving_car"])
                if not van:
                    S.box(x[k] - 0.15 * L * cu, y[k] - 0.15 * L * su, h[k], 0.27 * L, W / 2 - 0.1,
                          gz[k] + 0.95, gz[k] + H, 0, CLS["moving_car"])
        sp = self.peds[:, 0] + self.peds[:, 1] * t
        m = (np.abs(sp - s_ego_ref) < reach) & (sp >= 0) & (sp <= ref.length)
        if m.any():
            q = self.peds[m]
            x, y, h = ref.at(sp[m])
            hw = np.interp(sp[m], ref.s, ref.hw)
            sw = np.interp(sp[m], ref.s, ref.sw)
            off = q[:, 2] * (hw + q[:, 3] * sw)
            x, y = x + off * np.sin(h), y - off * np.cos(h)
            gz = town.terrain.height(x, y)
            for k in range(len(q)):
                S.cyl(x[k], y[k], q[k, 4], gz[k], gz[k] + q[k, 5], CLS["pedestrian"])
        return S.finalize()


# --------------------------------------------------------------------------
# submaps


def _voxel_reduce(p, w, v):
    """Weighted centroids of the points in each occupied voxel of size v."""
    x, y, z = p[:, 0], p[:, 1], p[:, 2]
    qx = np.floor((x - x.min()) / v).astype(np.int64)
    qy = np.floor((y - y.min()) / v).astype(np.int64)
    qz = np.floor((z - z.min()) / v).astype(np.int64)
    ny, nz = int(qy.max()) + 1, int(qz.max()) + 1
    key = (qx * ny + qy) * nz + qz
    uk, inv = np.unique(key, return_inverse=True)
    cnt = np.bincount(inv, weights=w, minlength=uk.size)
    out = np.empty((uk.size, 3))
    out[:, 0] = np.bincount(inv, weights=x * w, minlength=uk.size) / cnt
    out[:, 1] = np.bincount(inv, weights=y * w, minlength=uk.size) / cnt
    out[:, 2] = np.bincount(inv, weights=z * w, minlength=uk.size) / cnt
    return out, cnt


def adaptive_voxel(p, P: Params):
    """PointNetVLAD-style voxel grid: the largest voxel size of the ladder that
    still leaves >= voxel_margin * n_points occupied voxels (centroids).  Returns (centroids, size)."""
    fine, w = _voxel_reduce(p, np.ones(len(p)), P.voxel_fine_m)
    ladder = [v for v in P.voxel_ladder_m if v > P.voxel_fine_m]
    need = int(np.ceil(P.n_points * P.voxel_margin))
    if len(fine) < need:
        return fine, P.voxel_fine_m
    lo, hi = -1, len(ladder)  # ladder[lo] feasible (lo=-1: the fine grid), ladder[hi] infeasible
    cache = {-1: fine}
    while hi - lo > 1:
        mid = (lo + hi) // 2
        c, _ = _voxel_reduce(fine, w, ladder[mid])
        if len(c) >= need:
            lo = mid
            cache[mid] = c
        else:
            hi = mid
    return cache[lo], (P.voxel_fine_m if lo < 0 else ladder[lo])


def remove_ground(pts, origin, P: Params):
    """Per-scan ground segmentation (grid-minimum with a noise-aware threshold).

    The scan is gridded in ground_cell_m cells around the sensor; the local
    ground height of a cell is the minimum z over its 3x3 neighbourhood of
    cell minima (so cells under cars / next to walls borrow the ground of
    their neighbours).  Residual heights of the near-ground points give the
    ground mode (median) and noise (1.4826 * MAD); a point is ground when
    its residual is below mode + ground_thr_base_m + ground_thr_sigmas * sigma
    (capped at ground_thr_max_m).  Returns (keep mask, threshold, sigma)."""
    cs = P.ground_cell_m
    R = P.ground_grid_radius_m
    n = int(np.ceil(2 * R / cs)) + 2  # one empty guard cell on each side
    ix = np.clip(((pts[:, 0] - origin[0] + R) / cs).astype(np.int64) + 1, 1, n - 2)
    iy = np.clip(((pts[:, 1] - origin[1] + R) / cs).astype(np.int64) + 1, 1, n - 2)
    cell = ix * n + iy
    zmin = np.full(n * n, np.inf)
    np.minimum.at(zmin, cell, pts[:, 2])
    Z = zmin.reshape(n, n)
    G = Z.copy()
    for di in (-1, 0, 1):
        for dj in (-1, 0, 1):
            if di or dj:
                G[1:-1, 1:-1] = np.minimum(G[1:-1, 1:-1], Z[1 + di:n - 1 + di, 1 + dj:n - 1 + dj])
    res = pts[:, 2] - G.ravel()[cell]
    near = res[res < 0.4]
    if near.size > 50:
        mode = float(np.median(near))
        sigma = float(1.4826 * np.median(np.abs(near - mode)))
    else:
        mode, sigma = 0.0, 0.05
    thr = min(P.ground_thr_max_m, mode + P.ground_thr_base_m + P.ground_thr_sigmas * sigma)
    return res >= thr, thr, sigma


def select_points(vox, P: Params, rng):
    """Seeded choice of exactly n_points voxel centroids such that, after
    subtracting their mean, every coordinate is within scale_m (so dividing
    by the fixed scale lands in [-1, 1] without clipping).

    Usually every centroid qualifies.  When the cloud is lopsided (its mean
    far from the crop centre), a box window of half-width scale_m is moved
    to a self-consistent position (the mean of the centroids inside it, a
    box-kernel mean shift) and centroids outside it are not used; a final
    pass swaps the odd chosen point that still falls outside after centring.
    Returns (points, number of duplicated points, number of unused centroids)."""
    N = P.n_points
    lim = 0.999 * P.scale_m
    inner = lim - 0.25  # room for the sample mean deviating from the window centre
    c = vox.mean(0)
    valid = np.ones(len(vox), bool)
    for _ in range(50):
        valid = np.all(np.abs(vox - c) <= inner, axis=1)
        if valid.all():
            break
        c_new = vox[valid].mean(0)
        if np.abs(c_new - c).max() < 1e-4:
            break
        c = c_new
    idx = np.nonzero(valid)[0]
    if len(idx) >= N:
        sel = np.sort(rng.choice(idx, N, replace=False))
    else:
        sel = np.concatenate([idx, np.sort(rng.choice(idx, N - len(idx), replace=True))])
    for _ in range(20):
        pts = vox[sel]
        bad = np.any(np.abs(pts - pts.mean(0)) > lim, axis=1)
        if not bad.any():
            break
        valid[sel[bad]] = False
        used = np.zeros(len(vox), bool)
        used[sel] = True
        avail = np.nonzero(valid & ~used)[0]
        nb = int(bad.sum())
        keep = sel[~bad]
        if len(avail) >= nb:
            sel = np.sort(np.concatenate([keep, rng.choice(avail, nb, replace=False)]))
        else:
            sel = np.concatenate([np.sort(np.concatenate([keep, avail])),
                                  np.sort(rng.choice(keep, nb - len(avail), replace=True))])
    dup = N - len(np.unique(sel))
    return vox[sel], dup, int((~valid).sum())


def build_submap(scans, cx, cy, ch, cz, P: Params, rng, stats):
    """Merge (ground-free) world-frame scans into one normalised n_points submap."""
    pts = np.concatenate([s[0] for s in scans])
    if P.submap_frame == "heading":
        c, s = np.cos(ch), np.sin(ch)
    else:
        c, s = 1.0, 0.0
    dx, dy = pts[:, 0] - cx, pts[:, 1] - cy
    lx = c * dx + s * dy
    ly = -s * dx + c * dy
    lz = pts[:, 2] - cz
    B = P.crop_half_extent_m
    m = (np.abs(lx) <= B) & (np.abs(ly) <= B) & (lz <= P.crop_max_height_m)
    loc = np.stack([lx[m], ly[m], lz[m]], 1)
    vox, vsize = adaptive_voxel(loc, P)
    n_vox = len(vox)
    out, dup, pruned = select_points(vox, P, rng)
    out = (out - out.mean(0)) / P.scale_m
    clipped = int((np.abs(out) > 1).any(1).sum())  # 0 unless the pool is degenerate
    out = np.clip(out, -1.0, 1.0)
    stats["n_merged"].append(len(loc))
    stats["n_voxels"].append(n_vox)
    stats["voxel_m"].append(vsize)
    stats["n_dup"].append(dup)
    stats["n_pruned"].append(pruned)
    stats["n_clipped"].append(clipped)
    stats["max_abs"].append(float(np.abs(out).max()))
    stats["extent_x"].append(float(out[:, 0].max() - out[:, 0].min()))
    stats["extent_y"].append(float(out[:, 1].max() - out[:, 1].min()))
    stats["extent_z"].append(float(out[:, 2].max() - out[:, 2].min()))
    return out


def submap_centres(traj: Trajectory, rects, P: Params, rng):
    half = P.submap_length_m / 2
    lo, hi = half, traj.length - half
    out = []
    for kind, sp in (("test", P.test_spacing_m), ("train", P.train_spacing_m)):
        s = np.arange(lo + rng.uniform(0, sp), hi, sp)
        x, y, _ = traj.pose(s)
        xy = np.stack([x, y], 1)
        if kind == "test":
            m = in_rects(xy, rects)
        else:
            m = dist_to_rects(xy, rects) > P.buffer_m
        out += [(float(si), kind) for si in s[m]]
    out.sort()
    return out


# --------------------------------------------------------------------------
# generation


def run_t0_us(date):
    y, mo, d, h, mi, se = (int(v) for v in date.split("-"))
    return calendar.timegm((y, mo, d, h, mi, se, 0, 0, 0)) * 1_000_000


def generate(out_dir, P: Params, log=print):
    t_start = time.time()
    town = Town(P)
    rects = town.test_rects()
    path = plan_route(town, rects)
    ref = Reference(town, path)
    log(f"town {town.extent[0]:.0f} x {town.extent[1]:.0f} m, {town.static.count()} static primitives, "
        f"route {ref.length:.0f} m over {len(path) - 1} street segments, "
        f"{_length_in_rects(ref.xy, rects):.0f} m inside the test regions")
    os.makedirs(out_dir, exist_ok=True)
    lidar_base = dict(P.lidar)
    cull = P.submap_length_m / 2 + np.sqrt(2) * P.crop_half_extent_m + 2.0
    stats = {k: [] for k in ("scan_points", "scan_ground_true_frac", "ground_left_frac", "object_removed_frac",
                             "ground_thr", "ground_sigma", "n_merged", "n_voxels", "voxel_m", "n_dup", "n_pruned",
                             "n_clipped", "max_abs", "extent_x", "extent_y", "extent_z")}
    runs_meta = []
    baseline_data = {}
    n_scans_total = 0
    for r in range(P.n_runs):
        t_run = time.time()
        name = P.run_dates[r]
        season = P.run_seasons[r]
        reverse = P.run_reverse[r]
        wet = P.run_wet[r]
        lid = dict(lidar_base)
        if wet:
            lid["dropout_base"] = P.wet_dropout_base
            lid["range_sigma"] = P.wet_range_sigma
        caster = RayCaster(LidarModel(**lid), town.terrain)
        t0 = run_t0_us(name)
        traj = Trajectory(ref, P, r, reverse, t0)
        traffic = Traffic(ref, town, P, r)
        run_objs = town.run_objects(r, season)
        rrng = rng_for(P.seed, "run", r)
        centres = submap_centres(traj, rects, P, rrng)
        # keyframe scan positions, only where a submap needs them
        steps = rrng.uniform(*P.scan_step_m, int(traj.length / P.scan_step_m[0]) + 2)
        s_scan = np.cumsum(steps) - steps[0] * rrng.random()
        s_scan = s_scan[(s_scan >= 0) & (s_scan <= traj.length)]
        half = P.submap_length_m / 2
        cs = np.array([c[0] for c in centres])
        need = np.zeros(len(s_scan), bool)
        if len(cs):
            j = np.searchsorted(cs, s_scan)
            for jj in (j - 1, j):
                ok = (jj >= 0) & (jj < len(cs))
                need[ok] |= np.abs(cs[np.clip(jj, 0, len(cs) - 1)][ok] - s_scan[ok]) <= half
        s_scan = s_scan[need]
        run_dir = os.path.join(out_dir, name)
        pc_dir = os.path.join(run_dir, "pointcloud_20m")
        os.makedirs(pc_dir, exist_ok=True)
        cache = {}
        rows = []
        split = {"train": [], "test": []}
        descs, bevs = [], []
        for k, (sc, kind) in enumerate(centres):
            for i in np.nonzero(np.abs(s_scan - sc) <= half)[0]:
                if i in cache:
                    continue
                cache[i] = _simulate_scan(caster, town, traj, traffic, run_objs, float(s_scan[i]), P, r, int(i), cull,
                                          stats)
            for i in [i for i in cache if s_scan[i] < sc - half]:
                del cache[i]
            win = [cache[i] for i in sorted(cache) if abs(s_scan[i] - sc) <= half]
            x, y, h = traj.pose(sc)
            cz = town.g(x, y)
            sub = build_submap(win, x, y, h, cz, P, rng_for(P.seed, "submap", r, k), stats)
            ts = int(t0 + round(traj.time(sc) * 1e6))
            sub.astype("<f8").tofile(os.path.join(pc_dir, f"{ts}.bin"))
            rows.append((ts, float(y), float(x)))
            split[kind].append(ts)
            if kind == "test":
                descs.append(height_range_descriptor(sub))
                bevs.append(bev_descriptor(sub))
        n_scans_total += len(s_scan)
        with open(os.path.join(run_dir, "pointcloud_locations_20m.csv"), "w", newline="\n") as f:
            f.write("timestamp,northing,easting\n")
            for ts, n_, e_ in rows:
                f.write(f"{ts},{n_:.4f},{e_:.4f}\n")
        test_rows = [rw for rw in rows if rw[0] in set(split["test"])]
        baseline_data[name] = (np.array([[rw[1], rw[2]] for rw in test_rows]).reshape(-1, 2),
                               np.array(descs).reshape(len(descs), -1), np.array(bevs).reshape(len(bevs), -1))
        runs_meta.append(dict(name=name, train=True, test=True, direction="reverse" if reverse else "forward",
                              season=season, wet=wet, n_submaps=len(rows), n_train=len(split["train"]),
                              n_test=len(split["test"]), n_scans=int(len(s_scan)),
                              trajectory_length_m=round(float(traj.length), 2),
                              train_timestamps=split["train"], test_timestamps=split["test"]))
        log(f"run {r} {name}: {'rev' if reverse else 'fwd'} {season}{' wet' if wet else ''}: "
            f"{len(split['train'])} train + {len(split['test'])} test submaps from {len(s_scan)} scans "
            f"in {time.time() - t_run:.1f} s")
    baseline = run_baseline(baseline_data, P, [m["direction"] == "reverse" for m in runs_meta])
    elapsed = time.time() - t_start
    summary = {k: _summ(v) for k, v in stats.items()}
    meta = dict(
        name=BENCHMARK_NAME, generator="models/benchmark.py", generator_version=GENERATOR_VERSION,
        format="pointnetvlad", seed=P.seed,
        layout=dict(submap_dir="pointcloud_20m", locations_csv="pointcloud_locations_20m.csv",
                    csv_header="timestamp,northing,easting", bin_dtype="<f8", points=P.n_points,
                    point_layout="x,y,z interleaved, no header",
                    coords="northing = world y (m), easting = world x (m); timestamps are microseconds"),
        submap=dict(trajectory_length_m=P.submap_length_m, frame=P.submap_frame,
                    crop_half_extent_m=P.crop_half_extent_m, crop_max_height_m=P.crop_max_height_m,
                    voxel="adaptive: largest of voxel_ladder_m leaving >= points voxels (centroids of a "
                          "voxel_fine_m pre-grid), then a seeded random choice of exactly `points`",
                    scale_m=P.scale_m,
                    normalisation="p_out = (p - mean(p)) / scale_m; points are chosen so that no coordinate "
                                  "leaves [-1, 1] (see select_points)"),
        runs=runs_meta,
        train_runs=[m["name"] for m in runs_meta if m["train"]],
        test_runs=[m["name"] for m in runs_meta if m["test"]],
        split=dict(test_regions=[dict(zip(("easting_min", "easting_max", "northing_min", "northing_max"), rc))
                                 for rc in rects],
                   buffer_m=P.buffer_m,
                   rule="test: centre inside a test region (spacing test_spacing_m); train: centre farther "
                        "than buffer_m from every test region (spacing train_spacing_m); nothing in between",
                   test_spacing_m=P.test_spacing_m, train_spacing_m=P.train_spacing_m),
        train=dict(positive_radius_m=P.pos_radius_train_m, negative_radius_m=P.neg_radius_train_m),
        test=dict(positive_radius_m=P.pos_radius_test_m,
                  protocol="for every ordered pair of distinct test runs (query run i, database run j): "
                           "queries = test submaps of run i with >= 1 database entry of run j within "
                           "positive_radius_m; report recall@N and recall@1% averaged over pairs"),
        params=_jsonable(dataclasses.asdict(P)),
        world=dict(extent_m=[round(float(v), 2) for v in town.extent], static_primitives=town.static.count(),
                   route_length_m=round(float(ref.length), 2), route_nodes=[list(p) for p in path],
                   block_types={f"{k[0]},{k[1]}": v for k, v in sorted(town.block_type.items())},
                   n_trees=len(town.trees), n_poles=len(town.poles), n_park_slots=len(town.park_slots),
                   n_lot_slots=sum(len(l) for l in town.lots)),
        stats=dict(n_scans=n_scans_total, n_submaps=sum(m["n_submaps"] for m in runs_meta),
                   n_train=sum(m["n_train"] for m in runs_meta), n_test=sum(m["n_test"] for m in runs_meta),
                   pipeline=summary),
        baseline=baseline,
    )
    with open(os.path.join(out_dir, "benchmark.json"), "w", newline="\n") as f:
        json.dump(meta, f, indent=1, sort_keys=False)
        f.write("\n")
    log(f"scan points: {summary['scan_points']}; merged non-ground points per submap: {summary['n_merged']}")
    log(f"voxel size: {summary['voxel_m']}; voxels per submap: {summary['n_voxels']}; duplicated points: {summary['n_dup']}")
    log(f"ground threshold: {summary['ground_thr']} m; true-ground share after removal: {summary['ground_left_frac']}; "
        f"object points removed with the ground: {summary['object_removed_frac']}")
    log(f"pruned/clipped by the fixed scale: {summary['n_pruned']['sum']}/{summary['n_clipped']['sum']} points")
    for k, v in baseline.items():
        if isinstance(v, dict) and "recall_at_1" in v:
            extra = "".join(f"; {t}: @1 {v[t]['recall_at_1']:.2f}%, @1% {v[t]['recall_at_1pct']:.2f}%"
                            for t in ("same_direction", "opposite_direction") if t in v)
            log(f"baseline {k}: recall@1 = {v['recall_at_1']:.2f}%, recall@1% = {v['recall_at_1pct']:.2f}% "
                f"(N for 1% = {v['one_percent_n']}, {v['n_queries']} queries over {v['n_pairs']} run pairs){extra}")
    log(f"generated in {elapsed:.1f} s (cpu {time.process_time():.1f} s), {_dir_size(out_dir) / 1e6:.1f} MB in {out_dir}")
    return meta


def _simulate_scan(caster, town, traj, traffic, run_objs, s, P, run_idx, scan_idx, cull, stats):
    rng = rng_for(P.seed, "scan", run_idx, scan_idx)
    x, y, h = traj.pose(s)
    gz = town.g(x, y)
    o = (x, y, gz + P.sensor_height_m)
    dyn = traffic.prims(traj.time(s), traj.sref(s), (x, y), cull + 15)
    pts, is_g, _ = caster.scan(o, h, [town.static, run_objs, dyn], rng, cull_range=cull)
    # odometry error of this keyframe: a small rigid perturbation about the sensor
    dxy = rng.normal(0, P.pose_noise_xy_m, 2)
    dz = rng.normal(0, P.pose_noise_z_m)
    dyaw = np.deg2rad(rng.normal(0, P.pose_noise_yaw_deg))
    c, s_ = np.cos(dyaw), np.sin(dyaw)
    rx, ry = pts[:, 0] - o[0], pts[:, 1] - o[1]
    pts[:, 0] = o[0] + c * rx - s_ * ry + dxy[0]
    pts[:, 1] = o[1] + s_ * rx + c * ry + dxy[1]
    pts[:, 2] += dz
    keep, thr, sigma = remove_ground(pts, o, P)
    n_obj = max(1, int((~is_g).sum()))
    stats["scan_points"].append(len(pts))
    stats["scan_ground_true_frac"].append(float(is_g.mean()) if len(pts) else 0.0)
    stats["ground_left_frac"].append(float(is_g[keep].mean()) if keep.any() else 0.0)
    stats["object_removed_frac"].append(float(((~is_g) & (~keep)).sum() / n_obj))
    stats["ground_thr"].append(thr)
    stats["ground_sigma"].append(sigma)
    return pts[keep], is_g[keep]


def _summ(v):
    a = np.asarray(v, float)
    if a.size == 0:
        return {}
    return dict(mean=round(float(a.mean()), 4), min=round(float(a.min()), 4), p50=round(float(np.median(a)), 4),
                max=round(float(a.max()), 4), sum=round(float(a.sum()), 4))


def _jsonable(x):
    if isinstance(x, dict):
        return {k: _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, (np.floating, np.integer)):
        return x.item()
    return x


def _dir_size(d):
    return sum(os.path.getsize(os.path.join(r, f)) for r, _, fs in os.walk(d) for f in fs)


# --------------------------------------------------------------------------
# sanity baseline


def height_range_descriptor(p, nb_r=10, nb_z=10):
    """Rotation-invariant 2D histogram of (horizontal radius, height), Hellinger-normalised."""
    r = np.hypot(p[:, 0], p[:, 1])
    H, _, _ = np.histogram2d(r, p[:, 2], bins=(nb_r, nb_z), range=((0, 1.2), (-0.6, 0.8)))
    H = np.sqrt(H.ravel() / len(p))
    return H / max(np.linalg.norm(H), 1e-12)


def bev_descriptor(p, n=8):
    """Bird's-eye occupancy in the submap frame (NOT rotation invariant)."""
    H, _, _ = np.histogram2d(p[:, 0], p[:, 1], bins=(n, n), range=((-1, 1), (-1, 1)))
    H = np.sqrt(H.ravel() / len(p))
    return H / max(np.linalg.norm(H), 1e-12)


def run_baseline(data, P: Params, reverse):
    """Trivial descriptors on the test set, PointNetVLAD protocol."""
    names = list(data)
    locs = [data[n][0] for n in names]
    out = {"description": "nearest neighbour (L2) over the test set, PointNetVLAD protocol (all ordered "
                          f"pairs of test runs, positives within {P.pos_radius_test_m} m). height_range_hist: "
                          "10x10 histogram of (horizontal radius, z), rotation invariant; bev_occupancy: 8x8 "
                          "occupancy in the submap frame; random: N(0,1) 32-d vectors. 'same_direction' / "
                          "'opposite_direction': only the run pairs driven in the same / opposite direction"}
    if len(names) < 2:
        return out
    rng = rng_for(P.seed, "baseline")
    descs = {"height_range_hist": [data[n][1] for n in names],
             "bev_occupancy": [data[n][2] for n in names],
             "random": [rng.normal(size=(len(l), 32)) for l in locs]}
    R = len(names)
    same = [(i, j) for i in range(R) for j in range(R) if i != j and reverse[i] == reverse[j]]
    opp = [(i, j) for i in range(R) for j in range(R) if i != j and reverse[i] != reverse[j]]
    for k, d in descs.items():
        res = pnv_dataset.evaluate_recall(d, locs, P.pos_radius_test_m)
        for tag, pr in (("same_direction", same), ("opposite_direction", opp)):
            if pr:
                r2 = pnv_dataset.evaluate_recall(d, locs, P.pos_radius_test_m, pairs=pr)
                res[tag] = {q: r2[q] for q in ("recall_at_1", "recall_at_1pct", "n_pairs")}
        out[k] = res
    return out


# --------------------------------------------------------------------------


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", required=True, help="output directory (created; existing runs are replaced)")
    ap.add_argument("--small", action="store_true", help="tiny version for CI smoke tests (seconds)")
    ap.add_argument("--seed", type=int, default=None, help="override the master seed")
    ap.add_argument("--runs", type=int, default=None, help="override the number of runs (<= 5)")
    a = ap.parse_args(argv)
    P = Params.small() if a.small else Params()
    if a.seed is not None:
        P.seed = a.seed
    if a.runs is not None:
        P.n_runs = max(1, min(a.runs, len(P.run_dates)))
    if os.path.isdir(a.out):
        for n in P.run_dates:
            if os.path.isdir(os.path.join(a.out, n)):
                shutil.rmtree(os.path.join(a.out, n))
    generate(a.out, P)
    return 0


if __name__ == "__main__":
    sys.exit(main())
