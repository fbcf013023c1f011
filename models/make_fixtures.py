#!/usr/bin/env python3
"""Deterministic generator of the golden fixtures under tests/fixtures/.

    python3 models/make_fixtures.py            # writes tests/fixtures/ (about 1 min)
    python3 models/make_fixtures.py --check    # regenerate elsewhere, compare bytes

The checkpoints are random but not degenerate. Weights are drawn with fixed
seeds, then calibrated in one forward pass over three calibration clouds (not
among the fixtures) run in lock step: every BN's running statistics follow
its pooled input, as a trained network's would, and every q_conv is rescaled
to set how sharp the attention is. The per-layer BN offsets and attention
targets in TUNING were tuned by hand against the health table printed at the
end, which comes from the reference's trace on the fixture clouds and the
files as written: every binarized activation has 5-95 % ones, H(A) has set
bits in every block on every cloud, descriptors of different clouds differ.

Every golden is computed from the checkpoint file as written (so f16 / bf16 /
f64 rounding is part of it) with models/reference.py, and every cloud is run
a second time with other float32 reduction orders: binary goldens must come
out with the same bits (no bit within rounding of its threshold). On x86-64
the script pins NumPy and OpenBLAS to their baseline code paths (below), so
that ``--check`` gives the same bytes on any x86-64 CPU.
"""

import argparse
import json
import os
import platform
import shutil
import struct
import sys
import tempfile
import threading
import time

# The float results (calibration sums, softmax, matmul) must not depend on the
# CPU: NumPy dispatches AVX2 / AVX-512 variants of its loops and OpenBLAS picks
# kernels per CPU, and their roundings differ (an AVX-512 Xeon and an AVX2 EPYC
# wrote different bytes). Pin both to the x86-64-v2 baseline before NumPy loads,
# so that the same fixtures come out on every x86-64 machine.
if platform.machine().lower() in ("x86_64", "amd64"):
    os.environ["NPY_DISABLE_CPU_FEATURES"] = "X86_V3 X86_V4 AVX512_ICL AVX512_SPR"
    os.environ["OPENBLAS_CORETYPE"] = "Nehalem"
os.environ["OPENBLAS_NUM_THREADS"] = "1"

import numpy as np  # noqa: E402
from safetensors.numpy import save_file

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
import reference as ref  # noqa: E402

ROOT = os.path.dirname(HERE)
FIX = os.path.join(ROOT, "tests", "fixtures")

DEFAULT = dict(c_emb=64, c1=128, c2=256, n_sa=4, c_qk=64, c_fuse=1024, d_out=256,
               opts=dict(s1_points=512, s1_k=32, s2_points=256, s2_k=32))
SMALL = dict(c_emb=16, c1=32, c2=48, n_sa=2, c_qk=12, c_fuse=80, d_out=None,
             opts=dict(s1_points=64, s1_k=8, s2_points=32, s2_k=8))

# Per checkpoint: the mean of each BN family's beta; the attention sharpness
# per block (binary: beta_Q^2 on the calibration clouds; fp: the row spread of
# E = Q Q^T); the std of the v_conv / trans_conv biases. Tuned by hand
# against the health table.
TUNING = {
    "default": dict(bn_beta={"bn1": 0.0, "bn2": 0.0, "gather_local_0.bn1": 0.0,
                             "gather_local_0.bn2": 0.0, "gather_local_1.bn1": 0.0,
                             "gather_local_1.bn2": -0.8, "pt_last.bn1": 0.0,
                             "pt_last.bn2": 0.0, "after_norm": -1.0,
                             "conv_fuse.1": 0.0},
                    beta_q2=[1.0, 1.0, 0.4, 1.0], bias_std=0.05),
    "small": dict(bn_beta={"bn1": 0.0, "bn2": 0.0, "gather_local_0.bn1": 0.0,
                           "gather_local_0.bn2": 0.0, "gather_local_1.bn1": 0.0,
                           "gather_local_1.bn2": -0.8, "pt_last.bn1": 0.0,
                           "pt_last.bn2": 0.0, "after_norm": -1.0,
                           "conv_fuse.1": 0.0},
                  beta_q2=[1.5, 1.5], bias_std=0.05, fp_e_row_std=2.0),
}


# ---------------------------------------------------------------- clouds

def quantize(p, step=1.0 / 128):
    """Snap to a grid: squared distances become exact and ties common."""
    return (np.round(p / step) * step).astype(np.float32)


def cloud_uniform(rng, n):
    return rng.uniform(-1.0, 1.0, size=(n, 3)).astype(np.float32)


def cloud_scene(rng, n):
    """Scene-like submap: ground plane, two walls, poles, a box; on a grid."""
    parts = []
    w = np.array([0.40, 0.20, 0.15, 0.15, 0.10])
    counts = rng.multinomial(n, w)
    # ground z = -0.8 with some roughness
    k = counts[0]
    parts.append(np.c_[rng.uniform(-1, 1, k), rng.uniform(-1, 1, k),
                       -0.8 + 0.02 * rng.standard_normal(k)])
    # wall x = 0.7 and wall y = -0.6
    k = counts[1]
    parts.append(np.c_[np.full(k, 0.7), rng.uniform(-1, 1, k), rng.uniform(-0.8, 0.6, k)])
    k = counts[2]
    parts.append(np.c_[rng.uniform(-1, 0.7, k), np.full(k, -0.6), rng.uniform(-0.8, 0.3, k)])
    # three poles (vertical cylinders)
    k = counts[3]
    centers = np.array([[-0.5, 0.4], [0.1, 0.6], [0.3, -0.1]])
    which = rng.integers(0, 3, k)
    th = rng.uniform(0, 2 * np.pi, k)
    r = 0.06
    parts.append(np.c_[centers[which, 0] + r * np.cos(th), centers[which, 1] + r * np.sin(th),
                       rng.uniform(-0.8, 0.9, k)])
    # a box (car-like) surface
    k = counts[4]
    lo, hi = np.array([-0.6, -0.3, -0.8]), np.array([-0.1, 0.0, -0.5])
    p = rng.uniform(lo, hi, size=(k, 3))
    face = rng.integers(0, 6, k)
    ax, side = face % 3, face // 3
    p[np.arange(k), ax] = np.where(side == 0, lo[ax], hi[ax])
    parts.append(p)
    pts = np.concatenate(parts)
    pts = pts[rng.permutation(len(pts))]
    pts = pts / np.abs(pts).max()
    return quantize(pts)


def cloud_blobs(rng, n):
    """Gaussian clusters of different spread, clipped into [-1, 1]."""
    centers = rng.uniform(-0.7, 0.7, size=(6, 3))
    spread = rng.uniform(0.05, 0.3, size=6)
    which = rng.integers(0, 6, n)
    pts = centers[which] + spread[which, None] * rng.standard_normal((n, 3))
    return np.clip(pts, -1, 1).astype(np.float32)


def cloud_sphere(rng, n):
    v = rng.standard_normal((n, 3))
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    return (0.9 * v).astype(np.float32)


def cloud_dupes(rng, n, distinct):
    base = rng.uniform(-1, 1, size=(distinct, 3)).astype(np.float32)
    idx = np.concatenate([np.arange(distinct), rng.integers(0, distinct, n - distinct)])
    return base[rng.permutation(idx)]


def make_clouds():
    rng = np.random.default_rng(1001)
    return {
        "default": {
            "uniform_4096": cloud_uniform(rng, 4096),
            "scene_4096": cloud_scene(rng, 4096),
            "blobs_5000": cloud_blobs(rng, 5000),
        },
        "small": {
            "small_uniform_256": cloud_uniform(rng, 256),
            "small_scene_256": cloud_scene(rng, 256),
            "small_sphere_256": cloud_sphere(rng, 256),
            "small_dupes_256": cloud_dupes(rng, 256, 40),
            "small_exact_64": cloud_uniform(rng, 64),
        },
    }


# ---------------------------------------------------------------- weights

def bn_family(prefix):
    return "after_norm" if prefix.endswith("after_norm") else prefix


def layer_list(c):
    """(name, shape, kind) of every tensor, kind in conv/bconv/bias/bn/head."""
    e, c1, c2, q, fu = c["c_emb"], c["c1"], c["c2"], c["c_qk"], c["c_fuse"]
    out = []

    def cbn(conv, bnp, cout, cin, kind):
        out.append((conv, (cout, cin), kind))
        out.append((bnp, (cout,), "bn"))

    cbn("conv1.weight", "bn1", e, 3, "conv")
    cbn("conv2.weight", "bn2", e, e, "conv")
    cbn("gather_local_0.conv1.weight", "gather_local_0.bn1", c1, 2 * e, "conv")
    cbn("gather_local_0.conv2.weight", "gather_local_0.bn2", c1, c1, "conv")
    cbn("gather_local_1.conv1.weight", "gather_local_1.bn1", c2, 2 * c1, "conv")
    cbn("gather_local_1.conv2.weight", "gather_local_1.bn2", c2, c2, "conv")
    cbn("pt_last.conv1.weight", "pt_last.bn1", c2, c2, "bconv")
    cbn("pt_last.conv2.weight", "pt_last.bn2", c2, c2, "bconv")
    for i in range(1, c["n_sa"] + 1):
        p = f"pt_last.sa{i}"
        out.append((f"{p}.q_conv.weight", (q, c2), "qconv"))
        out.append((f"{p}.v_conv.weight", (c2, c2), "bconv"))
        out.append((f"{p}.v_conv.bias", (c2,), "bias"))
        out.append((f"{p}.trans_conv.weight", (c2, c2), "bconv"))
        out.append((f"{p}.trans_conv.bias", (c2,), "bias"))
        out.append((f"{p}.after_norm", (c2,), "bn"))
    cbn("conv_fuse.0.weight", "conv_fuse.1", fu, (c["n_sa"] + 1) * c2, "bconv")
    if c["d_out"] is not None:
        out.append(("head.weight", (c["d_out"], fu), "head"))
        out.append(("head.bias", (c["d_out"],), "bias"))
    return out


def make_weights(c, tune, seed, calib_clouds, precision="binary"):
    """Random float64 weights, calibrated in one forward pass on calib_clouds.

    Every BN's running statistics follow its input on the calibration clouds
    in the given precision (with fixed noise, so they are not exactly the
    batch statistics), and each block's q_conv weight is rescaled, just before
    it is used, to set the sharpness of the attention: binary, so that
    beta_Q^2 = tune["beta_q2"][i - 1] on block i (the binary pattern of W_q does
    not depend on the scale, only alpha does); fp, so that the rows of
    E = Q Q^T have a mean standard deviation of tune["fp_e_row_std"].
    """
    rng = np.random.default_rng(seed)
    sd, noise = {}, {}
    for name, shape, kind in layer_list(c):
        if kind == "bn":
            n = shape[0]
            sd[f"{name}.weight"] = rng.uniform(0.6, 1.4, n)
            sd[f"{name}.bias"] = tune["bn_beta"][bn_family(name)] + 0.25 * rng.standard_normal(n)
            sd[f"{name}.running_mean"] = np.zeros(n)
            sd[f"{name}.running_var"] = np.ones(n)
            noise[name] = (0.1 * rng.standard_normal(n), rng.uniform(0.8, 1.25, n))
        elif kind in ("conv", "head"):
            sd[name] = rng.standard_normal(shape) / np.sqrt(shape[1])
        elif kind in ("bconv", "qconv"):
            std = 1.0 / np.sqrt(shape[1])
            # a non-zero latent mean, so centring before sign() matters
            sd[name] = std * (rng.standard_normal(shape) + 0.1 * rng.choice([-1.0, 1.0]))
        elif kind == "bias":
            sd[name] = tune["bias_std"] * rng.standard_normal(shape)
    sd32 = {k: v.astype(np.float32) for k, v in sd.items()}
    thr = np.float32(0.5)

    def calibrate(name, ys):
        y = np.concatenate(ys).astype(np.float64)
        if name.endswith(".q_conv") and precision == "fp":
            w = sd[name + ".weight"]
            row_std = np.mean([((q @ q.T).std(axis=1)).mean()
                               for q in (yk.astype(np.float64) @ w.T for yk in ys)])
            sd[name + ".weight"] = w * np.sqrt(tune["fp_e_row_std"] / row_std)
            updated = [name + ".weight"]
        elif name.endswith(".q_conv"):
            w = sd[name + ".weight"]
            w_b = np.where(w - w.mean() >= 0, 1.0, -1.0)
            q_int = np.where(y >= thr, 1.0, 0.0) @ w_b.T
            beta_q = np.abs(w).mean() * np.abs(y).mean() * np.abs(q_int).mean()
            block = int(name.split(".")[1][2:])
            sd[name + ".weight"] = w * (np.sqrt(tune["beta_q2"][block - 1]) / beta_q)
            updated = [name + ".weight"]
        else:
            m, s = y.mean(axis=0), y.std(axis=0) + 1e-3
            dm, fv = noise[name]
            sd[f"{name}.running_mean"] = m + dm * s
            sd[f"{name}.running_var"] = (s * s) * fv
            updated = [f"{name}.running_mean", f"{name}.running_var"]
        for n in updated:
            sd32[n] = sd[n].astype(np.float32)

    # One forward pass per calibration cloud, in lock step: at every BN and
    # q_conv all clouds wait, the layer is calibrated on their pooled input,
    # then all go on with it.
    cfg = ref.config_from_checkpoint(sd32, **c["opts"])
    barrier = threading.Barrier(len(calib_clouds))
    slots, errors = {}, []

    def hook_for(k):
        def hook(name, y):
            slots.setdefault(name, [None] * len(calib_clouds))[k] = y
            barrier.wait()
            if k == 0:
                calibrate(name, slots[name])
            barrier.wait()
        return hook

    def run(k, cloud):
        try:
            ref.describe(sd32, cfg, cloud, precision, hook=hook_for(k))
        except BaseException as e:  # noqa: BLE001 - re-raised below
            errors.append(e)
            barrier.abort()

    threads = [threading.Thread(target=run, args=(k, cl)) for k, cl in enumerate(calib_clouds)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    if errors:
        raise errors[0]
    return sd


def calibration_clouds(rng, n):
    """One cloud of each kind, not among the fixtures."""
    return [cloud_uniform(rng, n), cloud_scene(rng, n), cloud_blobs(rng, n)]


# ---------------------------------------------------------------- writers

def f32_to_bf16_bits(a):
    """Round-to-nearest-even float32 -> bfloat16 bit patterns (no NaNs here)."""
    bits = np.ascontiguousarray(a, dtype=np.float32).view(np.uint32).astype(np.uint64)
    bits = (bits + 0x7FFF + ((bits >> 16) & 1)) >> 16
    return bits.astype(np.uint16)


def write_bf16(path, tensors):
    """safetensors writer for bf16 (safetensors.numpy cannot express bf16)."""
    header, chunks, off = {}, [], 0
    for name in sorted(tensors):
        raw = f32_to_bf16_bits(tensors[name]).astype("<u2").tobytes()
        header[name] = {"dtype": "BF16", "shape": list(tensors[name].shape),
                        "data_offsets": [off, off + len(raw)]}
        chunks.append(raw)
        off += len(raw)
    h = json.dumps(header, separators=(",", ":")).encode()
    h += b" " * (-len(h) % 8)
    with open(path, "wb") as fh:
        fh.write(struct.pack("<Q", len(h)) + h + b"".join(chunks))


def write_default(path, sd):
    """f16, 'module.' prefix, conv weights [out,in,1], k_conv only, nbt present."""
    out = {}
    for name, arr in sd.items():
        if ".q_conv." in name:
            name = name.replace(".q_conv.", ".k_conv.")
        a = arr.astype(np.float32).astype(np.float16)
        if name.endswith(".weight") and a.ndim == 2 and not name.startswith("head."):
            a = a[:, :, None]
        out["module." + name] = a
        if name.endswith(".running_var"):
            out["module." + name.replace(".running_var", ".num_batches_tracked")] = \
                np.array(1000, dtype=np.int64)
    save_file(out, path)


def small_tensors(sd, dtype):
    """Small layout: 2-D convs, q_conv and k_conv both, plus an unused tensor."""
    out = {}
    for name, arr in sd.items():
        out[name] = arr.astype(dtype)
        if ".q_conv." in name:
            out[name.replace(".q_conv.", ".k_conv.")] = arr.astype(dtype)
    rng = np.random.default_rng(77)
    out["linear1.weight"] = rng.standard_normal((8, sd["conv_fuse.0.weight"].shape[0])).astype(dtype)
    return out


# ---------------------------------------------------------------- goldens

CHECKED = ("in_ones", "acc_sum", "acc_abs_sum", "a_ones", "r_int_sum", "e_int_sum",
           "q_pos", "v_pos", "h_ones")


def bit_signature(records):
    """Everything in a binary trace that is a count of bits or an exact integer."""
    return [(r["stage"], k, r[k]) for r in records for k in CHECKED if k in r]


def run_golden(ckpt_path, opts, clouds, precision):
    """Golden lines of one checkpoint file. Every cloud is rerun with other
    float32 reduction orders (Arith alt): binary runs must give the same bits."""
    sd = ref.load_checkpoint(ckpt_path)
    cfg = ref.config_from_checkpoint(sd, **opts)
    lines, runs, unstable = [], {}, []
    for name, pts in clouds.items():
        rec = []
        d = ref.describe(sd, cfg, pts, precision, trace=rec)
        assert np.all(np.isfinite(d)), (ckpt_path, name)
        rel = f"tests/fixtures/clouds/{name}.npy"
        lines.append(json.dumps({"cloud": rel, "descriptor": [float(v) for v in d]}))
        rec_alt = []
        d_alt = ref.describe(sd, cfg, pts, precision, trace=rec_alt, alt_rounding=True)
        err = float(np.max(np.abs(d - d_alt)) / (np.max(np.abs(d)) + 1e-30))
        if precision == "binary":
            diff = [a for a, b in zip(bit_signature(rec), bit_signature(rec_alt)) if a != b]
            if diff:
                unstable.append((name, diff[:3]))
        runs[name] = (d, rec, err)
    return lines, runs, unstable


def health(tag, runs):
    """Per-layer shares of ones across clouds; returns a list of problems."""
    rows, problems = {}, []
    for name, (_, rec, _) in runs.items():
        h_margin = np.inf
        for r in rec:
            st = r["stage"]
            if "in_ones_frac" in r:
                rows.setdefault((st, "in ones"), []).append(r["in_ones_frac"])
                if r["binarizer"] == "h":
                    h_margin = min(h_margin, r["margin"])
            if st.endswith(".attention") and "a_ones" in r:
                rows.setdefault((st, "sign(Q)+"), []).append(r["q_pos"] / r["q_total"])
                rows.setdefault((st, "sign(V)+"), []).append(r["v_pos"] / r["v_total"])
                rows.setdefault((st, "beta_Q^2"), []).append(r["beta_q"] ** 2)
                rows.setdefault((st, "S diag"), []).append(r["s_diag_mean"])
                rows.setdefault((st, "H(A) cols"), []).append(r["a_cols_with_one"])
                rows.setdefault((st, "H(A) ones"), []).append(r["a_ones"])
                rows.setdefault((st, "A margin"), []).append(r["a_margin"])
                rows.setdefault((st, "V margin"), []).append(r["v_margin"])
            if st == "F1":
                rows.setdefault((st, "H(F1)"), []).append(r["h_ones"] / np.prod(r["shape"]))
        rows.setdefault(("all {0,1} inputs", "H margin"), []).append(h_margin)
    print(f"\n== health: {tag} (per cloud: {', '.join(runs)})")
    for (st, what), vals in rows.items():
        if "margin" in what:
            txt = " ".join(f"{v:7.0e}" for v in vals)
        else:
            txt = " ".join(f"{v:7.3f}" if isinstance(v, float) else f"{v:7d}" for v in vals)
        print(f"  {st:28s} {what:10s} {txt}")
        for v, cname in zip(vals, runs):
            if what in ("in ones", "sign(Q)+", "sign(V)+", "H(F1)") and not 0.05 <= v <= 0.95:
                problems.append(f"{tag} {st} {what} = {v:.3f} on {cname}")
            if what == "H(A) cols" and v == 0:
                problems.append(f"{tag} {st} H(A) all zero on {cname}")
    return problems


def fp_health(tag, runs, strict):
    """Sharpness of the full-precision attention; strict: it must be moderate.

    On the checkpoints calibrated for the binary network the fp activations
    grow layer after layer (a binary linear's output is smaller than W x, and
    the BN statistics are the binary ones), so there the attention is nearly
    one-hot and only printed; small_fp is calibrated on the fp network.
    """
    rows, problems = {}, []
    for name, (_, rec, _) in runs.items():
        for r in rec:
            if r["stage"].endswith(".attention"):
                rows.setdefault((r["stage"], "E row std"), []).append(r["e_row_std"])
                rows.setdefault((r["stage"], "S row max"), []).append(r["s_rowmax_mean"])
                rows.setdefault((r["stage"], "argmax #"), []).append(r["s_argmax_distinct"])
            if r["stage"] == "pt_last.x0" or r["stage"].endswith(".out"):
                rows.setdefault((r["stage"], "mean"), []).append(r["mean"])
    print(f"\n== fp attention: {tag} (per cloud: {', '.join(runs)})")
    for (st, what), vals in rows.items():
        txt = " ".join(f"{v:9.3g}" for v in vals)
        print(f"  {st:28s} {what:10s} {txt}")
        if strict and what == "S row max":
            problems += [f"{tag} {st} S row max {v:.3f} on {n}"
                         for v, n in zip(vals, runs) if not 0.1 <= v <= 0.9]
    return problems


def distinct(tag, runs):
    """Pairwise relative distances of the descriptors; a problem if any is tiny."""
    names = list(runs)
    worst, txt = np.inf, []
    for i in range(len(names)):
        for j in range(i + 1, len(names)):
            a, b = runs[names[i]][0], runs[names[j]][0]
            rel = float(np.linalg.norm(a - b) / (np.linalg.norm(a) + 1e-30))
            worst = min(worst, rel)
            txt.append(f"{rel:.2f}")
    print(f"  {tag}: pairwise |d_i - d_j| / |d_i| over {len(names)} clouds: "
          f"min {worst:.3f} ({' '.join(txt)})")
    return [f"{tag}: two descriptors nearly equal ({worst:.4f})"] if worst < 0.02 else []


def check_layout(ck):
    """The written files carry the layouts the fixtures promise."""
    import safetensors
    from safetensors import safe_open

    def header(path):
        with open(path, "rb") as fh:
            (n,) = struct.unpack("<Q", fh.read(8))
            return json.loads(fh.read(n))

    h = header(os.path.join(ck, "default.safetensors"))
    names = [k for k in h if k != "__metadata__"]
    assert all(k.startswith("module.") for k in names)
    assert not any(".q_conv." in k for k in names) and any(".k_conv." in k for k in names)
    assert any(k.endswith("num_batches_tracked") for k in names)
    assert h["module.conv_fuse.0.weight"]["shape"][2:] == [1]
    assert {h[k]["dtype"] for k in names} == {"F16", "I64"}
    for f, dt in (("small", "F32"), ("small_f64", "F64"), ("small_bf16", "BF16")):
        h = header(os.path.join(ck, f"{f}.safetensors"))
        assert {v["dtype"] for k, v in h.items() if k != "__metadata__"} == {dt}
        assert "linear1.weight" in h and "pt_last.sa1.q_conv.weight" in h
        assert "pt_last.sa1.k_conv.weight" in h and len(h["conv1.weight"]["shape"]) == 2
    h = header(os.path.join(ck, "small_fp.safetensors"))
    assert "pt_last.sa1.k_conv.weight" not in h and "linear1.weight" not in h
    with safe_open(os.path.join(ck, "small.safetensors"), "numpy") as fh:
        assert np.array_equal(fh.get_tensor("pt_last.sa1.q_conv.weight"),
                              fh.get_tensor("pt_last.sa1.k_conv.weight"))
    # the official parser must accept the hand-written bf16 file
    with open(os.path.join(ck, "small_bf16.safetensors"), "rb") as fh:
        assert len(safetensors.deserialize(fh.read())) > 0


# ---------------------------------------------------------------- main

def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--check", action="store_true",
                    help="regenerate into a temporary directory and compare with tests/fixtures")
    args = ap.parse_args()
    t0 = time.time()
    clouds = make_clouds()

    calib = np.random.default_rng(2002)
    sd_default = make_weights(DEFAULT, TUNING["default"], 11, calibration_clouds(calib, 4096))
    sd_small = make_weights(SMALL, TUNING["small"], 12, calibration_clouds(calib, 256))
    sd_small_fp = make_weights(SMALL, TUNING["small"], 13, calibration_clouds(calib, 256), "fp")

    out = FIX if not args.check else tempfile.mkdtemp(prefix="bpt-fixtures-")
    for sub in ("ckpt", "clouds", "golden"):
        os.makedirs(os.path.join(out, sub), exist_ok=True)
    ck = os.path.join(out, "ckpt")
    write_default(os.path.join(ck, "default.safetensors"), sd_default)
    save_file(small_tensors(sd_small, np.float32), os.path.join(ck, "small.safetensors"))
    save_file(small_tensors(sd_small, np.float64), os.path.join(ck, "small_f64.safetensors"))
    write_bf16(os.path.join(ck, "small_bf16.safetensors"), small_tensors(sd_small, np.float32))
    save_file({k: v.astype(np.float32) for k, v in sd_small_fp.items()},
              os.path.join(ck, "small_fp.safetensors"))
    check_layout(ck)
    for group in clouds.values():
        for name, pts in group.items():
            np.save(os.path.join(out, "clouds", f"{name}.npy"), pts)
    print(f"weights and clouds in {time.time() - t0:.1f} s "
          "(the 'unused tensor linear1.weight' warnings below are expected)")

    # the small checkpoint also with H(A) at 0.1 on the attention map (its own
    # threshold, docs/MODEL-READING.md item 5): up to ten tokens per column
    small_attn = dict(SMALL, opts=dict(SMALL["opts"], attn_threshold=0.1))
    # (checkpoint, configuration, precision, golden name: CKPT.TAG.jsonl)
    jobs = [("default", DEFAULT, "binary", "binary"), ("default", DEFAULT, "fp", "fp"),
            ("small", SMALL, "binary", "binary"), ("small", SMALL, "fp", "fp"),
            ("small_bf16", SMALL, "binary", "binary"), ("small_f64", SMALL, "binary", "binary"),
            ("small_fp", SMALL, "fp", "fp"), ("small", small_attn, "binary", "binary_attn0.1")]
    problems, results = [], {}
    for ckpt, c, prec, tag in jobs:
        t1 = time.time()
        group = clouds["default" if ckpt == "default" else "small"]
        lines, runs, unstable = run_golden(os.path.join(ck, f"{ckpt}.safetensors"),
                                           c["opts"], group, prec)
        results[(ckpt, tag)] = lines
        with open(os.path.join(out, "golden", f"{ckpt}.{tag}.jsonl"), "w") as fh:
            fh.write("\n".join(lines) + "\n")
        print(f"\n{ckpt}.{tag}: {len(lines)} clouds in {time.time() - t1:.1f} s"
              + " (each run twice)")
        if prec == "binary":
            problems += health(f"{ckpt}.{tag}", runs)
            print("  other-rounding rerun: bits identical on all clouds" if not unstable
                  else f"  other-rounding rerun: BITS DIFFER {unstable}")
            problems += [f"{ckpt}: bits not robust on {u[0]}: {u[1]}" for u in unstable]
        else:
            problems += fp_health(f"{ckpt}.{tag}", runs, strict=(ckpt == "small_fp"))
        print("  max |d - d_other_rounding| / max |d|: "
              + " ".join(f"{t[2]:.1e}" for t in runs.values()))
        problems += distinct(f"{ckpt}.{tag}", runs)
    if results[("small", "binary")] == results[("small", "binary_attn0.1")]:
        problems.append("small: the attention threshold 0.1 changes no descriptor")
    if results[("small", "binary")] != results[("small_f64", "binary")]:
        problems.append("small_f64 golden differs from small (f64 -> f32 rounding?)")

    if args.check:
        print()
        for sub in ("ckpt", "clouds", "golden"):
            for f in sorted(os.listdir(os.path.join(out, sub))):
                new, old = os.path.join(out, sub, f), os.path.join(FIX, sub, f)
                same = os.path.exists(old) and open(new, "rb").read() == open(old, "rb").read()
                print(f"check {sub}/{f}: {'identical' if same else 'DIFFERENT'}")
                if not same:
                    problems.append(f"{sub}/{f} differs from the committed fixture")
        shutil.rmtree(out)
    print(f"\ntotal {time.time() - t0:.1f} s")
    if problems:
        print("PROBLEMS:\n  " + "\n  ".join(problems))
        sys.exit(1)
    print("all fixtures healthy")


if __name__ == "__main__":
    main()
