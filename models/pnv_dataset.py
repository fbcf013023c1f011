"""Reader of a PointNetVLAD-layout benchmark (as written by models/benchmark.py).

Layout::

    ROOT/benchmark.json                          runs, split, radii, parameters
    ROOT/RUN/pointcloud_locations_20m.csv        timestamp,northing,easting
    ROOT/RUN/pointcloud_20m/TIMESTAMP.bin        N x 3 float64 little endian

Usage::

    from pnv_dataset import PNVDataset, evaluate_recall
    ds = PNVDataset("/tmp/bench")
    ds.runs()                                  # run names
    loc = ds.locations(run)                    # dict of timestamp / northing / easting arrays
    pts = ds.load_submap(run, loc["timestamp"][0])   # (4096, 3) float32
    train, tq = ds.training_tuples()           # PointNetVLAD TRAINING_QUERIES style
    db_sets, q_sets = ds.evaluation_sets()     # PointNetVLAD DATABASE_SETS / QUERY_SETS style
    evaluate_recall(descs_per_run, locs_per_run, 25.0)

numpy only.  Without benchmark.json (a plain PointNetVLAD folder), runs are the
sub-directories that hold the csv, and the split must be given by the caller
(``test_regions``), as PointNetVLAD does.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass

import numpy as np

SUBMAP_DIR = "pointcloud_20m"
LOCATIONS_CSV = "pointcloud_locations_20m.csv"


@dataclass(frozen=True)
class Entry:
    run: str
    timestamp: int
    northing: float
    easting: float
    path: str  # relative to the dataset root


class PNVDataset:
    def __init__(self, root, test_regions=None, buffer_m=None):
        self.root = os.path.abspath(root)
        mp = os.path.join(self.root, "benchmark.json")
        self.meta = json.load(open(mp)) if os.path.exists(mp) else None
        sp = (self.meta or {}).get("split", {})
        if test_regions is None:
            test_regions = [(r["easting_min"], r["easting_max"], r["northing_min"], r["northing_max"])
                            for r in sp.get("test_regions", [])]
        self.test_regions = [tuple(map(float, r)) for r in test_regions]
        self.buffer_m = float(buffer_m if buffer_m is not None else sp.get("buffer_m", 0.0))
        self._loc = {}

    # -- basic access ------------------------------------------------------
    def runs(self, split=None):
        """Run names; ``split`` = 'train' / 'test' keeps the runs with that role."""
        if self.meta:
            return [r["name"] for r in self.meta["runs"] if split is None or r.get(split, True)]
        return sorted(d for d in os.listdir(self.root)
                      if os.path.exists(os.path.join(self.root, d, LOCATIONS_CSV)))

    def locations(self, run):
        if run not in self._loc:
            a = np.loadtxt(os.path.join(self.root, run, LOCATIONS_CSV), delimiter=",", skiprows=1,
                           dtype=[("timestamp", np.int64), ("northing", float), ("easting", float)], ndmin=1)
            self._loc[run] = {k: np.ascontiguousarray(a[k]) for k in ("timestamp", "northing", "easting")}
        return self._loc[run]

    def submap_relpath(self, run, timestamp):
        return os.path.join(run, SUBMAP_DIR, f"{int(timestamp)}.bin")

    def load_submap(self, run_or_path, timestamp=None, dtype=np.float32):
        """(N, 3) points; ``load_submap(run, ts)`` or ``load_submap(relpath)``."""
        rel = run_or_path if timestamp is None else self.submap_relpath(run_or_path, timestamp)
        p = os.path.join(self.root, rel)
        a = np.fromfile(p, dtype="<f8")
        if a.size % 3:
            raise ValueError(f"{p}: {a.size} doubles is not a multiple of 3")
        return a.reshape(-1, 3).astype(dtype, copy=False)

    # -- split ---------------------------------------------------------------
    def _region_split(self, n, e):
        inside = np.zeros(len(n), bool)
        dist = np.full(len(n), np.inf)
        for x0, x1, y0, y1 in self.test_regions:
            inside |= (e >= x0) & (e <= x1) & (n >= y0) & (n <= y1)
            dx = np.maximum(np.maximum(x0 - e, e - x1), 0)
            dy = np.maximum(np.maximum(y0 - n, n - y1), 0)
            dist = np.minimum(dist, np.hypot(dx, dy))
        return inside, dist > self.buffer_m

    def entries(self, split):
        """All submaps of ``split`` ('train' or 'test') over the runs with that role."""
        out = []
        by_name = {r["name"]: r for r in self.meta["runs"]} if self.meta else {}
        for run in self.runs(split):
            loc = self.locations(run)
            ts, n, e = loc["timestamp"], loc["northing"], loc["easting"]
            key = f"{split}_timestamps"
            if run in by_name and key in by_name[run]:
                m = np.isin(ts, np.asarray(by_name[run][key], np.int64))
            else:
                test, train = self._region_split(n, e)
                m = test if split == "test" else train
            out += [Entry(run, int(t), float(a), float(b), self.submap_relpath(run, t))
                    for t, a, b in zip(ts[m], n[m], e[m])]
        return out

    # -- PointNetVLAD tuples -----------------------------------------------------
    def training_tuples(self, pos_radius=None, neg_radius=None):
        """(entries, queries): queries[i] = {'query': relpath, 'positives': idx array,
        'negatives': idx array} over the flat training list, as PointNetVLAD's
        generate_training_tuples (positives within pos_radius, excluding itself;
        negatives beyond neg_radius)."""
        tr = (self.meta or {}).get("train", {})
        pr = float(pos_radius if pos_radius is not None else tr.get("positive_radius_m", 10.0))
        nr = float(neg_radius if neg_radius is not None else tr.get("negative_radius_m", 50.0))
        ents = self.entries("train")
        xy = np.array([[e.northing, e.easting] for e in ents]).reshape(-1, 2)
        q = {}
        for i, e in enumerate(ents):
            d = np.hypot(xy[:, 0] - xy[i, 0], xy[:, 1] - xy[i, 1])
            pos = np.nonzero(d <= pr)[0]
            q[i] = {"query": e.path, "positives": pos[pos != i], "negatives": np.nonzero(d > nr)[0]}
        return ents, q

    def evaluation_sets(self, pos_radius=None):
        """(database_sets, query_sets) like PointNetVLAD's evaluation pickles.

        database_sets[j][k] = {'query': relpath, 'northing', 'easting'}
        query_sets[i][k]    = same plus, for every other run j, query_sets[i][k][j]
                              = list of indices into database_sets[j] within pos_radius."""
        te = (self.meta or {}).get("test", {})
        pr = float(pos_radius if pos_radius is not None else te.get("positive_radius_m", 25.0))
        ents = self.entries("test")
        runs = self.runs("test")
        per = [[e for e in ents if e.run == r] for r in runs]
        db = [{k: {"query": e.path, "northing": e.northing, "easting": e.easting} for k, e in enumerate(es)}
              for es in per]
        xy = [np.array([[e.northing, e.easting] for e in es]).reshape(-1, 2) for es in per]
        qs = []
        for i, es in enumerate(per):
            qi = {}
            for k, e in enumerate(es):
                d = {"query": e.path, "northing": e.northing, "easting": e.easting}
                for j in range(len(per)):
                    if j != i:
                        dist = np.hypot(xy[j][:, 0] - e.northing, xy[j][:, 1] - e.easting)
                        d[j] = np.nonzero(dist <= pr)[0].tolist()
                qi[k] = d
            qs.append(qi)
        return db, qs

    def test_arrays(self):
        """Per test run: (entries, locations (n, 2) as northing, easting) for evaluate_recall."""
        ents = self.entries("test")
        out = []
        for r in self.runs("test"):
            es = [e for e in ents if e.run == r]
            out.append((es, np.array([[e.northing, e.easting] for e in es]).reshape(-1, 2)))
        return out


def evaluate_recall(descs, locs, pos_radius=25.0, n_top=25, pairs=None):
    """PointNetVLAD evaluation.

    descs[r]: (n_r, D) descriptors of test run r; locs[r]: (n_r, 2) positions.
    For every ordered pair (i, j), i != j, queries of run i with >= 1 entry of
    run j within ``pos_radius`` are matched against run j by L2 distance
    (``pairs``: optional list of (i, j) to restrict the evaluation to).
    Returns recall@1, @5, @10, @1% (in %, averaged over pairs as PointNetVLAD
    does), the recall@N curve, and counts."""
    R = len(descs)
    curves, one_pct, n_q, n_pos, n_pairs, npct = [], [], 0, [], 0, []
    for i in range(R):
        for j in range(R):
            if i == j or len(descs[j]) == 0 or len(descs[i]) == 0:
                continue
            if pairs is not None and (i, j) not in pairs:
                continue
            dq = np.asarray(descs[i], float)
            dd = np.asarray(descs[j], float)
            g = np.hypot(locs[i][:, None, 0] - locs[j][None, :, 0], locs[i][:, None, 1] - locs[j][None, :, 1])
            truth = g <= pos_radius
            has = truth.any(1)
            if not has.any():
                continue
            D = (dq * dq).sum(1)[:, None] + (dd * dd).sum(1)[None, :] - 2 * dq @ dd.T
            order = np.argsort(D, axis=1, kind="stable")[:, :n_top]
            hit = np.take_along_axis(truth, order, axis=1)[has]
            first = np.where(hit.any(1), hit.argmax(1), n_top)
            curve = np.array([(first < k).mean() for k in range(1, n_top + 1)]) * 100
            t = max(int(round(len(dd) / 100.0)), 1)
            curves.append(curve)
            one_pct.append((first < t).mean() * 100)
            npct.append(t)
            n_q += int(has.sum())
            n_pos.append(truth[has].sum(1).mean())
            n_pairs += 1
    if not n_pairs:
        return {"n_pairs": 0}
    c = np.mean(curves, axis=0)
    return {"recall_at_1": round(float(c[0]), 3), "recall_at_5": round(float(c[min(4, n_top - 1)]), 3),
            "recall_at_10": round(float(c[min(9, n_top - 1)]), 3),
            "recall_at_1pct": round(float(np.mean(one_pct)), 3),
            "one_percent_n": int(round(float(np.mean(npct)))),
            "recall_curve": [round(float(v), 3) for v in c],
            "n_pairs": n_pairs, "n_queries": n_q, "mean_positives_per_query": round(float(np.mean(n_pos)), 3)}
