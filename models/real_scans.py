#!/usr/bin/env python3
"""Real LiDAR scans for the submap and place tests (tests/fixtures/real/),
and their NumPy reference submaps.

These scans are test data only: never use them for training or tuning.

Two steps:

``extract`` (needs the sources and the ``ouster-sdk`` Python package)::

    # the pcd-rs crate's test file: any cargo project depending on pcd-rs, then `cargo fetch`
    # the ouster-sdk 1.0.1 source distribution and its Python package:
    pip download --no-deps --no-binary ouster-sdk ouster-sdk==1.0.1 -d /tmp/ouster
    tar xzf /tmp/ouster/ouster_sdk-1.0.1.tar.gz -C /tmp/ouster
    pip install ouster-sdk==1.0.1          # (a venv is fine)
    python3 models/real_scans.py extract --pcd-rs ~/.cargo/registry/src/*/pcd-rs-0.13.0 \
        --ouster /tmp/ouster/ouster_sdk-1.0.1

writes

* ``vlp16_pcdrs.pcd``: pcd-rs ``test_files/binary.pcd`` (a 16-beam scan,
  1809 x 16, x y z rgb, binary), with the 3914 zero bytes past the 28944
  declared points cut off (the strict reader rejects trailing data).
  Otherwise byte-identical. No-return beams are (0, 0, 0) in that file.
* ``os1_128_f{0,1,2}.npy``: the three frames of ouster-sdk
  ``sdk/tests/pcaps/OS-1-128_v2.3.0_1024x10_lb_n3.pcap`` (OS-1-128, low
  bandwidth profile, metadata ``OS-1-128_v2.3.0_1024x10.json``), decoded with
  the SDK's pcap reader and ``XYZLut`` (sensor frame, metres), subsampled to
  every 2nd beam and every 2nd column (64 x 512) to keep the fixtures small,
  float32 ``(32768, 3)`` in (beam, column) order, **NaN where the sensor
  reported no return** (range 0), as organised-cloud drivers emit.
* ``os1_128_poses.txt``: the SDK's KITTI-format poses of those three frames
  (``OS-1-128_v2.3.0_1024x10_lb_n3_poses_kitti.txt``, LiDAR poses, no calib).
* ``os1_32_g.npy``: the frame of ``OS-1-32-G_v2.1.1_1024x10.pcap`` (32 x 1024,
  full resolution), same conventions.

and the other recordings of ``sdk/tests`` with a complete frame (the table
``RECORDINGS`` below; same conventions: sensor frame, metres, NaN = no
return, float32 ``(H * W, 3)`` in (beam, column) order, at most 32768
points). They are there for ``bpt-convert/tests/real_places.rs``: frames of
one recording against frames of other recordings. A recording with several
frames gives ``NAME_f0.npy``, ``NAME_f1.npy``, ... (consecutive frames,
100 ms apart), one with a single frame ``NAME.npy``:

* ``os0_128_v301_f{0,1}.npy``: ``osfs/OS-0-128_v3.0.1_1024x10_20241017_141645.osf``
  (OS-0-128, an indoor bench scene), its 2 complete frames (the 2nd and 3rd
  of the file; the 1st is partial), every 2nd beam and column (64 x 512);
* ``os0_8_f{0,1,2}.npy``: ``osfs/osf_fw_3.2_10scans.osf`` (OS-0-8, 8 x 2048,
  full resolution, 16384 points), the first 3 of its 10 frames;
* ``os0_128_pd1.npy``: ``osfs/pose_delta_1_128.osf``, the OS-0-128 frame
  (128 x 2048 -> every 2nd beam, every 4th column, 64 x 512). The file holds
  one frame of each of two sensors, not two frames of one;
* ``os1_128_pd2.npy``: ``osfs/pose_delta_2_128.osf``, the first sensor's
  OS-1-128 frame (64 x 512 as above); same layout as ``pose_delta_1``;
* ``os0_128_u1.npy``: ``pcaps/OS-0-128-U1_v2.3.0_1024x10.pcap`` (64 x 512);
* ``os0_32_u1.npy``: ``pcaps/OS-0-32-U1_v2.2.0_1024x10.pcap`` (32 x 1024);
* ``os1_64.npy``: ``pcaps/OS-1-64_1024x10_fw20.pcap`` with
  ``OS-1-64_sensor_config_reduced.json`` (64 x 1024 -> 64 x 512);
* ``os2_128_u1.npy``: ``pcaps/OS-2-128-U1_v2.3.0_1024x10.pcap`` (64 x 512);
* ``os2_32_u0.npy``: ``pcaps/OS-2-32-U0_v2.0.0_1024x10.pcap`` (32 x 1024).

Each pcap has the metadata ``.json`` of the same name unless said otherwise;
an OSF carries its own. Of the pcaps only the OS-1-128 one holds more than
one complete frame, hence the OSFs. What is left out, and why, is listed
above ``RECORDINGS``. The existing files above are written exactly as before
(checked byte for byte).

``refs`` (numpy only; regenerates the reference outputs from the committed
scans with ``models/submap_ref.py``)::

    python3 models/real_scans.py refs

writes ``CASE.cfg`` / ``CASE.out.bin`` in the format of
``tests/fixtures/submap/`` (see ``submap_ref.py``), including the
accumulated case ``os1_128_accum3``: the three OS-1-128 frames merged in the
frame of the middle pose exactly as ``bpt_convert::accumulate`` does it
(the ``accumulate`` function below is the NumPy reference of that step).
"""

from __future__ import annotations

import math
import os
import sys

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
import submap_ref as sr  # noqa: E402

OUT = os.path.join(HERE, "..", "tests", "fixtures", "real")


# --------------------------------------------------------------------------
# readers (numpy only)


def read_pcd_binary(path):
    """x, y, z (float32) of a binary PCD with F4/F8 x y z fields."""
    b = open(path, "rb").read()
    i = 0
    head = {}
    while True:
        j = b.index(b"\n", i)
        line = b[i:j].decode().strip()
        i = j + 1
        if not line or line.startswith("#"):
            continue
        k, *v = line.split()
        head[k.upper()] = v
        if k.upper() == "DATA":
            break
    assert head["DATA"] == ["binary"], head["DATA"]
    names, sizes, types = head["FIELDS"], list(map(int, head["SIZE"])), head["TYPE"]
    counts = list(map(int, head.get("COUNT", ["1"] * len(names))))
    n = int(head["POINTS"][0])
    fields = []
    for nm, s, t, c in zip(names, sizes, types, counts):
        code = {"F": "f", "I": "i", "U": "u"}[t] + str(s)
        fields.append((nm, "<" + code, (c,)) if c > 1 else (nm, "<" + code))
    dt = np.dtype(fields)
    d = np.frombuffer(b[i:], dtype=dt, count=n)
    return np.stack([d["x"], d["y"], d["z"]], axis=1).astype(np.float32), b[: i + n * dt.itemsize]


def read_npy(path):
    return np.load(path).astype(np.float32)


def read_kitti_poses(path):
    """Rows of 12 values -> list of 4x4 (python floats, correctly rounded)."""
    out = []
    for line in open(path):
        v = [float(t) for t in line.split()]
        if not v:
            continue
        assert len(v) == 12
        out.append([v[0:4], v[4:8], v[8:12], [0.0, 0.0, 0.0, 1.0]])
    return out


# --------------------------------------------------------------------------
# accumulation reference (bpt_convert::accumulate)


def mat_mul(a, b):
    return [[((a[r][0] * b[0][k] + a[r][1] * b[1][k]) + a[r][2] * b[2][k]) + a[r][3] * b[3][k] for k in range(4)]
            for r in range(4)]


def rigid_inverse(m):
    o = [[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]]
    for r in range(3):
        for c in range(3):
            o[r][c] = m[c][r]
        o[r][3] = -((m[0][r] * m[0][3] + m[1][r] * m[1][3]) + m[2][r] * m[2][3])
    return o


def travelled(poses):
    d, out = 0.0, []
    for i, p in enumerate(poses):
        if i > 0:
            q = poses[i - 1]
            dx, dy, dz = p[0][3] - q[0][3], p[1][3] - q[1][3], p[2][3] - q[2][3]
            d += math.sqrt((dx * dx + dy * dy) + dz * dz)
        out.append(d)
    return out


def centre_index(dist):
    a, b = dist[0], dist[-1]
    if b - a <= 0.0:
        return (len(dist) - 1) // 2
    half = a + (b - a) * 0.5
    best = 0
    for i, d in enumerate(dist):
        if abs(d - half) < abs(dist[best] - half):
            best = i
    return best


def accumulate(scans, poses, cfg):
    """Merged cloud in the LiDAR frame of the middle pose: per-scan f64 range
    crop in the scan's own frame, then M_i = rigid_inverse(L_c) . L_i in f64
    (identity for the centre scan), rounded once to float32. Non-finite
    points are kept (the builder counts them)."""
    c = centre_index(travelled(poses))
    inv = rigid_inverse(poses[c])
    rmin = float(np.float32(cfg.range_min))
    rmax = float(np.float32(cfg.range_max))
    out = []
    for i, (s, p) in enumerate(zip(scans, poses)):
        s = np.asarray(s, dtype=np.float32)
        fin = np.isfinite(s).all(axis=1)
        x, y, z = (s[:, k].astype(np.float64) for k in range(3))
        r2 = (x * x + y * y) + z * z
        keep = ~fin | ((r2 >= rmin * rmin) & (r2 <= rmax * rmax))
        if i == c:
            out.append(s[keep])
            continue
        m = mat_mul(inv, p)
        t = np.empty_like(s)
        for r in range(3):
            t[:, r] = (((m[r][0] * x + m[r][1] * y) + m[r][2] * z) + m[r][3]).astype(np.float32)
        t[~fin] = s[~fin]
        out.append(t[keep])
    return np.concatenate(out, axis=0), c


# --------------------------------------------------------------------------
# reference cases


def cases():
    C = sr.Config
    return [
        ("vlp16_default", ["vlp16_pcdrs.pcd"], C()),
        ("vlp16_height_stride", ["vlp16_pcdrs.pcd"],
         C(n_points=1024, ground="height", ground_z=-1.2, reduce="stride", scale="max_abs", max_voxels=4096)),
        ("os1_32_default", ["os1_32_g.npy"], C()),
        ("os1_32_coarse_clamp", ["os1_32_g.npy"],
         C(n_points=512, voxel_size=0.05, max_voxels=1024, plane_iterations=64, plane_seed=3,
           out_of_box="clamp", flip=(True, False, False))),
        ("os1_128_f0_default", ["os1_128_f0.npy"], C()),
        ("os1_128_f2_none_keep", ["os1_128_f2.npy"],
         C(n_points=2048, ground="none", range_max=40.0, out_of_box="keep", scale="half_extent", scale_value=20.0)),
        ("os1_128_accum3", ["os1_128_f0.npy", "os1_128_f1.npy", "os1_128_f2.npy"], C()),
    ]


def load_scan(dirname, name):
    p = os.path.join(dirname, name)
    return read_pcd_binary(p)[0] if name.endswith(".pcd") else read_npy(p)


def write_case(dirname, name, scans, cfg, pts):
    out, st = sr.build_submap(pts, cfg)
    out.astype("<f4").tofile(os.path.join(dirname, f"{name}.out.bin"))
    lines = ["# generated by models/real_scans.py refs", f"scan {' '.join(scans)}"] + cfg.to_lines()
    if len(scans) > 1:
        lines.append("poses os1_128_poses.txt")
    for k, v in st.items():
        if v is None:
            v = "none"
        elif isinstance(v, list):
            v = " ".join(repr(float(x)) for x in v)
        elif isinstance(v, float):
            v = repr(v)
        lines.append(f"expect.{k} {v}")
    with open(os.path.join(dirname, f"{name}.cfg"), "w") as f:
        f.write("\n".join(lines) + "\n")
    return st


def refs(dirname):
    for name, scans, cfg in cases():
        pts = [load_scan(dirname, s) for s in scans]
        if len(pts) > 1:
            poses = read_kitti_poses(os.path.join(dirname, "os1_128_poses.txt"))
            merged, c = accumulate(pts, poses, cfg)
        else:
            merged = pts[0]
        st = write_case(dirname, name, scans, cfg, merged)
        print(name, {k: st[k] for k in ("points_pushed", "non_finite", "cropped", "voxels", "coarsenings",
                                         "ground_voxels", "kept_voxels", "cells", "padded", "duplicated",
                                         "out_of_box")})


# --------------------------------------------------------------------------
# extraction (needs ouster-sdk)


def _decode(src, rows, cols, limit=None):
    """The complete frames of the first sensor of an ouster-sdk scan source,
    in file order: ``XYZLut`` (sensor frame, metres, no extrinsics), NaN where
    the range is 0 (no return), every ``rows``-th beam and ``cols``-th column,
    float32 ``(H/rows * W/cols, 3)`` in (beam, column) order. Partial frames
    (``complete()`` false) are skipped; at most ``limit`` frames."""
    from ouster.sdk import core  # noqa: imported here: only `extract` needs it

    info = src.sensor_info[0]
    lut = core.XYZLut(info)
    frames = []
    for scans in src:
        s = scans[0]
        if s is None or not s.complete():
            continue
        r = s.field(core.ChanField.RANGE)
        xyz = lut(r).astype(np.float32)  # (H, W, 3) sensor frame, metres
        xyz[r == 0] = np.nan
        frames.append(np.ascontiguousarray(xyz[::rows, ::cols].reshape(-1, 3)))
        if limit is not None and len(frames) == limit:
            break
    return frames


def ouster_frames(pcap_path, meta_path, rows=1, cols=1, limit=None):
    from ouster.sdk import pcap  # noqa: imported here: only `extract` needs it

    return _decode(pcap.PcapScanSource(pcap_path, meta=[meta_path]), rows, cols, limit)


def osf_frames(osf_path, rows=1, cols=1, limit=None):
    from ouster.sdk import osf  # noqa: imported here: only `extract` needs it

    return _decode(osf.OsfScanSource(osf_path), rows, cols, limit)


# The other recordings of ouster-sdk 1.0.1 ``sdk/tests`` that hold a
# complete frame (besides the two extracted first, which other tests pin):
# (fixture name, file, pcap metadata or None for an OSF, beam step, column
# step, frames). The first ``frames`` complete frames are taken, consecutive
# (100 ms apart); a recording with one frame is written as NAME.npy, one with
# several as NAME_f0.npy, NAME_f1.npy, ... The steps keep a frame at
# <= 32768 points.
#
# * ``pose_delta_{1,2}_128.osf`` hold one frame of each of two sensors, not
#   two frames of one: the SDK's scan source hands the second sensor's frame
#   to the first sensor (the "out-of-order data" warning), so only the first
#   frame (the first sensor's) is taken.
# * Left out: the OS-1-128 OSF (``OS-1-128_v2.3.0_1024x10_lb_n3.osf``, the
#   frames of os1_128_f*), the copies of the OS-0-128-U1 pcap in
#   ``pcap_with(out)_extrinsics``; files without a complete frame
#   (``OS-1-128_767798045_*``: 128 of 1024 columns, ``shot_limiting_test``,
#   ``duplicate_id``, ``*-single-packet``, ``empty_*``, ``imu_zm_no_lidar``,
#   ``bags/512x10_raw.bag``) or that do not decode (``same_ports*``: duplicate
#   ports, ``VLI-16-one-packet``: no metadata); ``windowed_frame*`` (an
#   azimuth window of a frame); the OSFs that are reader test cases
#   (``bad_*``, ``single_scan_*``, ``normals_*``, ``empty_osf``); and the
#   indoor bench scenes of the sensor of ``os0_128_v301`` (``crc_test.pcap``,
#   ``zone_monitor/single_frame_zm.osf``), which may show the same place as
#   that recording and would then not be "another place".
RECORDINGS = [
    # several consecutive frames of one place
    ("os0_128_v301", "osfs/OS-0-128_v3.0.1_1024x10_20241017_141645.osf", None, 2, 2, 2),  # 1st frame partial
    ("os0_8", "osfs/osf_fw_3.2_10scans.osf", None, 1, 1, 3),
    # one frame
    ("os0_128_pd1", "osfs/pose_delta_1_128.osf", None, 2, 4, 1),
    ("os1_128_pd2", "osfs/pose_delta_2_128.osf", None, 2, 4, 1),
    ("os0_128_u1", "pcaps/OS-0-128-U1_v2.3.0_1024x10.pcap", "pcaps/OS-0-128-U1_v2.3.0_1024x10.json", 2, 2, 1),
    ("os0_32_u1", "pcaps/OS-0-32-U1_v2.2.0_1024x10.pcap", "pcaps/OS-0-32-U1_v2.2.0_1024x10.json", 1, 1, 1),
    ("os1_64", "pcaps/OS-1-64_1024x10_fw20.pcap", "pcaps/OS-1-64_sensor_config_reduced.json", 1, 2, 1),
    ("os2_128_u1", "pcaps/OS-2-128-U1_v2.3.0_1024x10.pcap", "pcaps/OS-2-128-U1_v2.3.0_1024x10.json", 2, 2, 1),
    ("os2_32_u0", "pcaps/OS-2-32-U0_v2.0.0_1024x10.pcap", "pcaps/OS-2-32-U0_v2.0.0_1024x10.json", 1, 1, 1),
]


def extract_recordings(ouster, dirname):
    tests = os.path.join(ouster, "sdk", "tests")
    for name, path, meta, rows, cols, frames in RECORDINGS:
        p = os.path.join(tests, path)
        if meta is None:
            fr = osf_frames(p, rows, cols, limit=frames)
        else:
            fr = ouster_frames(p, os.path.join(tests, meta), rows, cols, limit=frames)
        assert len(fr) == frames, (path, len(fr))
        for f in fr:
            assert f.shape[0] <= 32768 and f.dtype == np.float32, (path, f.shape, f.dtype)
        if frames == 1:
            np.save(os.path.join(dirname, f"{name}.npy"), fr[0])
        else:
            for i, f in enumerate(fr):
                np.save(os.path.join(dirname, f"{name}_f{i}.npy"), f)


def extract(pcd_rs, ouster, dirname):
    os.makedirs(dirname, exist_ok=True)
    _, trimmed = read_pcd_binary(os.path.join(pcd_rs, "test_files", "binary.pcd"))
    with open(os.path.join(dirname, "vlp16_pcdrs.pcd"), "wb") as f:
        f.write(trimmed)
    pc = os.path.join(ouster, "sdk", "tests", "pcaps")
    fr = ouster_frames(os.path.join(pc, "OS-1-128_v2.3.0_1024x10_lb_n3.pcap"),
                       os.path.join(pc, "OS-1-128_v2.3.0_1024x10.json"), rows=2, cols=2)
    assert len(fr) == 3, len(fr)
    for i, f in enumerate(fr):
        np.save(os.path.join(dirname, f"os1_128_f{i}.npy"), f)
    with open(os.path.join(pc, "OS-1-128_v2.3.0_1024x10_lb_n3_poses_kitti.txt")) as f:
        poses = f.read()
    with open(os.path.join(dirname, "os1_128_poses.txt"), "w") as f:
        f.write(poses)
    fr = ouster_frames(os.path.join(pc, "OS-1-32-G_v2.1.1_1024x10.pcap"), os.path.join(pc, "OS-1-32-G_v2.1.1_1024x10.json"))
    np.save(os.path.join(dirname, "os1_32_g.npy"), fr[0])
    extract_recordings(ouster, dirname)
    for n in sorted(os.listdir(dirname)):
        print(n, os.path.getsize(os.path.join(dirname, n)))


def main(argv):
    args = argv[1:]
    opt = {}
    while len(args) >= 2 and args[-2].startswith("--"):
        opt[args[-2][2:]] = args[-1]
        args = args[:-2]
    out = opt.get("out", OUT)
    if args == ["extract"] and "pcd-rs" in opt and "ouster" in opt:
        extract(opt["pcd-rs"], opt["ouster"], out)
    elif args == ["refs"]:
        refs(out)
    else:
        print(__doc__)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
