#!/usr/bin/env python3
"""knife_edge.py: the parity-ke verdicts of docs/SHIPPING.md.

    python3 models/test_knife_edge.py
    pytest models/test_knife_edge.py

* ``verdict`` at its edges: a cloud within the tolerance is ``ok`` (at the
  tolerance too), one beyond it is ``knife-edge`` only if the runtime is
  within ``excuse`` of a noisy PyTorch descriptor, ``MISS`` otherwise;
* the committed binary pair on a fixture cloud: ``ok``, exit status 0;
* the same blob against PyTorch weights with one tensor changed (the
  runtime no longer computes PyTorch's function): ``MISS``, exit status 1,
  so a real disagreement is not excused as a knife edge.

Without torch the test is skipped (exit 0 with a message), like test_parity.py.
"""

from __future__ import annotations

import contextlib
import io
import os
import sys
import tempfile

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
CLOUD = os.path.join(ROOT, "tests", "fixtures", "clouds", "small_scene_256.npy")


def check_verdict():
    from knife_edge import verdict
    assert verdict(6.6e-7, 6.6e-7) == "ok"
    assert verdict(1e-3, 1.0) == "ok"
    assert verdict(1.01e-3, 1e-5) == "knife-edge"
    assert verdict(9.9e-3, 6.4e-7) == "knife-edge"
    assert verdict(9.9e-3, 1.01e-5) == "MISS"
    assert verdict(9.9e-3, 3.25e-3) == "MISS"
    assert verdict(2e-3, 1e-4, tol=1e-3, excuse=1e-3) == "knife-edge"


def run(st, blob):
    import knife_edge
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        rc = knife_edge.main([st, os.path.join(ROOT, "models", blob), CLOUD, "--draws", "2"])
    return rc, out.getvalue().strip()


def check_pairs():
    import torch
    from safetensors import safe_open
    from safetensors.torch import save_file

    st = os.path.join(ROOT, "models", "default.safetensors")
    rc, line = run(st, "default.bpt")
    assert rc == 0 and line.endswith(": ok"), line

    with safe_open(st, "pt") as f:
        meta = f.metadata()
        tensors = {k: f.get_tensor(k) for k in f.keys()}
    name = next(k for k in sorted(tensors) if k.endswith("weight") and tensors[k].dim() >= 2)
    g = torch.Generator().manual_seed(0)
    tensors[name] = tensors[name] * (1 + 0.5 * torch.randn(tensors[name].shape, generator=g))
    with tempfile.TemporaryDirectory() as d:
        bad = os.path.join(d, "changed.safetensors")
        save_file(tensors, bad, metadata=meta)
        rc, line = run(bad, "default.bpt")
    assert rc == 1 and line.endswith(": MISS"), (name, line)


def main():
    try:
        import torch  # noqa: F401
    except ImportError:
        print("test_knife_edge: torch not installed, skipped")
        return 0
    sys.path.insert(0, HERE)
    check_verdict()
    check_pairs()
    print("test_knife_edge: ok (verdict edges; committed pair ok; changed weights MISS)")
    return 0


def test_knife_edge():
    assert main() == 0


if __name__ == "__main__":
    sys.exit(main())
