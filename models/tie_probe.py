#!/usr/bin/env python3
"""Is a parity failure a float-rounding knife-edge? Perturb the input clouds
by float-rounding-sized noise and see whether PyTorch's own descriptor jumps
to the runtime's.

    python3 models/tie_probe.py CKPT.pt BLOB.bpt CLOUD.bin [CLOUD.bin ...] \
        [--eps 1e-7 1e-6] [--trials 6] [--convert BPT_CONVERT]

For each cloud and each eps it prints the relative L2 change of PyTorch's
eval-mode descriptor of ``cloud * (1 + eps N(0, 1))`` against the
unperturbed one, and its relative L2 distance to the runtime's descriptor
(``bpt-convert describe BLOB``) of the unperturbed cloud. A cloud whose
PyTorch descriptor flips between two states under eps = 1e-7, one of them
the runtime's, sits on a tie of some discrete decision (a binary bit, an
FPS or kNN pick): the two implementations round differently and both
answers are float-rounding-correct. A cloud that does not move but stays
far from the runtime would be a real disagreement.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys

import numpy as np
import torch

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)

from export import load_trained  # noqa: E402
from test_parity import find_convert, load_points  # noqa: E402


def rel(a, b):
    return float((a - b).norm() / b.norm())


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("ckpt")
    ap.add_argument("blob")
    ap.add_argument("clouds", nargs="+")
    ap.add_argument("--eps", type=float, nargs="+", default=[1e-7, 1e-6])
    ap.add_argument("--trials", type=int, default=6)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--convert", default=None, help="default: as test_parity.py")
    a = ap.parse_args(argv)

    model, _, _ = load_trained(a.ckpt)
    x = torch.from_numpy(np.stack([load_points(p) for p in a.clouds]))
    out = subprocess.run([find_convert(a.convert), "describe", a.blob] + a.clouds + ["--json"],
                         check=True, capture_output=True, text=True).stdout
    by_cloud = {r["cloud"]: r["descriptor"] for r in map(json.loads, filter(str.strip, out.splitlines()))}
    rt = torch.tensor([by_cloud[p] for p in a.clouds])
    gen = torch.Generator().manual_seed(a.seed)
    with torch.no_grad():
        d0 = model(x)
        for i, p in enumerate(a.clouds):
            print(f"{p}: unperturbed, runtime vs PyTorch {rel(rt[i], d0[i]):.1e}")
        for eps in a.eps:
            runs = [model(x * (1 + eps * torch.randn(x.shape, generator=gen)))
                    for _ in range(a.trials)]
            for i, p in enumerate(a.clouds):
                moved = " ".join(f"{rel(d[i], d0[i]):.1e}" for d in runs)
                to_rt = " ".join(f"{rel(d[i], rt[i]):.1e}" for d in runs)
                print(f"eps {eps:.0e} {os.path.basename(p)}: vs unperturbed {moved} | vs runtime {to_rt}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
