#!/usr/bin/env python3
"""Choose a checkpoint on validation towns, through the Rust runtime.

    python3 models/select_snapshots.py RUN/snap --val /tmp/bench_seed7 --val /tmp/bench_seed8 \
        --out /tmp/sel [--from-step 12000] [--convert target/release/bpt-convert] [--watch RUN]

``train.py --snapshots`` keeps every evaluation's checkpoint as
``RUN/snap/step_N.pt``. For each of them (from ``--from-step`` on) this exports
it (``export.py``: safetensors + blob into ``--out``), runs ``bpt-convert eval
BLOB --dataset VAL --json --baseline none`` on every validation benchmark and
prints one line per snapshot with recall@1 and recall@1% per town and their
means; finally the table sorted by mean recall@1 and the best snapshot.
Results are cached in ``--out`` (``step_N.<town>.json``), so a rerun only does
new snapshots. With ``--watch RUN`` it keeps polling until ``RUN/train.log``
says ``done:`` and then does the last snapshots.

The validation towns must not be the test split (``benchmark.py --out DIR``
without ``--seed``): the test split is for reporting only.
"""

from __future__ import annotations

import argparse
import glob
import json
import os
import re
import subprocess
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)


def step_of(path):
    m = re.search(r"step_(\d+)\.pt$", path)
    return int(m.group(1)) if m else -1


def town(val):
    return os.path.basename(os.path.normpath(val))


def evaluate(snap, out, vals, convert):
    """Export snap and evaluate it on every validation town; {town: (r@1, r@1%)}."""
    name = os.path.basename(snap)[:-3]
    res = {}
    blob = os.path.join(out, name + ".bpt")
    for val in vals:
        js = os.path.join(out, f"{name}.{town(val)}.json")
        if not (os.path.exists(js) and os.path.getsize(js) > 0):
            if not os.path.exists(blob):
                with open(os.path.join(out, name + ".export.log"), "w") as log:
                    subprocess.run([sys.executable, os.path.join(HERE, "export.py"), snap,
                                    "-o", os.path.join(out, name + ".safetensors"),
                                    "--bpt", blob, "--convert", convert],
                                   cwd=ROOT, check=True, stdout=log, stderr=subprocess.STDOUT)
            r = subprocess.run([convert, "eval", blob, "--dataset", val, "--json",
                                "--baseline", "none"], cwd=ROOT, check=True,
                               stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
            line = [ln for ln in r.stdout.splitlines() if ln.startswith("{")][-1]
            with open(js, "w") as f:
                f.write(line + "\n")
        with open(js) as f:
            d = json.load(f)
        res[town(val)] = (d["recall_at_1"], d["recall_at_1pct"])
    return res


def fmt(name, res):
    cells = " ".join(f"{t} {r1:6.2f} {r1p:6.2f}" for t, (r1, r1p) in res.items())
    m1 = sum(r[0] for r in res.values()) / len(res)
    m1p = sum(r[1] for r in res.values()) / len(res)
    return f"{name:>12} {cells}  mean@1 {m1:6.2f} mean@1% {m1p:6.2f}", m1, m1p


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("snap", help="directory of step_N.pt snapshots")
    ap.add_argument("--val", action="append", required=True, help="validation benchmark dir")
    ap.add_argument("--out", required=True, help="directory for blobs and cached results")
    ap.add_argument("--from-step", type=int, default=0)
    ap.add_argument("--convert", default=os.path.join(ROOT, "target", "release", "bpt-convert"))
    ap.add_argument("--watch", default=None, metavar="RUN",
                    help="poll until RUN/train.log has 'done:'")
    a = ap.parse_args(argv)
    os.makedirs(a.out, exist_ok=True)
    done = {}
    while True:
        finished = a.watch is None or (
            os.path.exists(os.path.join(a.watch, "train.log"))
            and "done:" in open(os.path.join(a.watch, "train.log")).read())
        snaps = sorted(glob.glob(os.path.join(a.snap, "step_*.pt")), key=step_of)
        for s in snaps:
            if step_of(s) < a.from_step or s in done:
                continue
            t0 = time.time()
            done[s] = evaluate(s, a.out, a.val, a.convert)
            line, _, _ = fmt(os.path.basename(s)[:-3], done[s])
            print(f"{line}  ({time.time() - t0:.0f} s)", flush=True)
        if finished:
            break
        time.sleep(60)
    if not done:
        print("no snapshots", file=sys.stderr)
        return 1
    rows = sorted((fmt(os.path.basename(s)[:-3], r) for s, r in done.items()),
                  key=lambda x: (x[1], x[2]), reverse=True)
    print("sorted by mean recall@1:")
    for line, _, _ in rows:
        print(line)
    print("best:", rows[0][0].split()[0])
    return 0


if __name__ == "__main__":
    sys.exit(main())
