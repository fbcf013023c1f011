"""PyTorch BPT (the network of /work/shared/spec/MODEL.md), trainable.

State-dict names are those of MODEL.md (the common PCT implementation):
``conv1, bn1, conv2, bn2, gather_local_{0,1}.{conv1,bn1,conv2,bn2},
pt_last.{conv1,bn1,conv2,bn2}, pt_last.sa{i}.{q_conv,k_conv,v_conv,trans_conv,
after_norm}, conv_fuse.0, conv_fuse.1`` and an optional ``head``. Convs are
``nn.Conv1d`` (weights ``[out, in, 1]``); ``k_conv`` shares ``q_conv``'s weight.

``binary=True`` binarizes the transformer module exactly as MODEL.md says
(weights ``alpha * sign(W - mean W)``, inputs ``beta * sign(x)`` or
``beta * H(x >= act_threshold)`` with ``beta = mean |x|`` over the layer input
of the forward pass, per cloud), with straight-through estimators in training:

* weights: identity gradient to the latent weight where ``|W - mu| <= 1``
  (training option: ``max(1, WEIGHT_CLIP_ALPHA * alpha)``, see below);
* ``sign``: gradient passed where ``|x| <= 1`` (training option for activations:
  ``max(1, ACT_CLIP_BETA * mean |x|)``, see below);
* ``H(x >= t)``: gradient passed where ``0 <= x <= 1`` (the clip range).

``alpha`` and ``beta`` carry their own (exact) gradients.

``model.eval()`` computes what the runtime computes (to float rounding):
FPS from index 0 with the lowest index on a tie (picked points stay
candidates), ``d = (dx*dx + dy*dy) + dz*dz`` in float32, stable kNN, means in
float64 cast to float32, ``sign(0) = +1``, ``H(x) = x >= t``, inference BN as
``gamma * (x - mean) / sqrt(var + eps) + beta``, row softmax with the row max
subtracted, column normalisation ``S / (1e-9 + sum_i S)``. The grouping conv
is applied to ``[f_j - f_c ; f_c]`` literally in eval mode; in training the
exact rewrite ``U f_j + (V - U) f_c`` is used (cheaper, same function).
The per-point embedding is evaluated only on the points stage 1 reads.

Geometry (FPS/kNN indices) has no gradient and depends only on the cloud, so
``geometry()`` can be computed once per cloud and passed to ``forward``.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Optional

import torch
import torch.nn as nn
import torch.nn.functional as F

BN_EPS = 1e-5
ATTN_EPS = 1e-9

# Training only (train.py --weight-clip-alpha): the weight STE passes the
# gradient where |W - mu| <= max(1, WEIGHT_CLIP_ALPHA * alpha). 0 keeps the plain
# clip of 1, which freezes latent weights of a layer whose alpha is near 1 (the
# scaled-up q_conv). Eval (the exported network) does not depend on it.
WEIGHT_CLIP_ALPHA = 0.0

# Training only (train.py --act-clip-beta): the sign STE of an activation (the
# queries Q, the values V, trans_conv's input x - R) passes the gradient where
# |x| <= max(1, ACT_CLIP_BETA * mean |x|) of the batch instead of |x| <= 1.
# sign(x) does not depend on x's scale, but a clip of 1 does: v8's sa3/sa4 have
# mean |V| of 3.5-3.8 and pass the gradient to 15 % of V, 23 % of Q. 0 keeps the
# plain clip. Eval does not depend on it.
ACT_CLIP_BETA = 0.0

# How an SA block forms its energy (BPT(..., attn_variant=)). "shared" is
# MODEL.md (k_conv shares q_conv's weight, K = Q) and the only variant the
# runtime computes and export.py writes. The others are experiments outside
# the contract, for the contract owner's question whether a binary attention
# that mixes tokens closes the gap to FP (docs/MODEL-READING.md): "own_k",
# k_conv with a weight of its own (K != Q, energy beta_Q beta_K sign(Q)
# sign(K)^T); "no_diag", K = Q with each token's own energy left out of its
# row softmax. Two more locate the binary model's gap to FP (both with K = Q):
# "real_attn", a binary model whose attention is computed in real numbers (Q and
# V are the binary linears' outputs, not their signs; E = Q Q^T, A as in FP, R
# = A^T V; every binary linear stays binary), and "binary_map", an FP model
# whose attention map alone is binarized as MODEL.md does it (A_b = beta_A
# H(A >= t), R = A_b^T V with V real). train.py --attn-variant sets it and its
# checkpoints record it.
ATTN_VARIANTS = ("shared", "own_k", "no_diag", "real_attn", "binary_map")
# the variants defined for one precision only: variant -> binary
ATTN_VARIANT_PRECISION = {"real_attn": True, "binary_map": False}


@dataclass
class BPTConfig:
    c_emb: int = 64
    s1_points: int = 512
    s1_k: int = 32
    c1: int = 128
    s2_points: int = 256
    s2_k: int = 32
    c2: int = 256
    n_sa: int = 4
    c_qk: int = 0  # 0 -> c2 // 4
    c_fuse: int = 1024
    d_out: int = 256  # 0 -> no head (d_out = c_fuse)
    fuse_slope: float = 0.2
    act_threshold: float = 0.5
    # threshold of H(A) on the column-normalised attention map; None: act_threshold
    # (docs/MODEL-READING.md: the blob header's act_threshold is the attention's,
    # every binary layer keeps its own)
    attn_threshold: Optional[float] = None

    def __post_init__(self):
        if not self.c_qk:
            self.c_qk = self.c2 // 4

    @property
    def attention_threshold(self):
        return float(self.act_threshold if self.attn_threshold is None else self.attn_threshold)

    @property
    def has_head(self):
        return bool(self.d_out)

    def to_dict(self):
        return asdict(self)

    def convert_args(self):
        """The bpt-convert options that this configuration needs."""
        return ["--s1-points", str(self.s1_points), "--s1-k", str(self.s1_k),
                "--s2-points", str(self.s2_points), "--s2-k", str(self.s2_k),
                "--fuse-slope", repr(float(self.fuse_slope)),
                "--act-threshold", repr(float(self.act_threshold))] + (
                    [] if self.attn_threshold is None
                    else ["--attn-threshold", repr(float(self.attn_threshold))])


# ---------------------------------------------------------------- geometry

def _sqd(p, c):
    """(dx*dx + dy*dy) + dz*dz, float32: p (..., M, 3), c (..., K, 3) -> (..., K, M)."""
    dx = p[..., None, :, 0] - c[..., :, None, 0]
    dy = p[..., None, :, 1] - c[..., :, None, 1]
    dz = p[..., None, :, 2] - c[..., :, None, 2]
    return (dx * dx + dy * dy) + dz * dz


@torch.no_grad()
def fps(xyz, m):
    """Farthest point sampling, batched: xyz (B, N, 3) -> (B, m) int64, start at 0."""
    B, N, _ = xyz.shape
    mind = torch.full((B, N), float("inf"), dtype=xyz.dtype, device=xyz.device)
    picks = torch.empty((B, m), dtype=torch.long, device=xyz.device)
    cur = torch.zeros(B, dtype=torch.long, device=xyz.device)
    ar = torch.arange(B, device=xyz.device)
    for t in range(m):
        picks[:, t] = cur
        c = xyz[ar, cur]  # (B, 3)
        dx = xyz[..., 0] - c[:, None, 0]
        dy = xyz[..., 1] - c[:, None, 1]
        dz = xyz[..., 2] - c[:, None, 2]
        d = (dx * dx + dy * dy) + dz * dz
        mind = torch.minimum(mind, d)
        cur = torch.argmax(mind, dim=1)  # first maximal index
    return picks


@torch.no_grad()
def knn(xyz, cent, k, chunk=128):
    """For each centroid index (B, M), its k nearest indices into xyz (B, N, 3).

    The set of a stable sort (ties: lowest index): topk(k + 1) gives it unless
    the k-th and (k+1)-th distances tie, and those rows use the stable sort.
    """
    B, N, _ = xyz.shape
    if k > N:
        raise ValueError(f"k = {k} neighbours requested among {N} points")
    out = []
    ar = torch.arange(B, device=xyz.device)[:, None]
    for s in range(0, cent.shape[1], chunk):
        c = xyz[ar, cent[:, s:s + chunk]]  # (B, m, 3)
        d = _sqd(xyz, c)  # (B, m, N)
        if k < N:
            v, i = torch.topk(d, k + 1, dim=-1, largest=False, sorted=True)
            # the set is what matters (the max over neighbours is order-free)
            tie = v[..., k - 1] == v[..., k]
            i = i[..., :k]
            if tie.any():
                full = torch.sort(d[tie], dim=-1, stable=True).indices[..., :k]
                i = i.clone()
                i[tie] = full
        else:
            i = torch.sort(d, dim=-1, stable=True).indices[..., :k]
        out.append(i)
    return torch.cat(out, dim=1)


@torch.no_grad()
def geometry(xyz, cfg):
    """Indices of both grouping stages for clouds xyz (B, N, 3) float32.

    Returns dict c1 (B, s1), n1 (B, s1, k1) into the N points, c2 (B, s2),
    n2 (B, s2, k2) into the s1 stage-1 tokens.
    """
    xyz = xyz.float()
    ar = torch.arange(xyz.shape[0])[:, None]
    c1 = fps(xyz, cfg.s1_points)
    n1 = knn(xyz, c1, cfg.s1_k)
    x1 = xyz[ar, c1]
    c2 = fps(x1, cfg.s2_points)
    n2 = knn(x1, c2, cfg.s2_k)
    return {"c1": c1, "n1": n1, "c2": c2, "n2": n2}


# ---------------------------------------------------------------- binarizers

class _SignSTE(torch.autograd.Function):
    """sign(x) with sign(0) = +1; gradient passed where |x| <= clip."""

    @staticmethod
    def forward(ctx, x, clip):
        ctx.save_for_backward(x)
        ctx.clip = clip
        return torch.where(x >= 0, torch.ones_like(x), -torch.ones_like(x))

    @staticmethod
    def backward(ctx, g):
        (x,) = ctx.saved_tensors
        return g * (x.abs() <= ctx.clip).to(g.dtype), None


class _StepSTE(torch.autograd.Function):
    """H(x >= t) in {0, 1}; gradient passed where lo <= x <= hi."""

    @staticmethod
    def forward(ctx, x, t, lo, hi):
        ctx.save_for_backward(x)
        ctx.lo, ctx.hi = lo, hi
        return (x >= t).to(x.dtype)

    @staticmethod
    def backward(ctx, g):
        (x,) = ctx.saved_tensors
        return g * ((x >= ctx.lo) & (x <= ctx.hi)).to(g.dtype), None, None, None


def bin_sign(x, clip=1.0):
    return _SignSTE.apply(x, clip)


def act_clip(mean_abs, k):
    """The activation sign STE's clip: max(1, k mean |x|), or 1 with k <= 0."""
    return max(1.0, k * mean_abs) if k > 0 else 1.0


def act_sign(x):
    """bin_sign of an activation, with ACT_CLIP_BETA's clip in training."""
    if ACT_CLIP_BETA <= 0 or not x.requires_grad:
        return bin_sign(x)
    return bin_sign(x, act_clip(float(x.detach().abs().mean()), ACT_CLIP_BETA))


def bin_step(x, t, lo=0.0, hi=1.0):
    return _StepSTE.apply(x, t, lo, hi)


def attention_step(s, col, a, thr):
    """H(A) by the tie-free rule (docs/MODEL-READING.md, item 7): the bit is
    S >= thr * (1e-9 + column sum) in float64 on the float32 values, so two
    equal rows dominating a column give 0 in any summation order (an f32
    quotient A would be exactly 0.5 there). The gradient is bin_step's on A."""
    with torch.no_grad():
        t = torch.tensor(thr, dtype=torch.float32).item()  # the blob keeps an f32
        exact = (s.double() >= t * (ATTN_EPS + col.double())).to(a.dtype)
    h = bin_step(a, thr)
    return h + (exact - h).detach()


def fp_mixing(a):
    """The FP attention map as R = A^T V uses it: A itself (a seam that
    models/attn_probe.py replaces to ablate the mixing, as it replaces
    attention_step for a binary model)."""
    return a


def mean_abs(x, dims, exact):
    """mean |x| over dims (keepdim). exact: float64 then cast to float32 (eval)."""
    if exact:
        return x.detach().double().abs().mean(dim=dims, keepdim=True).float()
    return x.abs().mean(dim=dims, keepdim=True)


def binary_weight(w, exact):
    """(alpha, W_b) of a latent weight [out, in]: alpha = mean|W|, W_b = sign(W - mean W)."""
    if exact:
        w64 = w.detach().double()
        mu = w64.mean()
        alpha = w64.abs().mean().float()
        wb = torch.where(w64 - mu >= 0, 1.0, -1.0).float()
        return alpha, wb
    mu = w.mean()
    alpha = w.abs().mean()
    clip = max(1.0, WEIGHT_CLIP_ALPHA * float(alpha.detach()))
    return alpha, bin_sign(w - mu, clip)


# ---------------------------------------------------------------- layers

def _bn(x, bn, training):
    """BatchNorm over the last (channel) axis of x (..., C)."""
    if training:
        shp = x.shape
        return F.batch_norm(x.reshape(-1, shp[-1]), bn.running_mean, bn.running_var,
                            bn.weight, bn.bias, True, bn.momentum, bn.eps).reshape(shp)
    return bn.weight * (x - bn.running_mean) / torch.sqrt(bn.running_var + BN_EPS) + bn.bias


def _lin(x, conv, bias=True):
    """1x1 conv on tokens x (..., C_in) -> (..., C_out)."""
    w = conv.weight[:, :, 0]
    b = conv.bias if (bias and conv.bias is not None) else None
    return F.linear(x, w, b)


def binary_linear(x, conv, binarizer, thr, training):
    """MODEL.md binary linear on x (B, n, C_in): alpha * beta * (X_b . W_b^T) + b."""
    exact = not training
    alpha, wb = binary_weight(conv.weight[:, :, 0], exact)
    beta = mean_abs(x, (1, 2), exact)  # per cloud, (B, 1, 1)
    m = getattr(conv, ACT_SHIFT_KEY, None)  # outside MODEL.md: see enable_act_shift
    xs = x if m is None else x - m
    xb = act_sign(xs) if binarizer == "sign" else bin_step(xs, thr)
    acc = torch.matmul(xb, wb.t())
    y = (alpha * beta) * acc
    if conv.bias is not None:
        y = y + conv.bias
    return y


class LocalOp(nn.Module):
    """gather_local_*: two conv+BN+ReLU on [f_j - f_c ; f_c], max over neighbours."""

    def __init__(self, c_in, c_out):
        super().__init__()
        self.conv1 = nn.Conv1d(c_in, c_out, 1, bias=False)
        self.conv2 = nn.Conv1d(c_out, c_out, 1, bias=False)
        self.bn1 = nn.BatchNorm1d(c_out)
        self.bn2 = nn.BatchNorm1d(c_out)

    def forward(self, f_j, f_c):
        """f_j (B, M, k, C) neighbour features, f_c (B, M, C) -> (B, M, C_out)."""
        C = f_c.shape[-1]
        if self.training:  # exact rewrite: U f_j + (V - U) f_c
            w = self.conv1.weight[:, :, 0]
            u, v = w[:, :C], w[:, C:]
            y = F.linear(f_j, u) + F.linear(f_c, v - u)[:, :, None, :]
        else:
            fc = f_c[:, :, None, :].expand_as(f_j)
            y = _lin(torch.cat([f_j - fc, fc], dim=-1), self.conv1)
        y = F.relu(_bn(y, self.bn1, self.training))
        y = F.relu(_bn(_lin(y, self.conv2), self.bn2, self.training))
        return y.max(dim=2).values


class SA(nn.Module):
    """Offset-attention block (PCT's SA_Layer names)."""

    def __init__(self, c2, c_qk, variant="shared", binary=None):
        super().__init__()
        self.q_conv = nn.Conv1d(c2, c_qk, 1, bias=False)
        self.k_conv = nn.Conv1d(c2, c_qk, 1, bias=False)
        if variant not in ATTN_VARIANTS:
            raise ValueError(f"attention variant {variant!r}: not one of {ATTN_VARIANTS}")
        want = ATTN_VARIANT_PRECISION.get(variant)
        if want is not None and binary is not None and want != binary:
            raise ValueError(f"attention variant {variant!r} is for "
                             f"{'binary' if want else 'FP'} models only")
        self.variant = variant
        if self.variant != "own_k":
            self.k_conv.weight = self.q_conv.weight
        self.v_conv = nn.Conv1d(c2, c2, 1)
        self.trans_conv = nn.Conv1d(c2, c2, 1)
        self.after_norm = nn.BatchNorm1d(c2)

    def attention(self, x, binary, thr):
        """(Q, E, S, col, A): the queries (binary: sign(Q), the energy's
        integer factors), the energy matrix, its row softmax S, S's column
        sums and the column-normalised map A."""
        own_k = self.variant == "own_k"
        if binary and self.variant == "real_attn":
            q = binary_linear(x, self.q_conv, "h", thr, self.training)
            e = torch.matmul(q, q.transpose(1, 2))
        elif binary:
            q = binary_linear(x, self.q_conv, "h", thr, self.training)
            beta_q = mean_abs(q, (1, 2), not self.training)
            q = act_sign(q)
            if own_k:
                k = binary_linear(x, self.k_conv, "h", thr, self.training)
                beta_k = mean_abs(k, (1, 2), not self.training)
                e = (beta_q * beta_k) * torch.matmul(q, act_sign(k).transpose(1, 2))
            else:
                e = (beta_q * beta_q) * torch.matmul(q, q.transpose(1, 2))
        else:
            q = _lin(x, self.q_conv)
            k = _lin(x, self.k_conv) if own_k else q
            e = torch.matmul(q, k.transpose(1, 2))
        if self.variant == "no_diag":
            eye = torch.eye(e.shape[-1], dtype=torch.bool, device=e.device)
            e = e.masked_fill(eye, float("-inf"))
        z = torch.exp(e - e.max(dim=-1, keepdim=True).values)
        s = z / z.sum(dim=-1, keepdim=True)
        col = s.sum(dim=1, keepdim=True)
        return q, e, s, col, s / (ATTN_EPS + col)  # the last: column-normalised

    def forward(self, x, binary, thr, attn_thr):
        tr = self.training
        _, _, s, col, a = self.attention(x, binary, thr)
        if binary and self.variant == "real_attn":
            v = binary_linear(x, self.v_conv, "h", thr, tr)
            r = torch.matmul(a.transpose(1, 2), v)
            t = binary_linear(x - r, self.trans_conv, "sign", thr, tr)
        elif binary:
            v = binary_linear(x, self.v_conv, "h", thr, tr)
            if getattr(self, "v_log_scale", None) is not None:
                v = v * torch.exp(self.v_log_scale)  # training only: see enable_v_scale
            beta_a = mean_abs(a, (1, 2), not tr)
            beta_v = mean_abs(v, (1, 2), not tr)
            ha = attention_step(s, col, a, attn_thr)
            vs = act_sign(v)
            r = (beta_v * beta_a) * torch.matmul(ha.transpose(1, 2), vs)
            t = binary_linear(x - r, self.trans_conv, "sign", thr, tr)
        elif self.variant == "binary_map":
            v = _lin(x, self.v_conv)
            ha = mean_abs(a, (1, 2), not tr) * attention_step(s, col, a, attn_thr)
            r = torch.matmul(ha.transpose(1, 2), v)
            t = _lin(x - r, self.trans_conv)
        else:
            v = _lin(x, self.v_conv)
            r = torch.matmul(fp_mixing(a).transpose(1, 2), v)
            t = _lin(x - r, self.trans_conv)
        t = F.relu(_bn(t, self.after_norm, tr))
        return x + t


class PtLast(nn.Module):
    def __init__(self, cfg, attn_variant="shared", binary=None):
        super().__init__()
        c2 = cfg.c2
        self.conv1 = nn.Conv1d(c2, c2, 1, bias=False)
        self.conv2 = nn.Conv1d(c2, c2, 1, bias=False)
        self.bn1 = nn.BatchNorm1d(c2)
        self.bn2 = nn.BatchNorm1d(c2)
        for i in range(1, cfg.n_sa + 1):
            self.add_module(f"sa{i}", SA(c2, cfg.c_qk, attn_variant, binary))
        self.n_sa = cfg.n_sa

    def forward(self, f1, binary, thr, attn_thr):
        tr = self.training
        if binary:
            x = F.relu(_bn(binary_linear(f1, self.conv1, "h", thr, tr), self.bn1, tr))
            x = F.relu(_bn(binary_linear(x, self.conv2, "h", thr, tr), self.bn2, tr))
        else:
            x = F.relu(_bn(_lin(f1, self.conv1), self.bn1, tr))
            x = F.relu(_bn(_lin(x, self.conv2), self.bn2, tr))
        outs = []
        for i in range(1, self.n_sa + 1):
            x = getattr(self, f"sa{i}")(x, binary, thr, attn_thr)
            outs.append(x)
        return outs


class BPT(nn.Module):
    def __init__(self, cfg: BPTConfig, binary=True, attn_variant="shared"):
        super().__init__()
        self.cfg = cfg
        self.binary = binary
        self.conv1 = nn.Conv1d(3, cfg.c_emb, 1, bias=False)
        self.conv2 = nn.Conv1d(cfg.c_emb, cfg.c_emb, 1, bias=False)
        self.bn1 = nn.BatchNorm1d(cfg.c_emb)
        self.bn2 = nn.BatchNorm1d(cfg.c_emb)
        self.gather_local_0 = LocalOp(2 * cfg.c_emb, cfg.c1)
        self.gather_local_1 = LocalOp(2 * cfg.c1, cfg.c2)
        self.pt_last = PtLast(cfg, attn_variant, binary)
        self.attn_variant = attn_variant
        self.conv_fuse = nn.Sequential(
            nn.Conv1d((cfg.n_sa + 1) * cfg.c2, cfg.c_fuse, 1, bias=False),
            nn.BatchNorm1d(cfg.c_fuse))
        if cfg.has_head:
            self.head = nn.Linear(cfg.c_fuse, cfg.d_out)

    def forward(self, xyz, geo=None):
        """xyz (B, N, 3) float32 -> descriptors (B, d_out). geo: from geometry()."""
        cfg, tr = self.cfg, self.training
        xyz = xyz.float()
        if geo is None:
            geo = geometry(xyz, cfg)
        thr = float(cfg.act_threshold)
        B = xyz.shape[0]
        ar = torch.arange(B, device=xyz.device)
        n1, c1 = geo["n1"], geo["c1"]
        M1, K1 = n1.shape[1], n1.shape[2]
        # The embedding is per point, so it is computed only on the points that
        # stage 1 reads (neighbours, then centroids): the same values as
        # embedding all N points (in training the BN batch statistics are
        # taken over these points).
        p = torch.cat([xyz[ar[:, None, None], n1].reshape(B, M1 * K1, 3),
                       xyz[ar[:, None], c1]], dim=1)
        f = F.relu(_bn(_lin(p, self.conv1), self.bn1, tr))
        f = F.relu(_bn(_lin(f, self.conv2), self.bn2, tr))
        f_j = f[:, :M1 * K1].reshape(B, M1, K1, -1)
        g = self.gather_local_0(f_j, f[:, M1 * K1:])
        n2, c2 = geo["n2"], geo["c2"]
        f1 = self.gather_local_1(g[ar[:, None, None], n2], g[ar[:, None], c2])
        outs = self.pt_last(f1, self.binary, thr, cfg.attention_threshold)
        z = torch.cat(outs + [f1], dim=-1)
        if self.binary:
            y = binary_linear(z, self.conv_fuse[0], "h", thr, tr)
        else:
            y = _lin(z, self.conv_fuse[0])
        y = _bn(y, self.conv_fuse[1], tr)
        y = torch.where(y >= 0, y, cfg.fuse_slope * y)
        gvec = y.max(dim=1).values
        if cfg.has_head:
            gvec = self.head(gvec) if tr else (
                torch.matmul(self.head.weight, gvec[..., None])[..., 0] + self.head.bias)
        return gvec


# ------------------------------------------------- 180-degree yaw invariance
#
# A weight structure (no change to the computed network): hidden channels come
# in twin pairs (2i, 2i + 1), and every layer commutes with the rotation of the
# cloud by 180 degrees about z, R (x, y, z) = (-x, -y, z), acting on hidden
# features as the twin swap P (c -> c ^ 1):
#   conv1           W[P] = W diag(-1, -1, 1)     (xyz -> twins)
#   hidden layers   W[P][:, P] = W, b[P] = b     (incl. BN gamma, beta, stats)
#   conv_fuse.0     W[:, P] = W                  (twins -> invariant channels)
# Concatenations of even-sized twin blocks ([f_j - f_c; f_c], the fuse input)
# keep the c ^ 1 form, q q^T is invariant under P, softmax, binarizers
# (elementwise; alpha, beta, mean W are permutation invariant) commute with it.
# FPS/kNN see the same squared distances, so the descriptor of R(cloud) equals
# that of the cloud up to float summation order. Each tied weight is kept as
# the projection 0.5 (W + P W P^T) of a free parameter (torch parametrize).


def _twin(n):
    if n % 2:
        raise ValueError(f"flip equivariance needs even channel counts, got {n}")
    return torch.arange(n) ^ 1


class _SymHidden(nn.Module):
    def forward(self, w):
        po = _twin(w.shape[0])
        if w.dim() == 1:
            return 0.5 * (w + w[po])
        return 0.5 * (w + w[po][:, _twin(w.shape[1])])


class _SymXyz(nn.Module):
    def forward(self, w):
        s = torch.tensor([-1.0, -1.0, 1.0], dtype=w.dtype).view(1, 3, *([1] * (w.dim() - 2)))
        return 0.5 * (w + w[_twin(w.shape[0])] * s)


class _SymFuse(nn.Module):
    def forward(self, w):
        return 0.5 * (w + w[:, _twin(w.shape[1])])


def _flip_plan(model):
    """(module, tensor names, parametrization) of every constrained layer."""
    hid = _SymHidden
    plan = [(model.conv1, ("weight",), _SymXyz), (model.bn1, ("weight", "bias"), hid),
            (model.conv2, ("weight",), hid), (model.bn2, ("weight", "bias"), hid)]
    for lo in (model.gather_local_0, model.gather_local_1, model.pt_last):
        for n in ("conv1", "conv2", "bn1", "bn2"):
            m = getattr(lo, n)
            plan.append((m, ("weight",) if n.startswith("conv") else ("weight", "bias"), hid))
    for i in range(1, model.cfg.n_sa + 1):
        sa = getattr(model.pt_last, f"sa{i}")
        plan += [(sa.q_conv, ("weight",), hid), (sa.v_conv, ("weight", "bias"), hid),
                 (sa.trans_conv, ("weight", "bias"), hid), (sa.after_norm, ("weight", "bias"), hid)]
        if sa.variant == "own_k":
            plan.append((sa.k_conv, ("weight",), hid))
    plan.append((model.conv_fuse[0], ("weight",), _SymFuse))
    return plan


def make_flip_equivariant(model):
    """Constrain model (in place) to the twin structure above."""
    from torch.nn.utils import parametrize
    for m, names, cls in _flip_plan(model):
        for n in names:
            parametrize.register_parametrization(m, n, cls())
    symmetrize_bn_stats(model)
    return model


def symmetrize_bn_stats(model):
    """Average the running statistics of twin channels (in place)."""
    with torch.no_grad():
        for m, names, cls in _flip_plan(model):
            if isinstance(m, nn.BatchNorm1d) and cls is _SymHidden:
                for b in (m.running_mean, m.running_var):
                    b.copy_(0.5 * (b + b[_twin(b.shape[0])]))


def is_flip_equivariant(model):
    from torch.nn.utils import parametrize
    return parametrize.is_parametrized(model.conv1)


def binary_latent_weights(model):
    """(name, parameter) of the latent weight of every binary linear, MODEL.md's
    1-bit layers: the transformer's conv1 and conv2, each SA block's q_conv
    (and k_conv), v_conv and trans_conv, and the fuse layer, in that order.
    The parameter is the one the optimiser moves: under the flip-equivariant
    structure, the parametrization's ``original``."""
    from torch.nn.utils import parametrize
    pl = model.pt_last
    mods = [pl.conv1, pl.conv2]
    for i in range(1, model.cfg.n_sa + 1):
        sa = getattr(pl, f"sa{i}")
        mods += [sa.q_conv] + ([sa.k_conv] if sa.variant == "own_k" else []) + [sa.v_conv, sa.trans_conv]
    mods.append(model.conv_fuse[0])
    want = [id(m.parametrizations.weight.original if parametrize.is_parametrized(m, "weight")
               else m.weight) for m in mods]
    by_id = {id(p): (n, p) for n, p in model.named_parameters()}
    return [by_id[i] for i in want]


@torch.no_grad()
def sa_inputs(model, x):
    """[(block, its input)] for every SA block of model on the clouds x (one
    forward pass in model's current mode), for looking inside the attention:
    ``block.attention(input, ...)`` is what the block computed."""
    inputs = []
    hooks = [getattr(model.pt_last, f"sa{i}").register_forward_pre_hook(
        lambda mod, args: inputs.append((mod, args[0]))) for i in range(1, model.cfg.n_sa + 1)]
    try:
        model(x)
    finally:
        for h in hooks:
            h.remove()
    return inputs


V_SCALE_KEY = "v_log_scale"


def enable_v_scale(model):
    """Give every SA block a trainable log-scale g on V (in place; g = 0, so
    the model computes what it did). A training-only reparametrization, not
    a change to MODEL.md: ``exp(g) V`` is ``V`` with ``v_conv``'s latent
    weight and bias scaled by ``exp(g)`` (alpha = mean |W| scales with it,
    ``sign(W - mean W)`` does not change), which is how ``bake`` exports it.
    Why (models/train_logs/lever.prereg.txt): ``R``'s size is ``beta_A
    beta_V``, with ``beta_A`` about ``1 / n``, so Adam's small steps on
    ``v_conv`` can grow ``R`` only slowly; g lets the optimiser set it."""
    for i in range(1, model.cfg.n_sa + 1):
        sa = getattr(model.pt_last, f"sa{i}")
        if getattr(sa, V_SCALE_KEY, None) is None:
            sa.register_parameter(V_SCALE_KEY, nn.Parameter(torch.zeros(())))
    return model


def has_v_scale(sd):
    return any(k.endswith("." + V_SCALE_KEY) for k in sd)


ACT_SHIFT_KEY = "act_shift"
ACT_SHIFT_WHERE = ("trans", "h", "all")


def act_shift_layers(model, where):
    """The binary linears whose input binarizer gets a per-channel shift:
    "trans": every SA block's ``trans_conv`` (input ``x - R``, sign); "h":
    the layers with an H input, ``pt_last.conv1``, ``pt_last.conv2``, every
    ``q_conv`` and ``v_conv`` and ``conv_fuse.0``; "all": both (every
    binarized activation but the energy's and ``V``'s signs and the map's H)."""
    if where not in ACT_SHIFT_WHERE:
        raise ValueError(f"act shift {where!r}: not one of {ACT_SHIFT_WHERE}")
    pl = model.pt_last
    sas = [getattr(pl, f"sa{i}") for i in range(1, model.cfg.n_sa + 1)]
    trans = [sa.trans_conv for sa in sas]
    h = [pl.conv1, pl.conv2] + [c for sa in sas for c in (sa.q_conv, sa.v_conv)] + [model.conv_fuse[0]]
    return {"trans": trans, "h": h, "all": h + trans}[where]


def enable_act_shift(model, where):
    """OUTSIDE MODEL.md (an experiment; export.py refuses it): a trainable
    per-channel shift m on the input binarizer of the layers of
    ``act_shift_layers(model, where)``, ``sign(X - m)`` or ``H(X - m >=
    act_threshold)`` instead of ``sign(X)`` / ``H(X >= act_threshold)``
    (``beta = mean |X|`` unchanged), m = 0 at the start, so the model
    computes what it did. A learnable threshold per channel, like ReActNet's
    RSign. Why (models/train_logs/shift.prereg.txt): ``trans_conv``'s input
    ``sign(x - R)`` is constant in 15-52 % of v8's channels
    (docs/MODEL-READING.md). In a flip-equivariant model m is tied across
    twin channels like a bias. In place; returns model."""
    from torch.nn.utils import parametrize
    for conv in act_shift_layers(model, where):
        if getattr(conv, ACT_SHIFT_KEY, None) is None:
            conv.register_parameter(ACT_SHIFT_KEY, nn.Parameter(torch.zeros(conv.weight.shape[1])))
            if is_flip_equivariant(model):
                parametrize.register_parametrization(conv, ACT_SHIFT_KEY, _SymHidden())
    return model


def is_act_shift_name(name):
    """True for a state-dict / parameter name of an act shift (plain, or the
    free parameter of a flip-equivariant model's tied shift)."""
    return name.endswith("." + ACT_SHIFT_KEY) or name.endswith(f".parametrizations.{ACT_SHIFT_KEY}.original")


def act_shift_of(sd):
    """The enable_act_shift ``where`` of a state dict's model, or None."""
    keys = [k for k in sd if is_act_shift_name(k)]
    if not keys:
        return None
    trans, h = any("trans_conv" in k for k in keys), any("conv_fuse" in k for k in keys)
    return "all" if trans and h else ("h" if h else "trans")


def bake(model):
    """A plain BPT (no parametrizations, no V log-scale: folded into
    ``v_conv``) computing what ``model`` computes, with symmetrized BN
    statistics; ``model`` itself is left untouched."""
    plain = BPT(model.cfg, binary=model.binary, attn_variant=model.attn_variant)
    where = act_shift_of(model.state_dict())
    if where is not None:
        enable_act_shift(plain, where)
    sd = {}
    with torch.no_grad():
        for name in plain.state_dict():
            mod_path, _, leaf = name.rpartition(".")
            if mod_path.endswith("k_conv") and model.attn_variant != "own_k":  # K = Q
                mod_path = mod_path[:-len("k_conv")] + "q_conv"
            mod = model.get_submodule(mod_path)
            sd[name] = getattr(mod, leaf).detach().clone()
        for i in range(1, model.cfg.n_sa + 1):
            g = getattr(getattr(model.pt_last, f"sa{i}"), V_SCALE_KEY, None)
            if g is not None:
                for leaf in ("weight", "bias"):
                    sd[f"pt_last.sa{i}.v_conv.{leaf}"] *= torch.exp(g.detach())
    plain.load_state_dict(sd)
    if is_flip_equivariant(model):
        symmetrize_bn_stats(plain)
    return plain.train(model.training)


def export_state_dict(model):
    """Float32 tensors with MODEL.md's names (k_conv dropped: it is q_conv)."""
    sd = {}
    for k, v in model.state_dict().items():
        if k.endswith("num_batches_tracked") or k.endswith("k_conv.weight"):
            continue
        sd[k] = v.detach().float().contiguous().clone()
    return sd


def config_from_state_dict(sd, **geo):
    """BPTConfig read off the tensor shapes (geometry fields from kwargs)."""
    c_emb = sd["conv1.weight"].shape[0]
    c1 = sd["gather_local_0.conv1.weight"].shape[0]
    c2 = sd["gather_local_1.conv1.weight"].shape[0]
    n_sa = 0
    while f"pt_last.sa{n_sa + 1}.v_conv.weight" in sd:
        n_sa += 1
    q = sd.get("pt_last.sa1.q_conv.weight", sd.get("pt_last.sa1.k_conv.weight"))
    c_fuse = sd["conv_fuse.0.weight"].shape[0]
    d_out = sd["head.weight"].shape[0] if "head.weight" in sd else 0
    return BPTConfig(c_emb=c_emb, c1=c1, c2=c2, n_sa=n_sa, c_qk=q.shape[0],
                     c_fuse=c_fuse, d_out=d_out, **geo)


def load_model(sd, binary, **geo):
    """A BPT in eval mode from a state dict (names of MODEL.md, k_conv optional)."""
    sd = {k[len("module."):] if k.startswith("module.") else k: v for k, v in sd.items()}
    cfg = config_from_state_dict(sd, **geo)
    m = BPT(cfg, binary=binary)
    full = dict(sd)
    for i in range(1, cfg.n_sa + 1):
        q, k = f"pt_last.sa{i}.q_conv.weight", f"pt_last.sa{i}.k_conv.weight"
        if q not in full:
            full[q] = full[k]
        full[k] = full[q]
    for k, v in list(full.items()):
        if k.endswith(".weight") and "conv" in k and v.dim() == 2:
            full[k] = v[:, :, None]
    missing, unexpected = m.load_state_dict(full, strict=False)
    missing = [k for k in missing if not k.endswith("num_batches_tracked")]
    if missing:
        raise ValueError(f"missing tensors: {missing}")
    return m.eval()


def load_exported(path, binary=None):
    """A BPT in eval mode from a safetensors file written by export.py: the
    geometry options come from its ``bpt_config`` metadata; ``binary``
    defaults to the ``trained_binary`` metadata."""
    import json
    from safetensors import safe_open
    from safetensors.torch import load_file
    with safe_open(path, "pt") as fh:
        meta = fh.metadata() or {}
    cfg = json.loads(meta["bpt_config"]) if "bpt_config" in meta else {}
    geo = {k: cfg[k] for k in ("s1_points", "s1_k", "s2_points", "s2_k", "fuse_slope",
                               "act_threshold", "attn_threshold") if k in cfg}
    if binary is None:
        binary = meta.get("trained_binary", "True") == "True"
    sd = {k: v.float() for k, v in load_file(path).items()}
    return load_model(sd, binary, **geo)

