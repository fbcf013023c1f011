#!/usr/bin/env python3
"""models/attn_probe.py's figures and ablations on a small random BPT.

    python3 models/test_attn_probe.py
    pytest models/test_attn_probe.py

On test_widen's small models with BN statistics calibrated on the clouds (so
that the attention is not degenerate), binary and FP:

* ``probe`` gives one row per SA block, its percentages within [0, 100], and
  for a binary model "itself" and "another" are parts of the columns with a
  token (at 0.5 a column admits one token, two on an exact tie, which this
  small model's 8 query bits make common);
* ``Ablate("off")`` equals an independent way of switching the attention
  off: a binary model with the threshold 1.01 (``H(A) = 0`` everywhere,
  since ``A <= 1``), an FP model with ``v_conv`` zeroed (``V = 0``, so ``R =
  0``); and it changes the descriptors, so the comparison can fail;
* inside ``Ablate("self")`` the seam it replaces (``attention_step`` for a
  binary model, ``fp_mixing`` for an FP one) gives exactly the diagonal of
  the original's result on a random map, inside ``Ablate("off")`` zeros;
  on the FP model "self" changes the descriptors;
* leaving a context restores the model's computation;
* ``as_variant`` ("shared" unchanged, "real_attn" changes a binary model's
  descriptors, "binary_map" refused for a binary model) and ``scale_v``
  (weights and biases scaled, descriptors changed);
* ``yaw_rotate`` and ``describe_views`` (``--yaw-views``: no view or the
  view 0 is the model's descriptor, two views their mean; 0 and 180 on a
  flip-equivariant FP model its descriptor).

Without torch the test is skipped (exit 0 with a message), like test_parity.py.
"""

from __future__ import annotations

import os
import sys

HERE = os.path.dirname(os.path.abspath(__file__))


def _modules():
    sys.path.insert(0, HERE)
    from test_ste import _torch

    if _torch() is None:
        return None
    import attn_probe
    import test_widen

    return attn_probe, test_widen


def _rel(a, b):
    return float((a - b).abs().max() / a.abs().max().clamp_min(1e-12))


def check(ap, tw, binary):
    import torch

    bt = ap.bpt_torch
    x = tw._clouds()
    m = tw._calibrated(tw._model(bt, binary, False, seed=31 + binary), x)
    rows = ap.probe(m, x)
    assert len(rows) == m.cfg.n_sa
    for r in rows:
        for k, v in r.items():
            if "energies" not in k and "beta" not in k:
                assert 0.0 <= v <= 100.0 + 1e-9, (k, v)
    with torch.no_grad():
        d0 = m(x)
        with ap.Ablate("off", binary):
            d_off = m(x)
        with ap.Ablate("self", binary):
            d_self = m(x)
        d_back = m(x)
        if binary:
            m.cfg.attn_threshold = 1.01
            d_ref = m(x)
            m.cfg.attn_threshold = None
        else:
            sas = [getattr(m.pt_last, f"sa{i}") for i in range(1, m.cfg.n_sa + 1)]
            saved = [(sa.v_conv.weight.clone(), sa.v_conv.bias.clone()) for sa in sas]
            for sa in sas:
                sa.v_conv.weight.zero_()
                sa.v_conv.bias.zero_()
            d_ref = m(x)
            for sa, (w, b) in zip(sas, saved):
                sa.v_conv.weight.copy_(w)
                sa.v_conv.bias.copy_(b)
    tag = f"binary={binary}"
    assert torch.equal(d0, d_back), f"{tag}: leaving the context did not restore the model"
    assert _rel(d_ref, d_off) <= 1e-6, f"{tag}: 'off' differs from R = 0 ({_rel(d_ref, d_off):.2e})"
    assert _rel(d0, d_off) > 1e-3, f"{tag}: switching the attention off changed nothing"
    # the seam each ablation replaces, on a random map: "self" keeps exactly
    # the diagonal of what the model's own step would give, "off" nothing
    g = torch.Generator().manual_seed(5)
    s_ = torch.softmax(torch.randn((2, 12, 12), generator=g) * 3, dim=-1)
    col = s_.sum(dim=1, keepdim=True)
    a_ = s_ / (bt.ATTN_EPS + col)
    full = bt.attention_step(s_, col, a_, 0.1) if binary else bt.fp_mixing(a_)
    eye = torch.eye(12, dtype=torch.bool)
    for mode in ("self", "off"):
        with ap.Ablate(mode, binary):
            got = bt.attention_step(s_, col, a_, 0.1) if binary else bt.fp_mixing(a_)
        assert torch.equal(got[:, ~eye], torch.zeros_like(got[:, ~eye])), (tag, mode)
        want = full[:, eye] if mode == "self" else torch.zeros_like(full[:, eye])
        assert torch.equal(got[:, eye], want), (tag, mode)
    assert bool((full[:, ~eye] != 0).any()), f"{tag}: the random map has no mixing to remove"
    if not binary:
        assert _rel(d0, d_self) > 1e-3, f"{tag}: keeping only A[j][j] changed nothing"
    else:
        for r in rows:  # both parts of the columns with a token (a tie admits two)
            assert r["  the token itself"] <= r["columns with a token"] + 1e-9, r
            assert r["  another token"] <= r["columns with a token"] + 1e-9, r
    return rows


def check_as_variant(ap, tw):
    """``as_variant``: "shared" computes what the model computes; a binary
    model as "real_attn" computes something else (so the check can fail); a
    variant of the other precision is refused with ValueError."""
    import torch

    bt = ap.bpt_torch
    x = tw._clouds()
    m = tw._calibrated(tw._model(bt, True, False, seed=32), x).eval()
    with torch.no_grad():
        d = m(x)
        same = ap.as_variant(m, "shared")
        assert same.attn_variant == "shared" and torch.equal(same(x), d)
        real = ap.as_variant(m, "real_attn")
        assert real.attn_variant == "real_attn" and _rel(d, real(x)) > 1e-3
        # scale_v: weight and bias times the factor, and a changed descriptor
        v1 = m.pt_last.sa1.v_conv
        w, b = v1.weight.clone(), v1.bias.clone()
        scaled = ap.scale_v(ap.as_variant(m, "shared"), 4.0)
        assert torch.equal(scaled.pt_last.sa1.v_conv.weight, 4.0 * w)
        assert torch.equal(scaled.pt_last.sa1.v_conv.bias, 4.0 * b)
        assert torch.equal(v1.weight, w), "as_variant must not share tensors with m"
        assert _rel(d, scaled(x)) > 1e-6
    try:
        ap.as_variant(m, "binary_map")
    except ValueError:
        pass
    else:
        raise AssertionError("binary_map is for FP models only")


def check_views(ap, tw):
    """``yaw_rotate`` turns x into y; ``describe_views`` without views or
    with the single view 0 is the model's descriptor, with two views the
    mean of the two (which differs from the first, so the check can fail);
    on a flip-equivariant FP model the views 0 and 180 give its descriptor."""
    import torch

    bt = ap.bpt_torch
    p = torch.tensor([[[1.0, 0.0, 0.5]]])
    assert torch.allclose(ap.yaw_rotate(p, 90.0), torch.tensor([[[0.0, 1.0, 0.5]]]), atol=1e-6)
    x = tw._clouds()
    m = tw._calibrated(tw._model(bt, True, False, seed=33), x).eval()
    with torch.no_grad():
        d = m(x)
        assert torch.equal(ap.describe_views(m, x), d)
        assert torch.equal(ap.describe_views(m, x, [0.0]), d)
        two = ap.describe_views(m, x, [0.0, 10.0])
        assert torch.allclose(two, 0.5 * (d + m(ap.yaw_rotate(x, 10.0))), rtol=1e-6, atol=1e-7)
        assert _rel(d, two) > 1e-6, "a second view changed nothing"
        f = tw._model(bt, False, True, seed=34)
        df = f(x)
        assert _rel(df, ap.describe_views(f, x, [0.0, 180.0])) < 1e-4
        assert _rel(df, ap.describe_views(f, x, [0.0, 10.0])) > 1e-6


def run_all(report=None):
    """Every check; False without torch. ``report`` gets a line per model."""
    mods = _modules()
    if mods is None:
        return False
    ap, tw = mods
    for binary in (True, False):
        rows = check(ap, tw, binary)
        if report is not None:
            report(f"binary={binary!s:5}: sa1 {rows[0]}")
    check_as_variant(ap, tw)
    check_views(ap, tw)
    return True


def test_attn_probe():
    if not run_all():
        import pytest

        pytest.skip("torch not installed")


if __name__ == "__main__":
    if run_all(print):
        print("test_attn_probe: ok")
    else:
        print("test_attn_probe: torch not installed, skipped")
