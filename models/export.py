#!/usr/bin/env python3
"""Export a train.py checkpoint to safetensors (MODEL.md names) and convert it.

    python3 models/export.py /tmp/bpt_runs/bin/best.pt -o models/default.safetensors \
        [--bpt models/default.bpt --precision binary] [--convert target/release/bpt-convert]

The safetensors file holds float32 tensors named as in MODEL.md (``k_conv``
is dropped: it is ``q_conv``; ``num_batches_tracked`` is dropped) and, in its
metadata, the configuration (``bpt_config``, JSON) with the geometry options
the converter needs. With ``--bpt`` the file is converted with bpt-convert,
passing those options (``--s1-points ... --s2-k``, ``--fuse-slope``,
``--act-threshold``) and ``--precision``. ``--s2-points N`` exports the same
weights for N second-stage centroids instead of the trained number (the
weights do not depend on it; v7 is v6 exported with ``--s2-points 128``).
``--attn-threshold T`` exports them with the attention map's ``H(A)`` at T
(docs/MODEL-READING.md, item 5): the same weights, another network.

    python3 models/export.py --runtime-recall models/default.bpt --bench /tmp/bench

computes recall@1 / recall@1% of a blob through the Rust runtime
(``bpt-convert describe`` on every test submap, PointNetVLAD protocol of
``pnv_dataset.evaluate_recall``).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys

import torch
from safetensors.torch import save_file

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)

from bpt_torch import (BPT, BPTConfig, _twin, act_shift_of, bake, enable_act_shift,  # noqa: E402
                       enable_v_scale,
                       export_state_dict, has_v_scale, make_flip_equivariant)


def load_trained(path):
    ck = torch.load(path, map_location="cpu")
    cfg = BPTConfig(**ck["cfg"])
    # a checkpoint of an experiment outside MODEL.md (train.py --attn-variant)
    # is built as it was trained; export() refuses it
    m = BPT(cfg, binary=bool(ck["binary"]), attn_variant=ck.get("attn_variant", "shared"))
    flip = any(".parametrizations." in k for k in ck["model"])
    shift = act_shift_of(ck["model"])
    if flip or has_v_scale(ck["model"]) or shift:
        # train.py's last.pt of a --flip-equivariant run (the free parameters)
        # and/or of a --v-scale-lr run (the log-scales, folded by bake)
        # and/or of an --act-shift run (outside MODEL.md: kept, export refuses it)
        if flip:
            make_flip_equivariant(m)
        if has_v_scale(ck["model"]):
            enable_v_scale(m)
        if shift:
            enable_act_shift(m, shift)
        m.load_state_dict(ck["model"])
        m = bake(m)
        if ck.get("hist"):
            ck = dict(ck, recall=ck["hist"][-1])
    else:
        m.load_state_dict(ck["model"])
    return m.eval(), cfg, ck


def has_twin_structure(sd):
    """True if the weights carry bpt_torch.make_flip_equivariant's structure
    (checked exactly on the embedding and the fuse layer)."""
    w1 = sd["conv1.weight"][:, :, 0]
    if not torch.equal(w1[_twin(w1.shape[0])], w1 * torch.tensor([-1.0, -1.0, 1.0])):
        return False
    wf = sd["conv_fuse.0.weight"][:, :, 0]
    return bool(torch.equal(wf[:, _twin(wf.shape[1])], wf))


def export(ckpt, out, bpt=None, precision=None, convert="target/release/bpt-convert",
           s2_points=None, attn_threshold=None):
    model, cfg, ck = load_trained(ckpt)
    if ck.get("attn_variant", "shared") != "shared":
        raise SystemExit(f"{ckpt}: attention variant {ck['attn_variant']!r} is outside MODEL.md; "
                         "the runtime does not compute it, so it is not exported")
    if act_shift_of(model.state_dict()) is not None:
        raise SystemExit(f"{ckpt}: act shifts (train.py --act-shift) are outside MODEL.md; "
                         "the runtime does not compute them, so they are not exported")
    if s2_points:
        # the weights do not depend on the grouping sizes (1x1 convs, attention
        # and max-pool over any number of centroids): the same network, run
        # with another number of stage-2 centroids
        cfg = BPTConfig(**{**cfg.to_dict(), "s2_points": s2_points})
    if attn_threshold is not None:
        cfg = BPTConfig(**{**cfg.to_dict(), "attn_threshold": float(attn_threshold)})
    sd = export_state_dict(model)
    meta = {"bpt_config": json.dumps(cfg.to_dict()), "trained_binary": str(bool(ck["binary"])),
            "train_step": str(ck.get("step")),
            "yaw180_twin_structure": str(has_twin_structure(sd)),
            "recall": json.dumps({k: v for k, v in (ck.get("recall") or {}).items()
                                  if k != "recall_curve"})}
    save_file(sd, out, metadata=meta)
    print(f"wrote {out}: {len(sd)} tensors, {sum(v.numel() for v in sd.values())} values")
    if bpt:
        precision = precision or ("binary" if ck["binary"] else "fp")
        cmd = [convert, "convert", out, "-o", bpt, "--precision", precision] + cfg.convert_args()
        print(" ".join(cmd))
        subprocess.run(cmd, check=True)
    return cfg


def runtime_recall(blob, bench, convert="target/release/bpt-convert", chunk=200):
    from pnv_dataset import PNVDataset, evaluate_recall
    ds = PNVDataset(bench)
    descs, locs = [], []
    for ents, loc in ds.test_arrays():
        paths = [os.path.join(ds.root, e.path) for e in ents]
        got = {}
        for s in range(0, len(paths), chunk):
            out = subprocess.run([convert, "describe", blob] + paths[s:s + chunk] + ["--json"],
                                 check=True, capture_output=True, text=True).stdout
            for line in out.splitlines():
                if line.strip():
                    r = json.loads(line)
                    got[r["cloud"]] = r["descriptor"]
        descs.append([got[p] for p in paths])
        locs.append(loc)
    r = evaluate_recall(descs, locs, 25.0)
    r.pop("recall_curve", None)
    # per driving direction of the run pair (benchmark.json runs[].direction)
    dirs = {x["name"]: x.get("direction") for x in (ds.meta or {}).get("runs", [])}
    rd = [dirs.get(r_) for r_ in ds.runs("test")]
    if all(rd):
        R = len(rd)
        for name, same in (("same_direction", True), ("opposite_direction", False)):
            pairs = [(i, j) for i in range(R) for j in range(R) if i != j and (rd[i] == rd[j]) == same]
            if pairs:
                q = evaluate_recall(descs, locs, 25.0, pairs=pairs)
                r[name] = {k: q[k] for k in ("recall_at_1", "recall_at_1pct", "n_pairs", "n_queries")}
    return r


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("ckpt", nargs="?", help="best.pt / last.pt of train.py (last.pt of a "
                    "--flip-equivariant run is baked: bpt_torch.bake)")
    ap.add_argument("-o", "--out", help="safetensors output")
    ap.add_argument("--runtime-recall", default=None, metavar="BLOB",
                    help="recall of BLOB through bpt-convert on --bench's test split")
    ap.add_argument("--bench", default=None)
    ap.add_argument("--bpt", default=None, help="also convert to this blob")
    ap.add_argument("--precision", choices=("binary", "fp"), default=None,
                    help="blob precision (default: how the checkpoint was trained)")
    ap.add_argument("--convert", default="target/release/bpt-convert")
    ap.add_argument("--s2-points", type=int, default=None,
                    help="export for this many stage-2 centroids instead of the trained number")
    ap.add_argument("--attn-threshold", type=float, default=None,
                    help="export with this threshold of H(A) on the attention map")
    a = ap.parse_args(argv)
    if a.runtime_recall:
        print(json.dumps({"blob": a.runtime_recall, **runtime_recall(a.runtime_recall, a.bench,
                                                                        a.convert)}))
        return 0
    if not a.ckpt or not a.out:
        ap.error("ckpt and -o are required")
    export(a.ckpt, a.out, a.bpt, a.precision, a.convert, a.s2_points, a.attn_threshold)
    return 0


if __name__ == "__main__":
    sys.exit(main())
