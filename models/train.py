#!/usr/bin/env python3
"""Train BPT (binary) or its full-precision counterpart on a PointNetVLAD-layout benchmark.

    python3 models/train.py --data /tmp/bench --out /tmp/run_bin --binary
    python3 models/train.py --data /tmp/bench --out /tmp/run_fp  --fp

The paper's recipe (bpt-place-recognition.tex, "Place recognition implementation
details"): lazy quadruplet loss (eq. 8) with gamma = 0.5, theta = 0.2; one
training tuple = 1 anchor + 2 positives + 8 negatives + 1 extra negative; Adam,
lr 5e-5 decaying to 1e-5 over the run. Positives are within 10 m, negatives
beyond 50 m (pnv_dataset.training_tuples); the extra negative is beyond 50 m
from the anchor and from every chosen negative. After the first evaluation,
half of the negatives are hard negatives (nearest in descriptor space among a
random candidate set, from a cache of training descriptors refreshed at each
evaluation), as PointNetVLAD does; the other half stay random.

Every --eval-every steps (and at the end) the test split (of --eval-data if
given, a validation town, else of --data) is evaluated with the
PointNetVLAD protocol (pnv_dataset.evaluate_recall: each test run a database,
queries from the others, positive within 25 m) in eval mode, and the best
checkpoint by recall@1% (then recall@1) is kept as OUT/best.pt. The run stops
at --epochs or at --deadline (UTC HH:MM), whichever is first; the cosine lr
schedule runs over the planned steps or the time to the deadline, whichever
is shorter, so it reaches lr_end at the end either way.

FPS/kNN indices depend only on the cloud, so they are computed once per cloud
and cached (OUT/../geo_*.pt keyed by the geometry options and a hash of the
clouds).
"""

from __future__ import annotations

import argparse
import copy
import datetime as dt
import hashlib
import json
import math
import os
import sys
import time

import numpy as np
import torch

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)

import bpt_torch  # noqa: E402
from bpt_torch import (BPT, BPTConfig, V_SCALE_KEY, act_shift_of, bake,  # noqa: E402
                       binary_latent_weights, enable_act_shift, enable_v_scale, geometry,
                       is_act_shift_name, has_v_scale, is_flip_equivariant, load_exported,
                       make_flip_equivariant, symmetrize_bn_stats)
from pnv_dataset import PNVDataset, evaluate_recall  # noqa: E402

# the grouping sizes: they set the geometry (FPS/kNN), not the weights' shapes
GEO_KEYS = ("s1_points", "s1_k", "s2_points", "s2_k")


def log(fh, msg):
    line = f"[{dt.datetime.utcnow().strftime('%H:%M:%S')}] {msg}"
    print(line, flush=True)
    if fh is not None:
        fh.write(line + "\n")
        fh.flush()


class Data:
    """All clouds of the train and test split in memory, with cached geometry."""

    def __init__(self, root, cfg, cache_dir, fh=None, eval_root=None):
        """``eval_root``: evaluate on that benchmark's test split (a
        validation town) instead of ``root``'s."""
        self.ds = PNVDataset(root)
        eval_ds = PNVDataset(eval_root) if eval_root else self.ds
        self.train_ents, self.tq = self.ds.training_tuples()
        self.test_ents = eval_ds.entries("test")
        self.test_runs = eval_ds.runs("test")
        # an absolute path loads from any root (os.path.join keeps it)
        paths = [e.path for e in self.train_ents] + [
            os.path.join(os.path.abspath(eval_root), e.path) if eval_root else e.path
            for e in self.test_ents]
        self.n_train = len(self.train_ents)
        t0 = time.time()
        self.xyz = torch.from_numpy(np.stack([self.ds.load_submap(p) for p in paths]))
        log(fh, f"loaded {len(paths)} clouds ({self.n_train} train, {len(self.test_ents)} test) "
                f"in {time.time() - t0:.1f} s")
        # keyed by the grouping sizes and the clouds themselves (their order
        # and bytes), so that another benchmark with the same file names, or
        # one regenerated in place, never reuses a stale cache
        digest = hashlib.sha256(self.xyz.numpy().tobytes()).hexdigest()[:16]
        key = f"s1_{cfg.s1_points}_{cfg.s1_k}_s2_{cfg.s2_points}_{cfg.s2_k}_{digest}"
        cache = os.path.join(cache_dir, f"geo_{key}.pt")
        if os.path.exists(cache):
            c = torch.load(cache)
            assert c["paths"] == paths, "geometry cache does not match the data"
            self.geo = c["geo"]
        else:
            t0 = time.time()
            parts = []
            for s in range(0, len(paths), 32):
                parts.append(geometry(self.xyz[s:s + 32], cfg))
            self.geo = {k: torch.cat([p[k] for p in parts]) for k in parts[0]}
            torch.save({"paths": paths, "geo": self.geo}, cache)
            log(fh, f"geometry for {len(paths)} clouds in {time.time() - t0:.1f} s -> {cache}")
        xy = np.array([[e.northing, e.easting] for e in self.train_ents])
        self.train_xy = xy
        tr = (self.ds.meta or {}).get("train", {})
        self.neg_radius = float(tr.get("negative_radius_m", 50.0))
        self.pos_radius = float(tr.get("positive_radius_m", 10.0))
        self.usable = [i for i in range(self.n_train)
                       if len(self.tq[i]["positives"]) >= 2 and len(self.tq[i]["negatives"]) >= 9]
        # test split: global indices grouped by run, and positions
        self.test_groups = []
        for r in self.test_runs:
            idx = [self.n_train + k for k, e in enumerate(self.test_ents) if e.run == r]
            loc = np.array([[self.test_ents[i - self.n_train].northing,
                             self.test_ents[i - self.n_train].easting] for i in idx]).reshape(-1, 2)
            self.test_groups.append((idx, loc))

    def batch(self, idx):
        idx = torch.as_tensor(idx, dtype=torch.long)
        return self.xyz[idx], {k: v[idx] for k, v in self.geo.items()}


@torch.no_grad()
def describe_all(model, data, idx, bs=32):
    was = model.training
    model.eval()
    out = []
    for s in range(0, len(idx), bs):
        x, g = data.batch(idx[s:s + bs])
        out.append(model(x, g))
    model.train(was)
    return torch.cat(out).numpy() if out else np.zeros((0, 0), np.float32)


def evaluate(model, data):
    allidx = [i for idx, _ in data.test_groups for i in idx]
    d = describe_all(model, data, allidx)
    descs, locs, s = [], [], 0
    for idx, loc in data.test_groups:
        descs.append(d[s:s + len(idx)])
        locs.append(loc)
        s += len(idx)
    return evaluate_recall(descs, locs, 25.0)


def lazy_quadruplet(a, p, n, n_star, m1=0.5, m2=0.2):
    """Paper eq. 8: a (D,), p (Np, D), n (Nn, D), n_star (D,)."""
    dp = ((p - a) ** 2).sum(-1)  # (Np,)
    dn = ((n - a) ** 2).sum(-1)  # (Nn,)
    dn2 = ((n - n_star) ** 2).sum(-1)  # (Nn,)
    l1 = torch.clamp(dp[:, None] - dn[None, :] + m1, min=0).max()
    l2 = torch.clamp(dp[:, None] - dn2[None, :] + m2, min=0).max()
    return l1 + l2, l1, l2


def sample_tuple(data, q, rng, cache, n_pos=2, n_neg=8, hard_frac=0.5, n_cand=400):
    t = data.tq[q]
    pos = rng.choice(t["positives"], n_pos, replace=False)
    negs_all = t["negatives"]
    n_hard = int(round(n_neg * hard_frac)) if cache is not None else 0
    negs = []
    if n_hard:
        cand = rng.choice(negs_all, min(n_cand, len(negs_all)), replace=False)
        dd = ((cache[cand] - cache[q]) ** 2).sum(1)
        negs = list(cand[np.argsort(dd)[:n_hard]])
    rest = np.setdiff1d(negs_all, negs)
    negs += list(rng.choice(rest, n_neg - len(negs), replace=False))
    negs = np.asarray(negs)
    # extra negative: beyond neg_radius from the anchor and every negative
    xy = data.train_xy
    far = np.hypot(*(xy[negs_all][:, None, :] - xy[negs][None, :, :]).transpose(2, 0, 1)).min(1) \
        > data.neg_radius
    cand = negs_all[far]
    if len(cand) == 0:
        cand = rest
    other = int(rng.choice(cand))
    return [q] + list(pos) + list(negs) + [other]


def yaw_augment(x, rng, mode, jitter_deg):
    """Rotate each cloud of x (B, N, 3) about z by a random yaw (training only).

    'flip': 0 or pi (same or opposite driving direction) plus a uniform
    jitter of +-jitter_deg; 'full': uniform in [0, 2 pi). FPS/kNN depend only
    on distances, so the cached geometry stays valid for the rotated cloud."""
    if mode == "none":
        return x
    B = x.shape[0]
    if mode == "flip":
        a = np.pi * rng.integers(0, 2, B) + np.deg2rad(jitter_deg) * rng.uniform(-1, 1, B)
    else:
        a = rng.uniform(0, 2 * np.pi, B)
    c = torch.from_numpy(np.cos(a)).float()[:, None]
    s = torch.from_numpy(np.sin(a)).float()[:, None]
    x0, y0 = x[..., 0], x[..., 1]
    return torch.stack([c * x0 - s * y0, s * x0 + c * y0, x[..., 2]], dim=-1)


def point_augment(x, rng, drop_max=0.0, block_p=0.0, block_max=0.0, jitter=0.0, shift=0.0):
    """Point-level augmentation of clouds x (B, N, 3) (training only; after
    MinkLoc3D's): remove a random fraction in [0, drop_max) of the points;
    with probability block_p also erase the m points nearest a random point,
    m a uniform fraction in [0.02, block_max) of N (an occluded or changed
    object); refill the removed slots with copies of random kept points, so a
    cloud keeps its N points as the runtime's input does; add Gaussian noise
    of std jitter (clipped at 3 jitter) to every coordinate, which also keeps
    the copies apart; shift each cloud by a uniform offset in [-shift, shift]
    per axis. Unlike a yaw, this changes FPS/kNN: the caller recomputes the
    geometry of the returned clouds."""
    B, N, _ = x.shape
    out = torch.empty_like(x)
    for b in range(B):
        keep = np.ones(N, bool)
        n_drop = int(rng.uniform(0, drop_max) * N)
        if n_drop:
            keep[rng.choice(N, n_drop, replace=False)] = False
        if block_max > 0 and rng.random() < block_p:
            c = x[b, int(rng.integers(N))]
            m = int(rng.uniform(0.02, block_max) * N)
            near = torch.topk(((x[b] - c) ** 2).sum(-1), m, largest=False).indices
            keep[near.numpy()] = False
        kept = np.flatnonzero(keep)
        idx = np.sort(np.concatenate([kept, rng.choice(kept, N - len(kept))]))
        out[b] = x[b, torch.from_numpy(idx)]
    if jitter > 0:
        out = out + torch.from_numpy(rng.normal(0, jitter, out.shape)).float().clamp(-3 * jitter, 3 * jitter)
    if shift > 0:
        out = out + torch.from_numpy(rng.uniform(-shift, shift, (B, 1, 3))).float()
    return out


def augmented_batch(data, idx, cfg, paug, rng):
    """data.batch(idx), point-augmented when any of paug (point_augment's
    five options) is > 0: then FPS/kNN are those of the augmented clouds, not
    the cached ones."""
    x, geo = data.batch(idx)
    if any(v > 0 for v in paug):
        x = point_augment(x, rng, *paug)
        geo = geometry(x, cfg)
    return x, geo


def sample_groups(data, q, rng, cache, n_groups, hard_frac=0.5, n_cand=400):
    """n_groups groups of 3 submaps (an anchor and 2 of its positives, all
    three within pos_radius of each other, so that each member is an anchor
    whose positives are the other two). The group anchors are more than
    neg_radius + 2 pos_radius apart, so every member of another group is a
    negative (beyond neg_radius) of every member of this one. With a
    descriptor cache, half of the further anchors are hard (nearest in
    descriptor space to the anchors chosen so far among n_cand random
    candidates), the rest random. Returns the flat index list (3 per group)."""
    xy, pos_radius = data.train_xy, data.pos_radius
    sep = data.neg_radius + 2 * pos_radius
    anchors = [q]
    n_hard = int(round((n_groups - 1) * hard_frac)) if cache is not None else 0
    pool = np.asarray(data.usable)
    for gi in range(1, n_groups):
        d_geo = np.hypot(*(xy[pool][:, None, :] - xy[anchors][None, :, :]).transpose(2, 0, 1)).min(1)
        ok = pool[d_geo > sep]
        if len(ok) == 0:
            ok = pool[d_geo > data.neg_radius]
        if gi <= n_hard:
            cand = rng.choice(ok, min(n_cand, len(ok)), replace=False)
            dd = ((cache[cand][:, None, :] - cache[anchors][None, :, :]) ** 2).sum(-1).min(1)
            anchors.append(int(cand[np.argmin(dd)]))
        else:
            anchors.append(int(rng.choice(ok)))
    out = []
    for a in anchors:
        pos = np.asarray(data.tq[a]["positives"])
        p1 = int(rng.choice(pos))
        close = pos[(pos != p1) & (np.hypot(*(xy[pos] - xy[p1]).T) <= pos_radius)]
        p2 = int(rng.choice(close)) if len(close) else int(rng.choice(pos[pos != p1]))
        out += [a, p1, p2]
    return out


def group_quadruplet(d, n_groups, rng, m1=0.5, m2=0.2):
    """The lazy quadruplet loss (paper eq. 8) for every member of every group
    as the anchor: its 2 positives are the other members of its group, its
    negatives the members of the other groups; the extra negative is a random
    member of one other group c, compared against the negatives outside c
    (which are all beyond neg_radius from it). Mean over the 3 n_groups
    anchors. d: (3 n_groups, D)."""
    D = ((d[:, None, :] - d[None, :, :]) ** 2).sum(-1)
    g = torch.arange(3 * n_groups) // 3
    same = g[:, None] == g[None, :]
    eye = torch.eye(3 * n_groups, dtype=torch.bool)
    big = torch.finfo(d.dtype).max / 4
    dp = torch.where(same & ~eye, D, torch.zeros_like(D)).max(1).values
    dn = torch.where(~same, D, torch.full_like(D, big)).min(1).values
    l1 = torch.clamp(dp - dn + m1, min=0)
    l2 = []
    for i in range(3 * n_groups):
        gi = int(g[i])
        c = int(rng.choice([k for k in range(n_groups) if k != gi]))
        star = 3 * c + int(rng.integers(0, 3))
        neg = (g != gi) & (g != c)
        if not bool(neg.any()):
            l2.append(torch.zeros((), dtype=d.dtype))
            continue
        l2.append(torch.clamp(dp[i] - D[star][neg].min() + m2, min=0))
    l2 = torch.stack(l2)
    return (l1 + l2).mean(), l1.mean(), l2.mean()


def relational_distill(d, t):
    """Distance-wise relational distillation (Park et al., RKD-D): the
    pairwise L2 distances of the student's descriptors d, divided by their
    mean, match the teacher's t (smooth L1). Neither descriptor space has to
    match the other; only the geometry of the batch does."""
    n = d.shape[0]
    off = ~torch.eye(n, dtype=torch.bool)

    def dist(x):
        sq = ((x[:, None, :] - x[None, :, :]) ** 2).sum(-1)[off]
        r = torch.sqrt(sq + 1e-12)
        return r / r.mean().clamp_min(1e-6)

    return torch.nn.functional.smooth_l1_loss(dist(d), dist(t.detach()))


def token_gram(x):
    """Cosine similarities between the tokens of each cloud: x (B, n, C) ->
    (B, n, n). Width-agnostic, so a student and a teacher of different
    widths compare token for token (they share the batch's geometry)."""
    xn = torch.nn.functional.normalize(x, dim=-1, eps=1e-6)
    return torch.matmul(xn, xn.transpose(1, 2))


def feature_distill(s_outs, t_outs):
    """Mean over the SA blocks of the squared difference of the student's and
    the teacher's token Gram matrices (train.py --feat-distill-weight)."""
    if len(s_outs) != len(t_outs):
        raise ValueError(f"{len(s_outs)} student blocks, {len(t_outs)} teacher blocks")
    loss = 0.0
    for s_, t_ in zip(s_outs, t_outs):
        loss = loss + ((token_gram(s_) - token_gram(t_.detach())) ** 2).mean()
    return loss / len(s_outs)


def ema_init(model):
    """The moving average's starting point: a copy of every tensor of
    ``model.state_dict()`` (latent weights, BN parameters and statistics)."""
    return {k: v.detach().clone() for k, v in model.state_dict().items()}


@torch.no_grad()
def ema_update(ema, model, decay):
    """``ema = decay * ema + (1 - decay) * current`` for every float tensor;
    integer ones (BN's batch counters) take the current value."""
    for k, v in model.state_dict().items():
        if v.is_floating_point():
            ema[k].mul_(decay).add_(v.detach(), alpha=1.0 - decay)
        else:
            ema[k].copy_(v)


def ema_state(model, ema, flip_equivariant):
    """The averaged network's state dict, loaded into a copy of ``model``
    (whose twin channels' BN statistics are then averaged, as an evaluation
    does to the model itself), in the form snapshots and export.py read."""
    m = copy.deepcopy(model)
    m.load_state_dict(ema)
    if flip_equivariant:
        symmetrize_bn_stats(m)
    return m.state_dict()


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", required=True)
    ap.add_argument("--out", required=True)
    g = ap.add_mutually_exclusive_group(required=True)
    g.add_argument("--binary", action="store_true")
    g.add_argument("--fp", action="store_true")
    ap.add_argument("--c-emb", type=int, default=32)
    ap.add_argument("--c1", type=int, default=64)
    ap.add_argument("--c2", type=int, default=128)
    ap.add_argument("--n-sa", type=int, default=4)
    ap.add_argument("--c-qk", type=int, default=0)
    ap.add_argument("--c-fuse", type=int, default=256)
    ap.add_argument("--d-out", type=int, default=0, help="0 = no head")
    ap.add_argument("--s1-points", type=int, default=256)
    ap.add_argument("--s1-k", type=int, default=16)
    ap.add_argument("--s2-points", type=int, default=128)
    ap.add_argument("--s2-k", type=int, default=16)
    ap.add_argument("--attn-threshold", type=float, default=None,
                    help="threshold of H(A) on the attention map (default: act_threshold, "
                         "0.5; docs/MODEL-READING.md)")
    ap.add_argument("--epochs", type=float, default=20)
    ap.add_argument("--steps-per-epoch", type=int, default=0, help="0 = one per usable query")
    ap.add_argument("--lr", type=float, default=5e-5)
    ap.add_argument("--lr-end", type=float, default=1e-5)
    ap.add_argument("--margin1", type=float, default=0.5)
    ap.add_argument("--margin2", type=float, default=0.2)
    ap.add_argument("--hard-frac", type=float, default=0.5)
    ap.add_argument("--eval-every", type=int, default=500)
    ap.add_argument("--eval-data", default=None,
                    help="evaluate on this benchmark's test split (a validation town, "
                         "benchmark.py --seed N) instead of --data's, which keeps the test "
                         "split out of best.pt and of the printed evaluations")
    ap.add_argument("--deadline", default=None, help="UTC HH:MM: stop (and evaluate) by then")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--max-steps", type=int, default=0, help="stop after this many steps (timing)")
    ap.add_argument("--qk-init-scale", type=float, default=1.0,
                    help="scale q_conv's initial weight (binary: 10 makes the attention non-degenerate)")
    ap.add_argument("--sa-bias-init", type=float, default=None,
                    help="initial after_norm.bias of every SA block (binary: -1)")
    ap.add_argument("--batch-mode", choices=["tuple", "groups"], default="tuple",
                    help="tuple: one PointNetVLAD tuple (1+2+8+1 clouds) per step; groups: "
                         "--groups groups of 3 mutual positives, every member an anchor")
    ap.add_argument("--groups", type=int, default=4)
    ap.add_argument("--rot-aug", choices=["none", "flip", "full"], default="none",
                    help="random yaw of every training cloud (see yaw_augment)")
    ap.add_argument("--rot-jitter-deg", type=float, default=20.0)
    # point augmentation (point_augment; all 0 = off; any > 0 recomputes the
    # batch's FPS/kNN every step); the clouds are in units of 25 m
    for name, what in (("drop", "remove up to this fraction of each training cloud's points"),
                       ("block-p", "erase a block of nearest points with this probability"),
                       ("block-max", "a block is up to this fraction of the points"),
                       ("jitter", "Gaussian noise of this std on every coordinate"),
                       ("shift", "a uniform shift of the cloud of up to this much per axis")):
        ap.add_argument(f"--aug-{name}", type=float, default=0.0,
                        help=f"point augmentation (point_augment): {what}; 0 = off")
    ap.add_argument("--flip-equivariant", action="store_true",
                    help="twin-channel weight structure: descriptor invariant to a 180 degree yaw "
                         "(bpt_torch.make_flip_equivariant; the network is still MODEL.md's)")
    ap.add_argument("--init-from", default=None,
                    help="best.pt / last.pt (or an exported .safetensors) whose weights start this run with a fresh optimiser and "
                         "schedule (e.g. the FP model for a binary run, or a warm restart)")
    ap.add_argument("--init-prefixes", default=None,
                    help="with --init-from: only tensors whose names start with one of these "
                         "(comma-separated), e.g. the FP front end conv1,bn1,conv2,bn2,gather_local_")
    ap.add_argument("--distill", default=None,
                    help="an exported FP model (safetensors) as a teacher: adds "
                         "--distill-weight x relational distillation of the batch's distances")
    ap.add_argument("--distill-weight", type=float, default=1.0)
    ap.add_argument("--feat-distill-weight", type=float, default=0.0,
                    help="> 0 (with --distill): also match the teacher's token similarities "
                         "after every SA block (feature_distill), with this weight")
    ap.add_argument("--snapshots", action="store_true",
                    help="also keep every evaluation's last.pt as OUT/snap/step_N.pt (for choosing "
                         "a checkpoint on a validation set afterwards)")
    ap.add_argument("--weight-clip-alpha", type=float, default=0.0,
                    help="weight STE clip max(1, K * alpha) instead of 1 (0 = off; "
                         "bpt_torch.WEIGHT_CLIP_ALPHA)")
    ap.add_argument("--act-clip-beta", type=float, default=0.0,
                    help="activation sign STE clip max(1, K * mean|x|) instead of 1 (0 = off; "
                         "bpt_torch.ACT_CLIP_BETA)")
    ap.add_argument("--attn-variant", choices=bpt_torch.ATTN_VARIANTS, default="shared",
                    help="the energy of the attention: shared = MODEL.md (the only one the "
                    "runtime computes); own_k, no_diag: experiments outside the contract")
    ap.add_argument("--v-scale-lr", type=float, default=0.0,
                    help="> 0: a trainable log-scale on each SA block's V (bpt_torch.enable_v_scale; "
                         "folded into v_conv on export, so still MODEL.md's network), at this lr "
                         "(following the schedule's shape)")
    ap.add_argument("--act-shift", choices=bpt_torch.ACT_SHIFT_WHERE, default=None,
                    help="OUTSIDE MODEL.md (not exported): a trainable per-channel shift on the "
                         "input binarizer of trans_conv (trans), of the layers with an H input (h), "
                         "or of both (all) (bpt_torch.enable_act_shift)")
    ap.add_argument("--act-shift-lr", type=float, default=0.0,
                    help="the shifts' lr (following the schedule's shape; 0 = --lr)")
    ap.add_argument("--lr-std-ref", type=float, default=0.0,
                    help="> 0 (binary): the latent weight of each binary linear trains at lr x "
                         "max(1, std(W) / this), std measured when the run first starts (a layer-wise "
                         "rate, frozen: layers whose latent weights are large, such as q_conv after "
                         "its x14 init, move as fast relative to their scale as the rest); the "
                         "network is still MODEL.md's")
    ap.add_argument("--ema", type=float, default=0.0,
                    help="decay of an exponential moving average of the latent weights and BN "
                         "statistics, updated after every training step (training only, the "
                         "network is MODEL.md's; 0 = off): every evaluation also writes it as "
                         "RUN/ema.pt, and with --snapshots as RUN/snap_ema/step_N.pt")
    ap.add_argument("--mine-at-start", action="store_true",
                    help="fill the hard-negative mining cache from the start model's descriptors "
                         "before step 1 (otherwise the negatives are random until the first "
                         "evaluation); a run resumed past step 0 takes the cache from last.pt")
    ap.add_argument("--resume", default=None, help="last.pt to continue from")
    ap.add_argument("--save-every", type=int, default=0,
                    help="also write last.pt (with the sampler's state) every N steps between "
                         "evaluations, so a run cut short resumes close to where it stopped "
                         "(0 = only at evaluations); changes nothing in the training")
    ap.add_argument("--schedule-start", default=None,
                    help="UTC HH:MM the run first started (with --resume: the lr schedule continues)")
    a = ap.parse_args(argv)

    torch.set_num_threads(a.threads)
    bpt_torch.WEIGHT_CLIP_ALPHA = a.weight_clip_alpha
    bpt_torch.ACT_CLIP_BETA = a.act_clip_beta
    torch.manual_seed(a.seed)
    rng = np.random.default_rng(a.seed)
    # the point augmentation draws from its own stream, so that switching it
    # on leaves the batches (and yaws) of the same seed unchanged
    paug = (a.aug_drop, a.aug_block_p, a.aug_block_max, a.aug_jitter, a.aug_shift)
    if min(paug) < 0 or a.aug_block_p > 1 or a.aug_drop + a.aug_block_max >= 1:
        raise SystemExit("--aug-*: none negative, --aug-block-p at most 1, and --aug-drop + "
                         "--aug-block-max under 1 (some points must be kept)")
    if a.mine_at_start and a.hard_frac <= 0:
        raise SystemExit("--mine-at-start: --hard-frac is 0, no negative would be mined")
    paug_rng = np.random.default_rng([a.seed, 7919])
    os.makedirs(a.out, exist_ok=True)
    fh = open(os.path.join(a.out, "train.log"), "a")
    cfg = BPTConfig(c_emb=a.c_emb, s1_points=a.s1_points, s1_k=a.s1_k, c1=a.c1,
                    s2_points=a.s2_points, s2_k=a.s2_k, c2=a.c2, n_sa=a.n_sa, c_qk=a.c_qk,
                    c_fuse=a.c_fuse, d_out=a.d_out, attn_threshold=a.attn_threshold)
    binary = bool(a.binary)
    log(fh, f"args {json.dumps(vars(a))}")
    log(fh, f"config {json.dumps(cfg.to_dict())} binary={binary}")
    data = Data(a.data, cfg, os.path.dirname(os.path.abspath(a.out)), fh, a.eval_data)
    log(fh, f"{len(data.usable)} usable training queries of {data.n_train}")

    model = BPT(cfg, binary=binary, attn_variant=a.attn_variant)
    if a.init_from:
        if a.init_from.endswith(".safetensors"):
            # an exported model (export.py), e.g. the shipped one: its tensors
            # and configuration, as a checkpoint without optimiser state
            m0 = load_exported(a.init_from)
            ck0 = {"model": m0.state_dict(), "cfg": m0.cfg.to_dict(), "binary": m0.binary}
        else:
            ck0 = torch.load(a.init_from)
        # the grouping sizes and the attention threshold may differ (the
        # weights do not depend on them: a warm start with more or fewer
        # centroids, or another threshold); everything else may not
        free = GEO_KEYS + ("attn_threshold",)
        same = {k: v for k, v in ck0["cfg"].items() if k not in free}
        if same != {k: v for k, v in cfg.to_dict().items() if k not in free}:
            raise SystemExit(f"--init-from {a.init_from}: configuration differs")
        regrouped = [k for k in free if ck0["cfg"].get(k) != getattr(cfg, k)]
        if regrouped:
            log(fh, "--init-from: configuration " + ", ".join(
                f"{k} {ck0['cfg'].get(k)} -> {getattr(cfg, k)}" for k in regrouped))
        sd0 = ck0["model"]
        if has_v_scale(sd0):
            enable_v_scale(model)
        if act_shift_of(sd0) is not None:
            raise SystemExit(f"--init-from {a.init_from}: has act shifts (outside MODEL.md); "
                             "use --resume to continue such a run")
        if any(".parametrizations." in k for k in sd0):
            # a flip-equivariant checkpoint (a warm restart with a new lr
            # schedule): the structure has to exist before its weights load
            if not a.flip_equivariant:
                raise SystemExit(f"--init-from {a.init_from} is flip-equivariant: "
                                 "add --flip-equivariant")
            make_flip_equivariant(model)
        if a.init_prefixes:
            pre = tuple(x.strip() for x in a.init_prefixes.split(",") if x.strip())
            sd0 = {k: v for k, v in sd0.items() if k.startswith(pre)}
        missing, unexpected = model.load_state_dict(sd0, strict=not a.init_prefixes)
        log(fh, f"initialised {len(sd0)} tensors from {a.init_from} (step {ck0.get('step')}, "
                f"binary={ck0.get('binary')}, prefixes {a.init_prefixes})")
    if a.qk_init_scale != 1.0 or a.sa_bias_init is not None:
        # Binary attention needs beta_Q^2 * c_qk >> log(n) for the softmax to
        # be peaked enough that some A >= act_threshold; with PyTorch's default
        # init it is ~0.3, so A_b = 0, R = 0, x - R >= 0 and trans_conv sees
        # all +1 (no information, no gradient). A larger q_conv init and a
        # negative after_norm bias (x does not grow block after block, so
        # H(x) stays balanced) fix that at the start; the trained function is
        # still exactly MODEL.md's.
        with torch.no_grad():
            for i in range(1, cfg.n_sa + 1):
                sa = getattr(model.pt_last, f"sa{i}")
                sa.q_conv.weight.mul_(a.qk_init_scale)
                if a.sa_bias_init is not None:
                    sa.after_norm.bias.fill_(a.sa_bias_init)
        log(fh, f"init: q_conv x{a.qk_init_scale}, after_norm.bias = {a.sa_bias_init}")
    if a.flip_equivariant and not is_flip_equivariant(model):
        make_flip_equivariant(model)
        log(fh, "flip-equivariant twin-channel structure")
    if a.v_scale_lr > 0:
        enable_v_scale(model)
        log(fh, f"V log-scale per SA block, lr {a.v_scale_lr} (x the schedule)")
    if a.act_shift:
        enable_act_shift(model, a.act_shift)  # after the flip structure: the shifts are tied too
        log(fh, f"act shift ({a.act_shift}; outside MODEL.md), lr {a.act_shift_lr or a.lr} (x the schedule)")
    teacher = None
    if a.distill:
        teacher = load_exported(a.distill).eval()
        for p_ in teacher.parameters():
            p_.requires_grad_(False)
        # the teacher reads the student's geometry (FPS/kNN indices), so the
        # grouping sizes must agree; its widths may differ (a wider student)
        if any(getattr(teacher.cfg, k) != getattr(cfg, k) for k in GEO_KEYS):
            raise SystemExit(f"--distill {a.distill}: grouping configuration differs")
        log(fh, f"teacher {a.distill} (binary={teacher.binary}), weight {a.distill_weight}")
    taps = {}
    if a.feat_distill_weight > 0:
        if teacher is None:
            raise SystemExit("--feat-distill-weight needs --distill")
        if teacher.cfg.n_sa != cfg.n_sa:
            raise SystemExit(f"--feat-distill-weight: teacher has {teacher.cfg.n_sa} SA blocks")
        # the SA outputs of the last forward pass of each network
        model.pt_last.register_forward_hook(lambda mod, inp, out: taps.__setitem__("s", out))
        teacher.pt_last.register_forward_hook(lambda mod, inp, out: taps.__setitem__("t", out))
        log(fh, f"feature distillation (token Gram after each SA block), weight {a.feat_distill_weight}")
    n_par = sum(p.numel() for p in model.parameters())
    log(fh, f"{n_par} parameters")
    vs_par = [p_ for n_, p_ in model.named_parameters() if n_.endswith("." + V_SCALE_KEY)]
    sh_par = [p_ for n_, p_ in model.named_parameters() if is_act_shift_name(n_)]
    std_par = []  # (name, parameter, lr multiplier) of --lr-std-ref
    if a.lr_std_ref > 0:
        if not binary:
            raise SystemExit("--lr-std-ref is for a binary model's latent weights")
        # one group per binary layer whatever its multiplier, so that a resumed
        # run's optimiser state (which keeps each group's lr_mult) fits
        std_par = [(n_, p_, max(1.0, float(p_.detach().std()) / a.lr_std_ref))
                   for n_, p_ in binary_latent_weights(model)]
    own_ids = {id(p_) for p_ in vs_par + sh_par + [q_ for _, q_, _ in std_par]}
    groups = [{"params": [p_ for p_ in model.parameters() if id(p_) not in own_ids], "lr_mult": 1.0}]
    groups += [{"params": [p_], "lr_mult": m_} for _, p_, m_ in std_par]
    if vs_par:
        groups.append({"params": vs_par, "lr_mult": (a.v_scale_lr / a.lr) if a.v_scale_lr > 0 else 1.0})
    if sh_par:
        groups.append({"params": sh_par, "lr_mult": (a.act_shift_lr / a.lr) if a.act_shift_lr > 0 else 1.0})
    opt = torch.optim.Adam(groups, lr=a.lr)
    if std_par and not a.resume:
        log(fh, f"--lr-std-ref {a.lr_std_ref}: lr x " + ", ".join(
            f"{n_.replace('.parametrizations.weight.original', '')} {m_:.2f}" for n_, _, m_ in std_par))
    ema = ema_init(model) if a.ema > 0 else None
    # an epoch: every usable training submap in a batch once on average
    per_step = 3 * a.groups if a.batch_mode == "groups" else 1
    spe = a.steps_per_epoch or int(math.ceil(len(data.usable) / per_step))
    total = int(math.ceil(a.epochs * spe))
    step0, best, hist = 0, None, []
    if a.resume:
        ck = torch.load(a.resume)  # tensors, lists, ints and strings only (weights_only)
        if has_v_scale(ck["model"]) != bool(vs_par):
            raise SystemExit(f"--resume {a.resume}: --v-scale-lr must match the run it continues")
        if act_shift_of(ck["model"]) != a.act_shift:
            raise SystemExit(f"--resume {a.resume}: --act-shift must match the run it continues")
        if ck.get("attn_variant", "shared") != a.attn_variant:
            raise SystemExit(f"--resume {a.resume}: attention variant "
                             f"{ck.get('attn_variant', 'shared')}, not {a.attn_variant}")
        model.load_state_dict(ck["model"])
        opt.load_state_dict(ck["opt"])  # with each group's lr_mult as the run first set it
        if std_par:
            log(fh, f"--lr-std-ref: lr x (from {a.resume}) " + ", ".join(
                f"{g_['lr_mult']:.2f}" for g_ in opt.param_groups[1:1 + len(std_par)]))
        step0, best, hist = ck["step"], ck.get("best"), ck.get("hist", [])
        if ema is not None:
            if ck.get("ema") is None:
                raise SystemExit(f"--resume {a.resume}: no EMA in it; --ema must match the run")
            ema = ck["ema"]
        if "sampler" in ck:  # saved by a later last.pt: the data order goes on where it was
            rng.bit_generator.state = json.loads(ck["sampler"]["np"])
            torch.set_rng_state(ck["sampler"]["torch"])
            if "paug" in ck["sampler"]:
                paug_rng.bit_generator.state = json.loads(ck["sampler"]["paug"])
        else:  # an older last.pt: a stream of its own, not a replay of steps 1, 2, ...
            rng = np.random.default_rng([a.seed, step0])
            torch.manual_seed(a.seed * 1_000_003 + step0)
    deadline = None
    if a.deadline:
        hh, mm = map(int, a.deadline.split(":"))
        now = dt.datetime.utcnow()
        deadline = now.replace(hour=hh, minute=mm, second=0, microsecond=0)
        if deadline < now:
            deadline += dt.timedelta(days=1)

    t_begin = time.time()
    if a.schedule_start:  # resuming: keep the lr schedule of the first start
        hh, mm = map(int, a.schedule_start.split(":"))
        st = dt.datetime.utcnow().replace(hour=hh, minute=mm, second=0, microsecond=0)
        t_begin -= (dt.datetime.utcnow() - st).total_seconds()
    span = (deadline - dt.datetime.utcnow()).total_seconds() + (time.time() - t_begin) \
        if deadline is not None else None

    def lr_at(step):
        """Cosine from lr to lr_end over the planned steps, or over the time
        to the deadline if that is shorter (whichever runs out first)."""
        f = step / max(total, 1)
        if span:
            f = max(f, (time.time() - t_begin) / span)
        f = min(f, 1.0)
        return a.lr_end + 0.5 * (a.lr - a.lr_end) * (1 + math.cos(math.pi * f))

    def save_last(step, mining):
        """last.pt: everything --resume needs (with the hard-negative mining
        cache in use), written via a temporary file so a run killed mid-write
        keeps the previous one."""
        last = {"model": model.state_dict(), "opt": opt.state_dict(), "step": step,
                "best": best, "hist": hist, "cfg": cfg.to_dict(), "binary": binary,
                "attn_variant": a.attn_variant, "order": [int(i) for i in order],
                "sampler": {"np": json.dumps(rng.bit_generator.state), "torch": torch.get_rng_state(),
                            "paug": json.dumps(paug_rng.bit_generator.state)},
                "mining_cache": None if mining is None else torch.from_numpy(mining),
                "ema": ema}
        tmp = os.path.join(a.out, "last.pt.tmp")
        torch.save(last, tmp)
        os.replace(tmp, os.path.join(a.out, "last.pt"))
        return last

    def mine():
        """The hard-negative mining cache: every training submap's descriptor."""
        return describe_all(model, data, list(range(data.n_train)))

    def do_eval(step, refresh, cache):
        """Evaluate, save; with refresh, first recompute the mining cache from
        the current weights. Returns the cache in use (saved in last.pt)."""
        t0 = time.time()
        if a.flip_equivariant:
            symmetrize_bn_stats(model)
        r = evaluate(model, data)
        if refresh:
            cache = mine()
        rec = {"step": step, "epoch": round(step / spe, 3), "recall_at_1": r["recall_at_1"],
               "recall_at_1pct": r["recall_at_1pct"], "recall_at_5": r["recall_at_5"],
               "eval_s": round(time.time() - t0, 1)}
        hist.append(rec)
        nonlocal best
        key = (r["recall_at_1pct"], r["recall_at_1"])
        if best is None or key > (best["recall_at_1pct"], best["recall_at_1"]):
            best = dict(rec)
            torch.save({"model": bake(model).state_dict(), "cfg": cfg.to_dict(), "binary": binary,
                        "attn_variant": a.attn_variant,
                        "step": step, "recall": r}, os.path.join(a.out, "best.pt"))
        log(fh, f"eval {json.dumps(rec)} best {json.dumps(best)}")
        last = save_last(step, cache)
        if a.snapshots:
            os.makedirs(os.path.join(a.out, "snap"), exist_ok=True)
            torch.save(last, os.path.join(a.out, "snap", f"step_{step}.pt"))
        if ema is not None:
            ck_ema = {"model": ema_state(model, ema, a.flip_equivariant), "cfg": cfg.to_dict(),
                      "binary": binary, "attn_variant": a.attn_variant, "step": step,
                      "ema_decay": a.ema}
            torch.save(ck_ema, os.path.join(a.out, "ema.pt"))
            if a.snapshots:
                os.makedirs(os.path.join(a.out, "snap_ema"), exist_ok=True)
                torch.save(ck_ema, os.path.join(a.out, "snap_ema", f"step_{step}.pt"))
        json.dump({"hist": hist, "best": best, "cfg": cfg.to_dict(), "binary": binary},
                  open(os.path.join(a.out, "hist.json"), "w"), indent=1)
        return cache

    model.train()
    cache = None
    t_start = time.time()
    run_loss, run_n, run_active, t_win = 0.0, 0, 0, time.time()
    run_kd = run_fkd = 0.0
    step = step0
    order = [int(i) for i in ck["order"]] if a.resume and "order" in ck else []
    if a.resume and a.hard_frac > 0 and step0 > 0:
        # the hard negatives are mined from the training descriptors of the last
        # evaluation; a resumed run needs them too, or it trains on random
        # negatives until its next evaluation
        if "mining_cache" in ck:  # None when nothing filled it yet (an evaluation, --mine-at-start)
            cache = None if ck["mining_cache"] is None else ck["mining_cache"].numpy()
            log(fh, f"resumed at step {step0}: mining cache "
                    f"{'empty' if cache is None else 'from last.pt'}")
        else:  # an older last.pt, saved only at evaluations, each of which fills it
            t0 = time.time()
            cache = mine()
            log(fh, f"resumed at step {step0}: mining cache recomputed in {time.time() - t0:.0f} s")
    elif a.mine_at_start:  # (--hard-frac > 0, checked above)
        t0 = time.time()
        if a.flip_equivariant:  # as an evaluation describes
            symmetrize_bn_stats(model)
        cache = mine()
        log(fh, f"mining cache from the start model in {time.time() - t0:.0f} s")
    while step < total:
        if deadline is not None and dt.datetime.utcnow() >= deadline:
            log(fh, "deadline reached")
            break
        if a.max_steps and step - step0 >= a.max_steps:
            break
        if not order:
            order = list(rng.permutation(data.usable))
        q = int(order.pop())
        if a.batch_mode == "groups":
            idx = sample_groups(data, q, rng, cache, a.groups, hard_frac=a.hard_frac)
        else:
            idx = sample_tuple(data, q, rng, cache, hard_frac=a.hard_frac)
        for gph in opt.param_groups:
            gph["lr"] = lr_at(step) * gph.get("lr_mult", 1.0)
        x, geo = augmented_batch(data, idx, cfg, paug, paug_rng)
        x = yaw_augment(x, rng, a.rot_aug, a.rot_jitter_deg)
        d = model(x, geo)
        if a.batch_mode == "groups":
            loss, l1, l2 = group_quadruplet(d, a.groups, rng, a.margin1, a.margin2)
        else:
            loss, l1, l2 = lazy_quadruplet(d[0], d[1:3], d[3:11], d[11], a.margin1, a.margin2)
        if teacher is not None:
            with torch.no_grad():
                dt_ = teacher(x, geo)
            kd = relational_distill(d, dt_)
            run_kd += kd.item()
            loss = loss + a.distill_weight * kd
            if a.feat_distill_weight > 0:
                fkd = feature_distill(taps["s"], taps["t"])
                run_fkd += fkd.item()
                loss = loss + a.feat_distill_weight * fkd
        opt.zero_grad(set_to_none=True)
        if loss.item() > 0:
            loss.backward()
            opt.step()
            run_active += 1
        if ema is not None:
            ema_update(ema, model, a.ema)
        run_loss += loss.item()
        run_n += 1
        step += 1
        if step % 50 == 0:
            el = time.time() - t_win
            log(fh, f"step {step}/{total} ep {step / spe:.2f} loss {run_loss / run_n:.4f} "
                    f"active {run_active}/{run_n} lr {lr_at(step):.2e} "
                    f"{el / run_n:.3f} s/step |d| {d.norm(dim=1).mean().item():.2f}"
                    + (f" distill {run_kd / run_n:.4f}" if teacher is not None else "")
                    + (f" feat {run_fkd / run_n:.4f}" if a.feat_distill_weight > 0 else "")
                    + (" v-scale " + " ".join(f"{math.exp(p_.item()):.3f}" for p_ in vs_par)
                       if vs_par else ""))
            run_loss, run_n, run_active, t_win = 0.0, 0, 0, time.time()
            run_kd = run_fkd = 0.0
        if step % a.eval_every == 0:
            # no step draws from the cache after the last one: not refreshed there
            cache = do_eval(step, a.hard_frac > 0 and step < total, cache)
        elif a.save_every and step % a.save_every == 0:
            save_last(step, cache)
    if not hist or hist[-1]["step"] != step:
        do_eval(step, False, cache)
    log(fh, f"done: {step} steps in {time.time() - t_start:.0f} s; best {json.dumps(best)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
