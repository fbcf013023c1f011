#!/usr/bin/env python3
"""Widen a trained BPT's transformer width c2 by channel duplication, keeping
its function: a warm start for a wider model (train.py --init-from).

    python3 models/widen.py RUN/last.pt|MODEL.safetensors --factor 2 -o WIDE.pt [--noise 0.05] \
        [--check /tmp/bench_seed7 --n-check 24]

Every c2-wide feature x becomes [x; x] (new channel j is old channel
j mod c2; with c2 even this keeps the twin pairs (2i, 2i+1) of
``--flip-equivariant``). Described for ``--factor 2``; a factor F (a power
of two) makes F copies and divides by F where 2 halves. Layer by layer:

* a layer whose *output* is c2-wide gets its rows (and bias, BN parameters
  and running statistics) repeated;
* a layer whose *input* is c2-wide (or a concatenation of c2-wide blocks,
  conv_fuse.0) gets its columns repeated and halved. For a float layer that
  is W x = [W/2, W/2] [x; x]. For a binary layer (MODEL.md: alpha *
  beta * (X_b . sign(W - mean W)) + b), halving W halves alpha = mean |W| and
  mean W, leaves sign(W - mean W) alone, the doubled input doubles the integer
  dot product, and beta = mean |x| is unchanged by the repetition: the same
  output, exactly (the factors are powers of two).
* q_conv keeps its c_qk outputs (its input is halved as above): doubling
  them would double Q_b Q_b^T and change the softmax. The offset attention,
  x - R, trans_conv, after_norm and the residual then all see [x; x].

So the widened network computes the same descriptor (checked with
``--check``: eval-mode descriptors of validation clouds, old against new).
Duplicated channels get identical gradients and would stay copies, so
``--noise S`` adds Gaussian noise of S times each widened tensor's standard
deviation to the latent weights of the widened layers (projected onto the
twin structure): a few binary weights near their mean flip, which breaks the
symmetry at a small, measured cost.

The output is a checkpoint like train.py's last.pt (step 0, no optimiser):
give it to ``train.py --init-from WIDE.pt --c2 <wide> --c-qk <c_qk>``.
"""

from __future__ import annotations

import argparse
import os
import sys

import numpy as np
import torch

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)

from bpt_torch import BPT, BPTConfig, bake, load_exported, make_flip_equivariant  # noqa: E402
from export import has_twin_structure, load_trained  # noqa: E402


def widen_state_dict(sd, cfg, f, col_scale):
    """The plain state dict of cfg widened by factor f in c2, the columns that
    read widened channels scaled by col_scale (1 / f: see module doc)."""
    c2 = cfg.c2
    out = {}
    rep_rows = lambda t: t.repeat(f, *([1] * (t.dim() - 1)))  # noqa: E731

    def rep_cols(t, blocks=1):
        # columns: `blocks` consecutive c2-wide blocks, each repeated f times, x col_scale
        parts = t.split(c2, dim=1)
        assert len(parts) == blocks, (t.shape, blocks)
        return torch.cat([p.repeat(1, f, *([1] * (t.dim() - 2))) for p in parts], dim=1) * col_scale

    for k, v in sd.items():
        mod, _, leaf = k.rpartition(".")
        if leaf == "num_batches_tracked":
            out[k] = v.clone()
            continue
        if mod.startswith("gather_local_1."):
            if mod.endswith("conv1"):  # in: [f_j - f_c; f_c] (c1 wide), out: c2
                out[k] = rep_rows(v)
            elif mod.endswith("conv2"):
                out[k] = rep_rows(rep_cols(v))
            else:  # bn1, bn2
                out[k] = rep_rows(v)
        elif mod.startswith("pt_last."):
            if mod.endswith("q_conv") or mod.endswith("k_conv"):
                out[k] = rep_cols(v)  # c_qk outputs kept
            elif leaf == "weight" and v.dim() == 3:  # conv1, conv2, v_conv, trans_conv
                out[k] = rep_rows(rep_cols(v))
            else:  # biases, BN parameters and statistics
                out[k] = rep_rows(v)
        elif mod == "conv_fuse.0":
            out[k] = rep_cols(v, blocks=cfg.n_sa + 1)
        else:  # embedding, gather_local_0, conv_fuse.1, head: untouched
            out[k] = v.clone()
    return out


def widen(plain, factor, halve=True):
    """A new BPT (plain, no parametrizations) computing what ``plain`` does, with
    c2 multiplied by ``factor``. ``halve=False`` skips the column scaling (a
    wrong widening, for the test that this one is exact)."""
    if factor < 2 or factor & (factor - 1):
        # 1/factor must be exact in floating point for the binary layers'
        # alpha and mean W to scale exactly
        raise ValueError(f"widening factor {factor}: a power of two >= 2 is needed")
    cfg = plain.cfg
    wide_cfg = BPTConfig(**{**cfg.to_dict(), "c2": cfg.c2 * factor, "c_qk": cfg.c_qk})
    wide = BPT(wide_cfg, binary=plain.binary)
    sd = widen_state_dict(plain.state_dict(), cfg, factor, 1.0 / factor if halve else 1.0)
    wide.load_state_dict(sd)
    return wide.train(plain.training)


def widen_fuse(plain, factor):
    """A new BPT computing what ``plain`` does with c_fuse multiplied by
    ``factor`` (a power of two) and a float head: conv_fuse's rows (and its
    BN) repeated, which leaves its alpha and mean W unchanged, so every copy
    of a pooled channel equals the original; the head averages the copies
    (without a head in ``plain``, the new head is that average alone:
    ``[I/f, ..., I/f]``, zero bias, d_out = the old c_fuse)."""
    if factor < 2 or factor & (factor - 1):
        raise ValueError(f"widening factor {factor}: a power of two >= 2 is needed")
    cfg = plain.cfg
    d_out = cfg.d_out if cfg.has_head else cfg.c_fuse
    wide_cfg = BPTConfig(**{**cfg.to_dict(), "c_fuse": cfg.c_fuse * factor, "d_out": d_out})
    wide = BPT(wide_cfg, binary=plain.binary)
    sd = {}
    for k, v in plain.state_dict().items():
        if k.startswith(("conv_fuse.0.", "conv_fuse.1.")) and k.rpartition(".")[2] != \
                "num_batches_tracked":
            sd[k] = v.repeat(factor, *([1] * (v.dim() - 1)))
        elif k == "head.weight":
            sd[k] = v.repeat(1, factor) / factor
        else:
            sd[k] = v.clone()
    if not cfg.has_head:
        eye = torch.eye(cfg.c_fuse) / factor
        sd["head.weight"] = eye.repeat(1, factor)
        sd["head.bias"] = torch.zeros(cfg.c_fuse)
    wide.load_state_dict(sd)
    return wide.train(plain.training)


def widen_qk(plain, factor):
    """A new BPT computing what ``plain`` does with c_qk multiplied by
    ``factor`` (a power of two): every q_conv's rows repeated and its weight
    scaled by 1 / sqrt(factor). The energy is a sum over the c_qk channels,
    so the copies multiply it by ``factor``; the scaling divides Q (binary:
    alpha = mean |W| and mean W scale, sign(W - mean W) does not) and so
    beta_Q = mean |Q| by sqrt(factor), and beta_Q^2 by ``factor``: the same
    energy, to float rounding (1 / sqrt 2 is not exact). v_conv, the softmax,
    the attention step and everything after see the same values."""
    if factor < 2 or factor & (factor - 1):
        raise ValueError(f"widening factor {factor}: a power of two >= 2 is needed")
    cfg = plain.cfg
    wide_cfg = BPTConfig(**{**cfg.to_dict(), "c_qk": cfg.c_qk * factor})
    wide = BPT(wide_cfg, binary=plain.binary)
    scale = 1.0 / float(np.sqrt(factor))
    sd = {}
    for k, v in plain.state_dict().items():
        if k.endswith(("q_conv.weight", "k_conv.weight")):
            sd[k] = v.repeat(factor, *([1] * (v.dim() - 1))) * scale
        else:
            sd[k] = v.clone()
    wide.load_state_dict(sd)
    return wide.train(plain.training)


@torch.no_grad()
def fuse_beta(model, x):
    """The fuse layer's beta = mean |Z| on each cloud of x (eval mode; the
    model's mode is restored), with Z = [x_1 .. x_n_sa, f1] taken from
    pt_last's outputs and input."""
    seen, mode = [], model.training
    h = model.pt_last.register_forward_hook(
        lambda mod, args, outs: seen.append(torch.cat(list(outs) + [args[0]], dim=-1)))
    try:
        model.eval()(x)
    finally:
        h.remove()
        model.train(mode)
    return seen[0].double().abs().mean(dim=(1, 2))


def deepen(plain, n_new=2, scale=0.05, x=None):
    """A new BPT with ``n_new`` (even) more SA blocks appended, computing nearly
    what ``plain`` does (a warm start for a deeper model; not exact, measured
    with ``--check``).

    Every new block is a copy of the last one with its ``after_norm`` gamma and
    beta times ``scale``: relu(s (gamma y + beta)) = s relu(gamma y + beta), so
    a new block adds ``scale`` times what the last block's layers make of its
    input, and H(x >= act_threshold) of the features changes only near the
    threshold. conv_fuse.0 reads the new blocks' outputs (before f1's columns,
    in the order of the concatenation) with the last block's columns W,
    alternately as W and (binary) 2 mean(W) - W, whose sign(. - mean W) is the
    negation, or (float) -W: the new outputs are nearly equal, so their dot
    products nearly cancel (binary: exactly where H agrees), and mean W, so
    the old columns' signs, stay as they were. The
    longer concatenation changes the fuse layer's beta = mean |Z| and alpha =
    mean |W|; its latent weight is scaled (signs unchanged) by
    alpha_old beta_old / (alpha_new beta_new), with the betas measured on the
    clouds ``x`` (binary only: a float fuse layer has neither, and is left
    unscaled)."""
    if n_new < 2 or n_new % 2:
        raise ValueError(f"--deepen {n_new}: an even number >= 2 of new blocks is needed")
    if not 0.0 < scale <= 1.0:
        raise ValueError(f"--deepen-scale {scale}: in (0, 1]")
    cfg = plain.cfg
    n_sa, c2 = cfg.n_sa, cfg.c2
    deep_cfg = BPTConfig(**{**cfg.to_dict(), "n_sa": n_sa + n_new})
    deep = BPT(deep_cfg, binary=plain.binary)
    psd = plain.state_dict()
    sd = {k: v.clone() for k, v in psd.items()}
    last = f"pt_last.sa{n_sa}."
    for i in range(n_sa + 1, n_sa + n_new + 1):
        for k, v in psd.items():
            if k.startswith(last):
                leaf = k[len(last):]
                t = v.clone()
                if leaf in ("after_norm.weight", "after_norm.bias"):
                    t = t * scale
                sd[f"pt_last.sa{i}.{leaf}"] = t
    w = psd["conv_fuse.0.weight"]  # [c_fuse, (n_sa + 1) c2, 1]
    blocks = list(w.split(c2, dim=1))  # x_1 .. x_n_sa, f1
    # binary: +W and 2 mu - W, so that sign(W' - mu) is negated exactly and
    # mu = mean W stays what it was (the old columns keep their signs); float:
    # +W and -W
    w_last = blocks[n_sa - 1]
    mu = float(w.double().mean()) if plain.binary else 0.0
    new = [w_last.clone() if j % 2 == 0 else 2.0 * mu - w_last for j in range(n_new)]
    wd = torch.cat(blocks[:n_sa] + new + [blocks[n_sa]], dim=1)
    ratio = 1.0
    if x is not None and plain.binary:  # a float fuse layer has no alpha or beta
        b_old = fuse_beta(plain, x)
        deep.load_state_dict({**sd, "conv_fuse.0.weight": wd})
        b_new = fuse_beta(deep, x)
        ratio = float((b_old / b_new).mean())
    a_old = float(w.double().abs().mean())
    a_new = float(wd.double().abs().mean())
    sd["conv_fuse.0.weight"] = wd * (ratio * a_old / a_new) if plain.binary else wd
    deep.load_state_dict(sd)
    return deep.train(plain.training)


WIDENED = ("gather_local_1.conv", "pt_last.", "conv_fuse.0.")


@torch.no_grad()
def add_noise(model, scale, gen, prefixes=WIDENED):
    """Gaussian noise of `scale` x std on the widened layers' weights."""
    n = 0
    for name, p in model.named_parameters():
        if not name.startswith(prefixes) or not name.endswith("weight") or p.dim() < 2:
            continue
        if "after_norm" in name or ".bn" in name:
            continue
        p.add_(torch.randn(p.shape, generator=gen) * (scale * float(p.std())))
        n += 1
    return n


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("ckpt")
    ap.add_argument("-o", "--out", required=True)
    ap.add_argument("--factor", type=int, default=2, help="a power of two")
    ap.add_argument("--fuse", action="store_true",
                    help="widen c_fuse (and add a float head) instead of c2")
    ap.add_argument("--qk", action="store_true",
                    help="widen c_qk (the query/key channels) instead of c2")
    ap.add_argument("--deepen", type=int, default=0,
                    help="append this many (even) SA blocks instead of widening (needs --check "
                         "for a binary model: the fuse layer's beta is measured on its clouds)")
    ap.add_argument("--deepen-scale", type=float, default=0.05,
                    help="the new blocks' after_norm gamma and beta, times the last block's")
    ap.add_argument("--noise", type=float, default=0.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--check", default=None, help="a benchmark dir: compare descriptors")
    ap.add_argument("--n-check", type=int, default=16)
    a = ap.parse_args()

    if a.ckpt.endswith(".safetensors"):
        # an exported model (export.py), e.g. the shipped one
        plain = load_exported(a.ckpt)
        cfg, ck = plain.cfg, {"model": plain.state_dict()}
    else:
        plain, cfg, ck = load_trained(a.ckpt)
    binary = plain.binary
    # flip-equivariant: a training checkpoint's parametrizations, or an
    # exported model's twin structure (the noise is then projected onto it)
    flip = (any(".parametrizations." in k for k in ck["model"])
            or has_twin_structure(plain.state_dict()))

    if a.fuse + a.qk + bool(a.deepen) > 1:
        raise SystemExit("--fuse, --qk, --deepen: one change at a time")
    x = None
    if a.check:
        from pnv_dataset import PNVDataset  # noqa: E402
        ds = PNVDataset(a.check)
        ents = ds.entries("test")
        pick = np.linspace(0, len(ents) - 1, a.n_check).astype(int)
        x = torch.from_numpy(np.stack([ds.load_submap(ents[i].path) for i in pick]))
    if a.deepen:
        if binary and x is None:
            raise SystemExit("--deepen on a binary model needs --check DIR (the fuse layer's beta)")
        wide = deepen(plain, a.deepen, a.deepen_scale, x).eval()
    else:
        wide = (widen_fuse if a.fuse else widen_qk if a.qk else widen)(plain, a.factor).eval()
    wide_cfg = wide.cfg

    if a.check:
        with torch.no_grad():
            d0, d1 = plain.eval()(x), wide(x)
        err = float((d0 - d1).abs().max() / d0.abs().max())
        cos = float(torch.nn.functional.cosine_similarity(d0, d1).mean())
        print(f"{'deepened' if a.deepen else 'widened'} (no noise): max |d_old - d_new| / "
              f"max |d_old| = {err:.3e}, mean cosine {cos:.4f} over {len(x)} clouds")
    if a.noise:
        gen = torch.Generator().manual_seed(a.seed)
        qk = tuple(f"pt_last.sa{i}.q_conv." for i in range(1, cfg.n_sa + 1))
        new_sa = tuple(f"pt_last.sa{i}." for i in range(cfg.n_sa + 1, wide_cfg.n_sa + 1))
        n = add_noise(wide, a.noise, gen, ("conv_fuse.0.",) if a.fuse else qk if a.qk
                      else new_sa if a.deepen else WIDENED)
        print(f"noise {a.noise} x std on {n} weight tensors")
    if flip:
        make_flip_equivariant(wide)  # projects the noise onto the twin structure
    if a.check and a.noise:
        wide.eval()
        with torch.no_grad():
            d2 = bake(wide).eval()(x)
        err = float((d0 - d2).abs().max() / d0.abs().max())
        cos = float(torch.nn.functional.cosine_similarity(d0, d2).mean())
        print(f"with noise: max rel diff {err:.3e}, mean cosine {cos:.4f}")
    n_par = sum(p.numel() for p in wide.parameters())
    torch.save({"model": wide.state_dict(), "cfg": wide_cfg.to_dict(), "binary": binary,
                "step": 0, "widened_from": os.path.abspath(a.ckpt), "factor": a.factor,
                "deepen": a.deepen, "deepen_scale": a.deepen_scale, "noise": a.noise}, a.out)
    print(f"wrote {a.out}: c2 {cfg.c2} -> {wide_cfg.c2}, c_qk {cfg.c_qk} -> {wide_cfg.c_qk}, "
          f"n_sa {cfg.n_sa} -> {wide_cfg.n_sa}, "
          f"c_fuse {cfg.c_fuse} -> {wide_cfg.c_fuse}, d_out {wide_cfg.d_out}, "
          f"{n_par} parameters")


if __name__ == "__main__":
    main()
