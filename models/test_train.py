#!/usr/bin/env python3
"""Smoke test of the training loop (models/train.py) on two tiny benchmarks.

    python3 models/test_train.py
    pytest models/test_train.py

Writes two ``benchmark.py --small`` towns (the default seed and ``--seed 7``)
into a temporary directory and runs ``train.py --binary`` for 2 steps on the
first: once evaluating on its own test split, once with ``--eval-data`` on the
second town's. Checks that both runs finish, write ``best.pt``, and that the
second one evaluated exactly the second town's test submaps (its log's test
count equals ``PNVDataset(town2).entries('test')``), so a validation town,
not the training data's test split, decides ``best.pt``. Then a run with
``--init-from models/default.safetensors`` and no step must write the shipped
model's tensors unchanged into ``best.pt``. And a run cut short and resumed
(``--max-steps 1`` or ``2``, then ``--resume last.pt``) must end with exactly the
weights of the same run left alone (the sampler's state and the
hard-negative mining cache travel in ``last.pt``), with the same weight
average (``--ema``) and point augmentation (``--aug-*``, its own random
stream) too. One step from the shipped model with and without
``--lr-std-ref`` must move each binary layer's latent weights by its
multiplier times as much, and every other tensor equally, and resumed
it must end where the run left alone ends. ``--mine-at-start`` must mine
before step 1, draw from that cache, and resume exactly. Also
``train.point_augment`` on random clouds, ``train.ema_update`` on a tiny module, ``train.feature_distill``
(``--feat-distill-weight``) on hand-made tokens.

Without torch the test is skipped (exit 0 with a message), like test_parity.py.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import tempfile

HERE = os.path.dirname(os.path.abspath(__file__))


def run_smoke():
    sys.path.insert(0, HERE)
    from pnv_dataset import PNVDataset

    with tempfile.TemporaryDirectory() as tmp:
        towns = [os.path.join(tmp, "t1"), os.path.join(tmp, "t2")]
        for town, seed in zip(towns, ([], ["--seed", "7"])):
            subprocess.run([sys.executable, os.path.join(HERE, "benchmark.py"), "--out", town,
                            "--small"] + seed, check=True, capture_output=True)
        n_test = [len(PNVDataset(t).entries("test")) for t in towns]
        assert n_test[0] != n_test[1], f"the two towns should differ: {n_test}"
        for i, extra in enumerate(([], ["--eval-data", towns[1]])):
            out = os.path.join(tmp, f"run{i}", "r")
            subprocess.run([sys.executable, os.path.join(HERE, "train.py"), "--data", towns[0],
                            "--out", out, "--binary", "--s1-points", "64", "--s2-points", "32",
                            "--batch-mode", "tuple", "--max-steps", "2", "--eval-every", "2",
                            "--threads", "2"] + extra, check=True, capture_output=True)
            log = open(os.path.join(out, "train.log")).read()
            m = re.search(r"loaded \d+ clouds \((\d+) train, (\d+) test\)", log)
            assert m, "train.log has no 'loaded' line"
            want = n_test[1] if extra else n_test[0]
            assert int(m.group(2)) == want, f"run {i}: {m.group(2)} test clouds, want {want}"
            assert "done:" in log and os.path.exists(os.path.join(out, "best.pt")), f"run {i}"
        # --init-from an exported .safetensors (the shipped model), no step:
        # best.pt must hold its tensors exactly
        import torch
        from safetensors.torch import load_file
        from safetensors import safe_open
        st = os.path.join(HERE, "default.safetensors")
        with safe_open(st, "numpy") as f:  # the shipped model's widths, from its metadata
            cfg = json.loads(f.metadata()["bpt_config"])
        widths = [x for k in ("c2", "c_qk", "c_fuse", "d_out")
                  for x in (f"--{k.replace('_', '-')}", str(cfg[k]))]
        out = os.path.join(tmp, "init", "r")
        subprocess.run([sys.executable, os.path.join(HERE, "train.py"), "--data", towns[0],
                        "--out", out, "--binary", "--init-from", st] + widths +
                       ["--s1-points", "64", "--s2-points", "32", "--flip-equivariant",
                        "--batch-mode", "tuple", "--epochs", "0", "--threads", "2"],
                       check=True, capture_output=True)
        got, want = torch.load(os.path.join(out, "best.pt"))["model"], load_file(st)
        bad = [k for k in want if not torch.equal(got[k].float(), want[k].float())]
        assert not bad, f"--init-from {st}: {len(bad)} tensors differ, e.g. {bad[0]}"
        check_resume(towns[0], tmp)
        check_mine_at_start(towns[0], tmp)
        check_lr_std_ref(towns[0], tmp, st, widths)
        return n_test


def check_lr_std_ref(town, tmp, st, widths):
    """--lr-std-ref: one step from the shipped model, with and without the
    option, on the same batch (the same seed), so with the same gradients:
    Adam's first step is lr_group x m / (sqrt(v) + eps), so each binary
    layer's latent weights move by their multiplier, max(1, std / ref), times
    what they move without it, and every other tensor moves the same. q_conv
    (std about 0.12) must get a multiplier above 1 at ref 0.02, or the check
    would prove nothing."""
    import torch
    sys.path.insert(0, HERE)
    from bpt_torch import binary_latent_weights, load_exported, make_flip_equivariant

    lr, ref = 1e-4, 0.02
    m0 = make_flip_equivariant(load_exported(st))
    names = [n for n, _ in binary_latent_weights(m0)]
    n_sa = sum(1 for n in names if ".q_conv." in n)
    assert len(names) == 3 + 3 * n_sa, names
    init = {n: p.detach().clone() for n, p in m0.named_parameters()}
    base = [sys.executable, os.path.join(HERE, "train.py"), "--data", town, "--binary",
            "--init-from", st] + widths + [
            "--s1-points", "64", "--s2-points", "32", "--flip-equivariant", "--batch-mode", "tuple",
            "--epochs", "2", "--steps-per-epoch", "1", "--eval-every", "1000", "--lr", str(lr),
            "--lr-end", str(lr), "--threads", "2", "--seed", "5"]
    std = ["--lr-std-ref", str(ref)]
    steps = {}
    for tag, extra in (("plain", []), ("std", std)):
        out = os.path.join(tmp, f"lrstd_{tag}")
        subprocess.run(base + extra + ["--out", out, "--max-steps", "1"], check=True,
                       capture_output=True)
        got = torch.load(os.path.join(out, "last.pt"))["model"]
        steps[tag] = {n: float((got[n] - init[n]).abs().max()) for n in init}  # the largest move
    for n in init:
        want = max(1.0, float(init[n].std()) / ref) if n in names else 1.0
        d0, d1 = steps["plain"][n], steps["std"][n]
        assert d0 > 0 and abs(d1 / d0 - want) < 1e-3 * want, f"{n}: moved {d1} / {d0}, want x{want}"
    boosted = [n for n in names if ".q_conv." in n and steps["std"][n] > 2 * steps["plain"][n]]
    assert len(boosted) == n_sa, f"q_conv not boosted: {boosted}"
    # resumed: the run cut after step 1 (its multipliers in last.pt's optimiser
    # state) ends where the same 2 steps in one go end
    whole, cut = os.path.join(tmp, "lrstd_whole"), os.path.join(tmp, "lrstd_cut")
    subprocess.run(base + std + ["--out", whole], check=True, capture_output=True)
    subprocess.run(base + std + ["--out", cut, "--max-steps", "1"], check=True, capture_output=True)
    subprocess.run(base + std + ["--out", cut, "--resume", os.path.join(cut, "last.pt")], check=True,
                   capture_output=True)
    a_, b_ = (torch.load(os.path.join(d, "last.pt")) for d in (whole, cut))
    assert a_["step"] == b_["step"] == 2, (a_["step"], b_["step"])
    # the parameters, what the multipliers move; not the BN running statistics:
    # the cut run's closing evaluation at step 1 averages those of twin channels
    # (flip-equivariant), which the run left alone does only at step 2
    bad = [k for k in a_["model"] if not k.endswith(("running_mean", "running_var"))
           and not torch.equal(a_["model"][k], b_["model"][k])]
    assert not bad, f"--lr-std-ref cut and resumed: {len(bad)} tensors differ: {bad}"
    log = open(os.path.join(cut, "train.log")).read()
    assert re.search(r"--lr-std-ref: lr x \(from .*last\.pt\) ", log), "no multipliers on resume"


def check_resume(town, tmp):
    """4 steps in one go against the same run cut after step 1 or 2 and then
    resumed (--resume) for the rest: the final weights must be equal bit for
    bit. The evaluation at step 2 fills the mining cache the later steps draw
    hard negatives from; cut at step 1, there is none yet to carry."""
    import torch
    base = [sys.executable, os.path.join(HERE, "train.py"), "--data", town, "--binary",
            "--s1-points", "64", "--s2-points", "32", "--batch-mode", "tuple",
            "--epochs", "4", "--steps-per-epoch", "1", "--eval-every", "2", "--threads", "1",
            "--ema", "0.5", "--aug-drop", "0.1", "--aug-block-p", "0.5", "--aug-block-max", "0.2",
            "--aug-jitter", "0.001", "--aug-shift", "0.02"]
    whole = os.path.join(tmp, "whole")
    subprocess.run(base + ["--out", whole], check=True, capture_output=True)
    a = torch.load(os.path.join(whole, "last.pt"))
    assert a["step"] == 4, a["step"]
    for at in (1, 2):
        cut = os.path.join(tmp, f"cut{at}")
        subprocess.run(base + ["--out", cut, "--max-steps", str(at)], check=True,
                       capture_output=True)
        first = torch.load(os.path.join(cut, "last.pt"))
        assert first["step"] == at, f"last.pt at step {first['step']}, not {at}"
        assert (first["mining_cache"] is not None) == (at == 2), f"mining cache at step {at}"
        subprocess.run(base + ["--out", cut, "--resume", os.path.join(cut, "last.pt")],
                       check=True, capture_output=True)
        b = torch.load(os.path.join(cut, "last.pt"))
        assert b["step"] == 4, b["step"]
        bad = [k for k in a["model"] if not torch.equal(a["model"][k], b["model"][k])]
        assert not bad, (f"cut at step {at} and resumed: differs from the whole run in "
                         f"{len(bad)} tensors, e.g. {bad[0]}")
        moved = [k for k in a["model"] if not torch.equal(a["model"][k], first["model"][k])]
        assert moved, "the steps after the cut changed no weight: the check would prove nothing"
        bad = [k for k in a["ema"] if not torch.equal(a["ema"][k], b["ema"][k])]
        assert not bad, f"cut at step {at} and resumed: the EMA differs in {len(bad)} tensors"
    ema_ck = torch.load(os.path.join(whole, "ema.pt"))
    assert ema_ck["step"] == 4 and ema_ck["ema_decay"] == 0.5
    lagged = [k for k in moved if not torch.equal(ema_ck["model"][k], a["model"][k])]
    assert lagged, "the EMA equals the weights: it averaged nothing"


def check_mine_at_start(town, tmp):
    """--mine-at-start: the mining cache is there from step 1 (one descriptor
    per training submap, in last.pt before any evaluation), the first step
    draws hard negatives from it (its weights differ from the same step
    without the option), a run cut after that step and resumed ends where
    the run left alone ends, and an evaluation at the last step does not
    refresh the cache (no step would use it): last.pt keeps the one in use."""
    import torch
    base = [sys.executable, os.path.join(HERE, "train.py"), "--data", town, "--binary",
            "--s1-points", "64", "--s2-points", "32", "--batch-mode", "tuple",
            "--epochs", "3", "--steps-per-epoch", "1", "--eval-every", "3", "--threads", "1",
            "--save-every", "1"]

    def run(name, *extra):
        out = os.path.join(tmp, name)
        subprocess.run(base + ["--out", out] + list(extra), check=True, capture_output=True)
        return out, torch.load(os.path.join(out, "last.pt"))

    out, one = run("mine1", "--mine-at-start", "--max-steps", "1")
    m = re.search(r"loaded \d+ clouds \((\d+) train", open(os.path.join(out, "train.log")).read())
    c = one["mining_cache"]
    assert one["step"] == 1 and c is not None, "--mine-at-start: no mining cache at step 1"
    assert c.shape[0] == int(m.group(1)) and bool(torch.isfinite(c).all()), c.shape
    _, plain = run("plain1", "--max-steps", "1")
    assert plain["mining_cache"] is None
    assert any(not torch.equal(one["model"][k], plain["model"][k]) for k in one["model"]), \
        "--mine-at-start: step 1 is the step without it (no hard negative drawn)"
    subprocess.run(base + ["--out", out, "--mine-at-start", "--resume",
                           os.path.join(out, "last.pt")], check=True, capture_output=True)
    resumed = torch.load(os.path.join(out, "last.pt"))
    _, whole = run("mine3", "--mine-at-start")
    assert whole["step"] == resumed["step"] == 3
    bad = [k for k in whole["model"] if not torch.equal(whole["model"][k], resumed["model"][k])]
    assert not bad, f"--mine-at-start cut at step 1 and resumed: {len(bad)} tensors differ"
    assert torch.equal(whole["mining_cache"], c), "the evaluation at the last step refreshed the cache"


def check_point_augment():
    """train.point_augment: off, it returns the clouds unchanged; removal and
    the block erase keep N points, all copies of input points, some and at
    most the fractions asked for removed, and a block (the nearest points of
    one of them) of at least 2 % when it always fires; the shift moves a cloud
    rigidly within bounds; the jitter is clipped; one seed, one result.
    train.augmented_batch groups an augmented batch by its own FPS/kNN."""
    import numpy as np
    import torch
    sys.path.insert(0, HERE)
    import train
    x = torch.from_numpy(np.random.default_rng(3).uniform(-1, 1, (3, 500, 3))).float()
    assert torch.equal(train.point_augment(x, np.random.default_rng(0)), x)
    for drop_max, block_p in ((0.1, 0.0), (0.0, 1.0), (0.1, 1.0)):
        y = train.point_augment(x, np.random.default_rng(1), drop_max=drop_max, block_p=block_p,
                                block_max=0.2)
        assert y.shape == x.shape
        for b in range(3):
            eq = (y[b][:, None, :] == x[b][None, :, :]).all(-1)  # (out, in)
            assert bool(eq.any(1).all()), "an output point is not an input point"
            kept = eq.any(0)
            used = int(kept.sum())
            lo = 500 * (1 - drop_max - 0.2 * block_p)
            assert lo <= used < 500, f"{used} distinct input points kept, want [{lo}, 500)"
            if block_p and not drop_max:
                # the erased points are a ball: the m nearest of one of them
                assert used <= 500 * 0.98, f"block erase always on, yet {used} of 500 kept"
                gone = x[b][~kept]
                d_gone = ((gone[:, None, :] - gone[None, :, :]) ** 2).sum(-1).max(1).values
                d_kept = ((gone[:, None, :] - x[b][kept][None, :, :]) ** 2).sum(-1).min(1).values
                assert bool((d_gone <= d_kept).any()), "the erased points are not a block"
    y = train.point_augment(x, np.random.default_rng(2), shift=0.05)
    off = y - x
    assert torch.allclose(off, off[:, :1, :].expand_as(off), atol=1e-6), "the shift is not rigid"
    assert float(off.abs().max()) <= 0.05 + 1e-6 and float(off.abs().max()) > 0
    y = train.point_augment(x, np.random.default_rng(2), jitter=0.01)
    assert 0 < float((y - x).abs().max()) <= 0.03 + 1e-6, "jitter not clipped at 3 std"
    # a batch with the augmentation on is grouped by its own FPS/kNN, not the cache's
    from bpt_torch import BPTConfig, geometry
    cfg = BPTConfig(s1_points=64, s1_k=8, s2_points=16, s2_k=8)

    class Cached:
        geo = geometry(x, cfg)

        def batch(self, idx):
            return x[idx], {k: v[idx] for k, v in self.geo.items()}
    for paug in ((0.0,) * 5, (0.1, 0.5, 0.2, 0.001, 0.02)):
        y, geo = train.augmented_batch(Cached(), [0, 2], cfg, paug, np.random.default_rng(4))
        want = geometry(y, cfg)
        assert all(torch.equal(geo[k], want[k]) for k in want), f"{paug}: stale FPS/kNN"
        assert torch.equal(y, x[[0, 2]]) == (max(paug) == 0), f"{paug}: clouds"
    a = train.point_augment(x, np.random.default_rng(5), 0.1, 0.5, 0.2, 0.001, 0.02)
    b = train.point_augment(x, np.random.default_rng(5), 0.1, 0.5, 0.2, 0.001, 0.02)
    assert torch.equal(a, b), "one seed gave two results"


def check_ema():
    """train.ema_update: decay * ema + (1 - decay) * current for float
    tensors, the current value for integer ones (BN's batch counter)."""
    import torch
    sys.path.insert(0, HERE)
    import train

    torch.manual_seed(1)
    m = torch.nn.Sequential(torch.nn.Linear(3, 2), torch.nn.BatchNorm1d(2))
    ema = train.ema_init(m)
    w0 = m[0].weight.detach().clone()
    with torch.no_grad():
        m[0].weight.add_(1.0)
    m.train()
    m(torch.rand(4, 3))  # BN statistics and counter move
    train.ema_update(ema, m, 0.75)
    assert torch.allclose(ema["0.weight"], 0.75 * w0 + 0.25 * m[0].weight.detach())
    assert torch.allclose(ema["1.running_mean"], 0.25 * m[1].running_mean)
    assert int(ema["1.num_batches_tracked"]) == 1
    assert not torch.equal(ema["0.weight"], m[0].weight)


def check_soup():
    """soup.soup: the mean of float tensors, integers from the first, and a
    refusal of checkpoints that differ in configuration or tensor names."""
    import torch
    sys.path.insert(0, HERE)
    import soup

    torch.manual_seed(2)
    ms = [torch.nn.Sequential(torch.nn.Linear(3, 2), torch.nn.BatchNorm1d(2)) for _ in range(3)]
    for i, m in enumerate(ms):
        m[1].num_batches_tracked.fill_(10 + i)
    cks = [{"model": m.state_dict(), "cfg": {"c": 1}, "binary": True} for m in ms]
    s = soup.soup(cks)
    mean = sum(m[0].weight.detach() for m in ms) / 3
    assert torch.allclose(s["model"]["0.weight"], mean)
    assert not torch.allclose(s["model"]["0.weight"], ms[0][0].weight)
    assert int(s["model"]["1.num_batches_tracked"]) == 10
    assert torch.equal(soup.soup(cks[:1])["model"]["0.weight"], ms[0][0].weight)
    for bad in ({"cfg": {"c": 2}}, {"model": {"x": torch.zeros(1)}}):
        try:
            soup.soup([cks[0], dict(cks[1], **bad)])
        except ValueError:
            continue
        raise AssertionError(f"soup accepted {bad}")


def check_bn_recal():
    """bn_recal.recalibrate: the running statistics become the plain average
    of the batches' statistics (whatever they were before), the weights do
    not change, and the model is left in eval mode."""
    import torch
    sys.path.insert(0, HERE)
    import bn_recal

    class Net(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.lin = torch.nn.Linear(3, 2)
            self.bn = torch.nn.BatchNorm1d(2, momentum=0.1)

        def forward(self, x, geo):
            return self.bn(self.lin(x))

    torch.manual_seed(3)
    net = Net()
    net.bn.running_mean.fill_(5.0)
    w = net.lin.weight.detach().clone()
    xs = [torch.randn(8, 3) * (1 + i) + i for i in range(3)]
    n = bn_recal.recalibrate(net, [(x, None) for x in xs], flip_equivariant=False)
    with torch.no_grad():
        ys = [net.lin(x) for x in xs]
    mean = sum(y.mean(0) for y in ys) / 3
    var = sum(y.var(0, unbiased=True) for y in ys) / 3
    assert n == 3 and not net.training
    assert torch.allclose(net.bn.running_mean, mean, atol=1e-5), (net.bn.running_mean, mean)
    assert torch.allclose(net.bn.running_var, var, atol=1e-5), (net.bn.running_var, var)
    assert torch.equal(net.lin.weight, w) and net.bn.momentum == 0.1


def check_feature_distill():
    """train.feature_distill: 0 for equal token similarities (also at another
    width or scale), the mean over blocks of the squared Gram difference, and
    a gradient for the student only."""
    import torch
    sys.path.insert(0, HERE)
    import train

    torch.manual_seed(0)
    s = [torch.rand(2, 5, 8, requires_grad=True) for _ in range(2)]
    t = [x.detach().repeat(1, 1, 2) * 3.0 for x in s]  # same cosines, twice the width
    assert train.feature_distill(s, t).item() < 1e-10
    t2 = [torch.rand(2, 5, 4, requires_grad=True) for _ in range(2)]
    got = train.feature_distill(s, t2)
    want = sum(((train.token_gram(a) - train.token_gram(b)) ** 2).mean() for a, b in zip(s, t2)) / 2
    assert torch.allclose(got, want), (got, want)
    g = train.token_gram(s[0])
    assert torch.allclose(g.diagonal(dim1=1, dim2=2), torch.ones(2, 5), atol=1e-6)
    got.backward()
    assert s[0].grad is not None and float(s[0].grad.abs().sum()) > 0
    assert t2[0].grad is None, "the teacher must get no gradient"


def _skip_without_torch():
    """pytest: skip the calling test where torch is missing."""
    try:
        import torch  # noqa: F401
    except ImportError:
        import pytest
        pytest.skip("torch is not installed")


def test_ema():
    _skip_without_torch()
    check_ema()


def test_soup():
    _skip_without_torch()
    check_soup()


def test_bn_recal():
    _skip_without_torch()
    check_bn_recal()


def test_feature_distill():
    _skip_without_torch()
    check_feature_distill()


def test_train_smoke():
    _skip_without_torch()
    run_smoke()


def main():
    try:
        import torch  # noqa: F401
    except ImportError:
        print("test_train: torch is not installed; skipped")
        return 0
    check_feature_distill()
    check_point_augment()
    check_ema()
    check_soup()
    check_bn_recal()
    n = run_smoke()
    print(f"test_train: ok (2 steps each; test clouds {n[0]} own, {n[1]} with --eval-data)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
