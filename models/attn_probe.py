#!/usr/bin/env python3
"""What the offset attention of a trained BPT does on real inputs: how much of
each token's attention output R comes from *other* tokens.

    python3 models/attn_probe.py MODEL.safetensors|RUN/last.pt [...] --data /tmp/bench_seed7 [--n 16]

For every SA block, on ``--n`` submaps of the benchmark's test split, in eval
mode (MODEL.md's computation, as bpt_torch does it):

* binary model: ``R[j] = sum_i V_b[i] A_b[i][j]`` with ``A_b = beta_A H(A >=
  t)``. Printed: the share of columns j with any ``H(A[i][j]) = 1``, split into
  i = j (the token itself) and i != j (another token); the share of rows whose
  best *other* token is tied with a second one; the number of distinct
  integer energies ``sum_c sign(Q_i c) sign(Q_j c)``; and ``beta_Q^2``.
* FP model: ``R[j] = sum_i V[i] A[i][j]`` with the column-normalised ``A``.
  Printed: the mean over columns of ``A[j][j]`` (the token's own weight) and
  of ``1 - A[j][j]`` (the weight of the other tokens), and the share of columns
  whose largest entry is another token.

With ``--recall``, the test split's recall@1 (PyTorch eval mode, the
PointNetVLAD protocol of pnv_dataset.evaluate_recall) as trained and with the
attention's mixing removed: ``self`` keeps only ``A[j][j]`` (each token's own
entry of the map, what the binary model's attention keeps in practice),
``off`` sets ``R = 0``.

Why it matters (docs/MODEL-READING.md, "What the binary attention computes"):
with ``K = Q`` every binary query has the same norm, so ``Q_i . Q_i = c_qk``
is the largest energy of row i; at ``t = 0.5`` a column admits at most one
token (a column sums to 1), and the probe shows which one it is.
"""

from __future__ import annotations

import argparse
import math
import os
import sys

import numpy as np
import torch

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)

from bpt_torch import load_exported  # noqa: E402
from export import load_trained  # noqa: E402
from pnv_dataset import PNVDataset, evaluate_recall  # noqa: E402
import bpt_torch  # noqa: E402


def load(path):
    if path.endswith(".safetensors"):
        return load_exported(path).eval()
    return load_trained(path)[0]


def as_variant(m, variant):
    """The same tensors in a BPT computing attention variant ``variant``
    (bpt_torch.ATTN_VARIANTS; ValueError where the variant is not for this
    precision): the "start" of a run with train.py --attn-variant, before any
    training step (MODEL_CARD, "After v8: where the gap lives")."""
    out = bpt_torch.BPT(m.cfg, binary=m.binary, attn_variant=variant)
    out.load_state_dict(m.state_dict())
    return out.eval()


@torch.no_grad()
def scale_v(m, factor):
    """m with every SA block's v_conv weight and bias multiplied by factor (in
    place): V scaled, the signs of its latent weight unchanged, which is what
    train.py --v-scale-lr's log-scale exports as (bpt_torch.enable_v_scale)."""
    for i in range(1, m.cfg.n_sa + 1):
        v = getattr(m.pt_last, f"sa{i}").v_conv
        v.weight.mul_(factor)
        v.bias.mul_(factor)
    return m


@torch.no_grad()
def zero_shifts(m):
    """m (a train.py --act-shift model) with every act shift set to 0 (in
    place): the rest of its training without the shifts
    (models/train_logs/shift.prereg.txt); ValueError if m has none."""
    where = bpt_torch.act_shift_of(m.state_dict())
    if where is None:
        raise ValueError("the model has no act shifts")
    for conv in bpt_torch.act_shift_layers(m, where):
        getattr(conv, bpt_torch.ACT_SHIFT_KEY).zero_()
    return m


def test_submaps(ds, n):
    """n submaps of ds's test split, evenly spaced, as one (n, N, 3) tensor."""
    ents = ds.entries("test")
    pick = np.linspace(0, len(ents) - 1, n).astype(int)
    return torch.from_numpy(np.stack([ds.load_submap(ents[i].path) for i in pick]))


@torch.no_grad()
def probe(model, x):
    """One dict of figures (percent) per SA block."""
    cfg = model.cfg
    rows = []
    for sa, xi in bpt_torch.sa_inputs(model, x):
        q, e, _, _, a = sa.attention(xi, model.binary, cfg.act_threshold)
        n = a.shape[1]
        eye = torch.eye(n, dtype=torch.bool)
        if model.binary:
            ip = torch.matmul(q, q.transpose(1, 2))  # integer energies, c_qk on the diagonal
            h = a >= cfg.attention_threshold
            off = ip.masked_fill(eye, float("-inf"))
            best = off.max(dim=-1, keepdim=True).values
            row = {
                "columns with a token": 100 * float(h.any(dim=1).float().mean()),
                "  the token itself": 100 * float(h[:, eye].float().mean()),
                "  another token": 100 * float((h & ~eye).any(dim=1).float().mean()),
            }
            if sa.variant == "shared":  # the energy figures assume K = Q (MODEL.md)
                row.update({
                    "rows with a tied best other token": 100 * float(
                        ((off == best).sum(dim=-1) > 1).float().mean()),
                    "distinct integer energies": float(torch.unique(ip).numel()),
                    "beta_Q^2": float((e[:, 0, 0] / cfg.c_qk).mean()),
                })
            rows.append(row)
        else:
            own = a[:, eye]
            rows.append({
                "own weight A[j][j]": 100 * float(own.mean()),
                "other tokens' weight": 100 * float((1 - own).mean()),
                "columns led by another token": 100 * float(
                    (a.argmax(dim=1) != torch.arange(n)).float().mean()),
            })
    return rows


class Ablate:
    """Context: every SA block's attention map kept on its diagonal only
    (``self``) or zeroed (``off``, R = 0); ``trained`` changes nothing. For a
    binary model it acts on H(A), for an FP model on A."""

    def __init__(self, mode, binary):
        if mode not in ("trained", "self", "off"):
            raise ValueError(f"ablation {mode!r}")
        self.mode, self.binary = mode, binary
        self.saved = bpt_torch.attention_step, bpt_torch.fp_mixing

    def _masked(self, a):
        return a * torch.eye(a.shape[-1], dtype=a.dtype) if self.mode == "self" else a * 0

    def __enter__(self):
        if self.mode != "trained" and self.binary:
            step0 = self.saved[0]
            bpt_torch.attention_step = lambda s, col, a, thr: self._masked(step0(s, col, a, thr))
        elif self.mode != "trained":
            bpt_torch.fp_mixing = self._masked
        return self

    def __exit__(self, *exc):
        bpt_torch.attention_step, bpt_torch.fp_mixing = self.saved
        return False


def yaw_rotate(x, deg):
    """Clouds ``x`` (..., N, 3) rotated by ``deg`` degrees about z."""
    t = math.radians(deg)
    c, s = math.cos(t), math.sin(t)
    rot = torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], dtype=x.dtype)
    return x @ rot.T


@torch.no_grad()
def describe_views(model, x, views=None):
    """Descriptors of clouds ``x``; with ``views`` (yaw angles in degrees),
    the mean of the descriptors of ``x`` rotated by each angle (outside
    MODEL.md: a probe of how much of the descriptor depends on the view)."""
    if not views:
        return model(x)
    return torch.stack([model(yaw_rotate(x, d)) for d in views]).mean(0)


@torch.no_grad()
def recall(model, ds, mode="trained", views=None):
    """Test-split recall figures of ``ds`` (PyTorch eval mode, the dict of
    pnv_dataset.evaluate_recall) under Ablate(mode), with each descriptor
    from describe_views(model, x, views)."""
    ents = ds.entries("test")
    descs, locs = [], []
    with Ablate(mode, model.binary):
        for r in ds.runs("test"):
            sel = [e for e in ents if e.run == r]
            out = []
            for s in range(0, len(sel), 32):
                x = torch.from_numpy(np.stack([ds.load_submap(e.path) for e in sel[s:s + 32]]))
                out.append(describe_views(model, x, views).numpy())
            descs.append(np.concatenate(out))
            locs.append(np.array([[e.northing, e.easting] for e in sel]))
    return evaluate_recall(descs, locs, 25.0)


def recall_at_1(model, ds, mode):
    """Test-split recall@1 of ``ds`` (PyTorch eval mode) under Ablate(mode)."""
    return recall(model, ds, mode)["recall_at_1"]


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("models", nargs="+")
    ap.add_argument("--data", required=True, help="a benchmark directory (its test split)")
    ap.add_argument("--n", type=int, default=16, help="submaps, evenly spaced")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--attn-threshold", type=float, default=None,
                    help="binary models: probe H(A >= T) instead of the model's threshold")
    ap.add_argument("--recall", action="store_true",
                    help="also recall@1 on the test split: as trained, self-only, off")
    ap.add_argument("--modes", default="trained,self,off",
                    help="with --recall: which of trained, self, off (comma-separated)")
    ap.add_argument("--as-variant", choices=bpt_torch.ATTN_VARIANTS, default=None,
                    help="probe each model's tensors computed as this attention variant, "
                         "untrained (the zero-shot start of a train.py --attn-variant run)")
    ap.add_argument("--scale-v", type=float, default=None,
                    help="probe each model with every v_conv's weight and bias times this "
                         "factor, untrained (models/train_logs/lever.prereg.txt)")
    ap.add_argument("--zero-shifts", action="store_true",
                    help="probe each train.py --act-shift model with its shifts set to 0 "
                         "(models/train_logs/shift.prereg.txt)")
    ap.add_argument("--yaw-views", default=None,
                    help="with --recall: also recall@1 and @1%% (trained) with each descriptor "
                         "the mean over the cloud rotated by these yaw angles, in degrees, "
                         "comma-separated, e.g. 0,10,-10 (outside MODEL.md; "
                         "models/train_logs/fuse2048.prereg.txt)")
    a = ap.parse_args()
    views = [float(v) for v in a.yaw_views.split(",")] if a.yaw_views else None
    modes = [x.strip() for x in a.modes.split(",") if x.strip()]
    if not set(modes) <= {"trained", "self", "off"}:
        ap.error(f"--modes {a.modes}: each one of trained, self, off")
    torch.set_num_threads(a.threads)
    ds = PNVDataset(a.data)
    x = test_submaps(ds, a.n)
    for path in a.models:
        m = load(path)
        if a.as_variant is not None:
            try:
                m = as_variant(m, a.as_variant)
            except ValueError as e:
                ap.error(f"{path}: {e}")
        if a.scale_v is not None:
            scale_v(m, a.scale_v)
        if a.zero_shifts:
            try:
                zero_shifts(m)
            except ValueError as e:
                ap.error(f"{path}: {e}")
        if a.attn_threshold is not None:
            m.cfg.attn_threshold = a.attn_threshold
        kind = "binary" if m.binary else "FP"
        print(f"{path} ({kind}, attention {m.attn_variant}, c_qk {m.cfg.c_qk}, "
              f"threshold {m.cfg.attention_threshold}, "
              f"{a.n} submaps of {a.data}):")
        for k, r in enumerate(probe(m, x), 1):
            cells = ", ".join(f"{name.strip()} {v:.1f}" + ("" if "energies" in name or
                                                          "beta" in name else " %")
                              for name, v in r.items())
            print(f"  sa{k}: {cells}")
        if a.recall:
            figs = {mode: recall_at_1(m, ds, mode) for mode in modes}
            print("  recall@1: " + ", ".join(f"{k} {v:.2f} %" for k, v in figs.items()))
            if views:
                r = recall(m, ds, "trained", views)
                print(f"  mean over yaw views {a.yaw_views}: recall@1 {r['recall_at_1']:.2f} %, "
                      f"recall@1% {r['recall_at_1pct']:.2f} %")
    return 0


if __name__ == "__main__":
    sys.exit(main())
