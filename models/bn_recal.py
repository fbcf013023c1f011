#!/usr/bin/env python3
"""Recompute a checkpoint's BatchNorm statistics on training data.

    python3 models/bn_recal.py RUN/snap/step_N.pt --data /tmp/bench_multi [--eval-data /tmp/bench_seed7] \
        --out DIR/step_N.pt [--cache-dir DIR] [--n 2048] [--batch 32] [--seed 0] [--rot-aug flip] [--rot-jitter-deg 20]

For an average of checkpoints (``soup.py``) the averaged BN statistics were
measured on the ingredients' weights, not on the averaged ones. This resets
every BN's running mean and variance and recomputes them as the plain
average over batches of training submaps (``--n`` drawn with ``--seed``,
rotated as in training by ``train.yaw_augment``), with the network in train
mode and without gradients (stochastic weight averaging's "bn_update"). For a
``--flip-equivariant`` checkpoint the twin channels' statistics are then
averaged, as an evaluation in train.py does. Only BN's running statistics
change; the result is written in the snapshot form that ``export.py`` and
``select_snapshots.py`` read. ``--eval-data`` only makes the geometry cache
the same as the training run's (its test split is not used).
"""

from __future__ import annotations

import argparse
import os

import numpy as np
import torch
from torch import nn

from bpt_torch import BPT, BPTConfig, make_flip_equivariant, symmetrize_bn_stats
import train


@torch.no_grad()
def recalibrate(model, batches, flip_equivariant):
    """Reset every BN's running statistics and recompute them over ``batches``
    (an iterable of ``(x, geo)``) as their plain average; ``model`` is left in
    eval mode with its BN momenta as they were."""
    bns = [m for m in model.modules() if isinstance(m, nn.modules.batchnorm._BatchNorm)]
    momenta = [m.momentum for m in bns]
    for m in bns:
        m.reset_running_stats()
    model.train()
    n = 0
    for x, geo in batches:
        # momentum 1 / (k + 1) at batch k: the running statistics are the
        # plain average of the batches' (what momentum None does in nn.BatchNorm;
        # bpt_torch calls F.batch_norm with the momentum itself)
        for m in bns:
            m.momentum = 1.0 / (n + 1)
        model(x, geo)
        n += 1
    for m, mo in zip(bns, momenta):
        m.momentum = mo
    if n == 0:
        raise ValueError("no batches to recompute the BN statistics on")
    if flip_equivariant:
        symmetrize_bn_stats(model)
    model.eval()
    return n


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("checkpoint")
    ap.add_argument("--data", required=True, help="the training benchmark (its training split is used)")
    ap.add_argument("--eval-data", default=None)
    ap.add_argument("--out", required=True)
    ap.add_argument("--n", type=int, default=2048)
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--rot-aug", choices=["none", "flip", "full"], default="flip")
    ap.add_argument("--rot-jitter-deg", type=float, default=20.0)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--cache-dir", default=None,
                    help="where train.py's geometry cache is (default: the parent of --out's directory)")
    a = ap.parse_args(argv)
    torch.set_num_threads(a.threads)
    ck = torch.load(a.checkpoint, map_location="cpu", weights_only=False)
    cfg = BPTConfig(**ck["cfg"])
    model = BPT(cfg, binary=bool(ck["binary"]), attn_variant=ck.get("attn_variant", "shared"))
    flip = any(".parametrizations." in k for k in ck["model"])
    if flip:
        make_flip_equivariant(model)
    model.load_state_dict(ck["model"])
    cache_dir = a.cache_dir or os.path.dirname(os.path.dirname(os.path.abspath(a.out)))
    data = train.Data(a.data, cfg, cache_dir, None, a.eval_data)
    rng = np.random.default_rng(a.seed)
    idx = rng.choice(data.n_train, size=min(a.n, data.n_train), replace=False)

    def batches():
        for s in range(0, len(idx), a.batch):
            x, geo = data.batch([int(i) for i in idx[s:s + a.batch]])
            yield train.yaw_augment(x, rng, a.rot_aug, a.rot_jitter_deg), geo

    n = recalibrate(model, batches(), flip)
    out = dict(ck, model=model.state_dict(), bn_recal={"n": len(idx), "batches": n, "seed": a.seed,
                                                       "from": a.checkpoint})
    out.pop("opt", None)
    os.makedirs(os.path.dirname(os.path.abspath(a.out)), exist_ok=True)
    torch.save(out, a.out)
    print(f"{a.out}: BN statistics recomputed over {len(idx)} submaps in {n} batches")


if __name__ == "__main__":
    main()
