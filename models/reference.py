#!/usr/bin/env python3
"""NumPy reference of the BPT model contract (/work/shared/spec/MODEL.md).

Written from the contract alone, as plain whole-tensor code: every step is
named as in MODEL.md so a reader with the page open can follow it. Two
precisions:

* ``binary``: "binary semantics in float". Every binarized value is an exact
  +-1 / 0 / 1 and every binary dot product is an exact integer (computed in
  float64, whose integers are exact far beyond these sizes), scaled by
  ``alpha * beta`` in float32.
* ``fp``: the full-precision PCT counterpart: no binarization at all.

Fixed readings of the contract (the Rust runtime follows the same):

* squared distance ``d = (dx*dx + dy*dy) + dz*dz`` in float32, no FMA;
* FPS starts at index 0, ``mindist`` is float32, initialised to +inf and
  updated with ``min`` after every pick (the pick itself becomes 0); the next
  pick is the lowest-index argmax, so an all-zero ``mindist`` (duplicates)
  picks index 0 again and centroids repeat;
* kNN is a stable argsort of the squared distances (ties: lowest index);
* every mean (``alpha``, ``mu_W``, ``beta``) is taken in float64 over the
  float32 values and cast to float32; ``W_b = sign(W - mu_W)`` is evaluated in
  float64;
* ``sign(x) = +1 if x >= 0 else -1`` (so ``-0.0 -> +1``),
  ``H(x) = 1 if x >= act_threshold else 0``; the attention map's ``H(A)``
  uses ``attn_threshold`` (default: ``act_threshold``; docs/MODEL-READING.md,
  item 5);
* a binary linear is ``Y = ((alpha * beta) * int) + b`` in float32;
* BN is ``((gamma * (x - mean)) / sqrt(var + 1e-5)) + beta`` in float32;
* softmax is per row of E, float32, with the row max subtracted; the column
  normalisation is ``A = S / (1e-9 + S.sum(axis=0))``;
* ``E = (beta_Q * beta_Q) * int`` and ``R = (beta_V * beta_A) * int``.

CLI::

    python3 models/reference.py CKPT CLOUD.npy... [--precision binary|fp]
        [--s1-points 512] [--s1-k 32] [--s2-points 256] [--s2-k 32]
        [--fuse-slope 0.2] [--act-threshold 0.5] [--attn-threshold T] [--json] [--trace]

``--trace`` writes one JSON object per pipeline stage to stderr (sums, set-bit
counts of every binarized activation, the beta values, integer dot-product
checksums) for debugging another implementation against this one.
"""

import argparse
import json
import re
import struct
import sys

import numpy as np

F32 = np.float32
F64 = np.float64
BN_EPS = 1e-5
ATTN_EPS = 1e-9


# ---------------------------------------------------------------- checkpoint

def _read_safetensors_raw(path):
    """Minimal safetensors reader: 8-byte LE header length, JSON header, data.

    Used when ``safetensors.numpy`` cannot represent a dtype (bf16).
    """
    with open(path, "rb") as fh:
        blob = fh.read()
    (hlen,) = struct.unpack("<Q", blob[:8])
    header = json.loads(blob[8:8 + hlen].decode("utf-8"))
    data = memoryview(blob)[8 + hlen:]
    dtypes = {"F64": "<f8", "F32": "<f4", "F16": "<f2", "I64": "<i8",
              "I32": "<i4", "I16": "<i2", "I8": "i1", "U8": "u1",
              "BOOL": "?"}
    out = {}
    for name, info in header.items():
        if name == "__metadata__":
            continue
        start, end = info["data_offsets"]
        raw = data[start:end]
        shape = tuple(info["shape"])
        if info["dtype"] == "BF16":
            bits = np.frombuffer(raw, dtype="<u2").astype(np.uint32) << 16
            arr = bits.view(F32)
        elif info["dtype"] in dtypes:
            arr = np.frombuffer(raw, dtype=dtypes[info["dtype"]])
        else:
            raise ValueError(f"{name}: unsupported dtype {info['dtype']}")
        out[name] = arr.reshape(shape).copy()
    return out


def load_checkpoint(path):
    """Load a safetensors state dict as float32 numpy arrays.

    Strips a ``module.`` prefix, casts f16/bf16/f64 to float32, squeezes conv
    weights ``[out, in, 1]`` to ``[out, in]``. Integer tensors (e.g.
    ``num_batches_tracked``) are kept as they are.
    """
    try:
        from safetensors.numpy import load_file
        raw = load_file(path)
    except (TypeError, ValueError, ImportError):
        raw = _read_safetensors_raw(path)
    sd = {}
    for name, arr in raw.items():
        if name.startswith("module."):
            name = name[len("module."):]
        arr = np.asarray(arr)
        if arr.dtype.kind == "f":
            arr = arr.astype(F32)
        if name.endswith(".weight") and arr.ndim == 3 and arr.shape[-1] == 1:
            arr = arr[:, :, 0]
        if name in sd:
            raise ValueError(f"{name}: present twice (with and without 'module.')")
        sd[name] = np.array(arr, order="C")
    return sd


def _bn_names(prefix):
    return [f"{prefix}.{s}" for s in ("weight", "bias", "running_mean", "running_var")]


def _qk_weight(sd, i):
    """The shared q_conv/k_conv weight of block i (either name may be missing)."""
    q = sd.get(f"pt_last.sa{i}.q_conv.weight")
    k = sd.get(f"pt_last.sa{i}.k_conv.weight")
    if q is not None and k is not None and not np.array_equal(q, k):
        raise ValueError(f"pt_last.sa{i}.q_conv.weight and k_conv.weight differ")
    return q if q is not None else k


def config_from_checkpoint(sd, s1_points=512, s1_k=32, s2_points=256, s2_k=32,
                           fuse_slope=0.2, act_threshold=0.5, attn_threshold=None):
    """Read the configuration off the tensor shapes and check every tensor.

    Raises ValueError naming a missing or misshaped tensor; warns (stderr)
    about tensors that are not part of the model.
    """
    def shape_of(name):
        if name not in sd:
            raise ValueError(f"missing tensor {name}")
        return sd[name].shape

    c_emb = shape_of("conv1.weight")[0]
    c1 = shape_of("gather_local_0.conv1.weight")[0]
    c2 = shape_of("gather_local_1.conv1.weight")[0]
    blocks = [re.match(r"pt_last\.sa(\d+)\.", k) for k in sd]
    n_sa = max([int(m.group(1)) for m in blocks if m], default=0)
    if n_sa == 0:
        raise ValueError("missing tensor pt_last.sa1.v_conv.weight")
    qk = _qk_weight(sd, 1)
    if qk is None:
        raise ValueError("missing tensor pt_last.sa1.q_conv.weight (or k_conv.weight)")
    c_qk = qk.shape[0]
    c_fuse = shape_of("conv_fuse.0.weight")[0]
    has_head = "head.weight" in sd or "head.bias" in sd
    d_out = shape_of("head.weight")[0] if has_head else c_fuse

    expect = {}

    def conv(name, cout, cin):
        expect[name] = (cout, cin)

    def bn(prefix, c):
        for n in _bn_names(prefix):
            expect[n] = (c,)

    conv("conv1.weight", c_emb, 3)
    bn("bn1", c_emb)
    conv("conv2.weight", c_emb, c_emb)
    bn("bn2", c_emb)
    conv("gather_local_0.conv1.weight", c1, 2 * c_emb)
    bn("gather_local_0.bn1", c1)
    conv("gather_local_0.conv2.weight", c1, c1)
    bn("gather_local_0.bn2", c1)
    conv("gather_local_1.conv1.weight", c2, 2 * c1)
    bn("gather_local_1.bn1", c2)
    conv("gather_local_1.conv2.weight", c2, c2)
    bn("gather_local_1.bn2", c2)
    conv("pt_last.conv1.weight", c2, c2)
    bn("pt_last.bn1", c2)
    conv("pt_last.conv2.weight", c2, c2)
    bn("pt_last.bn2", c2)
    optional = set()
    for i in range(1, n_sa + 1):
        p = f"pt_last.sa{i}"
        if _qk_weight(sd, i) is None:
            raise ValueError(f"missing tensor {p}.q_conv.weight (or k_conv.weight)")
        for n in (f"{p}.q_conv.weight", f"{p}.k_conv.weight"):
            expect[n] = (c_qk, c2)
            optional.add(n)
        conv(f"{p}.v_conv.weight", c2, c2)
        expect[f"{p}.v_conv.bias"] = (c2,)
        conv(f"{p}.trans_conv.weight", c2, c2)
        expect[f"{p}.trans_conv.bias"] = (c2,)
        bn(f"{p}.after_norm", c2)
    conv("conv_fuse.0.weight", c_fuse, (n_sa + 1) * c2)
    bn("conv_fuse.1", c_fuse)
    if has_head:
        expect["head.weight"] = (d_out, c_fuse)
        expect["head.bias"] = (d_out,)

    for name, shape in expect.items():
        if name not in sd:
            if name in optional:
                continue
            raise ValueError(f"missing tensor {name}")
        if tuple(sd[name].shape) != shape:
            raise ValueError(f"tensor {name} has shape {list(sd[name].shape)}, "
                             f"expected {list(shape)}")
        if sd[name].dtype != F32:
            raise ValueError(f"tensor {name} is not floating point")
    for name in sorted(sd):
        if name not in expect and not name.endswith(".num_batches_tracked"):
            print(f"warning: ignoring unused tensor {name}", file=sys.stderr)

    if s2_k > s1_points:
        raise ValueError(f"s2_k = {s2_k} > s1_points = {s1_points}")
    for key, v in (("s1_points", s1_points), ("s1_k", s1_k),
                   ("s2_points", s2_points), ("s2_k", s2_k)):
        if v < 1:
            raise ValueError(f"{key} must be >= 1")
    return dict(c_emb=c_emb, c1=c1, c2=c2, n_sa=n_sa, c_qk=c_qk, c_fuse=c_fuse,
                d_out=d_out, has_head=has_head,
                s1_points=s1_points, s1_k=s1_k, s2_points=s2_points, s2_k=s2_k,
                fuse_slope=float(fuse_slope), act_threshold=float(act_threshold),
                attn_threshold=float(act_threshold if attn_threshold is None
                                     else attn_threshold))


# ---------------------------------------------------------------- geometry

def sq_dist(p, c):
    """Squared distances (float32) from points p (M,3) to one point c (3,)."""
    dx = p[:, 0] - c[0]
    dy = p[:, 1] - c[1]
    dz = p[:, 2] - c[2]
    return (dx * dx + dy * dy) + dz * dz


def fps(xyz, m):
    """Farthest point sampling: m indices into xyz, starting at index 0."""
    mindist = np.full(xyz.shape[0], np.inf, dtype=F32)
    picks = np.empty(m, dtype=np.int64)
    cur = 0
    for t in range(m):
        picks[t] = cur
        mindist = np.minimum(mindist, sq_dist(xyz, xyz[cur]))
        cur = int(np.argmax(mindist))  # lowest index on a tie
    return picks


def knn(xyz, centroids, k):
    """For each centroid (index into xyz), its k nearest indices (stable)."""
    if k > xyz.shape[0]:
        raise ValueError(f"k = {k} neighbours requested among {xyz.shape[0]} points")
    d = np.stack([sq_dist(xyz, xyz[c]) for c in centroids])
    return np.argsort(d, axis=1, kind="stable")[:, :k]


# ---------------------------------------------------------------- arithmetic

class Arith:
    """The float32 reductions of the real arithmetic.

    The default uses NumPy's own orders (BLAS for 1x1 convs). With alt=True
    the same float32 values are reduced in other orders (convs sequential over
    input channels, softmax row sums sequential, column sums from the last
    row) and exp is evaluated in float64 and rounded, as another
    implementation might do it. make_fixtures runs both and requires the same
    bits from each, so no golden bit sits within rounding of its threshold.
    """

    def __init__(self, alt=False):
        self.alt = alt

    def conv(self, x, w, b=None):
        """1x1 conv on tokens x (n, C_in): y = x W^T (+ b), float32."""
        w = w.astype(F32)
        if self.alt:
            y = np.zeros((x.shape[0], w.shape[0]), dtype=F32)
            for c in range(w.shape[1]):
                y = y + x[:, c:c + 1] * w[None, :, c]
        else:
            y = x @ w.T
        return y if b is None else y + b.astype(F32)

    def exp(self, x):
        return np.exp(x.astype(F64)).astype(F32) if self.alt else np.exp(x)

    def row_sum(self, x):
        return np.cumsum(x, axis=1)[:, -1:] if self.alt else x.sum(axis=1, keepdims=True)

    def col_sum(self, x):
        return np.cumsum(x[::-1], axis=0)[-1:] if self.alt else x.sum(axis=0, keepdims=True)


# ---------------------------------------------------------------- real layers

def bn(sd, prefix, y, hook=None):
    """Inference BatchNorm, literally gamma * (x - mean) / sqrt(var + eps) + beta."""
    if hook is not None:
        hook(prefix, y)
    gamma, beta, mean, var = (sd[n].astype(F32) for n in _bn_names(prefix))
    return gamma * (y - mean) / np.sqrt(var + F32(BN_EPS)) + beta


def relu(x):
    return np.maximum(x, F32(0))


def mean_abs(x):
    """mean |x| in float64 over the float32 values, cast to float32."""
    return F32(np.mean(np.abs(x.astype(F64))))


def softmax_rows(e, ar):
    """Row softmax of E in float32 with the row max subtracted."""
    z = ar.exp(e - e.max(axis=1, keepdims=True))
    return z / ar.row_sum(z)


def column_normalise(s, ar):
    """A[i][j] = S[i][j] / (1e-9 + sum_i' S[i'][j]); returns (A, column sums)."""
    col = ar.col_sum(s)
    return s / (F32(ATTN_EPS) + col), col


def attention_bits(s, col, thr):
    """H(A) by the tie-free rule (docs/MODEL-READING.md, item 7):
    S[i][j] >= thr * (1e-9 + col[j]) in float64 on the float32 values, as float64."""
    bound = F64(thr) * (ATTN_EPS + col.astype(F64))
    return np.where(s.astype(F64) >= bound, 1.0, 0.0)


# ---------------------------------------------------------------- binarizers

def sign(x):
    """+1 where x >= 0 (including -0.0), -1 elsewhere, as float64."""
    return np.where(x >= 0, 1.0, -1.0)


def heaviside(x, thr):
    """1 where x >= thr, else 0, as float64."""
    return np.where(x >= thr, 1.0, 0.0)


def _margin(x, thr):
    """Smallest |x - thr|: how close a binarizer came to flipping a bit."""
    return float(np.min(np.abs(x.astype(F64) - thr))) if x.size else float("inf")


class Trace:
    """Collects one record per stage; prints them when given a stream."""

    def __init__(self, records=None, stream=None):
        self.records = records if records is not None else []
        self.stream = stream

    def __call__(self, stage, **kv):
        rec = {"stage": stage}
        for k, v in kv.items():
            if isinstance(v, (np.floating, float)):
                v = float(v)
            elif isinstance(v, np.integer):
                v = int(v)
            elif isinstance(v, np.ndarray):
                v = v.tolist()
            rec[k] = v
        self.records.append(rec)
        if self.stream is not None:
            print(json.dumps(rec), file=self.stream)


def _summ(x):
    x64 = x.astype(F64)
    return dict(shape=list(x.shape), sum=float(x64.sum()), mean=float(x64.mean()),
                max=float(x64.max()), min=float(x64.min()))


def binary_linear(w, x, binarizer, thr, trace, name, bias=None):
    """Binary linear of MODEL.md: Y = (alpha * beta) * (X_b . W_b^T) + b.

    binarizer is "sign" (signed input) or "h" ({0,1} input, x >= thr).
    """
    w64 = w.astype(F64)
    mu_w = np.mean(w64)
    alpha = F32(np.mean(np.abs(w64)))
    w_b = np.where(w64 - mu_w >= 0, 1.0, -1.0)
    beta = mean_abs(x)
    if binarizer == "sign":
        x_b = sign(x)
        margin = _margin(x, 0.0)
    else:
        x_b = heaviside(x, thr)
        margin = _margin(x, thr)
    ones = int(np.count_nonzero(x_b > 0))
    acc = x_b @ w_b.T  # exact integers (float64)
    y = (alpha * beta) * acc.astype(F32)
    if bias is not None:
        y = y + bias.astype(F32)
    trace(name, binarizer=binarizer, in_ones=ones, in_total=int(x.size),
          in_ones_frac=ones / x.size, margin=margin, alpha=alpha, beta=beta,
          mu_w=F32(mu_w), w_ones=int(np.count_nonzero(w_b > 0)),
          acc_sum=int(acc.sum()), acc_abs_sum=int(np.abs(acc).sum()),
          acc_first=acc.reshape(-1)[:4].astype(np.int64))
    return y


# ---------------------------------------------------------------- pipeline

def group(xyz, feats, m, k, trace, name):
    """FPS + kNN + [f_j - f_c ; f_c] vectors: returns (centroids, (m, k, 2C))."""
    cent = fps(xyz, m)
    nbr = knn(xyz, cent, k)
    f_c = feats[cent][:, None, :]
    f_j = feats[nbr]
    v = np.concatenate([f_j - f_c, np.broadcast_to(f_c, f_j.shape)], axis=-1)
    trace(f"{name}.fps", n=int(xyz.shape[0]), m=int(m), idx_sum=int(cent.sum()),
          distinct=int(np.unique(cent).size), first=cent[:8])
    trace(f"{name}.knn", k=int(k), idx_sum=int(nbr.sum()), first=nbr[0, :8])
    return cent, v


def conv_bn_relu(sd, x, conv_name, bn_prefix, ar, hook):
    return relu(bn(sd, bn_prefix, ar.conv(x, sd[conv_name]), hook))


def local_op(sd, v, prefix, ar, hook):
    """Two conv+BN+ReLU on every neighbour vector, then max over neighbours."""
    m, k, c = v.shape
    y = v.reshape(m * k, c)
    y = conv_bn_relu(sd, y, f"{prefix}.conv1.weight", f"{prefix}.bn1", ar, hook)
    y = conv_bn_relu(sd, y, f"{prefix}.conv2.weight", f"{prefix}.bn2", ar, hook)
    return y.reshape(m, k, -1).max(axis=1)


def offset_attention(sd, cfg, i, x, precision, ar, trace, hook):
    """SA_i of MODEL.md; returns x + T."""
    p = f"pt_last.sa{i}"
    thr = F32(cfg["act_threshold"])
    thr_a = F32(cfg.get("attn_threshold", cfg["act_threshold"]))
    if hook is not None:
        hook(f"{p}.q_conv", x)
    w_q = _qk_weight(sd, i)
    w_v, b_v = sd[f"{p}.v_conv.weight"], sd[f"{p}.v_conv.bias"]
    w_t, b_t = sd[f"{p}.trans_conv.weight"], sd[f"{p}.trans_conv.bias"]
    if precision == "binary":
        q = binary_linear(w_q, x, "h", thr, trace, f"{p}.q_conv")
        v = binary_linear(w_v, x, "h", thr, trace, f"{p}.v_conv", bias=b_v)
        beta_q = mean_abs(q)
        q_s = sign(q)
        e_int = q_s @ q_s.T  # exact integers
        e = (beta_q * beta_q) * e_int.astype(F32)
        s = softmax_rows(e, ar)
        a, col = column_normalise(s, ar)
        beta_a = mean_abs(a)
        h_a = attention_bits(s, col, thr_a)
        beta_v = mean_abs(v)
        v_s = sign(v)
        r_int = h_a.T @ v_s  # R[j][c] = sum_i sign(V[i][c]) H(A[i][j]), exact
        r = (beta_v * beta_a) * r_int.astype(F32)
        trace(f"{p}.attention", beta_q=beta_q, q_pos=int(np.count_nonzero(q >= 0)),
              q_total=int(q.size),
              e_int_sum=int(e_int.sum()), e_int_abs_sum=int(np.abs(e_int).sum()),
              s_diag_mean=float(np.mean(np.diag(s).astype(F64))),
              a_max=float(a.max()), a_ones=int(np.count_nonzero(h_a)),
              a_cols_with_one=int(np.count_nonzero(h_a.sum(axis=0))),
              a_margin=_margin(a, thr_a), beta_a=beta_a, beta_v=beta_v,
              v_pos=int(np.count_nonzero(v >= 0)), v_total=int(v.size),
              v_margin=_margin(v, 0.0),
              r_int_sum=int(r_int.sum()), r_int_abs_sum=int(np.abs(r_int).sum()))
        t = binary_linear(w_t, x - r, "sign", thr, trace, f"{p}.trans_conv", bias=b_t)
    else:
        q = ar.conv(x, w_q)
        v = ar.conv(x, w_v, b_v)
        e = q @ q.T
        s = softmax_rows(e, ar)
        a, _ = column_normalise(s, ar)
        r = a.T @ v  # R[j][c] = sum_i V[i][c] A[i][j]
        trace(f"{p}.attention", e=_summ(e),
              e_row_std=float(e.astype(F64).std(axis=1).mean()),
              s_rowmax_mean=float(s.max(axis=1).astype(F64).mean()),
              s_argmax_distinct=int(np.unique(s.argmax(axis=1)).size),
              a_max=float(a.max()), r=_summ(r))
        t = ar.conv(x - r, w_t, b_t)
    t = relu(bn(sd, f"{p}.after_norm", t, hook))
    x = x + t
    trace(f"{p}.out", **_summ(x))
    return x


def describe(sd, cfg, points, precision="binary", trace=None, hook=None,
             alt_rounding=False):
    """The descriptor (d_out,) float32 of one cloud points (N, 3).

    trace: a list (records appended) or a Trace. hook(name, y), if given, is
    called with the input of every BN (name = its prefix) and of every q_conv
    (name = "pt_last.sa{i}.q_conv") before they are used: make_fixtures uses it
    to calibrate random weights. alt_rounding: see Arith.
    """
    if precision not in ("binary", "fp"):
        raise ValueError(f"unknown precision {precision!r}")
    if not isinstance(trace, Trace):
        trace = Trace(trace)
    ar = Arith(alt_rounding)
    pts = np.asarray(points, dtype=F32)
    if pts.ndim != 2 or pts.shape[1] != 3 or pts.shape[0] == 0:
        raise ValueError(f"points must be (N, 3), got {pts.shape}")
    thr = F32(cfg["act_threshold"])

    # 1. embedding (real)
    f = conv_bn_relu(sd, pts, "conv1.weight", "bn1", ar, hook)
    f = conv_bn_relu(sd, f, "conv2.weight", "bn2", ar, hook)
    trace("embedding", **_summ(f))

    # 2-3. stage 1 grouping and local op
    c1, v = group(pts, f, cfg["s1_points"], cfg["s1_k"], trace, "stage1")
    g = local_op(sd, v, "gather_local_0", ar, hook)
    xyz1 = pts[c1]
    trace("stage1.out", **_summ(g))

    # 4. stage 2 on the stage-1 tokens
    _, v = group(xyz1, g, cfg["s2_points"], cfg["s2_k"], trace, "stage2")
    f1 = local_op(sd, v, "gather_local_1", ar, hook)
    trace("F1", **_summ(f1), h_ones=int(np.count_nonzero(f1 >= thr)))

    # 5. transformer module
    if precision == "binary":
        x = binary_linear(sd["pt_last.conv1.weight"], f1, "h", thr, trace, "pt_last.conv1")
        x = relu(bn(sd, "pt_last.bn1", x, hook))
        x = binary_linear(sd["pt_last.conv2.weight"], x, "h", thr, trace, "pt_last.conv2")
        x = relu(bn(sd, "pt_last.bn2", x, hook))
    else:
        x = conv_bn_relu(sd, f1, "pt_last.conv1.weight", "pt_last.bn1", ar, hook)
        x = conv_bn_relu(sd, x, "pt_last.conv2.weight", "pt_last.bn2", ar, hook)
    trace("pt_last.x0", **_summ(x))
    outs = []
    for i in range(1, cfg["n_sa"] + 1):
        x = offset_attention(sd, cfg, i, x, precision, ar, trace, hook)
        outs.append(x)
    z = np.concatenate(outs + [f1], axis=1)

    # 6. fuse and pool
    if precision == "binary":
        y = binary_linear(sd["conv_fuse.0.weight"], z, "h", thr, trace, "conv_fuse")
    else:
        y = ar.conv(z, sd["conv_fuse.0.weight"])
    y = bn(sd, "conv_fuse.1", y, hook)
    y = np.where(y >= 0, y, F32(cfg["fuse_slope"]) * y)
    gvec = y.max(axis=0)
    trace("pool", **_summ(gvec))

    # 7. head (real, optional)
    if cfg["has_head"]:
        gvec = sd["head.weight"].astype(F32) @ gvec + sd["head.bias"].astype(F32)
    out = gvec.astype(F32)
    trace("descriptor", **_summ(out))
    return out


# ---------------------------------------------------------------- CLI

def main(argv=None):
    ap = argparse.ArgumentParser(description="NumPy reference of MODEL.md")
    ap.add_argument("ckpt")
    ap.add_argument("clouds", nargs="+")
    ap.add_argument("--precision", choices=("binary", "fp"), default="binary")
    ap.add_argument("--s1-points", type=int, default=512)
    ap.add_argument("--s1-k", type=int, default=32)
    ap.add_argument("--s2-points", type=int, default=256)
    ap.add_argument("--s2-k", type=int, default=32)
    ap.add_argument("--fuse-slope", type=float, default=0.2)
    ap.add_argument("--act-threshold", type=float, default=0.5)
    ap.add_argument("--attn-threshold", type=float, default=None,
                    help="H(A) of the attention map (default: --act-threshold)")
    ap.add_argument("--json", action="store_true", help="one JSON line per cloud")
    ap.add_argument("--trace", action="store_true", help="per-stage summaries on stderr")
    args = ap.parse_args(argv)

    sd = load_checkpoint(args.ckpt)
    cfg = config_from_checkpoint(sd, args.s1_points, args.s1_k, args.s2_points,
                                 args.s2_k, args.fuse_slope, args.act_threshold,
                                 args.attn_threshold)
    if args.trace:
        print(json.dumps({"stage": "config", **cfg}), file=sys.stderr)
    for path in args.clouds:
        pts = np.load(path)
        tr = Trace(stream=sys.stderr) if args.trace else None
        if tr is not None:
            print(json.dumps({"stage": "cloud", "cloud": path,
                              "n": int(pts.shape[0])}), file=sys.stderr)
        d = describe(sd, cfg, pts, args.precision, trace=tr)
        if args.json:
            print(json.dumps({"cloud": path, "descriptor": [float(v) for v in d]}))
        else:
            print(path, " ".join(repr(float(v)) for v in d))


if __name__ == "__main__":
    main()
