#!/usr/bin/env python3
"""Is a parity miss a knife-edge cloud? A diagnostic for test_parity.py's failures.

    python3 models/knife_edge.py ST BLOB CLOUD.bin [CLOUD.bin ...] [--draws 32] [--noise 1e-7]

For each cloud (a benchmark ``.bin``), the binary model's descriptor in
PyTorch eval mode (``ST``) and through the runtime (``bpt-convert describe
BLOB``), and PyTorch's descriptor of the cloud with every coordinate
multiplied by ``1 + noise N(0, 1)`` (``--draws`` times; 1e-7 is float32
rounding size). Prints how far the runtime is from PyTorch, how far
PyTorch's own descriptor moves under that noise, and how close the runtime
comes to one of the noisy descriptors. If PyTorch moves by about as much as
the runtime differs, and the runtime equals one noisy descriptor to float
rounding, the miss is a value within rounding of a binarizer's threshold
taking the other bit, not a runtime error.

Each line ends with the verdict of docs/SHIPPING.md's parity-ke rule (for
runs registered from mine1 on): ``ok`` within ``--tol`` (1e-3) of
PyTorch, ``knife-edge`` beyond it but within ``--excuse`` (1e-5) of one
noisy PyTorch descriptor, ``MISS`` otherwise. Runs registered before mine1
count every descriptor beyond 1e-3 as a miss; for them this only explains.
The exit status is 1 if any cloud is a MISS.
"""

from __future__ import annotations

import argparse
import os
import sys

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))


def verdict(err, nearest, tol=1e-3, excuse=1e-5):
    """parity-ke for one cloud: ``err`` is the runtime's relative L2 to
    PyTorch, ``nearest`` to the nearest PyTorch descriptor of a noisy copy."""
    if err <= tol:
        return "ok"
    return "knife-edge" if nearest <= excuse else "MISS"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("safetensors")
    ap.add_argument("blob")
    ap.add_argument("clouds", nargs="+")
    ap.add_argument("--draws", type=int, default=32)  # parity-ke (docs/SHIPPING.md) asks for 32
    ap.add_argument("--noise", type=float, default=1e-7)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--tol", type=float, default=1e-3, help="parity tolerance (relative L2)")
    ap.add_argument("--excuse", type=float, default=1e-5,
                    help="a miss is knife-edge if the runtime is this close to a noisy PyTorch descriptor")
    a = ap.parse_args(argv)
    import torch
    sys.path.insert(0, HERE)
    from bpt_torch import load_exported
    from test_parity import find_convert, load_points, rel_l2 as rel, runtime_descriptors

    torch.set_num_threads(1)
    model = load_exported(a.safetensors, True)
    rust = runtime_descriptors(find_convert(), a.blob, a.clouds)
    rng = np.random.default_rng(a.seed)
    misses = 0
    for c in a.clouds:
        x = load_points(c)
        with torch.no_grad():
            d = model(torch.from_numpy(x)[None])[0].double().numpy()
            moves, near = [], []
            for _ in range(a.draws):
                xp = (x * (1 + a.noise * rng.standard_normal(x.shape))).astype(np.float32)
                dp = model(torch.from_numpy(xp)[None])[0].double().numpy()
                moves.append(rel(dp, d))
                near.append(rel(rust[c], dp))
        v = verdict(rel(rust[c], d), min(near), a.tol, a.excuse)
        misses += v == "MISS"
        print(f"{c}: runtime vs PyTorch {rel(rust[c], d):.2e}; PyTorch under {a.noise:g} input noise "
              f"moves up to {max(moves):.2e} ({sum(m > a.tol for m in moves)} of {a.draws} draws beyond "
              f"{a.tol:g}); runtime to the nearest noisy PyTorch descriptor {min(near):.2e}: {v}")
    return 1 if misses else 0


if __name__ == "__main__":
    sys.exit(main())
