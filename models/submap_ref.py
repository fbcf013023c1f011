#!/usr/bin/env python3
"""NumPy reference of the bpt-rt submap builder (bpt-rt/src/submap/).

Same steps, same arithmetic (float32 where the Rust code uses f32, float64
where it uses f64, exact int64 for the quantised grid), same operation order
where rounding depends on it. It is deliberately written *differently* where
the result must not depend on the method:

* the voxel level is computed from the closed form "smallest level whose
  distinct voxel count is <= max_voxels" instead of replaying the streaming
  table with its overflow/coarsen events (docs/SUBMAP.md proves both equal);
* voxels are grouped with lexsort + reduceat instead of a hash table.

Usage:
    python3 models/submap_ref.py gen-fixtures [DIR]   # default tests/fixtures/submap
    python3 models/submap_ref.py run CASE.cfg SCAN.bin OUT.bin

File formats (little endian): SCAN.bin / OUT.bin are float32 x,y,z triples;
CASE.cfg is "key value" lines: the config (see CFG_KEYS) and "expect.*"
statistics.
"""

from __future__ import annotations

import math
import os
import sys
from dataclasses import dataclass, field

import numpy as np

F = np.float32
Q = 65536  # quanta per metre
SEARCH_ITERS = 12
MAX_DOUBLINGS = 64
MAX_LEVEL = 31
M64 = (1 << 64) - 1


# --------------------------------------------------------------------------
# configuration


@dataclass
class Config:
    n_points: int = 4096
    range_min: float = 0.5
    range_max: float = 80.0
    z_min: float = -5.0
    z_max: float = 10.0
    ground: str = "plane"  # none | height | plane
    ground_z: float = -1.5  # Height { z }
    plane_iterations: int = 200
    plane_inlier_dist: float = 0.5
    plane_min_normal_z: float = 0.9
    plane_max_height: float = 0.0
    plane_seed: int = 0x0B975EED
    voxel_size: float = 0.1
    max_voxels: int = 16384
    reduce: str = "grid"  # grid | stride
    scale: str = "mean_distance"  # mean_distance | max_abs | half_extent
    scale_value: float = 0.5  # target / half_extent
    out_of_box: str = "refill"  # refill | clamp | keep
    flip: tuple = (False, False, False)

    def to_lines(self):
        out = []
        for k, v in self.__dict__.items():
            if k == "flip":
                v = " ".join("1" if b else "0" for b in v)
            elif isinstance(v, float):
                v = repr(float(F(v)))
            out.append(f"{k} {v}")
        return out

    @staticmethod
    def from_lines(lines):
        c = Config()
        for line in lines:
            line = line.strip()
            if not line or line.startswith("#") or line.startswith("expect."):
                continue
            k, v = line.split(None, 1)
            cur = getattr(c, k)
            if k == "flip":
                setattr(c, k, tuple(x == "1" for x in v.split()))
            elif isinstance(cur, bool):
                setattr(c, k, v == "1")
            elif isinstance(cur, int):
                setattr(c, k, int(v, 0))
            elif isinstance(cur, float):
                setattr(c, k, float(v))
            else:
                setattr(c, k, v)
        return c


def quantise(x):
    """floor(x * 2^16) as int64 (the float32 product is exact)."""
    return np.floor(np.asarray(x, dtype=F) * F(Q)).astype(np.int64)


# --------------------------------------------------------------------------
# generator


class SplitMix64:
    def __init__(self, seed):
        self.s = seed & M64

    def next(self):
        self.s = (self.s + 0x9E3779B97F4A7C15) & M64
        z = self.s
        z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & M64
        z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & M64
        return z ^ (z >> 31)

    def below(self, n):
        return ((self.next() >> 32) * (n & 0xFFFFFFFF)) >> 32


# --------------------------------------------------------------------------
# stages


def group_rows(keys, order_keys):
    """Sort rows by lexsort(order_keys) and return (order, starts)."""
    order = np.lexsort(order_keys)
    ks = keys[order]
    if len(ks) == 0:
        return order, np.zeros(0, dtype=np.int64)
    new = np.ones(len(ks), dtype=bool)
    new[1:] = np.any(ks[1:] != ks[:-1], axis=1)
    return order, np.flatnonzero(new)


def mean_m(sums, counts):
    """((sum / count) + 0.5) * 2^-16 in float64, rounded once to float32."""
    return (((sums.astype(np.float64) / counts.astype(np.float64)[:, None]) + 0.5) * 2.0**-16).astype(F)


def n_distinct(rows):
    if len(rows) == 0:
        return 0
    return len(np.unique(rows, axis=0))


def fit_plane(c, cfg):
    v = len(c)
    if v < 3:
        return None
    rng = SplitMix64(cfg.plane_seed)
    t = F(cfg.plane_inlier_dist)
    min_nz = F(cfg.plane_min_normal_z)
    max_h = F(cfg.plane_max_height)
    cx, cy, cz = c[:, 0], c[:, 1], c[:, 2]
    best, best_count = None, 0
    with np.errstate(all="ignore"):
        for _ in range(cfg.plane_iterations):
            i0 = rng.below(v)
            i1 = rng.below(v - 1)
            i2 = rng.below(v - 2)
            if i1 >= i0:
                i1 += 1
            lo, hi = min(i0, i1), max(i0, i1)
            if i2 >= lo:
                i2 += 1
            if i2 >= hi:
                i2 += 1
            p0, p1, p2 = c[i0], c[i1], c[i2]
            u = [p1[k] - p0[k] for k in range(3)]
            w = [p2[k] - p0[k] for k in range(3)]
            nx = u[1] * w[2] - u[2] * w[1]
            ny = u[2] * w[0] - u[0] * w[2]
            nz = u[0] * w[1] - u[1] * w[0]
            ln = np.sqrt((nx * nx + ny * ny) + nz * nz)
            if not (ln > 0 and np.isfinite(ln)):
                continue
            nx, ny, nz = nx / ln, ny / ln, nz / ln
            if nz < 0:
                nx, ny, nz = -nx, -ny, -nz
            if nz < min_nz:
                continue
            d = -((nx * p0[0] + ny * p0[1]) + nz * p0[2])
            z0 = -d / nz
            if np.isnan(z0) or z0 > max_h:
                continue
            dist = np.abs(((nx * cx + ny * cy) + nz * cz) + d)
            cnt = int(np.count_nonzero(dist <= t))
            if cnt > best_count:
                best, best_count = (nx, ny, nz, d), cnt
    assert best is None or all(isinstance(x, np.float32) for x in best)
    return best


def plane_dist(c, pl):
    nx, ny, nz, d = pl
    return np.abs(((nx * c[:, 0] + ny * c[:, 1]) + nz * c[:, 2]) + d)


def cell_of(c, g):
    with np.errstate(all="ignore"):
        return np.floor(c / g).astype(np.int32)


def search_grid(c, fine, n):
    def count(g):
        return n_distinct(cell_of(c, g))

    lo = F(fine)
    if count(lo) <= n:
        return lo
    hi = lo * F(2)
    d = 0
    while count(hi) > n and d < MAX_DOUBLINGS:
        lo = hi
        hi = hi * F(2)
        d += 1
    for _ in range(SEARCH_ITERS):
        mid = (lo + hi) * F(0.5)
        if not (mid > lo and mid < hi):
            break
        if count(mid) <= n:
            hi = mid
        else:
            lo = mid
    return hi


def golden_step(v):
    if v <= 1:
        return 1
    s = (v * 0x9E3779B9) >> 32
    if s == 0:
        s = 1
    while math.gcd(s, v) != 1 and s < v:
        s += 1
    return s


def inside(p):
    return np.all((p >= F(-1)) & (p <= F(1)), axis=-1)


def build_submap(points, cfg: Config):
    """Returns (out float32 (n,3), stats dict) or raises ValueError('NoPoints')."""
    st = {}
    pts = np.asarray(points, dtype=F).reshape(-1, 3)
    st["points_pushed"] = len(pts)
    finite = np.all(np.isfinite(pts), axis=1)
    st["non_finite"] = int(np.count_nonzero(~finite))
    p = pts[finite]
    over = np.any(np.abs(p) > F(cfg.range_max), axis=1)
    p = p[~over]
    q = quantise(p)
    rmin, rmax = int(quantise(cfg.range_min)), int(quantise(cfg.range_max))
    r2 = q[:, 0] * q[:, 0] + q[:, 1] * q[:, 1] + q[:, 2] * q[:, 2]
    crop = (r2 < rmin * rmin) | (r2 > rmax * rmax) | (q[:, 2] < int(quantise(cfg.z_min))) | (q[:, 2] > int(quantise(cfg.z_max)))
    st["cropped"] = int(np.count_nonzero(over) + np.count_nonzero(crop))
    q = q[~crop]
    ground_points = 0
    if cfg.ground == "height":
        g = q[:, 2] < int(quantise(cfg.ground_z))
        ground_points = int(np.count_nonzero(g))
        q = q[~g]
    st["binned_points"] = len(q)
    st["dropped_overflow"] = 0

    # voxels: level = smallest L with distinct(base >> L) <= max_voxels
    voxel_q = int(np.floor(F(cfg.voxel_size) * F(Q) + F(0.5)))
    base = q // voxel_q
    level = 0
    while level < MAX_LEVEL and n_distinct(base >> level) > cfg.max_voxels:
        level += 1
    keys = base >> level
    st["coarsenings"] = level
    fine_q = voxel_q << level
    fine = F(fine_q) * F(1.0 / Q)
    st["voxel_size"] = float(fine)
    order, starts = group_rows(keys, (keys[:, 2], keys[:, 1], keys[:, 0]))
    qs = q[order]
    if len(starts):
        sums = np.add.reduceat(qs, starts, axis=0)
        counts = np.diff(np.append(starts, len(qs))).astype(np.int64)
    else:
        sums = np.zeros((0, 3), np.int64)
        counts = np.zeros(0, np.int64)
    st["voxels"] = len(sums)
    if len(sums) == 0:
        raise ValueError("NoPoints")
    c = mean_m(sums, counts)

    # ground plane
    st["plane"] = None
    st["ground_voxels"] = 0
    if cfg.ground == "plane":
        pl = fit_plane(c, cfg)
        if pl is not None:
            st["plane"] = [float(x) for x in pl]
            g = plane_dist(c, pl) <= F(cfg.plane_inlier_dist)
            st["ground_voxels"] = int(np.count_nonzero(g))
            ground_points += int(counts[g].sum())
            c, sums, counts = c[~g], sums[~g], counts[~g]
    st["ground_points"] = ground_points
    v = len(c)
    st["kept_voxels"] = v
    if v == 0:
        raise ValueError("NoPoints")

    # exactly n points
    n = cfg.n_points
    st.update(grid_size=0.0, cells=0, padded=0, duplicated=0)
    if v <= n:
        out = c[np.arange(n) % v]
        st["duplicated"] = n - v
    elif cfg.reduce == "stride":
        out = c[(np.arange(n, dtype=np.int64) * v) // n]
    else:
        g = search_grid(c, fine, n)
        st["grid_size"] = float(g)
        cells = cell_of(c, g)
        order, starts = group_rows(
            cells,
            (counts, sums[:, 2], sums[:, 1], sums[:, 0], cells[:, 2], cells[:, 1], cells[:, 0]),
        )
        c, sums, counts = c[order], sums[order], counts[order]
        csum = np.add.reduceat(sums, starts, axis=0)
        ccnt = np.add.reduceat(counts, starts)
        k = min(len(starts), n)
        pad = n - k
        out = np.concatenate([mean_m(csum, ccnt)[:k], c[(np.arange(pad, dtype=np.int64) * v) // max(pad, 1)]])
        st["cells"] = k
        st["padded"] = pad
    out = np.array(out, dtype=F)

    # centre and scale
    xs = out.astype(np.float64)
    s = [0.0, 0.0, 0.0]
    for row in xs.tolist():
        s[0] += row[0]
        s[1] += row[1]
        s[2] += row[2]
    cen = np.array([s[0] / n, s[1] / n, s[2] / n])
    dxyz = xs - cen
    if cfg.scale == "mean_distance":
        dist = np.sqrt((dxyz[:, 0] * dxyz[:, 0] + dxyz[:, 1] * dxyz[:, 1]) + dxyz[:, 2] * dxyz[:, 2])
        tot = 0.0
        for x in dist.tolist():
            tot += x
        div = (tot / n) / float(F(cfg.scale_value))
    elif cfg.scale == "max_abs":
        div = float(np.max(np.abs(dxyz)))
    else:
        div = float(F(cfg.scale_value))
    if not (div > 0 and math.isfinite(div)):
        div = 1.0
    st["centroid"] = cen.tolist()
    st["scale_divisor"] = div
    sign = np.array([-1.0 if f else 1.0 for f in cfg.flip], dtype=F)

    def transform(pts32):
        return ((pts32.astype(np.float64) - cen) / div).astype(F) * sign

    out = transform(out)
    st.update(out_of_box=0, refilled=0, clamped=0)
    ins = inside(out)
    if cfg.out_of_box == "keep":
        st["out_of_box"] = int(np.count_nonzero(~ins))
    elif cfg.out_of_box == "clamp":
        st["out_of_box"] = st["clamped"] = int(np.count_nonzero(~ins))
        out = np.clip(out, F(-1), F(1))
    else:
        kept = out[ins]
        st["out_of_box"] = n - len(kept)
        need = n - len(kept)
        if need:
            step = golden_step(v)
            visit = (np.arange(v, dtype=np.int64) * step) % v
            cand = transform(c[visit])
            good = cand[inside(cand)]
            if len(good):
                extra = good[np.arange(need) % len(good)]
            else:
                j = (np.arange(need, dtype=np.int64) * step) % v
                extra = np.clip(transform(c[j]), F(-1), F(1))
                st["clamped"] = need
            out = np.concatenate([kept, extra])
        st["refilled"] = need - st["clamped"]
    assert out.shape == (n, 3) and out.dtype == F
    return out, st


# --------------------------------------------------------------------------
# synthetic spinning-LiDAR scans


def raycast_scan(rings, az_steps, elev_lo, elev_hi, seed, max_range=100.0, dropout=0.01, noise=0.02):
    """A spinning LiDAR 1.8 m above a slightly sloped ground with two
    building walls, poles, a parked car and tree canopies. Beams that hit
    nothing within max_range (and random dropouts) return NaN."""
    rng = np.random.default_rng(seed)
    el = np.deg2rad(np.linspace(elev_lo, elev_hi, rings))
    az = np.deg2rad(np.arange(az_steps) * (360.0 / az_steps) + 0.05)
    E, A = np.meshgrid(el, az, indexing="ij")
    d = np.stack([np.cos(E) * np.cos(A), np.cos(E) * np.sin(A), np.sin(E)], axis=-1).reshape(-1, 3)
    dx, dy, dz = d[:, 0], d[:, 1], d[:, 2]
    t = np.full(len(d), np.inf)

    def hit(tt, ok):
        np.minimum(t, np.where(ok & (tt > 0), tt, np.inf), out=t)

    with np.errstate(all="ignore"):
        # ground z = -1.8 + 0.01 x + 0.005 y
        den = dz - 0.01 * dx - 0.005 * dy
        hit(-1.8 / den, den < 0)
        # walls (axis aligned rectangles): (axis, value, (lo, hi) on other horizontal axis, z_hi)
        for axis, val, lo, hi, ztop in [(0, 18.0, -30.0, 10.0, 8.0), (1, 12.0, -25.0, 5.0, 5.0), (0, -22.0, -15.0, 20.0, 12.0), (1, -35.0, -20.0, 30.0, 6.0), (0, 65.0, -40.0, 40.0, 20.0), (1, 55.0, -30.0, 60.0, 15.0)]:
            tt = val / d[:, axis]
            o = d[:, 1 - axis] * tt
            z = dz * tt
            hit(tt, (o >= lo) & (o <= hi) & (z >= -2.5) & (z <= ztop))
        # poles: vertical cylinders
        for px, py, r, h in [(6.0, 4.0, 0.15, 6.0), (-8.0, -6.0, 0.2, 7.0), (14.0, -9.0, 0.15, 6.0), (-3.0, 9.0, 0.12, 4.0), (25.0, 2.0, 0.3, 8.0)]:
            a = dx * dx + dy * dy
            b = -2 * (dx * px + dy * py)
            cc = px * px + py * py - r * r
            disc = b * b - 4 * a * cc
            tt = (-b - np.sqrt(disc)) / (2 * a)
            z = dz * tt
            hit(tt, (disc >= 0) & (z >= -2.5) & (z <= h - 1.8))
        # parked car: axis aligned box
        lo = np.array([5.0, -4.0, -1.8])
        hi = np.array([9.5, -2.2, -0.3])
        t1 = lo / d
        t2 = hi / d
        tmin = np.max(np.minimum(t1, t2), axis=1)
        tmax = np.min(np.maximum(t1, t2), axis=1)
        hit(tmin, tmax >= tmin)
        # tree canopies: spheres
        for cx, cy, cz, r in [(-10.0, 6.0, 2.5, 2.5), (10.0, 8.0, 3.0, 2.0), (-15.0, -12.0, 2.0, 3.0)]:
            cvec = np.array([cx, cy, cz])
            bb = d @ cvec
            disc = bb * bb - (cvec @ cvec - r * r)
            hit(bb - np.sqrt(disc), disc >= 0)
    ok = np.isfinite(t) & (t <= max_range) & (rng.random(len(t)) >= dropout)
    t = t + rng.normal(0.0, noise, len(t))
    pts = (d * t[:, None]).astype(F)
    pts[~ok] = np.nan
    # a few half-NaN / inf returns some drivers emit
    bad = rng.choice(len(pts), size=max(1, len(pts) // 500), replace=False)
    pts[bad[0::2], 2] = np.nan
    pts[bad[1::2], 0] = np.inf
    return pts


# --------------------------------------------------------------------------
# fixtures


def cases():
    base = Config()
    return [
        ("default", "scan_a", base),
        (
            "height_stride_maxabs",
            "scan_a",
            Config(ground="height", ground_z=-1.5, reduce="stride", scale="max_abs", voxel_size=0.2, max_voxels=8192),
        ),
        (
            "overflow_clamp",
            "scan_a",
            Config(
                n_points=512,
                max_voxels=1024,
                voxel_size=0.05,
                plane_iterations=50,
                plane_inlier_dist=0.25,
                plane_seed=7,
                scale_value=0.9,
                out_of_box="clamp",
                flip=(True, False, False),
            ),
        ),
        ("few_dup", "scan_b", Config(n_points=1024, scale="half_extent", scale_value=25.0, out_of_box="keep")),
        (
            "none_refill",
            "scan_a",
            Config(
                n_points=2048,
                range_min=1.0,
                range_max=40.0,
                z_min=-3.0,
                z_max=6.0,
                ground="none",
                scale_value=0.7,
                flip=(True, True, True),
            ),
        ),
    ]


def write_case(dirname, name, scan_name, cfg, scan):
    out, st = build_submap(scan, cfg)
    out.astype("<f4").tofile(os.path.join(dirname, f"{name}.out.bin"))
    lines = [f"# generated by models/submap_ref.py gen-fixtures", f"scan {scan_name}"] + cfg.to_lines()
    for k, v in st.items():
        if v is None:
            v = "none"
        elif isinstance(v, list):
            v = " ".join(repr(float(x)) for x in v)
        elif isinstance(v, float):
            v = repr(v)
        lines.append(f"expect.{k} {v}")
    with open(os.path.join(dirname, f"{name}.cfg"), "w") as f:
        f.write("\n".join(lines) + "\n")
    return st


def gen_fixtures(dirname):
    os.makedirs(dirname, exist_ok=True)
    scans = {
        # 32 rings x 1024 azimuths = 32768 beams (~30k valid returns)
        "scan_a": raycast_scan(32, 1024, -25.0, 15.0, seed=1),
        # sparse 4 x 128 scan: fewer voxels than n_points
        "scan_b": raycast_scan(4, 128, -15.0, 3.0, seed=2),
    }
    for name, pts in scans.items():
        pts.astype("<f4").tofile(os.path.join(dirname, f"{name}.bin"))
    for name, scan_name, cfg in cases():
        st = write_case(dirname, name, scan_name, cfg, scans[scan_name])
        print(name, {k: st[k] for k in ("points_pushed", "non_finite", "voxels", "coarsenings", "ground_voxels", "kept_voxels", "cells", "padded", "duplicated", "out_of_box")})


def main(argv):
    if len(argv) >= 2 and argv[1] == "gen-fixtures":
        here = os.path.dirname(os.path.abspath(__file__))
        gen_fixtures(argv[2] if len(argv) > 2 else os.path.join(here, "..", "tests", "fixtures", "submap"))
    elif len(argv) == 5 and argv[1] == "run":
        with open(argv[2]) as f:
            cfg = Config.from_lines(l for l in f if not l.startswith("scan "))
        pts = np.fromfile(argv[3], dtype="<f4").reshape(-1, 3)
        out, st = build_submap(pts, cfg)
        out.astype("<f4").tofile(argv[4])
        print(st)
    else:
        print(__doc__)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
