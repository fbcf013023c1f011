#!/usr/bin/env python3
"""A training-only dataset of several generated towns.

    python3 models/combine_towns.py --out /tmp/bench_multi --main /tmp/bench \\
        --extra /tmp/bench_seed21 /tmp/bench_seed22

OUT holds the main town's runs as generated (its train and test split, as
symlinks) and every submap of each extra town (`benchmark.py --out DIR --seed
N`) as training data only: run names prefixed `xK-`, northing moved by K x
10 km so that no two towns share positives or come within a negative radius
of each other, the submaps themselves symlinked. `train.py --data OUT` then
trains on all towns and evaluates on the main town's test split only.

Never pass the validation (seed 7) or unseen (seed 11) towns as extras.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from pnv_dataset import LOCATIONS_CSV, SUBMAP_DIR, PNVDataset  # noqa: E402

OFFSET_M = 10000.0


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[1])
    ap.add_argument("--out", required=True)
    ap.add_argument("--main", required=True, help="the town whose split is kept")
    ap.add_argument("--extra", nargs="+", required=True, help="towns used only for training")
    a = ap.parse_args(argv)
    os.makedirs(a.out, exist_ok=True)
    meta = json.load(open(os.path.join(a.main, "benchmark.json")))
    for r in meta["runs"]:
        d = os.path.join(a.out, r["name"])
        if not os.path.lexists(d):
            os.symlink(os.path.abspath(os.path.join(a.main, r["name"])), d)
    for k, ex in enumerate(a.extra, 1):
        town = PNVDataset(ex)
        for run in town.runs():
            name = f"x{k}-{run}"
            d = os.path.join(a.out, name)
            os.makedirs(d, exist_ok=True)
            sub = os.path.join(d, SUBMAP_DIR)
            if not os.path.lexists(sub):
                os.symlink(os.path.abspath(os.path.join(ex, run, SUBMAP_DIR)), sub)
            loc = town.locations(run)
            with open(os.path.join(d, LOCATIONS_CSV), "w") as f:
                f.write("timestamp,northing,easting\n")
                for t, n, e in zip(loc["timestamp"], loc["northing"], loc["easting"]):
                    f.write(f"{int(t)},{float(n) + OFFSET_M * k!r},{float(e)!r}\n")
            meta["runs"].append({"name": name, "train": True, "test": False,
                                 "train_timestamps": [int(t) for t in loc["timestamp"]]})
    meta["train_runs"] = [r["name"] for r in meta["runs"] if r.get("train", True)]
    meta["combined_from"] = {"main": os.path.abspath(a.main),
                             "extra": [os.path.abspath(x) for x in a.extra], "offset_m": OFFSET_M}
    with open(os.path.join(a.out, "benchmark.json"), "w") as f:
        json.dump(meta, f)
    print(f"{len(meta['runs'])} runs in {a.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
