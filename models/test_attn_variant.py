#!/usr/bin/env python3
"""The attention variants outside MODEL.md (bpt_torch.ATTN_VARIANTS) compute
what they say, and cannot leave the training side.

    python3 models/test_attn_variant.py
    pytest models/test_attn_variant.py

On test_widen's small calibrated models (binary and FP, plain and with the
flip-equivariant twin structure), on random clouds:

* ``own_k`` loaded from a ``shared`` model (k_conv = q_conv) gives the same
  descriptors and energies; with a k_conv of its own, every SA block's energy
  is ``beta_Q beta_K sign(Q) sign(K)^T`` (binary) or ``Q K^T`` (FP), where Q
  and K come from two ``shared`` models whose q_conv is the variant's q_conv
  and k_conv, and the descriptors differ from the shared model's (so the
  comparison can fail);
* ``no_diag``: every row of S is the softmax of the shared model's energy row
  with its diagonal left out (S[i][i] = 0, the rest renormalised);
* attn_probe.probe reports only its column figures for a variant, and a
  ``no_diag`` block never admits the token itself;
* ``real_attn`` (binary) and ``binary_map`` (FP): every SA block's output is
  the one computed here from its layers (real attention with binary linears;
  the FP block with ``A_b = beta_A H(A >= t)``), the descriptors differ from
  the shared model's, and neither builds for the other precision;
* ``bake`` of a flip-equivariant ``own_k`` model keeps k_conv's own weight;
* ``export.export`` refuses a checkpoint of a variant (SystemExit), so an
  experiment cannot become a blob the runtime would compute differently.

Without torch the test is skipped (exit 0 with a message), like test_parity.py.
"""

from __future__ import annotations

import os
import sys
import tempfile

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)

import test_widen as tw  # noqa: E402  (its models; torch is imported inside)


def _blocks(bt, model, x):
    """Per SA block, (block, its input, E, S) of model on the clouds x (eval mode)."""
    import torch

    out = []
    with torch.no_grad():
        for sa, xi in bt.sa_inputs(model, x):
            _, e, s, _, _ = sa.attention(xi, model.binary, model.cfg.act_threshold)
            out.append((sa, xi, e, s))
    return out


def _variant(bt, base, variant):
    m = bt.BPT(base.cfg, binary=base.binary, attn_variant=variant)
    m.load_state_dict(base.state_dict())
    return m.eval()


def _with_q(bt, model, conv):
    """A shared copy of model whose every q_conv is ``conv(sa)``'s weight."""
    import torch

    m = _variant(bt, model, "shared")
    with torch.no_grad():
        for i in range(1, model.cfg.n_sa + 1):
            src = conv(getattr(model.pt_last, f"sa{i}"))
            getattr(m.pt_last, f"sa{i}").q_conv.weight.copy_(src.weight)
    return m.eval()


def check(bt, tw, binary, flip):
    import torch

    x = tw._clouds()
    base = tw._calibrated(tw._model(bt, binary, flip, seed=3), x)
    d0 = base(x).detach()

    own = _variant(bt, base, "own_k")
    assert tw._rel(d0, own(x).detach()) == 0.0, "own_k with k_conv = q_conv is the shared model"
    for (_, _, e0, _), (_, _, e1, _) in zip(_blocks(bt, base, x), _blocks(bt, own, x)):
        assert torch.equal(e0, e1)

    with torch.no_grad():
        for i in range(1, base.cfg.n_sa + 1):
            k = getattr(own.pt_last, f"sa{i}").k_conv.weight
            k.copy_(k[torch.randperm(k.shape[0])] * -1.0 + 0.3 * k.std() * torch.randn_like(k))
    assert tw._rel(d0, own(x).detach()) > 1e-3, "a k_conv of its own changes the descriptors"
    qm = _with_q(bt, own, lambda sa: sa.q_conv)
    km = _with_q(bt, own, lambda sa: sa.k_conv)
    for i, (_, xin, eo, _) in enumerate(_blocks(bt, own, x), 1):
        saq = getattr(qm.pt_last, f"sa{i}")
        sak = getattr(km.pt_last, f"sa{i}")
        with torch.no_grad():
            q, eq, _, _, _ = saq.attention(xin, binary, base.cfg.act_threshold)
            k, ek, _, _, _ = sak.attention(xin, binary, base.cfg.act_threshold)
        if binary:
            # eq = beta_Q^2 q q^T with q in {-1, 1}: beta_Q^2 = eq[0][0] / c_qk
            c = q.shape[-1]
            bq = torch.sqrt(eq[:, :1, :1] / c)
            bk = torch.sqrt(ek[:, :1, :1] / c)
            want = bq * bk * torch.matmul(q, k.transpose(1, 2))
        else:
            want = torch.matmul(q, k.transpose(1, 2))
        assert tw._rel(want, eo) < 1e-6, (i, tw._rel(want, eo))
        assert not torch.allclose(eo, eo.transpose(1, 2)), "K != Q: an asymmetric energy"

    if flip:
        twin = _variant(bt, own, "own_k").train()
        bt.make_flip_equivariant(twin)
        baked = bt.bake(twin).eval()
        assert baked.attn_variant == "own_k"
        for i in range(1, base.cfg.n_sa + 1):
            a, b = (getattr(m.pt_last, f"sa{i}").k_conv.weight for m in (baked, twin))
            assert torch.equal(a, b)
            assert not torch.equal(a, getattr(baked.pt_last, f"sa{i}").q_conv.weight)

    nd = _variant(bt, base, "no_diag")
    for i, (_, xin, _, s1) in enumerate(_blocks(bt, nd, x), 1):
        with torch.no_grad():  # the shared block's energy on the variant's input to it
            _, e0, _, _, _ = getattr(base.pt_last, f"sa{i}").attention(
                xin, binary, base.cfg.act_threshold)
        n = e0.shape[-1]
        eye = torch.eye(n, dtype=torch.bool)
        z = torch.exp(e0.double() - e0.double().masked_fill(eye, -1e300).max(-1, keepdim=True).values)
        z = z.masked_fill(eye, 0.0)
        want = z / z.sum(-1, keepdim=True)
        assert float(s1.diagonal(dim1=1, dim2=2).abs().max()) == 0.0
        assert float((s1.double() - want).abs().max()) < 1e-5
    assert tw._rel(d0, nd(x).detach()) > 1e-3, "no_diag changes the descriptors"
    if binary:  # attn_probe on a variant: the column figures only; no_diag never admits itself
        import attn_probe

        for r in attn_probe.probe(nd, x):
            assert set(r) == {"columns with a token", "  the token itself", "  another token"}, r
            assert r["  the token itself"] == 0.0, r
    return own


def check_hybrid(bt, tw, binary, flip):
    """real_attn (binary) and binary_map (FP): each SA block's output, computed
    here from the block's own layers, and the guard against the other precision."""
    import torch

    x = tw._clouds()
    base = tw._calibrated(tw._model(bt, binary, flip, seed=5), x)
    variant = "real_attn" if binary else "binary_map"
    try:
        bt.BPT(base.cfg, binary=not binary, attn_variant=variant)
    except ValueError as e:
        assert variant in str(e), e
    else:
        raise AssertionError(f"{variant} built for the other precision")
    hy = _variant(bt, base, variant)
    thr = base.cfg.act_threshold
    with torch.no_grad():
        for sa, xi in bt.sa_inputs(hy, x):
            def lin(conv, inp, kind="h"):
                if binary:
                    return bt.binary_linear(inp, conv, kind, thr, False)
                return bt._lin(inp, conv)
            q = lin(sa.q_conv, xi)
            _, e, s, col, a = sa.attention(xi, binary, thr)
            assert tw._rel(torch.matmul(q, q.transpose(1, 2)), e) < 1e-6, "E = Q Q^T, Q real"
            assert tw._rel(torch.softmax(e.double(), dim=-1).float(), s) < 1e-5
            if not binary:  # beta_A H(A >= t), the tie-free rule on S (float64)
                h = (s.double() >= thr * (bt.ATTN_EPS + col.double())).float()
                assert 0 < float(h.sum()) < h.numel()
                a = a.abs().mean(dim=(1, 2), keepdim=True) * h
            r = torch.matmul(a.transpose(1, 2), lin(sa.v_conv, xi))
            t = lin(sa.trans_conv, xi - r, "sign")
            want = xi + torch.relu(bt._bn(t, sa.after_norm, False))
            got = sa(xi, binary, thr, base.cfg.attention_threshold)
            assert tw._rel(want, got) < 1e-4, (variant, tw._rel(want, got))
    assert tw._rel(base(x).detach(), hy(x).detach()) > 1e-3, f"{variant} changes the descriptors"


def check_export(bt, own):
    import torch

    import export

    with tempfile.TemporaryDirectory() as d:
        ck = os.path.join(d, "own.pt")
        torch.save({"model": own.state_dict(), "cfg": own.cfg.to_dict(), "binary": own.binary,
                    "attn_variant": "own_k", "step": 0}, ck)
        model, _, _ = export.load_trained(ck)
        assert model.attn_variant == "own_k"
        try:
            export.export(ck, os.path.join(d, "own.safetensors"))
        except SystemExit as e:
            assert "outside MODEL.md" in str(e), e
        else:
            raise AssertionError("export wrote a checkpoint of an attention variant")
        assert not os.path.exists(os.path.join(d, "own.safetensors"))


def run_all(report=None):
    mods = tw._modules()  # (bpt_torch, widen), None without torch
    if mods is None:
        return False
    bt = mods[0]
    own = None
    for binary in (True, False):
        for flip in (False, True):
            m = check(bt, tw, binary, flip)
            check_hybrid(bt, tw, binary, flip)
            own = own or m
            if report is not None:
                report(f"binary={binary!s:5} flip={flip!s:5}: ok")
    check_export(bt, own)
    return True


def test_attn_variant():
    if not run_all():
        import pytest

        pytest.skip("torch not installed")


if __name__ == "__main__":
    if run_all(print):
        print("test_attn_variant: ok")
    else:
        print("test_attn_variant: skipped (torch not installed)")
