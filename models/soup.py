#!/usr/bin/env python3
"""A uniform average of checkpoints of one network (a "model soup").

    python3 models/soup.py RUN1/snap/step_N.pt RUN2/snap_ema/step_M.pt ... --out DIR/step_0.pt

Every float tensor of the checkpoints' ``model`` state dicts (latent weights,
BN parameters and statistics; for a ``--flip-equivariant`` run its free
parameters) is replaced by the mean over the checkpoints; integer tensors
(BN's batch counters) are taken from the first. The checkpoints must have
the same configuration, precision and tensor names. The result is written in
the form of a snapshot (``model``, ``cfg``, ``binary``, ``attn_variant``,
``step``), so that ``export.py`` and ``select_snapshots.py`` read it like any
other; the exported network is still MODEL.md's (``sign`` of the averaged
latent weights). This is training-side only and changes nothing the runtime
computes.
"""

from __future__ import annotations

import argparse
import os

import torch


def soup(checkpoints):
    """The averaged checkpoint of a list of loaded checkpoints."""
    if not checkpoints:
        raise ValueError("soup of no checkpoints")
    first = checkpoints[0]
    for c in checkpoints[1:]:
        for k in ("cfg", "binary"):
            if c[k] != first[k]:
                raise ValueError(f"checkpoints differ in {k}")
        if c.get("attn_variant", "shared") != first.get("attn_variant", "shared"):
            raise ValueError("checkpoints differ in attn_variant")
        if set(c["model"]) != set(first["model"]):
            raise ValueError("checkpoints differ in their tensor names")
    out = {}
    for k, v in first["model"].items():
        if v.is_floating_point():
            acc = torch.zeros_like(v, dtype=torch.float64)
            for c in checkpoints:
                acc += c["model"][k].to(torch.float64)
            out[k] = (acc / len(checkpoints)).to(v.dtype)
        else:
            out[k] = v.clone()
    return {"model": out, "cfg": first["cfg"], "binary": first["binary"],
            "attn_variant": first.get("attn_variant", "shared"), "step": 0}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("checkpoints", nargs="+", help="snapshots (step_N.pt, best.pt, ema.pt)")
    ap.add_argument("--out", required=True, help="the averaged checkpoint (.pt)")
    a = ap.parse_args(argv)
    cks = [torch.load(p, map_location="cpu", weights_only=False) for p in a.checkpoints]
    s = soup(cks)
    s["soup_of"] = list(a.checkpoints)
    os.makedirs(os.path.dirname(os.path.abspath(a.out)), exist_ok=True)
    torch.save(s, a.out)
    print(f"{a.out}: mean of {len(cks)} checkpoints, {len(s['model'])} tensors")


if __name__ == "__main__":
    main()
