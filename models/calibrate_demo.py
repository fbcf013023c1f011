#!/usr/bin/env python3
"""Choose the loop-closure acceptance ratio of `bpt-convert demo` on the
benchmark's TRAINING split (never on the demo sequence, never on the test split).

    python3 models/calibrate_demo.py --weights models/default.safetensors --data /tmp/bench

The demo accepts the nearest stored descriptor when ``d1 <= ratio * median(d)``
(d: the distances from the query to every eligible stored descriptor). This
script replays that rule on the training split: for every ordered pair of
training runs (i, j), every submap of run i queries the training submaps of
run j twice:

* against all of them: accepted and the nearest within --gt-radius (25 m, the
  demo's default and the PointNetVLAD positive radius) is a true closure,
  accepted and farther is a false one;
* against those farther than --novel-radius (50 m, the training negative
  radius; submaps are 40 m wide) from it, a place the database has not seen:
  any acceptance is a false closure.

It prints precision and recall for a range of ratios and the largest ratio
whose precision is at least --precision (default 0.90). Descriptors are the
PyTorch eval-mode outputs, which equal the runtime's to ~1e-6 (test_parity.py).
The demo's default is that ratio for the shipped model, one literal:
``DEMO_RATIO`` in ``bpt-convert/src/demo.rs`` (the firmware's ``run.sh`` reads
it there for ``placedb-m4``).

With --yaw-views 0,10,-10 the descriptor is the mean over the cloud turned
about z by each angle, as `bpt-convert demo --yaw-views` computes it (outside
MODEL.md), so the ratio for a demo with views is chosen the same way.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

import numpy as np
import torch

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)

from bpt_torch import load_exported  # noqa: E402
from pnv_dataset import PNVDataset  # noqa: E402
from attn_probe import describe_views  # noqa: E402


def descriptors(weights, data, threads, views=None):
    torch.set_num_threads(threads)
    model = load_exported(weights)
    binary = model.binary
    ds = PNVDataset(data)
    ents = ds.entries("train")
    out = []
    with torch.no_grad():
        for s in range(0, len(ents), 32):
            x = torch.from_numpy(np.stack([ds.load_submap(e.path) for e in ents[s:s + 32]]))
            out.append(describe_views(model, x, views).numpy())
    return ents, np.concatenate(out), binary


def replay(ents, d, gt_radius, novel_radius):
    """(ratio, correct, novel) per trial: novel trials have no true match."""
    runs = sorted({e.run for e in ents})
    by = {r: np.array([k for k, e in enumerate(ents) if e.run == r]) for r in runs}
    xy = np.array([[e.easting, e.northing] for e in ents])
    trials = []
    for i in runs:
        for j in runs:
            if i == j:
                continue
            q, db = by[i], by[j]
            D = np.sqrt(np.maximum(((d[q][:, None, :] - d[db][None, :, :]) ** 2).sum(-1), 0))
            G = np.hypot(*(xy[q][:, None, :] - xy[db][None, :, :]).transpose(2, 0, 1))
            for a in range(len(q)):
                k = int(np.argmin(D[a]))
                if (G[a] <= gt_radius).any():
                    trials.append((D[a, k] / np.median(D[a]), bool(G[a, k] <= gt_radius), False))
                far = G[a] > novel_radius
                if far.sum() > 1:
                    dn = D[a][far]
                    trials.append((dn.min() / np.median(dn), False, True))
    return np.array(trials, dtype=float)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--weights", required=True, help="safetensors written by export.py")
    ap.add_argument("--data", required=True, help="benchmark folder (models/benchmark.py --out)")
    ap.add_argument("--gt-radius", type=float, default=25.0)
    ap.add_argument("--novel-radius", type=float, default=50.0)
    ap.add_argument("--precision", type=float, default=0.90)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--yaw-views", default=None,
                    help="comma-separated yaw angles in degrees: the descriptor is the mean "
                         "over them, as `bpt-convert demo --yaw-views` (default: one view)")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)
    views = [float(v) for v in a.yaw_views.split(",")] if a.yaw_views else None
    ents, d, binary = descriptors(a.weights, a.data, a.threads, views)
    t = replay(ents, d, a.gt_radius, a.novel_radius)
    ratio, correct, novel = t[:, 0], t[:, 1] > 0, t[:, 2] > 0
    n_rev = int((~novel).sum())
    rows, best = [], None
    for r in np.round(np.arange(0.30, 1.001, 0.025), 3):
        acc = ratio <= r
        tp = int((acc & correct).sum())
        fp = int((acc & ~correct).sum())
        prec = tp / (tp + fp) if tp + fp else 1.0
        rec = tp / n_rev if n_rev else 0.0
        rows.append({"ratio": float(r), "precision": round(prec, 4), "recall": round(rec, 4),
                     "true": tp, "false": fp})
        if tp and prec >= a.precision:
            best = rows[-1]
    res = {"weights": a.weights, "binary": binary, "yaw_views_deg": views, "trials_revisit": n_rev,
           "trials_novel": int(novel.sum()), "target_precision": a.precision,
           "chosen": best, "sweep": rows}
    if a.json:
        print(json.dumps(res))
    else:
        print(f"{a.weights}: {n_rev} revisit and {int(novel.sum())} novel-place queries "
              f"(training split, run pairs)"
              + (f"; mean over yaw views {a.yaw_views}" if views else ""))
        print(" ratio  precision  recall")
        for r in rows:
            print(f" {r['ratio']:.3f}  {100 * r['precision']:8.2f}  {100 * r['recall']:6.2f}")
        print(f"largest ratio with precision >= {a.precision}: "
              f"{best['ratio'] if best else 'none'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
