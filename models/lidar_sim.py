"""Vectorised numpy ray casting for a simulated spinning LiDAR.

Scene primitives (all axis-vertical, which is what a street scene needs):

* boxes       oriented about the vertical axis: centre (cx, cy), yaw, half
              sizes (hx, hy), vertical extent [z0, z1];
* cylinders   vertical: centre (cx, cy), radius r, vertical extent [z0, z1]
              (side and top cap);
* spheroids   vertical axis: centre (cx, cy, cz), horizontal radius rh,
              vertical radius rz (tree crowns, bushes);
* the ground  a smooth height field z = g(x, y) (sum of a few sinusoids),
              intersected with a few Newton steps.

Boxes and spheroids may be *porous* (``mfp`` > 0, a mean free path in metres):
a ray that enters the volume is stopped after an exponentially distributed
distance and passes through if that distance exceeds the chord.  This models
foliage (dense in summer, sparse when leafless), mesh fences, hedges and
scaffolding.  Solid primitives have ``mfp`` = 0.

The sensor is a spinning multi-beam LiDAR: ``n_beams`` elevations, ``n_cols``
azimuth columns per revolution, a random azimuth phase per scan, Gaussian
range noise and range-dependent dropouts.  For every primitive the set of
(beam, column) rays that can possibly hit it is derived from its angular
footprint seen from the sensor, so the cost is proportional to the number of
rays that come near an object, not rays x objects.

Everything is deterministic given the ``numpy.random.Generator`` passed in.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

TWO_PI = 2.0 * np.pi
_EPS_DIR = 1e-12


# --------------------------------------------------------------------------
# terrain


class Terrain:
    """z = sum_k A_k sin(kx_k x + ky_k y + phi_k)  (smooth rolling ground)."""

    def __init__(self, amps, kx, ky, phases):
        self.A = np.asarray(amps, float)
        self.kx = np.asarray(kx, float)
        self.ky = np.asarray(ky, float)
        self.ph = np.asarray(phases, float)

    def height(self, x, y):
        x = np.asarray(x, float)
        y = np.asarray(y, float)
        arg = x[..., None] * self.kx + y[..., None] * self.ky + self.ph
        return (self.A * np.sin(arg)).sum(-1)

    def taylor2(self, x, y):
        """Height, gradient and Hessian (hxx, hxy, hyy) at one point."""
        arg = x * self.kx + y * self.ky + self.ph
        s = self.A * np.sin(arg)
        c = self.A * np.cos(arg)
        return (float(s.sum()), float((c * self.kx).sum()), float((c * self.ky).sum()),
                float(-(s * self.kx * self.kx).sum()), float(-(s * self.kx * self.ky).sum()),
                float(-(s * self.ky * self.ky).sum()))

    def height_grad(self, x, y):
        arg = x[..., None] * self.kx + y[..., None] * self.ky + self.ph
        s = np.sin(arg)
        c = np.cos(arg)
        h = (self.A * s).sum(-1)
        gx = (self.A * self.kx * c).sum(-1)
        gy = (self.A * self.ky * c).sum(-1)
        return h, gx, gy


# --------------------------------------------------------------------------
# primitive containers

_BOX_FIELDS = ("cx", "cy", "yaw", "hx", "hy", "z0", "z1", "mfp", "cls")
_CYL_FIELDS = ("cx", "cy", "r", "z0", "z1", "cls")
_ELL_FIELDS = ("cx", "cy", "cz", "rh", "rz", "mfp", "cls")


class PrimSet:
    """Column-oriented store of primitives, one float array per field."""

    FIELDS = {"box": _BOX_FIELDS, "cyl": _CYL_FIELDS, "ell": _ELL_FIELDS}

    def __init__(self):
        self._rows = {k: [] for k in self.FIELDS}
        self.arr = None

    # building -------------------------------------------------------------
    def box(self, cx, cy, yaw, hx, hy, z0, z1, mfp=0.0, cls=0):
        self._rows["box"].append((cx, cy, yaw, hx, hy, z0, z1, mfp, cls))

    def cyl(self, cx, cy, r, z0, z1, cls=0):
        self._rows["cyl"].append((cx, cy, r, z0, z1, cls))

    def ell(self, cx, cy, cz, rh, rz, mfp=0.0, cls=0):
        self._rows["ell"].append((cx, cy, cz, rh, rz, mfp, cls))

    def extend(self, other: "PrimSet"):
        for k in self.FIELDS:
            self._rows[k].extend(other._rows[k])

    def count(self):
        return sum(len(v) for v in self._rows.values())

    def finalize(self) -> "PrimSet":
        self.arr = {}
        for k, names in self.FIELDS.items():
            rows = self._rows[k]
            a = np.asarray(rows, float).reshape(len(rows), len(names))
            self.arr[k] = {n: np.ascontiguousarray(a[:, i]) for i, n in enumerate(names)}
        b = self.arr["box"]
        b["cos"] = np.cos(b["yaw"])
        b["sin"] = np.sin(b["yaw"])
        b["R"] = np.hypot(b["hx"], b["hy"])
        return self


# --------------------------------------------------------------------------
# sensor


@dataclass
class LidarModel:
    """Spinning LiDAR (defaults: an Ouster OS1-32-like unit, 1024 columns)."""

    n_beams: int = 32
    fov_down_deg: float = -22.5
    fov_up_deg: float = 22.5
    n_cols: int = 1024
    max_range: float = 60.0
    min_range: float = 1.5
    range_sigma: float = 0.02
    dropout_base: float = 0.03
    dropout_far: float = 0.12  # extra dropout probability at max_range (quadratic)
    elev: np.ndarray = field(init=False, repr=False)

    def __post_init__(self):
        self.elev = np.deg2rad(np.linspace(self.fov_down_deg, self.fov_up_deg, self.n_beams))
        self.cphi = np.cos(self.elev)
        self.sphi = np.sin(self.elev)
        self.dcol = TWO_PI / self.n_cols

    def params(self):
        return {
            "n_beams": self.n_beams,
            "fov_down_deg": self.fov_down_deg,
            "fov_up_deg": self.fov_up_deg,
            "n_cols": self.n_cols,
            "azimuth_step_deg": 360.0 / self.n_cols,
            "max_range_m": self.max_range,
            "min_range_m": self.min_range,
            "range_sigma_m": self.range_sigma,
            "dropout_base": self.dropout_base,
            "dropout_far": self.dropout_far,
        }


# --------------------------------------------------------------------------
# ray/primitive candidate pairs


def _col_range(lo_rel, hi_rel, dcol, n_cols):
    """Columns whose azimuth (relative to column 0) lies in [lo, hi]."""
    c_lo = np.ceil(lo_rel / dcol - 1e-9).astype(np.int64)
    c_hi = np.floor(hi_rel / dcol + 1e-9).astype(np.int64)
    nc = np.clip(c_hi - c_lo + 1, 0, n_cols)
    return c_lo, nc


def _beam_range(elev, e_lo, e_hi):
    b_lo = np.searchsorted(elev, e_lo - 1e-9, side="left")
    b_hi = np.searchsorted(elev, e_hi + 1e-9, side="right")
    return b_lo.astype(np.int64), np.maximum(b_hi - b_lo, 0).astype(np.int64)


def _elev_bounds(z0, z1, sz, d_near, d_far):
    d_near = np.maximum(d_near, 1e-3)
    top = z1 - sz
    bot = z0 - sz
    e_hi = np.where(top >= 0, np.arctan2(top, d_near), np.arctan2(top, d_far))
    e_lo = np.where(bot <= 0, np.arctan2(bot, d_near), np.arctan2(bot, d_far))
    return e_lo, e_hi


def _expand_pairs(c_lo, nc, b_lo, nb, n_cols):
    cnt = nc * nb
    tot = int(cnt.sum())
    if tot == 0:
        e = np.zeros(0, np.int64)
        return e, e, e
    prim = np.repeat(np.arange(cnt.size), cnt)
    start = np.cumsum(cnt) - cnt
    j = np.arange(tot, dtype=np.int64) - start[prim]
    nbp = nb[prim]
    col = (c_lo[prim] + j // nbp) % n_cols
    beam = b_lo[prim] + j % nbp
    return prim, beam, col


# --------------------------------------------------------------------------
# ray caster


class RayCaster:
    def __init__(self, lidar: LidarModel, terrain: Terrain):
        self.L = lidar
        self.T = terrain

    # each _cast_* returns (ray_id, t) of hits -------------------------------
    def _cast_boxes(self, B, o, theta0, cull, rng, ccos, csin):
        L = self.L
        if B["cx"].size == 0:
            return None
        vx = B["cx"] - o[0]
        vy = B["cy"] - o[1]
        d = np.hypot(vx, vy)
        m = d - B["R"] < cull
        if not m.any():
            return None
        idx = np.nonzero(m)[0]
        vx, vy, d = vx[idx], vy[idx], d[idx]
        c, s = B["cos"][idx], B["sin"][idx]
        hx, hy = B["hx"][idx], B["hy"][idx]
        # sensor in box frame
        lox = -(c * vx + s * vy)
        loy = -(-s * vx + c * vy)
        ex = np.maximum(np.abs(lox) - hx, 0.0)
        ey = np.maximum(np.abs(loy) - hy, 0.0)
        d_near = np.hypot(ex, ey)
        keep = d_near < cull
        inside = (ex == 0) & (ey == 0)
        # angular footprint from the four corners
        acen = np.arctan2(vy, vx)
        sx = np.array([1, 1, -1, -1.0])
        sy = np.array([1, -1, 1, -1.0])
        kx = vx[:, None] + c[:, None] * (sx * hx[:, None]) - s[:, None] * (sy * hy[:, None])
        ky = vy[:, None] + s[:, None] * (sx * hx[:, None]) + c[:, None] * (sy * hy[:, None])
        dk = np.arctan2(ky, kx) - acen[:, None]
        dk = (dk + np.pi) % TWO_PI - np.pi
        d_far = np.hypot(kx, ky).max(1)
        rel = (acen - theta0) % TWO_PI
        lo = rel + dk.min(1)
        hi = rel + dk.max(1)
        lo = np.where(inside, 0.0, lo)
        hi = np.where(inside, TWO_PI - 1e-9, hi)
        c_lo, nc = _col_range(lo, hi, L.dcol, L.n_cols)
        e_lo, e_hi = _elev_bounds(B["z0"][idx], B["z1"][idx], o[2], np.where(inside, 0.0, d_near), d_far)
        b_lo, nb = _beam_range(L.elev, e_lo, e_hi)
        nc = np.where(keep, nc, 0)
        p, beam, col = _expand_pairs(c_lo, nc, b_lo, nb, L.n_cols)
        if p.size == 0:
            return None
        gi = idx[p]
        cp, sp = L.cphi[beam], L.sphi[beam]
        dx = cp * ccos[col]
        dy = cp * csin[col]
        cc, ss = c[p], s[p]
        ldx = cc * dx + ss * dy
        ldy = -ss * dx + cc * dy
        ldz = sp
        ldx = np.where(np.abs(ldx) < _EPS_DIR, _EPS_DIR, ldx)
        ldy = np.where(np.abs(ldy) < _EPS_DIR, _EPS_DIR, ldy)
        ldz = np.where(np.abs(ldz) < _EPS_DIR, _EPS_DIR, ldz)
        ox, oy = lox[p], loy[p]
        hxp, hyp = hx[p], hy[p]
        t1 = (-hxp - ox) / ldx
        t2 = (hxp - ox) / ldx
        tn = np.minimum(t1, t2)
        tf = np.maximum(t1, t2)
        t1 = (-hyp - oy) / ldy
        t2 = (hyp - oy) / ldy
        tn = np.maximum(tn, np.minimum(t1, t2))
        tf = np.minimum(tf, np.maximum(t1, t2))
        t1 = (B["z0"][gi] - o[2]) / ldz
        t2 = (B["z1"][gi] - o[2]) / ldz
        tn = np.maximum(tn, np.minimum(t1, t2))
        tf = np.minimum(tf, np.maximum(t1, t2))
        tn = np.maximum(tn, 0.0)
        hit = (tn < tf) & (tf > 0)
        mfp = B["mfp"][gi]
        por = mfp > 0
        if por.any():
            u = rng.random(int(por.sum()))
            tn_p = tn[por] - mfp[por] * np.log1p(-u)
            tn = tn.copy()
            tn[por] = tn_p
            hit &= tn < tf
        ray = beam * L.n_cols + col
        return ray[hit], tn[hit]

    def _cast_cyls(self, C, o, theta0, cull, ccos, csin):
        L = self.L
        if C["cx"].size == 0:
            return None
        vx = C["cx"] - o[0]
        vy = C["cy"] - o[1]
        d = np.hypot(vx, vy)
        r = C["r"]
        m = (d - r < cull) & (d > r)
        if not m.any():
            return None
        idx = np.nonzero(m)[0]
        vx, vy, d, r = vx[idx], vy[idx], d[idx], r[idx]
        half = np.arcsin(np.clip(r / d, 0, 1))
        rel = (np.arctan2(vy, vx) - theta0) % TWO_PI
        c_lo, nc = _col_range(rel - half, rel + half, L.dcol, L.n_cols)
        z0, z1 = C["z0"][idx], C["z1"][idx]
        e_lo, e_hi = _elev_bounds(z0, z1, o[2], d - r, d + r)
        b_lo, nb = _beam_range(L.elev, e_lo, e_hi)
        p, beam, col = _expand_pairs(c_lo, nc, b_lo, nb, L.n_cols)
        if p.size == 0:
            return None
        cp, sp = L.cphi[beam], L.sphi[beam]
        ct, st = ccos[col], csin[col]
        ox, oy = -vx[p], -vy[p]
        rp = r[p]
        a = cp * cp
        bh = cp * (ox * ct + oy * st)  # b/2
        cc = ox * ox + oy * oy - rp * rp
        disc = bh * bh - a * cc
        ok = disc >= 0
        t = (-bh - np.sqrt(np.where(ok, disc, 0.0))) / np.maximum(a, 1e-12)
        z = o[2] + t * sp
        z0p, z1p = z0[p], z1[p]
        side = ok & (t > 0) & (z >= z0p) & (z <= z1p)
        t_res = np.where(side, t, np.inf)
        # top cap (sensor above the top, ray going down)
        above = (o[2] > z1p) & (sp < 0)
        if above.any():
            tt = (z1p - o[2]) / np.where(sp < 0, sp, -1.0)
            hx_ = ox + tt * cp * ct
            hy_ = oy + tt * cp * st
            top = above & (hx_ * hx_ + hy_ * hy_ <= rp * rp) & (tt > 0)
            t_res = np.where(top, np.minimum(t_res, tt), t_res)
        hit = np.isfinite(t_res)
        ray = beam * L.n_cols + col
        return ray[hit], t_res[hit]

    def _cast_ells(self, E, o, theta0, cull, rng, ccos, csin):
        L = self.L
        if E["cx"].size == 0:
            return None
        vx = E["cx"] - o[0]
        vy = E["cy"] - o[1]
        d = np.hypot(vx, vy)
        rh = E["rh"]
        m = (d - rh < cull) & (d > rh)
        if not m.any():
            return None
        idx = np.nonzero(m)[0]
        vx, vy, d, rh = vx[idx], vy[idx], d[idx], rh[idx]
        cz, rz = E["cz"][idx], E["rz"][idx]
        half = np.arcsin(np.clip(rh / d, 0, 1))
        rel = (np.arctan2(vy, vx) - theta0) % TWO_PI
        c_lo, nc = _col_range(rel - half, rel + half, L.dcol, L.n_cols)
        e_lo, e_hi = _elev_bounds(cz - rz, cz + rz, o[2], d - rh, d + rh)
        b_lo, nb = _beam_range(L.elev, e_lo, e_hi)
        p, beam, col = _expand_pairs(c_lo, nc, b_lo, nb, L.n_cols)
        if p.size == 0:
            return None
        gi = idx[p]
        cp, sp = L.cphi[beam], L.sphi[beam]
        q = (rh / rz)[p]
        dx = cp * ccos[col]
        dy = cp * csin[col]
        dz = sp * q
        ox, oy, oz = -vx[p], -vy[p], (o[2] - cz[p]) * q
        rp = rh[p]
        a = dx * dx + dy * dy + dz * dz
        bh = ox * dx + oy * dy + oz * dz
        cc = ox * ox + oy * oy + oz * oz - rp * rp
        disc = bh * bh - a * cc
        ok = disc >= 0
        sq = np.sqrt(np.where(ok, disc, 0.0))
        t_in = np.maximum((-bh - sq) / a, 0.0)
        t_out = (-bh + sq) / a
        hit = ok & (t_out > 0)
        mfp = E["mfp"][gi]
        por = mfp > 0
        t = t_in
        if por.any():
            u = rng.random(int(por.sum()))
            t = t_in.copy()
            t[por] = t_in[por] - mfp[por] * np.log1p(-u)
            hit &= t < t_out
        ray = beam * L.n_cols + col
        return ray[hit], t[hit]

    def _cast_ground(self, o, ccos, csin, cull):
        L = self.L
        down = np.nonzero(L.sphi < -1e-3)[0]
        nb = down.size
        cp = np.repeat(L.cphi[down], L.n_cols)
        sp = np.repeat(L.sphi[down], L.n_cols)
        dx = cp * np.tile(ccos, nb)
        dy = cp * np.tile(csin, nb)
        # second-order Taylor expansion of the terrain at the sensor gives a
        # quadratic in t; one Newton step on the exact surface refines it
        g0, gx0, gy0, hxx, hxy, hyy = self.T.taylor2(o[0], o[1])
        a = 0.5 * (hxx * dx * dx + 2 * hxy * dx * dy + hyy * dy * dy)
        b = gx0 * dx + gy0 * dy - sp
        c = g0 - o[2]  # a t^2 + b t + c = 0  (terrain minus ray height)
        disc = b * b - 4 * a * c
        sq = np.sqrt(np.maximum(disc, 0.0))
        # smallest positive root, computed stably (b > 0 for a descending ray)
        t = np.where(b > 1e-9, 2 * -c / np.maximum(b + sq, 1e-12), cull * 1.5)
        t = np.where(disc >= 0, t, cull * 1.5)
        t = np.clip(t, 0.0, cull * 1.5)
        h, gx, gy = self.T.height_grad(o[0] + t * dx, o[1] + t * dy)
        f = o[2] + t * sp - h
        fp = sp - gx * dx - gy * dy
        step = f / np.where(fp < -1e-6, fp, -1e-6)
        t = t - step
        ok = (np.abs(step) < 0.05) & (fp < 0) & (t > 0) & (t < cull)
        ray = (down[:, None] * L.n_cols + np.arange(L.n_cols)[None, :]).ravel()
        return ray[ok], t[ok]

    def scan(self, origin, heading, prim_sets, rng, cull_range=None):
        """One revolution from ``origin`` (x, y, z) with vehicle ``heading``.

        ``prim_sets``: finalized PrimSets (static world, per-run objects,
        moving objects at this instant).  ``cull_range``: primitives whose
        nearest point is farther than this are skipped (exact for every
        return closer than ``cull_range``; defaults to the sensor max range).
        Returns (points Nx3 in the world frame, is_ground bool N, ranges N).
        """
        L = self.L
        o = np.asarray(origin, float)
        cull = L.max_range if cull_range is None else min(cull_range, L.max_range)
        phase = rng.random() * L.dcol
        theta0 = heading + phase
        theta = theta0 + np.arange(L.n_cols) * L.dcol
        ccos, csin = np.cos(theta), np.sin(theta)
        n_rays = L.n_beams * L.n_cols
        t_obj = np.full(n_rays, np.inf)
        for ps in prim_sets:
            A = ps.arr
            for res in (
                self._cast_boxes(A["box"], o, theta0, cull, rng, ccos, csin),
                self._cast_cyls(A["cyl"], o, theta0, cull, ccos, csin),
                self._cast_ells(A["ell"], o, theta0, cull, rng, ccos, csin),
            ):
                if res is not None and res[0].size:
                    np.minimum.at(t_obj, res[0], res[1])
        t_gnd = np.full(n_rays, np.inf)
        gr, gt = self._cast_ground(o, ccos, csin, cull)
        t_gnd[gr] = gt
        t = np.minimum(t_obj, t_gnd)
        is_g = t_gnd < t_obj
        valid = (t < L.max_range) & (t > L.min_range)
        ids = np.nonzero(valid)[0]
        t = t[ids]
        is_g = is_g[ids]
        # sensor model: range noise and range-dependent dropouts
        t = t + rng.normal(0.0, L.range_sigma, t.size)
        p_drop = L.dropout_base + L.dropout_far * (t / L.max_range) ** 2
        keep = rng.random(t.size) >= p_drop
        ids, t, is_g = ids[keep], t[keep], is_g[keep]
        beam = ids // L.n_cols
        col = ids % L.n_cols
        cp = L.cphi[beam]
        pts = np.empty((ids.size, 3))
        pts[:, 0] = o[0] + t * cp * ccos[col]
        pts[:, 1] = o[1] + t * cp * csin[col]
        pts[:, 2] = o[2] + t * L.sphi[beam]
        return pts, is_g, t


# --------------------------------------------------------------------------
# self test:  python3 models/lidar_sim.py


def _selftest(seed=5):
    """Culling vs brute force on a random scene, and surface residuals."""
    import lidar_sim as S

    rng = np.random.default_rng(seed)
    T = S.Terrain([1.0, 0.5], [0.015, 0.0], [0.005, 0.02], [0.3, 1.0])
    L = S.LidarModel(range_sigma=0.0, dropout_base=0.0, dropout_far=0.0)
    ps = S.PrimSet()
    for k in range(90):
        x, y = rng.uniform(-40, 40, 2)
        if np.hypot(x, y) < 4:
            continue
        if k % 3 == 0:
            ps.box(x, y, rng.uniform(0, 3), rng.uniform(0.2, 8), rng.uniform(0.2, 3), -1, rng.uniform(0.5, 15))
        elif k % 3 == 1:
            ps.cyl(x, y, rng.uniform(0.05, 1), -1, rng.uniform(0.5, 8))
        else:
            ps.ell(x, y, rng.uniform(2, 6), rng.uniform(1, 3), rng.uniform(1, 3))
    ps.finalize()
    o = (1.0, 2.0, 1.9 + float(T.height(np.array(1.0), np.array(2.0))))
    a = S.RayCaster(L, T).scan(o, 0.7, [ps], np.random.default_rng(3))
    cr, br = S._col_range, S._beam_range
    try:
        S._col_range = lambda lo, hi, dc, n: (np.zeros(lo.shape, np.int64), np.full(lo.shape, n, np.int64))
        S._beam_range = lambda el, lo, hi: (np.zeros(lo.shape, np.int64), np.full(lo.shape, el.size, np.int64))
        b = S.RayCaster(L, T).scan(o, 0.7, [ps], np.random.default_rng(3))
    finally:
        S._col_range, S._beam_range = cr, br
    assert a[0].shape == b[0].shape and np.array_equal(a[0], b[0]), "culling changed the returns"
    g = a[1]
    err = np.abs(a[0][g, 2] - T.height(a[0][g, 0], a[0][g, 1])).max()
    assert err < 1e-4, f"terrain residual {err}"
    print(f"lidar_sim self-test ok: {len(a[0])} returns identical with and without culling; "
          f"terrain residual {err:.1e} m")


if __name__ == "__main__":
    import sys

    sys.path.insert(0, __import__("os").path.dirname(__import__("os").path.abspath(__file__)))
    _selftest()
