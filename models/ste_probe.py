#!/usr/bin/env python3
"""How much of each binarizer's input the straight-through gradient reaches.

    python3 models/ste_probe.py MODEL.safetensors|RUN/last.pt [...] --data /tmp/bench_seed7 [--n 8] [--act-clip-beta K]

(For a train.py --act-shift run it prints the shifts' size first.)

In eval mode on ``--n`` submaps of the benchmark's test split, for every
binarized activation of the transformer (in the order the network computes
them), prints ``mean |x|`` and the share of the input inside the STE's clip
range, where training passes a gradient (models/bpt_torch.py):

* ``sign``: ``|x| <= 1``, or ``max(1, K mean |x|)`` with ``--act-clip-beta K``
  (train.py's option of the same name);
* ``H(x >= t)``: ``0 <= x <= 1``; for ``H`` also the share of ones.

It also prints the share of *constant channels*: channels (the last axis) whose
binarized value is the same in more than 99 % of their entries over the
submaps and tokens, so a binary layer reading them gets no information from
them (not for the attention map, whose last axis is tokens). In v8 the
``trans_conv`` input ``sign(x - R)`` has 15-52 % constant channels in
sa1-sa4: ``x >= 0`` and ``R`` is small, so the sign is a presence bit
(models/train_logs/lever.prereg.txt).

For every sign input it prints the *knife-edge* shares too: entries with
``|x| < 1e-3`` and entries exactly 0, whose bit (``sign(0) = +1``) the
smallest change flips. In v8's ``trans_conv`` inputs ``x - R`` 4.3 / 10.0 /
6.6 / 12.6 % of the entries are exactly 0 in sa1-sa4 (``x = 0`` and ``R =
0``), so any positive shift of the threshold turns them to -1
(models/train_logs/shift.prereg.txt); where ``x = 0`` and ``R != 0`` the bit
is ``-sign(R)``, with ``|R| = beta_A beta_V`` about 1e-3 in sa1.

Why (models/train_logs/aclip.prereg.txt): ``sign(x)`` does not depend on x's
scale, the plain clip of 1 does, so a layer whose output grows (v8's later
``v_conv``) passes its gradient to fewer and fewer of its outputs.
"""

from __future__ import annotations

import argparse
import os
import sys

import torch

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)

import bpt_torch  # noqa: E402
from attn_probe import load, test_submaps  # noqa: E402
from pnv_dataset import PNVDataset  # noqa: E402


def labels(n_sa):
    """The binarized activations of one forward pass, in the order computed."""
    out = ["pt_last.conv1 in (H)", "pt_last.conv2 in (H)"]
    for i in range(1, n_sa + 1):
        out += [f"sa{i}.q_conv in (H)", f"sa{i} Q (sign)", f"sa{i}.v_conv in (H)",
                f"sa{i} A (H)", f"sa{i} V (sign)", f"sa{i}.trans_conv in x-R (sign)"]
    return out + ["conv_fuse in Z (H)"]


KNIFE_EDGE = 1e-3


def knife_edge(v, eps=KNIFE_EDGE):
    """Share of the entries of v with |v| < eps."""
    return float((v.abs() < eps).float().mean())


def constant_channels(bits, share=0.99):
    """Share of the channels (last axis) of a boolean tensor that take one
    value in more than ``share`` of their entries."""
    p = bits.reshape(-1, bits.shape[-1]).float().mean(0)
    return float(((p > share) | (p < 1 - share)).float().mean())


@torch.no_grad()
def clip_shares(model, x, k=0.0):
    """One dict per binarized activation: kind, mean |x|, share in the clip
    (with the activation clip max(1, k mean|x|) for sign), share of ones (H)."""
    rec = []
    sign0, step0 = bpt_torch.bin_sign, bpt_torch.bin_step

    def sign(v, clip=1.0):
        a = v.detach().abs()
        m = float(a.mean())
        c = bpt_torch.act_clip(m, k)
        rec.append({"kind": "sign", "mean_abs": m, "in_clip": float((a <= c).float().mean()),
                    "const": constant_channels(v.detach() >= 0), "edge": knife_edge(a),
                    "zero": float((a == 0).float().mean())})
        return sign0(v, clip)

    def step(v, t, lo=0.0, hi=1.0):
        d = v.detach()
        rec.append({"kind": "H", "mean_abs": float(d.abs().mean()),
                    "in_clip": float(((d >= lo) & (d <= hi)).float().mean()),
                    "ones": float((d >= t).float().mean()),
                    "const": constant_channels(d >= t)})
        return step0(v, t, lo, hi)

    bpt_torch.bin_sign, bpt_torch.bin_step = sign, step
    try:
        model.eval()(x)
    finally:
        bpt_torch.bin_sign, bpt_torch.bin_step = sign0, step0
    return rec


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("models", nargs="+")
    ap.add_argument("--data", required=True, help="a benchmark directory (its test split)")
    ap.add_argument("--n", type=int, default=8, help="submaps, evenly spaced")
    ap.add_argument("--act-clip-beta", type=float, default=0.0)
    ap.add_argument("--threads", type=int, default=1)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    x = test_submaps(PNVDataset(a.data), a.n)
    for path in a.models:
        m = load(path)
        if not m.binary:
            print(f"{path}: not a binary model")
            continue
        rec = clip_shares(m, x, a.act_clip_beta)
        print(f"{path} ({a.n} submaps of {a.data}, activation clip "
              f"{'max(1, %g mean|x|)' % a.act_clip_beta if a.act_clip_beta > 0 else '1'}):")
        where = bpt_torch.act_shift_of(m.state_dict())
        if where is not None:  # train.py --act-shift (outside MODEL.md): the shifts' size
            for conv in bpt_torch.act_shift_layers(m, where):
                name = next(n for n, mod in m.named_modules() if mod is conv)
                sh = getattr(conv, bpt_torch.ACT_SHIFT_KEY).detach().abs()
                print(f"  shift on {name + ' in':26s} mean|m| {float(sh.mean()):.4f}, "
                      f"max|m| {float(sh.max()):.4f}")
        for name, r in zip(labels(m.cfg.n_sa), rec):
            ones = f", ones {100 * r['ones']:.1f} %" if "ones" in r else ""
            const = "" if " A (H)" in name else f", constant channels {100 * r['const']:.1f} %"
            edge = (f", |x| < {KNIFE_EDGE:g} in {100 * r['edge']:.1f} %, x = 0 in {100 * r['zero']:.1f} %"
                    if "edge" in r else "")
            print(f"  {name:32s} mean|x| {r['mean_abs']:.3f}, gradient reaches "
                  f"{100 * r['in_clip']:.1f} %{ones}{const}{edge}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
