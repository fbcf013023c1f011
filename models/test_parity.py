#!/usr/bin/env python3
"""Parity: PyTorch eval-mode descriptors == the Rust runtime's (bpt-convert describe).

    python3 models/test_parity.py [--bench /tmp/bench --n-bench 6] [--convert PATH]
        [--pair CANDIDATE.safetensors CANDIDATE.bpt binary]
    pytest models/test_parity.py

For the committed models (``models/default.safetensors`` -> ``models/default.bpt``,
binary; ``models/default-fp.safetensors`` -> ``models/default-fp.bpt``, fp) the
descriptor of every cloud from PyTorch (``models/bpt_torch.py``, ``model.eval()``)
must equal ``bpt-convert describe BLOB CLOUD --json`` within 1e-3 relative L2.
The clouds are ``tests/fixtures/clouds/*.npy`` with at least ``s1_points``
points, plus (``--bench``) a few PointNetVLAD ``.bin`` submaps of a benchmark.
The geometry options are read from the safetensors metadata (``bpt_config``).
``--pair`` checks another safetensors/blob pair instead (a candidate, before
it is copied over the committed model).
PyTorch is also checked against the NumPy reference's goldens of the small
fixture checkpoint, with the attention threshold at 0.5 and at 0.1.

Without torch the test is skipped (exit 0 with a message): CI does not need
torch. bpt-convert is ``$BPT_CONVERT``, ``--convert``, or
``target/release/bpt-convert`` (built with cargo if it is missing).
"""

from __future__ import annotations

import argparse
import glob
import json
import os
import subprocess
import sys

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
TOL = 1e-3
MODELS = [("default.safetensors", "default.bpt", "binary"),
          ("default-fp.safetensors", "default-fp.bpt", "fp")]


def find_convert(path=None):
    path = path or os.environ.get("BPT_CONVERT") or os.path.join(ROOT, "target", "release",
                                                                   "bpt-convert")
    if not os.path.exists(path):
        subprocess.run(["cargo", "build", "--release", "-p", "bpt-convert"], cwd=ROOT, check=True)
    return path


def load_points(path):
    if path.endswith(".npy"):
        return np.load(path).astype(np.float32)
    return np.fromfile(path, dtype="<f8").reshape(-1, 3).astype(np.float32)


def rel_l2(d, g):
    """Relative L2 distance of d from g (the reference)."""
    return float(np.linalg.norm(d - g) / max(np.linalg.norm(g), 1e-30))


def runtime_descriptors(convert, blob, clouds):
    """{cloud path: descriptor} from ``bpt-convert describe BLOB CLOUDS --json``."""
    out = subprocess.run([convert, "describe", blob] + list(clouds) + ["--json"], check=True,
                         capture_output=True, text=True).stdout
    rust = {}
    for line in out.splitlines():
        if line.strip():
            r = json.loads(line)
            rust[r["cloud"]] = np.asarray(r["descriptor"], np.float64)
    return rust


def run_parity(convert=None, bench=None, n_bench=6, verbose=True, models=None):
    """Returns (n_checked, failures, worst). ``models``: (safetensors, blob,
    precision) triples, paths relative to ``models/`` or absolute; default
    the committed pair."""
    import torch

    sys.path.insert(0, HERE)
    from bpt_torch import load_exported

    torch.set_num_threads(min(2, os.cpu_count() or 1))
    convert = find_convert(convert)
    checked, failures, worst = 0, [], 0.0
    for st_name, blob_name, precision in models or MODELS:
        st = os.path.join(HERE, st_name)
        blob = os.path.join(HERE, blob_name)
        for p in (st, blob):
            if not os.path.exists(p):
                raise FileNotFoundError(f"{p} is missing")
        model = load_exported(st, precision == "binary")
        s1 = model.cfg.s1_points
        clouds = sorted(glob.glob(os.path.join(ROOT, "tests", "fixtures", "clouds", "*.npy")))
        clouds = [c for c in clouds if np.load(c, mmap_mode="r").shape[0] >= s1]
        if bench:
            bins = sorted(glob.glob(os.path.join(bench, "*", "pointcloud_20m", "*.bin")))
            if bins:
                pick = np.linspace(0, len(bins) - 1, min(n_bench, len(bins))).astype(int)
                clouds += [bins[i] for i in pick]
        rust = runtime_descriptors(convert, blob, clouds)
        for c in clouds:
            x = torch.from_numpy(load_points(c))[None]
            with torch.no_grad():
                d = model(x)[0].double().numpy()
            if c not in rust:
                failures.append(f"{blob_name} {c}: no descriptor from bpt-convert")
                continue
            g = rust[c]
            rel = rel_l2(d, g)
            worst = max(worst, rel)
            checked += 1
            ok = rel <= TOL and d.shape == g.shape
            if verbose:
                print(f"{'ok  ' if ok else 'FAIL'} {precision:6s} {os.path.relpath(c, ROOT) if c.startswith(ROOT) else c}: "
                      f"rel L2 {rel:.2e} (|d| {np.linalg.norm(g):.3f}, {g.size} values)")
            if not ok:
                failures.append(f"{blob_name} {c}: rel L2 {rel:.3e} > {TOL}")
    return checked, failures, worst


# PyTorch against the NumPy reference's goldens of the small fixture
# checkpoint (tests/fixtures/golden), with the attention map at the default
# 0.5 and at its own threshold 0.1 (docs/MODEL-READING.md item 5): fails if
# bpt_torch ignores attn_threshold, since the two goldens differ.
GOLDENS = [("small.binary.jsonl", None), ("small.binary_attn0.1.jsonl", 0.1)]
SMALL_GEO = dict(s1_points=64, s1_k=8, s2_points=32, s2_k=8)


def run_goldens(verbose=True):
    """Returns (n_checked, failures, worst) over GOLDENS."""
    import torch
    from safetensors.torch import load_file

    sys.path.insert(0, HERE)
    from bpt_torch import load_model

    sd = {k: v.float() for k, v in
          load_file(os.path.join(ROOT, "tests", "fixtures", "ckpt", "small.safetensors")).items()}
    checked, failures, worst = 0, [], 0.0
    for name, thr in GOLDENS:
        model = load_model(sd, True, attn_threshold=thr, **SMALL_GEO)
        with open(os.path.join(ROOT, "tests", "fixtures", "golden", name)) as fh:
            cases = [json.loads(ln) for ln in fh if ln.strip()]
        for case in cases:
            x = torch.from_numpy(load_points(os.path.join(ROOT, case["cloud"])))[None]
            with torch.no_grad():
                d = model(x)[0].double().numpy()
            g = np.asarray(case["descriptor"], np.float64)
            rel = rel_l2(d, g)
            worst = max(worst, rel)
            checked += 1
            if verbose:
                print(f"{'ok  ' if rel <= TOL else 'FAIL'} golden {name} {case['cloud']}: "
                      f"rel L2 {rel:.2e}")
            if rel > TOL:
                failures.append(f"golden {name} {case['cloud']}: rel L2 {rel:.3e} > {TOL}")
    return checked, failures, worst


def test_goldens():
    try:
        import torch  # noqa: F401
    except ImportError:
        import pytest
        pytest.skip("torch is not installed")
    checked, failures, _ = run_goldens()
    assert checked > 0
    assert not failures, "\n".join(failures)


def test_parity():
    try:
        import torch  # noqa: F401
    except ImportError:
        import pytest
        pytest.skip("torch is not installed")
    checked, failures, _ = run_parity(bench=os.environ.get("BPT_BENCH"))
    assert checked > 0
    assert not failures, "\n".join(failures)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--convert", default=None, help="bpt-convert binary")
    ap.add_argument("--bench", default=None, help="benchmark root: also check a few .bin submaps")
    ap.add_argument("--n-bench", type=int, default=6)
    ap.add_argument("--pair", nargs=3, action="append", metavar=("SAFETENSORS", "BLOB", "PRECISION"),
                    help="check this pair instead of the committed ones (a candidate before "
                         "it ships); PRECISION is binary or fp; repeatable")
    a = ap.parse_args(argv)
    for _, _, prec in a.pair or []:
        if prec not in ("binary", "fp"):
            ap.error(f"--pair: precision {prec!r} is not binary or fp")
    try:
        import torch  # noqa: F401
    except ImportError:
        print("test_parity: torch is not installed; skipped")
        return 0
    checked, failures, worst = run_parity(a.convert, a.bench, a.n_bench,
                                          models=[tuple(x) for x in a.pair] if a.pair else None)
    print(f"{checked} descriptors checked, worst relative L2 {worst:.2e} (bound {TOL})")
    g_checked, g_failures, g_worst = run_goldens()
    print(f"{g_checked} golden descriptors checked (small fixture, attention threshold 0.5 "
          f"and 0.1), worst relative L2 {g_worst:.2e} (bound {TOL})")
    checked, failures = checked + g_checked, failures + g_failures
    if failures or not checked:
        print("\n".join(failures) or "nothing checked", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
