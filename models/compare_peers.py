#!/usr/bin/env python3
"""Side-by-side timing of bpt against its peers on the same cloud and CPU.

Times, in one run on this machine:
  - bpt (this runtime): binary and fp blobs, single thread (`bpt-convert bench`);
  - PyTorch fp32 eager on the same network and weights (models/bpt_torch.py),
    single-threaded and at its default thread count;
  - ONNX Runtime fp32 on a traced export of the same network, single-threaded
    and at its default thread count (if the export works).
Each peer runs in its own process so its peak RSS is its own; for bpt the
memory figure is the arena (plus the blob, which is read in place).

    python3 models/compare_peers.py [--ckpt CKPT] [--cloud CLOUD.npy] [--runs 10]

Needs torch (and onnxruntime + onnx for the ONNX row); prints a table and
the ratios, and with --json one JSON object.
"""
import argparse, json, os, resource, statistics, subprocess, sys, tempfile, time

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)


def run_bpt(exe, blob, cloud, runs, compact):
    args = [exe, "bench", blob, cloud, "--runs", str(runs), "--json"] + (["--compact"] if compact else [])
    r = json.loads(subprocess.check_output(args, text=True))
    return {"median_ms": r["total"]["median_ms"], "min_ms": r["total"]["min_ms"], "mem_bytes": r["arena_bytes"],
            "mem_kind": "arena", "threads": 1, "blob_bytes": r["blob_bytes"]}


CHILD = r'''
import json, resource, statistics, sys, time
import numpy as np, torch
sys.path.insert(0, HERE)
import bpt_torch as bt
from reference import load_checkpoint
kind, ckpt, cloud, runs, threads = sys.argv[1], sys.argv[2], sys.argv[3], int(sys.argv[4]), int(sys.argv[5])
if threads > 0:
    torch.set_num_threads(threads)
sd = {k: torch.from_numpy(v) for k, v in load_checkpoint(ckpt).items()}
pts = torch.from_numpy(np.load(cloud).astype(np.float32)[:, :3])[None]
m = bt.load_model(sd, binary=(kind == "torch-binary")).eval()
res = {"threads": torch.get_num_threads()}
if kind.startswith("torch"):
    f = lambda: m(pts)
else:
    import onnxruntime as ort, tempfile, os
    path = os.path.join(tempfile.mkdtemp(), "bpt.onnx")
    try:
        with torch.no_grad():
            torch.onnx.export(m, (pts,), path, input_names=["xyz"], output_names=["desc"], opset_version=17, dynamo=False)
    except Exception as e:
        print(json.dumps({"error": "export failed: " + str(e).splitlines()[0][:200]}))
        sys.exit(0)
    so = ort.SessionOptions()
    if threads > 0:
        so.intra_op_num_threads = threads
        so.inter_op_num_threads = 1
    sess = ort.InferenceSession(path, so, providers=["CPUExecutionProvider"])
    x = pts.numpy()
    f = lambda: sess.run(None, {"xyz": x})
    res["threads"] = threads if threads > 0 else "default"
with torch.no_grad():
    f(); f()
    ts = []
    for _ in range(runs):
        t = time.perf_counter(); f(); ts.append((time.perf_counter() - t) * 1e3)
res.update({"median_ms": statistics.median(ts), "min_ms": min(ts),
            "mem_bytes": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024, "mem_kind": "peak RSS"})
print(json.dumps(res))
'''


def run_peer(kind, ckpt, cloud, runs, threads):
    code = "HERE = %r\n" % HERE + CHILD
    out = subprocess.run([sys.executable, "-c", code, kind, ckpt, cloud, str(runs), str(threads)],
                         capture_output=True, text=True)
    lines = [l for l in out.stdout.splitlines() if l.startswith("{")]
    if not lines:
        return {"error": (out.stderr.strip().splitlines() or ["failed"])[-1][:200]}
    return json.loads(lines[-1])


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ckpt", default=os.path.join(ROOT, "tests/fixtures/ckpt/default.safetensors"))
    ap.add_argument("--cloud", default=os.path.join(ROOT, "tests/fixtures/clouds/uniform_4096.npy"))
    ap.add_argument("--runs", type=int, default=10)
    ap.add_argument("--exe", default=os.path.join(ROOT, "target/release/bpt-convert"))
    ap.add_argument("--convert-args", default="", help="extra bpt-convert convert options (s1/s2 sizes)")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args()
    subprocess.check_call(["cargo", "build", "--release", "-q", "-p", "bpt-convert"], cwd=ROOT)
    tmp = tempfile.mkdtemp(prefix="bpt-peers-")
    blobs = {}
    for prec in ["binary", "fp"]:
        blobs[prec] = os.path.join(tmp, prec + ".bpt")
        subprocess.check_call([a.exe, "convert", a.ckpt, "-o", blobs[prec], "--precision", prec] + a.convert_args.split(),
                              stderr=subprocess.DEVNULL)
    rows = []
    rows.append(("bpt binary (fast plan)", run_bpt(a.exe, blobs["binary"], a.cloud, a.runs, False)))
    rows.append(("bpt binary (compact plan)", run_bpt(a.exe, blobs["binary"], a.cloud, a.runs, True)))
    rows.append(("bpt fp (fast plan)", run_bpt(a.exe, blobs["fp"], a.cloud, a.runs, False)))
    for kind, label in [("torch-fp", "PyTorch fp32 eager"), ("onnx-fp", "ONNX Runtime fp32")]:
        for threads in [1, 0]:
            r = run_peer(kind, a.ckpt, a.cloud, a.runs, threads)
            rows.append(("%s, %s thread%s" % (label, "1" if threads else "default", "" if threads == 1 else "s"), r))
    base = rows[0][1]["median_ms"]
    if a.json:
        print(json.dumps({"cloud": a.cloud, "ckpt": a.ckpt, "runs": a.runs, "rows": [{"name": n, **r} for n, r in rows]}))
        return
    print("cloud %s, %d runs each, machine: %s" % (os.path.relpath(a.cloud, ROOT), a.runs, os.uname().machine))
    print("%-36s %8s %10s %10s %12s  %s" % ("runtime", "threads", "median ms", "min ms", "memory", "vs bpt binary"))
    for n, r in rows:
        if "error" in r:
            print("%-36s %s" % (n, r["error"]))
            continue
        print("%-36s %8s %10.1f %10.1f %9.1f MiB  %.2fx slower (%s)" % (
            n, r["threads"], r["median_ms"], r["min_ms"], r["mem_bytes"] / 2**20, r["median_ms"] / base, r["mem_kind"]))


if __name__ == "__main__":
    main()
