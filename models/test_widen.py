#!/usr/bin/env python3
"""The widening of models/widen.py keeps the network's function.

    python3 models/test_widen.py
    pytest models/test_widen.py

On a small random BPT (binary and FP, with and without the flip-equivariant
twin structure), with random BN statistics and a scaled-up q_conv so that the
binary attention is not degenerate, on random clouds:

* the eval-mode descriptors of ``widen(model, 2)`` equal the model's (binary:
  to float rounding of the FP front end, relative 1e-5; the widened binary
  layers are exact);
* the widened model of a flip-equivariant model is still flip-equivariant
  (the weights keep the twin structure exactly);
* the same widening without the column halving changes the descriptors (so the
  comparison can fail);
* ``widen_fuse(model, 4)`` (c_fuse x 4 and a float head averaging the copies;
  on a model without a head and on one with a head) gives the same
  descriptors, and a head that sums the copies instead does not;
* ``widen_qk(model, 2)`` (c_qk x 2, q_conv scaled by 1 / sqrt 2) gives the
  same descriptors and the same energy matrices in every SA block, and the
  same copies without the scaling give energies twice as large. (The energies
  are compared, not only the descriptors: this small model's binary attention
  is so sharp that doubling its energy leaves every H(A) as it was.)
* ``deepen(model, 2, scale)`` (two SA blocks appended; not exact by design:
  beta of the fuse layer is matched on one cloud) gives n_sa + 2 blocks that
  copy the last one with after_norm times the scale, keeps the fuse layer's
  alpha * beta on the cloud it was measured on (binary), and at a vanishing
  scale gives that cloud's descriptor to 1e-5, while the same deepening with
  the second new fuse block at -W (binary: mean W moves) or +W (float) does
  not; it keeps the twin structure and the flip invariance.

Without torch the test is skipped (exit 0 with a message), like test_parity.py.
"""

from __future__ import annotations

import os
import sys

HERE = os.path.dirname(os.path.abspath(__file__))


def _modules():
    """(bpt_torch, widen), or None without torch (test_ste's optional import)."""
    sys.path.insert(0, HERE)
    from test_ste import _torch

    bpt_torch = _torch()
    if bpt_torch is None:
        return None
    import widen

    return bpt_torch, widen


def _model(bt, binary, flip, seed, d_out=0):
    import torch

    torch.manual_seed(seed)
    cfg = bt.BPTConfig(c_emb=8, s1_points=32, s1_k=8, c1=16, s2_points=16, s2_k=8, c2=16,
                       n_sa=2, c_qk=8, c_fuse=32, d_out=d_out)
    m = bt.BPT(cfg, binary=binary)
    with torch.no_grad():
        for mod in m.modules():
            if isinstance(mod, torch.nn.BatchNorm1d):
                mod.running_mean.uniform_(-0.2, 0.2)
                mod.running_var.uniform_(0.5, 2.0)
                mod.weight.uniform_(0.5, 1.5)
                mod.bias.uniform_(-0.5, 0.5)
        for i in range(1, cfg.n_sa + 1):
            getattr(m.pt_last, f"sa{i}").q_conv.weight.mul_(10.0)
    if flip:
        bt.make_flip_equivariant(m)
        m = bt.bake(m)
    return m.eval()


def _calibrated(model, x):
    """model with BN running statistics taken from the clouds x (one training-
    mode pass at momentum 1): with _model's random statistics alone, every
    token reaches the attention with the same binary pattern (a constant
    energy matrix), which would leave the attention untested."""
    import torch

    for mod in model.modules():
        if isinstance(mod, torch.nn.BatchNorm1d):
            mod.momentum = 1.0
    model.train()
    with torch.no_grad():
        model(x)
    return model.eval()


def _clouds(n=6, pts=128, seed=1):
    import torch

    g = torch.Generator().manual_seed(seed)
    return torch.rand((n, pts, 3), generator=g) * 2 - 1


def _rel(a, b):
    return float((a - b).abs().max() / a.abs().max().clamp_min(1e-12))


def check(bt, wd, binary, flip):
    import torch

    m = _model(bt, binary, flip, seed=3 + 2 * binary + flip)
    x = _clouds()
    w = wd.widen(m, 2).eval()
    assert w.cfg.c2 == 2 * m.cfg.c2 and w.cfg.c_qk == m.cfg.c_qk
    with torch.no_grad():
        d0, d1 = m(x), w(x)
        bad = wd.widen(m, 2, halve=False).eval()(x)
    err = _rel(d0, d1)
    assert err <= 1e-5, f"binary={binary} flip={flip}: widened differs by {err:.3e}"
    err_bad = _rel(d0, bad)
    assert err_bad > 1e-2, f"binary={binary} flip={flip}: unhalved widening too close ({err_bad})"
    if flip:
        # twin structure kept exactly: W[P][:, P] = W on a hidden layer, W[:, P] = W in the fuse
        p = bt._twin(w.cfg.c2)
        wt = w.pt_last.sa1.v_conv.weight[:, :, 0]
        assert torch.equal(wt[p][:, p], wt)
        wf = w.conv_fuse[0].weight[:, :, 0]
        assert torch.equal(wf[:, bt._twin(wf.shape[1])], wf)
        rot = x * torch.tensor([-1.0, -1.0, 1.0])
        with torch.no_grad():
            dr = w(rot)
        # same squared distances, so the same geometry; the sums differ in order
        assert _rel(d1, dr) <= 1e-4, f"flip invariance lost: {_rel(d1, dr):.3e}"
    return err, err_bad


def check_fuse(bt, wd, binary, flip, d_out):
    import torch

    m = _model(bt, binary, flip, seed=11 + 2 * binary + flip, d_out=d_out)
    x = _clouds()
    w = wd.widen_fuse(m, 4).eval()
    assert w.cfg.c_fuse == 4 * m.cfg.c_fuse and w.cfg.has_head
    assert w.cfg.d_out == (d_out or m.cfg.c_fuse)
    with torch.no_grad():
        d0, d1 = m(x), w(x)
        w.head.weight.mul_(4.0)  # the copies summed, not averaged
        bad = w(x)
    err, err_bad = _rel(d0, d1), _rel(d0, bad)
    tag = f"fuse binary={binary} flip={flip} d_out={d_out}"
    assert err <= 1e-5, f"{tag}: widened differs by {err:.3e}"
    assert err_bad > 1e-2, f"{tag}: summed head too close ({err_bad})"
    return err, err_bad


def _energies(model, x):
    """The energy matrix of every SA block (SA.attention on its input x)."""
    import torch

    import bpt_torch

    with torch.no_grad():
        return [sa.attention(xi, model.binary, model.cfg.act_threshold)[1]
                for sa, xi in bpt_torch.sa_inputs(model, x)]


def check_qk(bt, wd, binary, flip):
    import torch

    x = _clouds()
    m = _calibrated(_model(bt, binary, flip, seed=21 + 2 * binary + flip), x)
    w = wd.widen_qk(m, 2).eval()
    assert w.cfg.c_qk == 2 * m.cfg.c_qk and w.cfg.c2 == m.cfg.c2
    with torch.no_grad():
        d0, d1 = m(x), w(x)
    e0, e1 = _energies(m, x), _energies(w, x)
    assert all(float(e.std()) > 1e-3 * float(e.abs().max()) for e in e0), "degenerate attention"
    for i in range(1, w.cfg.n_sa + 1):  # the same copies without the 1 / sqrt 2
        with torch.no_grad():
            getattr(w.pt_last, f"sa{i}").q_conv.weight.mul_(2.0 ** 0.5)
    e_bad = _energies(w, x)
    tag = f"qk binary={binary} flip={flip}"
    err = max([_rel(d0, d1)] + [_rel(a, b) for a, b in zip(e0, e1)])
    err_bad = min(_rel(a, b) for a, b in zip(e0, e_bad))
    assert err <= 1e-5, f"{tag}: widened differs by {err:.3e}"
    assert err_bad > 0.5, f"{tag}: unscaled copies' energies too close ({err_bad})"
    return err, err_bad


def _fuse_alpha_beta(wd, model, x):
    """alpha * beta of the binary fuse layer on each cloud of x."""
    return wd.fuse_beta(model, x) * model.conv_fuse[0].weight.detach().double().abs().mean()


def check_deepen(bt, wd, binary, flip):
    import torch

    x = _clouds()
    m = _calibrated(_model(bt, binary, flip, seed=31 + 2 * binary + flip), x)
    if flip:  # the calibration pass does not keep the twins' statistics equal
        bt.symmetrize_bn_stats(m)
    n = m.cfg.n_sa
    w = wd.deepen(m, 2, 1e-6, x[:1]).eval()
    assert w.cfg.n_sa == n + 2 and w.cfg.c2 == m.cfg.c2
    last = getattr(m.pt_last, f"sa{n}")
    for i in (n + 1, n + 2):
        sa = getattr(w.pt_last, f"sa{i}")
        for name in ("q_conv", "v_conv", "trans_conv"):
            assert torch.equal(getattr(sa, name).weight, getattr(last, name).weight), (i, name)
        assert torch.allclose(sa.after_norm.weight, 1e-6 * last.after_norm.weight)
        assert torch.allclose(sa.after_norm.bias, 1e-6 * last.after_norm.bias)
    tag = f"deepen binary={binary} flip={flip}"
    if binary:  # the fuse layer's alpha * beta, measured on x[0], is kept there
        ab0, ab1 = _fuse_alpha_beta(wd, m, x[:1]), _fuse_alpha_beta(wd, w, x[:1])
        assert float((ab0 - ab1).abs().max() / ab0.abs().max()) <= 1e-6, f"{tag}: {ab0} {ab1}"
    bad = wd.deepen(m, 2, 1e-6, x[:1]).eval()
    c2 = m.cfg.c2
    with torch.no_grad():  # the second new fuse block as -W: no exact cancellation (binary)
        wf = bad.conv_fuse[0].weight
        if binary:
            wf[:, (n + 1) * c2:(n + 2) * c2] = -wf[:, n * c2:(n + 1) * c2]
        else:  # float: both new blocks at +W
            wf[:, (n + 1) * c2:(n + 2) * c2] = wf[:, n * c2:(n + 1) * c2]
        d0, d1, db = m(x[:1]), w(x[:1]), bad(x[:1])
    # at a vanishing scale the new blocks copy x_n_sa: on the measured cloud the
    # deepened model computes the original one's descriptor, to float rounding
    err, err_bad = _rel(d0, d1), _rel(d0, db)
    assert err <= 1e-5, f"{tag}: deepened differs by {err:.3e} on its own cloud"
    assert err_bad > 1e-3, f"{tag}: the uncancelled deepening too close ({err_bad:.3e})"
    if flip:
        p = bt._twin(c2)
        wv = getattr(w.pt_last, f"sa{n + 1}").v_conv.weight[:, :, 0]
        assert torch.equal(wv[p][:, p], wv)
        wf = w.conv_fuse[0].weight[:, :, 0]
        assert torch.equal(wf[:, bt._twin(wf.shape[1])], wf)
        with torch.no_grad():
            d1, dr = w(x), w(x * torch.tensor([-1.0, -1.0, 1.0]))
        assert _rel(d1, dr) <= 1e-4, f"{tag}: flip invariance lost: {_rel(d1, dr):.3e}"
    return err, err_bad


FUSE_CASES = [(b, f, d) for b in (True, False) for f in (False, True) for d in (0, 24)]


def main():
    mods = _modules()
    if mods is None:
        print("test_widen: torch not installed, skipped")
        return 0
    bt, wd = mods
    for binary in (True, False):
        for flip in (False, True):
            err, bad = check(bt, wd, binary, flip)
            print(f"binary={binary!s:5} flip={flip!s:5}: widened rel diff {err:.2e}, "
                  f"unhalved {bad:.2e}")
    for binary, flip, d_out in FUSE_CASES:
        err, bad = check_fuse(bt, wd, binary, flip, d_out)
        print(f"fuse x4 binary={binary!s:5} flip={flip!s:5} d_out={d_out:2}: rel diff "
              f"{err:.2e}, summed head {bad:.2e}")
    for binary in (True, False):
        for flip in (False, True):
            err, bad = check_qk(bt, wd, binary, flip)
            print(f"qk x2 binary={binary!s:5} flip={flip!s:5}: rel diff {err:.2e}, "
                  f"unscaled energies {bad:.2e}")
    for binary in (True, False):
        for flip in (False, True):
            err, bad = check_deepen(bt, wd, binary, flip)
            print(f"deepen +2 binary={binary!s:5} flip={flip!s:5}: rel diff {err:.2e}, "
                  f"uncancelled {bad:.2e}")
    print("test_widen: ok")
    return 0


def test_widen():
    mods = _modules()
    if mods is None:
        import pytest

        pytest.skip("torch not installed")
    bt, wd = mods
    for binary in (True, False):
        for flip in (False, True):
            check(bt, wd, binary, flip)
    for binary, flip, d_out in FUSE_CASES:
        check_fuse(bt, wd, binary, flip, d_out)
    for binary in (True, False):
        for flip in (False, True):
            check_qk(bt, wd, binary, flip)
            check_deepen(bt, wd, binary, flip)


if __name__ == "__main__":
    sys.exit(main())
