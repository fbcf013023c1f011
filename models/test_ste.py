#!/usr/bin/env python3
"""Straight-through estimators of the training reference (models/bpt_torch.py).

    python3 models/test_ste.py
    pytest models/test_ste.py

Checks the gradients the binarizers pass in training:

* ``bin_sign``: forward sign with sign(0) = +1; gradient passed where
  ``|x| <= clip`` and zero outside;
* ``bin_step``: forward ``H(x >= t)``; gradient passed where ``lo <= x <= hi``;
* ``binary_weight``: the weight STE clip is 1 with ``WEIGHT_CLIP_ALPHA = 0``
  (a latent weight at ``|W - mu| = 1.8`` gets no gradient of its own) and
  ``max(1, K alpha)`` with ``K > 0`` (the same weight gets the full
  straight-through gradient when ``K alpha >= 1.8``); the forward value and the
  exact (eval) path do not depend on ``K``;
* ``act_sign``: an activation's sign STE clip is 1 with ``ACT_CLIP_BETA = 0``
  and ``max(1, K mean |x|)`` with ``K > 0``; the forward value does not depend
  on ``K``;
* ``ste_probe.constant_channels`` on a hand-made tensor (a channel at 99.5 %
  one value is constant, at 98.5 % it is not) and ``knife_edge`` (the share
  with ``|x| < 1e-3``), recorded for every sign input and no H input;
* ``ste_probe.clip_shares``: one record per binarized activation, in the order
  of ``ste_probe.labels``.

Without torch the test is skipped (exit 0 with a message), like test_parity.py.
"""

from __future__ import annotations

import os
import sys

HERE = os.path.dirname(os.path.abspath(__file__))


def _torch():
    try:
        import torch  # noqa: F401
    except ImportError:
        return None
    sys.path.insert(0, HERE)
    import bpt_torch

    return bpt_torch


def check_sign(bt):
    import torch

    x = torch.tensor([-2.0, -1.0, -0.5, 0.0, 0.5, 1.0, 1.0001, 3.0], requires_grad=True)
    y = bt.bin_sign(x, 1.0)
    assert y.tolist() == [-1, -1, -1, 1, 1, 1, 1, 1], y
    y.backward(torch.arange(1.0, 9.0))
    # gradient passed where |x| <= 1, each entry's own upstream value
    assert x.grad.tolist() == [0, 2, 3, 4, 5, 6, 0, 0], x.grad
    x.grad = None
    bt.bin_sign(x, 2.5).sum().backward()
    assert x.grad.tolist() == [1, 1, 1, 1, 1, 1, 1, 0], x.grad


def check_step(bt):
    import torch

    x = torch.tensor([-0.1, 0.0, 0.3, 0.5, 0.7, 1.0, 1.2], requires_grad=True)
    y = bt.bin_step(x, 0.5)
    assert y.tolist() == [0, 0, 0, 1, 1, 1, 1], y
    y.sum().backward()
    assert x.grad.tolist() == [0, 1, 1, 1, 1, 1, 0], x.grad


def _upstream():
    import torch

    return torch.tensor([[1.0, 2.0, 3.0, 4.0, 5.0, 6.0]])


def expected_grad(w0, u, clip):
    """d/dW of <u, sign(W - mean W)> through the STE: m u - mean(m u), m = |W - mu| <= clip."""
    m = ((w0 - w0.mean()).abs() <= clip).to(u.dtype)
    return m * u - (m * u).mean()


def weight_grads(bt, w0, k):
    import torch

    old = bt.WEIGHT_CLIP_ALPHA
    bt.WEIGHT_CLIP_ALPHA = k
    try:
        w = w0.clone().requires_grad_(True)
        alpha, wb = bt.binary_weight(w, exact=False)
        wb.backward(_upstream())
        exact_alpha, exact_wb = bt.binary_weight(w0, exact=True)
        return float(alpha.detach()), wb.detach(), w.grad.clone(), float(exact_alpha), exact_wb
    finally:
        bt.WEIGHT_CLIP_ALPHA = old


def check_weight_clip(bt):
    import torch

    # one row whose mean is 0 and whose alpha (mean |W|) is 0.95; the entry at
    # 1.8 is outside the plain clip of 1 and inside 3 * 0.95 = 2.85
    w0 = torch.tensor([[1.8, -1.8, 0.5, -0.5, 0.55, -0.55]])
    assert abs(float(w0.mean())) < 1e-7
    assert abs(float(w0.abs().mean()) - 0.95) < 1e-6
    a0, wb0, g0, ea0, ewb0 = weight_grads(bt, w0, 0.0)
    a3, wb3, g3, ea3, ewb3 = weight_grads(bt, w0, 3.0)
    # forward and eval do not depend on K
    assert torch.equal(wb0, wb3) and torch.equal(ewb0, ewb3) and torch.equal(wb0, ewb0)
    assert a0 == a3 and ea0 == ea3
    u = _upstream()
    assert torch.allclose(g0, expected_grad(w0, u, 1.0), atol=1e-6), g0
    assert torch.allclose(g3, expected_grad(w0, u, 3.0 * 0.95), atol=1e-6), g3
    # the entries at |1.8| get no gradient of their own with K = 0 (only the
    # mean's share) and their full straight-through gradient with K = 3
    share0 = float(u[0, 2:].sum()) / 6  # mean of m u with m = (0, 0, 1, 1, 1, 1)
    assert abs(float(g0[0, 0]) + share0) < 1e-6 and abs(float(g0[0, 1]) + share0) < 1e-6, g0
    assert abs(float(g3[0, 0]) - (1.0 - float(u.mean()))) < 1e-6, g3
    assert abs(float(g3[0, 1]) - (2.0 - float(u.mean()))) < 1e-6, g3
    # K * alpha below 1 keeps the clip of 1
    _, _, g_small, _, _ = weight_grads(bt, w0, 0.5)
    assert torch.equal(g_small, g0), (g_small, g0)


def act_grad(bt, x0, k):
    old = bt.ACT_CLIP_BETA
    bt.ACT_CLIP_BETA = k
    try:
        x = x0.clone().requires_grad_(True)
        y = bt.act_sign(x)
        y.backward(_upstream())
        return y.detach(), x.grad.clone()
    finally:
        bt.ACT_CLIP_BETA = old


def check_act_clip(bt):
    import torch

    # mean |x| = 10 / 6; K = 1.5 gives a clip of 2.5: the entry at 2.0 gets
    # its gradient, the ones at |3| still do not
    x0 = torch.tensor([[3.0, -3.0, 0.5, -0.5, 2.0, -1.0]])
    u = _upstream()
    y0, g0 = act_grad(bt, x0, 0.0)
    y1, g1 = act_grad(bt, x0, 1.5)
    assert torch.equal(y0, y1) and torch.equal(y0, bt.bin_sign(x0)), (y0, y1)
    assert torch.equal(g0, u * torch.tensor([[0.0, 0, 1, 1, 0, 1]])), g0
    assert torch.equal(g1, u * torch.tensor([[0.0, 0, 1, 1, 1, 1]])), g1
    # K * mean |x| below 1 keeps the clip of 1; without a gradient it is off
    _, g_small = act_grad(bt, x0 / 4, 1.5)
    assert torch.equal(g_small, u), g_small
    old = bt.ACT_CLIP_BETA
    bt.ACT_CLIP_BETA = 1.5
    try:
        assert torch.equal(bt.act_sign(x0), y0)
    finally:
        bt.ACT_CLIP_BETA = old


def check_probe(bt):
    """models/ste_probe.py sees one record per binarized activation, of the
    kind its label says; K moves only the share of sign records whose mean
    |x| is above 1, never down, and strictly for at least 4 of them (on the
    shipped model, which has such records)."""
    import torch

    import ste_probe

    torch.manual_seed(0)
    m = bt.load_exported(os.path.join(HERE, "default.safetensors"))
    x = torch.rand(1, 4096, 3) * 2 - 1
    rec0 = ste_probe.clip_shares(m, x, 0.0)
    rec1 = ste_probe.clip_shares(m, x, 1.0)
    names = ste_probe.labels(m.cfg.n_sa)
    assert len(rec0) == len(names) == 2 + 6 * m.cfg.n_sa + 1, (len(rec0), len(names))
    wide = 0
    for name, r0, r1 in zip(names, rec0, rec1):
        assert name.endswith("(sign)") == (r0["kind"] == "sign"), (name, r0)
        if r0["kind"] == "sign" and r0["mean_abs"] > 1.0:
            # the wider clip max(1, mean |x|) never takes entries out; it adds
            # those in (1, mean |x|], of which a binary layer's discrete
            # outputs may have none (v11's sa1 Q: mean |x| 1.037, no entry
            # in (1, 1.037]), so the strict gain is counted, not required
            assert r0["in_clip"] <= r1["in_clip"], (name, r0, r1)
            wide += r0["in_clip"] < r1["in_clip"]
        else:
            assert r0 == r1, (name, r0, r1)
    assert wide >= 4, wide
    assert bt.bin_sign.__name__ == "bin_sign" and bt.bin_step.__name__ == "bin_step"
    # constant channels: of 4 channels over 200 entries, one always true, one
    # true in 199 (99.5 %: constant), one in 197 (98.5 %: not), one in half
    b = torch.zeros(2, 100, 4, dtype=torch.bool)
    b[..., 0] = True
    b[..., 1] = True
    b[0, 0, 1] = False
    b[..., 2] = True
    b[0, :3, 2] = False
    b[0, :, 3] = True
    assert ste_probe.constant_channels(b) == 0.5, ste_probe.constant_channels(b)
    assert ste_probe.constant_channels(~b) == 0.5
    assert all(0.0 <= r["const"] <= 1.0 for r in rec0)
    # the knife-edge share: |x| < 1e-3 (both signs, the edge itself excluded)
    v = torch.tensor([0.0, 5e-4, -5e-4, 1e-3, -2e-3, 0.5, -1.0, 3.0])
    assert ste_probe.knife_edge(v) == 3 / 8, ste_probe.knife_edge(v)
    assert all(("edge" in r) == (r["kind"] == "sign") for r in rec0)
    assert all(r["zero"] <= r["edge"] for r in rec0 if "edge" in r)


def main():
    bt = _torch()
    if bt is None:
        print("test_ste: torch not installed, skipped")
        return 0
    for f in (check_sign, check_step, check_weight_clip, check_act_clip, check_probe):
        f(bt)
        print(f"test_ste: {f.__name__} ok")
    return 0


def test_sign():
    bt = _torch()
    if bt is not None:
        check_sign(bt)


def test_step():
    bt = _torch()
    if bt is not None:
        check_step(bt)


def test_act_clip():
    bt = _torch()
    if bt is not None:
        check_act_clip(bt)


def test_probe():
    bt = _torch()
    if bt is not None:
        check_probe(bt)


def test_weight_clip():
    bt = _torch()
    if bt is not None:
        check_weight_clip(bt)


if __name__ == "__main__":
    sys.exit(main())
