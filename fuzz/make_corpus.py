#!/usr/bin/env python3
"""Writes the seed corpus of the fuzz targets (fuzz/corpus/<target>/).

    python3 fuzz/make_corpus.py [--bpt-convert PATH]

Deterministic (fixed seeds). Needs numpy and safetensors, and the
bpt-convert binary for the blobs (built with `cargo build --release -p
bpt-convert` when --bpt-convert is not given). Seeds:

- checkpoint_convert: a TINY checkpoint (c_emb 4, c1 4, c2 8, n_sa 1, c_qk 4,
  c_fuse 8; f32, 2-D convs, q_conv) and a variant in f16 with the `module.`
  prefix, `[o, i, 1]` convs, k_conv only and a head; small_bf16 fixture;
  truncated variants.
- blob_describe: a mode byte (bit 0: rewrite total_len + CRC) and a blob:
  the tiny checkpoint converted (binary, fp, f16, i8), the small fixture
  converted (binary, fp); truncated variants.
- cloud_*: fixture clouds in each format (npy v1/v2 f4/f8, Fortran order,
  extra columns; PointNetVLAD f64; KITTI f32 x 4; pcd ascii / binary /
  binary_compressed with extra fields), and truncated variants.
"""

import argparse
import os
import shutil
import struct
import subprocess
import sys
import tempfile

import numpy as np
from safetensors.numpy import save

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CORPUS = os.path.join(ROOT, "fuzz", "corpus")

C_EMB, C1, C2, N_SA, C_QK, C_FUSE, D_OUT = 4, 4, 8, 1, 4, 8, 6
TINY_OPTS = ["--s1-points", "16", "--s1-k", "4", "--s2-points", "8", "--s2-k", "4",
             "--act-threshold", "0"]
SMALL_OPTS = ["--s1-points", "64", "--s1-k", "8", "--s2-points", "32", "--s2-k", "8"]


def tiny_tensors(rng, conv3d=False, prefix="", q_name="q_conv", head=False, dtype=np.float32):
    t = {}

    def conv(name, o, i):
        w = (rng.uniform(-1, 1, (o, i)) / np.sqrt(i)).astype(dtype)
        t[prefix + name + ".weight"] = w[:, :, None] if conv3d else w

    def vec(name, c, base, spread):
        t[prefix + name] = (base + spread * rng.uniform(-1, 1, c)).astype(dtype)

    def bn(p, c):
        vec(p + ".weight", c, 1.0, 0.2)
        vec(p + ".bias", c, 0.0, 0.1)
        vec(p + ".running_mean", c, 0.0, 0.1)
        vec(p + ".running_var", c, 1.0, 0.5)
        t[prefix + p + ".num_batches_tracked"] = np.array(7, dtype=np.int64)

    conv("conv1", C_EMB, 3)
    bn("bn1", C_EMB)
    conv("conv2", C_EMB, C_EMB)
    bn("bn2", C_EMB)
    for g, ci, co in [(0, C_EMB, C1), (1, C1, C2)]:
        p = f"gather_local_{g}"
        conv(p + ".conv1", co, 2 * ci)
        bn(p + ".bn1", co)
        conv(p + ".conv2", co, co)
        bn(p + ".bn2", co)
    for k in (1, 2):
        conv(f"pt_last.conv{k}", C2, C2)
        bn(f"pt_last.bn{k}", C2)
    for i in range(1, N_SA + 1):
        p = f"pt_last.sa{i}"
        conv(f"{p}.{q_name}", C_QK, C2)
        conv(f"{p}.v_conv", C2, C2)
        vec(f"{p}.v_conv.bias", C2, 0.0, 0.1)
        conv(f"{p}.trans_conv", C2, C2)
        vec(f"{p}.trans_conv.bias", C2, 0.0, 0.1)
        bn(f"{p}.after_norm", C2)
    conv("conv_fuse.0", C_FUSE, (N_SA + 1) * C2)
    bn("conv_fuse.1", C_FUSE)
    if head:
        w = (rng.uniform(-1, 1, (D_OUT, C_FUSE)) / np.sqrt(C_FUSE)).astype(dtype)
        t[prefix + "head.weight"] = w
        vec("head.bias", D_OUT, 0.0, 0.1)
    return t


def write(target, name, data):
    d = os.path.join(CORPUS, target)
    os.makedirs(d, exist_ok=True)
    with open(os.path.join(d, name), "wb") as f:
        f.write(data)


def with_cuts(target, name, data, cuts, prefix=b""):
    write(target, name, prefix + data)
    for c in cuts:
        if 0 < c < len(data):
            write(target, f"{name}.cut{c}", prefix + data[:c])


def npy(arr, version=1, fortran=False):
    descr = arr.dtype.str
    shape = "(" + "".join(f"{s}, " for s in arr.shape)[:-2] + ("," if arr.ndim == 1 else "") + ")"
    d = f"{{'descr': '{descr}', 'fortran_order': {fortran}, 'shape': {shape}, }}"
    lenfmt = "<H" if version == 1 else "<I"
    pre = 10 if version == 1 else 12
    pad = (64 - (pre + len(d) + 1) % 64) % 64
    hdr = (d + " " * pad + "\n").encode()
    body = arr.tobytes(order="F" if fortran else "C")
    return b"\x93NUMPY" + bytes([version, 0]) + struct.pack(lenfmt, len(hdr)) + hdr + body


def lzf_literal(data):
    """LZF stream of literal runs only (valid for any liblzf decoder)."""
    out = bytearray()
    for i in range(0, len(data), 32):
        chunk = data[i:i + 32]
        out.append(len(chunk) - 1)
        out += chunk
    return bytes(out)


def lzf_rle(data):
    """LZF with back-references where a byte repeats (tests that path)."""
    out, lit, i = bytearray(), bytearray(), 0

    def flush():
        nonlocal lit
        while lit:
            c = lit[:32]
            out.append(len(c) - 1)
            out.extend(c)
            lit = lit[32:]

    while i < len(data):
        run = 1
        while i + run < len(data) and data[i + run] == data[i] and run < 264:
            run += 1
        if i > 0 and data[i - 1] == data[i] and run >= 3:
            flush()
            n = run - 2
            if n < 7:
                out.append(n << 5)
            else:
                out += bytes([7 << 5, n - 7])
            out.append(0)  # distance 1
            i += run
        else:
            lit.append(data[i])
            i += 1
    flush()
    return bytes(out)


def pcd(points, mode, extra=True):
    n = len(points)
    fields = [("x", 4, "F"), ("y", 4, "F"), ("z", 4, "F")]
    if extra:
        fields = [("intensity", 4, "F"), ("x", 4, "F"), ("y", 4, "F"), ("z", 8, "F"),
                  ("ring", 2, "U")]
    cols = {"x": points[:, 0], "y": points[:, 1], "z": points[:, 2],
            "intensity": np.linspace(0, 1, n), "ring": np.arange(n) % 16}
    hdr = ("# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\n"
           f"FIELDS {' '.join(f[0] for f in fields)}\n"
           f"SIZE {' '.join(str(f[1]) for f in fields)}\n"
           f"TYPE {' '.join(f[2] for f in fields)}\n"
           f"COUNT {' '.join('1' for _ in fields)}\n"
           f"WIDTH {n}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA {mode}\n").encode()
    np_t = {("F", 4): "<f4", ("F", 8): "<f8", ("U", 2): "<u2"}
    if mode == "ascii":
        lines = []
        for i in range(n):
            lines.append(" ".join(
                repr(float(np.float32(cols[f[0]][i]))) if f[2] == "F" else str(int(cols[f[0]][i]))
                for f in fields))
        return hdr + ("\n".join(lines) + "\n").encode()
    if mode == "binary":
        rec = np.zeros(n, dtype=[(f[0], np_t[(f[2], f[1])]) for f in fields])
        for f in fields:
            rec[f[0]] = cols[f[0]]
        return hdr + rec.tobytes()
    soa = b"".join(np.asarray(cols[f[0]], dtype=np_t[(f[2], f[1])]).tobytes() for f in fields)
    out = []
    for comp in (lzf_literal, lzf_rle):
        c = comp(soa)
        out.append(hdr + struct.pack("<II", len(c), len(soa)) + c)
    return out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--bpt-convert", help="path of the bpt-convert binary")
    args = ap.parse_args()
    exe = args.bpt_convert
    if not exe:
        subprocess.run(["cargo", "build", "-q", "--release", "-p", "bpt-convert"], cwd=ROOT,
                       check=True)
        target = os.environ.get("CARGO_TARGET_DIR", os.path.join(ROOT, "target"))
        exe = os.path.join(target, "release", "bpt-convert")

    for t in ("checkpoint_convert", "blob_describe", "cloud_npy", "cloud_pnv_bin",
              "cloud_kitti_bin", "cloud_pcd"):
        shutil.rmtree(os.path.join(CORPUS, t), ignore_errors=True)

    # --- checkpoints
    tiny = save(tiny_tensors(np.random.default_rng(1)))
    tiny_f16 = save(tiny_tensors(np.random.default_rng(2), conv3d=True, prefix="module.",
                                 q_name="k_conv", head=True, dtype=np.float16))
    with_cuts("checkpoint_convert", "tiny.safetensors", tiny, [8, 64, len(tiny) // 2, len(tiny) - 1])
    with_cuts("checkpoint_convert", "tiny_f16_head.safetensors", tiny_f16, [len(tiny_f16) - 4])
    bf16 = open(os.path.join(ROOT, "tests/fixtures/ckpt/small_bf16.safetensors"), "rb").read()
    write("checkpoint_convert", "small_bf16.safetensors", bf16)

    # --- blobs
    with tempfile.TemporaryDirectory() as tmp:
        def blob(ck_bytes, ck_name, opts, extra):
            src = os.path.join(tmp, ck_name)
            with open(src, "wb") as f:
                f.write(ck_bytes)
            out = os.path.join(tmp, "out.bpt")
            subprocess.run([exe, "convert", src, "-o", out] + opts + extra, check=True,
                           stderr=subprocess.DEVNULL)
            return open(out, "rb").read()

        small = open(os.path.join(ROOT, "tests/fixtures/ckpt/small.safetensors"), "rb").read()
        for name, ck, opts, extra in [
            ("tiny.binary", tiny, TINY_OPTS, []),
            ("tiny.fp", tiny, TINY_OPTS, ["--precision", "fp"]),
            ("tiny.f16", tiny, TINY_OPTS, ["--real-weights", "f16"]),
            ("tiny.i8", tiny, TINY_OPTS, ["--real-weights", "i8"]),
            ("tiny_head.f16", tiny_f16, TINY_OPTS, ["--real-weights", "f16"]),
            ("small.binary", small, SMALL_OPTS, []),
            ("small.fp", small, SMALL_OPTS, ["--precision", "fp"]),
        ]:
            b = blob(ck, "ck.safetensors", opts, extra)
            write("blob_describe", f"{name}.raw", b"\x00" + b)
            if name.startswith("tiny"):
                write("blob_describe", f"{name}.fixcrc", b"\x01" + b)
                write("blob_describe", f"{name}.misaligned", b"\x07" + b)
                for c in (40, 100, len(b) // 2, len(b) - 8):
                    write("blob_describe", f"{name}.cut{c}", b"\x01" + b[:c])

    # --- clouds
    def cloud(name):
        return np.load(os.path.join(ROOT, "tests/fixtures/clouds", name))

    exact = cloud("small_exact_64.npy")
    dupes = cloud("small_dupes_256.npy")[:48]
    scene = cloud("small_scene_256.npy")[:96]
    raw = open(os.path.join(ROOT, "tests/fixtures/clouds/small_exact_64.npy"), "rb").read()
    with_cuts("cloud_npy", "small_exact_64.npy", raw, [6, 10, 60, 200, len(raw) - 1])
    write("cloud_npy", "dupes_f8_v2.npy", npy(dupes.astype("<f8"), version=2))
    write("cloud_npy", "scene_f2_fortran.npy", npy(scene.astype("<f2"), fortran=True))
    write("cloud_npy", "scene_be_f4_4col.npy",
          npy(np.hstack([scene, scene[:, :1]]).astype(">f4")))
    pnv = exact.astype("<f8").tobytes()
    with_cuts("cloud_pnv_bin", "exact_64.bin", pnv, [24, 100, len(pnv) - 1])
    write("cloud_pnv_bin", "dupes_48.bin", dupes.astype("<f8").tobytes())
    kitti = np.hstack([exact, np.linspace(0, 1, 64)[:, None]]).astype("<f4").tobytes()
    with_cuts("cloud_kitti_bin", "exact_64.bin", kitti, [16, 100, len(kitti) - 1])
    write("cloud_kitti_bin", "dupes_48.bin",
          np.hstack([dupes, np.zeros((48, 1))]).astype("<f4").tobytes())
    a = pcd(scene, "ascii")
    with_cuts("cloud_pcd", "scene_ascii.pcd", a, [30, 200, len(a) - 5])
    write("cloud_pcd", "exact_ascii_xyz.pcd", pcd(exact, "ascii", extra=False))
    b = pcd(scene, "binary")
    with_cuts("cloud_pcd", "scene_binary.pcd", b, [len(b) - 3])
    write("cloud_pcd", "dupes_binary_xyz.pcd", pcd(dupes, "binary", extra=False))
    lit, rle = pcd(dupes, "binary_compressed")
    with_cuts("cloud_pcd", "dupes_lzf_literal.pcd", lit, [len(lit) - 2])
    write("cloud_pcd", "dupes_lzf_rle.pcd", rle)

    total = sum(os.path.getsize(os.path.join(dp, f))
                for dp, _, fs in os.walk(CORPUS) for f in fs)
    count = sum(len(fs) for _, _, fs in os.walk(CORPUS))
    print(f"wrote {count} seeds, {total} bytes, under {os.path.relpath(CORPUS, ROOT)}")


if __name__ == "__main__":
    sys.exit(main())
