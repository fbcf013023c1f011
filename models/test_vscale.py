#!/usr/bin/env python3
"""The V log-scale of train.py --v-scale-lr (bpt_torch.enable_v_scale).

    python3 models/test_vscale.py
    pytest models/test_vscale.py

A training-only reparametrization that must export as MODEL.md's network:

* with every log-scale at 0 the model computes what it computed before;
* on one block with diverse tokens, a log-scale changes the output and the
  block with ``v_conv`` scaled by hand computes the same;
* with log-scales set (different per block), ``bake(model)`` has no
  log-scale and ``v_conv``'s weight and bias multiplied by ``exp(g)``
  exactly, plain and flip-equivariant, and computes the same descriptors
  (on this tiny network a weak check: its attention admits almost nothing,
  so the weights are what tells);
* the same log-scale, folded by hand into a plain model's ``v_conv``, gives
  the same descriptors too (so bake is not checked against itself);
* ``export.load_trained`` reads a train.py-style ``last.pt`` that holds the
  log-scales and returns the folded model (the same weight check);
* the log-scale gets a gradient in training.

Without torch the test is skipped (exit 0 with a message), like test_parity.py.
"""

from __future__ import annotations

import math
import os
import sys
import tempfile

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)

from torch_test import pytest_run, script_main  # noqa: E402


def _setup():
    import torch

    sys.path.insert(0, HERE)
    import bpt_torch as bt

    torch.manual_seed(3)
    cfg = bt.BPTConfig(c_emb=8, s1_points=32, s1_k=8, c1=16, s2_points=16, s2_k=8, c2=16,
                       n_sa=2, c_qk=8, c_fuse=32, d_out=8)
    x = torch.rand(3, 256, 3) * 2 - 1
    return torch, bt, cfg, x


def _randomize(torch, bt, m):
    """Non-trivial weights and BN statistics, q_conv scaled so that the
    binary attention admits tokens (train.py's --qk-init-scale)."""
    with torch.no_grad():
        for name, p in m.named_parameters():
            if not name.endswith(bt.V_SCALE_KEY):
                p.copy_(torch.randn_like(p) * 0.5)
        for mod in m.modules():
            if isinstance(mod, torch.nn.BatchNorm1d):
                mod.running_mean.uniform_(-0.2, 0.2)
                mod.running_var.uniform_(0.5, 1.5)
        for i in range(1, m.cfg.n_sa + 1):
            getattr(m.pt_last, f"sa{i}").q_conv.weight.mul_(8.0)


def _randomize_block(torch, sa):
    with torch.no_grad():
        for p in sa.parameters():
            p.copy_(torch.randn_like(p))
        sa.q_conv.weight.mul_(16.0)
        sa.after_norm.running_mean.uniform_(-0.2, 0.2)
        sa.after_norm.running_var.uniform_(0.5, 1.5)


def _check_folded(torch, m, plain, scales, what):
    """plain's v_conv weight and bias are m's times exp(g), block by block
    (what the descriptors of this tiny network cannot show: its attention
    admits almost nothing, so V barely reaches them)."""
    for i, g in enumerate(scales, 1):
        sa, sp = getattr(m.pt_last, f"sa{i}"), getattr(plain.pt_last, f"sa{i}")
        for leaf in ("weight", "bias"):
            want = getattr(sa.v_conv, leaf).detach() * math.exp(g)
            got = getattr(sp.v_conv, leaf)
            assert torch.allclose(got, want, rtol=1e-6, atol=0), (what, i, leaf)


def _rel(a, b):
    return float((a - b).norm() / b.norm())


def run():
    torch, bt, cfg, x = _setup()
    for flip in (False, True):
        m = bt.BPT(cfg, binary=True)
        _randomize(torch, bt, m)
        if flip:
            bt.make_flip_equivariant(m)
        m.eval()
        geo = bt.geometry(x, cfg)
        with torch.no_grad():
            d0 = m(x, geo)
        bt.enable_v_scale(m)
        with torch.no_grad():
            assert torch.equal(m(x, geo), d0), "g = 0 must compute the same"
            scales = [math.log(3.0), math.log(0.5)]
            for i, g in enumerate(scales, 1):
                getattr(m.pt_last, f"sa{i}").v_log_scale.fill_(g)
            d1 = m(x, geo)
        plain = bt.bake(m).eval()
        assert not bt.has_v_scale(plain.state_dict())
        with torch.no_grad():
            d2 = plain(x, geo)
        assert _rel(d2, d1) < 1e-5, f"bake must fold the log-scale (flip={flip}): {_rel(d2, d1)}"
        _check_folded(torch, m, plain, scales, f"bake, flip={flip}")
        if not flip:
            # folded by hand, independent of bake
            hand = bt.BPT(cfg, binary=True)
            sd = {k: v for k, v in m.state_dict().items() if not k.endswith(bt.V_SCALE_KEY)}
            hand.load_state_dict(sd)
            with torch.no_grad():
                for i, g in enumerate(scales, 1):
                    v = getattr(hand.pt_last, f"sa{i}").v_conv
                    v.weight.mul_(math.exp(g))
                    v.bias.mul_(math.exp(g))
                d3 = hand.eval()(x, geo)
            assert _rel(d3, d1) < 1e-5, f"by hand: {_rel(d3, d1)}"
        # export.load_trained on a last.pt with the log-scales
        import export
        with tempfile.TemporaryDirectory() as tmp:
            p = os.path.join(tmp, "last.pt")
            torch.save({"model": m.state_dict(), "cfg": cfg.to_dict(), "binary": True,
                        "step": 0, "hist": []}, p)
            lm, _, _ = export.load_trained(p)
            assert not bt.has_v_scale(lm.state_dict())
            _check_folded(torch, m, lm, scales, f"export.load_trained, flip={flip}")
            with torch.no_grad():
                assert _rel(lm(x, geo), d1) < 1e-5, "export.load_trained must fold"
    # one block on diverse tokens (a tiny random network's blocks see few
    # distinct tokens, so its attention admits almost nothing): the log-scale
    # changes what the block computes, and folding it gives the same output
    sa = bt.SA(16, 8)
    _randomize_block(torch, sa)
    sa.eval()
    xt = torch.rand(2, 32, 16) * 1.5
    with torch.no_grad():
        y0 = sa(xt, True, 0.5, 0.5)
        sa.register_parameter(bt.V_SCALE_KEY, torch.nn.Parameter(torch.tensor(math.log(20.0))))
        y1 = sa(xt, True, 0.5, 0.5)
        _, _, _, _, a = sa.attention(xt, True, 0.5)
        admitted = float((a >= 0.5).float().mean()) * a.shape[-1]  # share of columns
        assert admitted > 0.25, f"a quarter of the columns should admit a token: {admitted}"
        assert _rel(y1, y0) > 1e-3, f"the log-scale should change the block's output: {_rel(y1, y0)}"
        folded = bt.SA(16, 8)
        folded.load_state_dict({k: v for k, v in sa.state_dict().items()
                                if not k.endswith(bt.V_SCALE_KEY)})
        folded.v_conv.weight.mul_(20.0)
        folded.v_conv.bias.mul_(20.0)
        assert _rel(folded.eval()(xt, True, 0.5, 0.5), y1) < 1e-5, "folded block"
    # a gradient reaches the log-scale in training
    m = bt.BPT(cfg, binary=True)
    _randomize(torch, bt, m)
    bt.enable_v_scale(m)
    m.train()
    m(x).square().sum().backward()
    gs = [getattr(m.pt_last, f"sa{i}").v_log_scale.grad for i in (1, 2)]
    assert all(g is not None for g in gs) and any(float(g.abs()) > 0 for g in gs), gs
    return True


def test_vscale():
    pytest_run(run)


def main():
    return script_main("test_vscale", run,
                       "g = 0 unchanged; folded by bake, by hand and by export.load_trained, "
                       "plain and flip-equivariant; the log-scale gets a gradient")


if __name__ == "__main__":
    sys.exit(main())
