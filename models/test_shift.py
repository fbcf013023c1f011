#!/usr/bin/env python3
"""The per-channel binarizer shift of train.py --act-shift (bpt_torch.enable_act_shift).

    python3 models/test_shift.py
    pytest models/test_shift.py

An experiment OUTSIDE MODEL.md (the runtime does not compute it; export
refuses it), so what is checked is that it computes what it says:

* with every shift at 0 the model computes what it computed before, for
  "trans" and "all", plain and flip-equivariant;
* a binary linear with a shift m computes ``alpha beta (b(X - m) . W_b^T) +
  b`` with ``beta = mean |X|`` (unshifted), by hand, for sign and for H;
* on one block with diverse tokens, a shift on ``trans_conv`` changes the
  block's output;
* in a flip-equivariant model the shifts are tied across twin channels, so
  a cloud turned by 180 degrees about z gives the same descriptor;
* ``bake`` and ``export.load_trained`` (a train.py-style ``last.pt``) keep
  the shifts and compute the same descriptors; ``export.export`` refuses;
* ``attn_probe.zero_shifts`` (``--zero-shifts``) gives back the descriptors
  without shifts;
* the shifts get a gradient in training.

Without torch the test is skipped (exit 0 with a message), like test_parity.py.
"""

from __future__ import annotations

import os
import sys
import tempfile

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)

from test_vscale import _randomize, _randomize_block, _rel, _setup  # noqa: E402
from torch_test import pytest_run, script_main  # noqa: E402


def _set_shifts(torch, bt, m, where, seed):
    """Random shifts on every layer of act_shift_layers (through the
    parametrization's free parameter where there is one)."""
    from torch.nn.utils import parametrize
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for conv in bt.act_shift_layers(m, where):
            if parametrize.is_parametrized(conv, bt.ACT_SHIFT_KEY):
                par = conv.parametrizations[bt.ACT_SHIFT_KEY].original
            else:
                par = getattr(conv, bt.ACT_SHIFT_KEY)
            par.copy_(torch.rand(par.shape, generator=g) * 0.6 - 0.2)


def _calibrate_bn(torch, bt, m, x):
    """BN statistics taken from x (one training-mode pass, momentum 1), so
    the tokens differ: with _randomize's random statistics this tiny
    network's SA inputs are the same for every token (and for twin
    channels), and a shift could not show anything."""
    saved = []
    for mod in m.modules():
        if isinstance(mod, torch.nn.BatchNorm1d):
            saved.append((mod, mod.momentum))
            mod.momentum = 1.0
    m.train()
    with torch.no_grad():
        m(x)
    for mod, mom in saved:
        mod.momentum = mom
    if bt.is_flip_equivariant(m):
        bt.symmetrize_bn_stats(m)
    m.eval()
    ins = bt.sa_inputs(m, x)
    assert all(float(t.std(dim=1).mean()) > 0.05 for _, t in ins), "tokens should differ"


def _check_linear(torch, bt):
    conv = torch.nn.Conv1d(6, 4, 1)
    with torch.no_grad():
        conv.weight.copy_(torch.randn_like(conv.weight))
        conv.bias.copy_(torch.randn_like(conv.bias))
    conv.register_parameter(bt.ACT_SHIFT_KEY, torch.nn.Parameter(torch.tensor(
        [0.3, -0.2, 0.0, 0.5, 0.1, -0.4])))
    x = torch.rand(2, 9, 6) * 1.2 - 0.2
    w = conv.weight[:, :, 0].detach().double()
    alpha = w.abs().mean()
    wb = torch.where(w - w.mean() >= 0, 1.0, -1.0).double()
    beta = x.double().abs().mean(dim=(1, 2), keepdim=True)
    xs = x.double() - conv.act_shift.detach().double()
    for binarizer, xb in (("sign", torch.where(xs >= 0, 1.0, -1.0).double()), ("h", (xs >= 0.5).double())):
        want = alpha * beta * (xb @ wb.t()) + conv.bias.detach().double()
        with torch.no_grad():
            got = bt.binary_linear(x, conv, binarizer, 0.5, False)
        assert torch.allclose(got.double(), want, rtol=1e-5, atol=1e-6), binarizer


def run():
    torch, bt, cfg, x = _setup()
    import attn_probe
    import export
    _check_linear(torch, bt)
    turned = x * torch.tensor([-1.0, -1.0, 1.0])
    for where in bt.ACT_SHIFT_WHERE:
        for flip in (False, True):
            what = f"{where}, flip={flip}"
            m = bt.BPT(cfg, binary=True)
            _randomize(torch, bt, m)
            if flip:
                bt.make_flip_equivariant(m)
            _calibrate_bn(torch, bt, m, x)
            geo = bt.geometry(x, cfg)
            with torch.no_grad():
                d0 = m(x, geo)
            bt.enable_act_shift(m, where)
            assert bt.act_shift_of(m.state_dict()) == where, what
            with torch.no_grad():
                assert torch.equal(m(x, geo), d0), f"m = 0 must compute the same ({what})"
                _set_shifts(torch, bt, m, where, seed=5)
                d1 = m(x, geo)
            assert _rel(d1, d0) > 1e-3, f"the shifts should change the output ({what}): {_rel(d1, d0)}"
            if flip:
                with torch.no_grad():
                    dt = m(turned)
                assert _rel(dt, m(x)) < 1e-4, f"tied shifts keep the flip invariance: {_rel(dt, d1)}"
            plain = bt.bake(m).eval()
            assert bt.act_shift_of(plain.state_dict()) == where, what
            with torch.no_grad():
                assert _rel(plain(x, geo), d1) < 1e-5, f"bake keeps the shifts ({what})"
                assert torch.equal(attn_probe.zero_shifts(plain)(x, geo), d0), \
                    f"attn_probe.zero_shifts gives back the model without shifts ({what})"
            with tempfile.TemporaryDirectory() as tmp:
                p = os.path.join(tmp, "last.pt")
                torch.save({"model": m.state_dict(), "cfg": cfg.to_dict(), "binary": True,
                            "step": 0, "hist": []}, p)
                lm, _, _ = export.load_trained(p)
                with torch.no_grad():
                    assert _rel(lm(x, geo), d1) < 1e-5, f"export.load_trained keeps the shifts ({what})"
                try:
                    export.export(p, os.path.join(tmp, "out.safetensors"))
                except SystemExit as e:
                    assert "outside MODEL.md" in str(e), e
                else:
                    raise AssertionError(f"export must refuse act shifts ({what})")
    # one block on diverse tokens: a shift on trans_conv changes its output
    sa = bt.SA(16, 8)
    _randomize_block(torch, sa)
    sa.eval()
    xt = torch.rand(2, 32, 16) * 1.5
    with torch.no_grad():
        y0 = sa(xt, True, 0.5, 0.5)
        sa.trans_conv.register_parameter(bt.ACT_SHIFT_KEY, torch.nn.Parameter(torch.full((16,), 0.7)))
        y1 = sa(xt, True, 0.5, 0.5)
    assert _rel(y1, y0) > 1e-3, f"a trans_conv shift should change the block: {_rel(y1, y0)}"
    # the shifts get a gradient in training
    for flip in (False, True):
        m = bt.BPT(cfg, binary=True)
        _randomize(torch, bt, m)
        if flip:
            bt.make_flip_equivariant(m)
        bt.enable_act_shift(m, "all")
        m.train()
        m(x).square().sum().backward()
        grads = [p.grad for n, p in m.named_parameters() if bt.ACT_SHIFT_KEY in n]
        assert len(grads) == len(bt.act_shift_layers(m, "all")) == 3 * cfg.n_sa + 3, len(grads)
        assert all(g is not None for g in grads) and any(float(g.abs().sum()) > 0 for g in grads)
    return True


def test_shift():
    pytest_run(run)


def main():
    return script_main("test_shift", run,
                       "m = 0 unchanged; shifted binarizers by hand; tied under the flip; "
                       "kept by bake and export.load_trained, refused by export; a gradient")


if __name__ == "__main__":
    sys.exit(main())
