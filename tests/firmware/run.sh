#!/usr/bin/env bash
# Firmware tests: bpt-rt on Cortex-M0/M4/M7 under QEMU (docs/FIRMWARE.md).
#
# Builds the host converter, converts the fixture checkpoints, computes the
# host descriptors (also of the shipped model models/default.bpt on submaps
# of the sample sequence, for placedb-m4; that step needs python3 with
# numpy), builds every image, runs each under QEMU with a timeout, and prints
# `image: NAME` followed by its figures. Exits non-zero if any image (or the
# defmt build check) fails.
#
#   bash tests/firmware/run.sh            # everything
#   bash tests/firmware/run.sh small-m4   # only the images named
set -uo pipefail

ROOT=$(cd "$(dirname "$0")/../.." && pwd)
FW=$ROOT/tests/firmware
GEN=${BPT_FW_GEN:-$FW/target/gen}
CLOUDS=$ROOT/tests/fixtures/clouds
CKPT=$ROOT/tests/fixtures/ckpt
# submap-m4: a real raw scan (Ouster OS-1-32, 32 x 1024, NaN = no return;
# tests/fixtures/real/LICENSE-NOTICE.md) and the `bpt-convert submap` options.
# build.rs parses the same list into the image's SubmapConfig (and checks it
# reproduces submap.npy), so this is the one place the configuration lives.
SUBMAP_SCAN=$ROOT/tests/fixtures/real/os1_32_g.npy
SUBMAP_OPTS=(--n 4096 --max-voxels 8192 --voxel-size 0.25)
# placedb-m4: loop closure on the device with the shipped trained model (read
# here at run time and copied into $GEN as trained.bpt; not a fixture) on
# these frames of the shipped sample sequence, in order. 104, 105, 140, 207
# and 225 revisit earlier frames within 10 m (poses.csv), the others do not;
# 6 is the neighbour of 5, and 105 of 104, which the exclusion window leaves
# out. build.rs reads the same list (placedb.args) and checks the mix.
# (BPT_FW_TRAINED=BLOB tries another blob of the kind, e.g. before shipping it.)
TRAINED=${BPT_FW_TRAINED:-$ROOT/models/default.bpt}
PLACEDB_SEQ=$ROOT/models/samples/sequence
PLACEDB_FRAMES=(5 6 25 53 80 104 105 140 170 190 207 225)
# As `bpt-convert demo`: the exclusion window (here in stored frames), the
# acceptance ratio of the nearest to the median distance (the demo's default,
# read from its one definition, DEMO_RATIO in bpt-convert/src/demo.rs), the
# ground-truth radius in metres.
DEMO_RATIO=$(sed -n 's/^pub const DEMO_RATIO: f32 = \([0-9.]*\);$/\1/p' "$ROOT/bpt-convert/src/demo.rs")
PLACEDB_OPTS=(--exclude 1 --ratio "$DEMO_RATIO" --gt-radius 25)
export CARGO_TERM_COLOR=never
t_start=$(date +%s)

# The same flags as the runners in .cargo/config.toml; the machine and CPU
# come from the table below. No stdin: -nographic would read the monitor.
QEMU_FLAGS=(-nographic -semihosting-config enable=on,target=native -icount shift=0)

# name       target                 machine     cpu        timeout/s  build
# (build "m7": compiled with -C target-cpu=cortex-m7, in its own target dir)
IMAGES=(
  "small-m4    thumbv7em-none-eabihf  mps2-an386  cortex-m4  120"
  "default-m4  thumbv7em-none-eabihf  mps2-an386  cortex-m4  900"
  "small-m7    thumbv7em-none-eabihf  mps2-an500  cortex-m7  120  m7"
  "small-m0    thumbv6m-none-eabi     mps2-an385  cortex-m3  300"
  "fault-m4    thumbv7em-none-eabihf  mps2-an386  cortex-m4  60"
  "selftest-m4 thumbv7em-none-eabihf  mps2-an386  cortex-m4  300"
  "selftest-m0 thumbv6m-none-eabi     mps2-an385  cortex-m3  600"
  "submap-m4   thumbv7em-none-eabihf  mps2-an386  cortex-m4  600"
  "placedb-m4  thumbv7em-none-eabihf  mps2-an386  cortex-m4  600"
  "views-m4    thumbv7em-none-eabihf  mps2-an386  cortex-m4  120"
)
# fault-m4 must fail: it checks that a HardFault is reported and exits 1.
EXPECT_FAIL=" fault-m4 "

if [ $# -gt 0 ]; then
  wanted=" $* "
  sel=()
  for row in "${IMAGES[@]}"; do
    read -r name _ <<<"$row"
    [[ $wanted == *" $name "* ]] && sel+=("$row")
  done
  IMAGES=("${sel[@]}")
fi

die() { echo "error: $*" >&2; exit 2; }
[[ $DEMO_RATIO =~ ^[0-9]+(\.[0-9]+)?$ ]] ||
  die "no DEMO_RATIO literal in bpt-convert/src/demo.rs (run.sh reads the demo's --ratio there)"
command -v qemu-system-arm >/dev/null ||
  die "qemu-system-arm not found (apt-get install -y qemu-system-arm)"
installed=$(rustup target list --installed 2>/dev/null || true)
for t in thumbv7em-none-eabihf thumbv6m-none-eabi; do
  [[ $installed == *"$t"* ]] || die "Rust target $t missing (rustup target add $t)"
done

step() { echo "--- $* ($(($(date +%s) - t_start)) s)" >&2; }

step "host converter"
(cd "$ROOT" && cargo build --release -q -p bpt-convert) || die "building bpt-convert failed"
CONVERT=${CARGO_TARGET_DIR:-$ROOT/target}/release/bpt-convert

step "blobs and host descriptors in $GEN"
mkdir -p "$GEN"
"$CONVERT" convert "$CKPT/small.safetensors" -o "$GEN/small.bpt" \
  --s1-points 64 --s1-k 8 --s2-points 32 --s2-k 8 2>/dev/null || die "converting small"
"$CONVERT" convert "$CKPT/default.safetensors" -o "$GEN/default.bpt" 2>/dev/null ||
  die "converting default"
"$CONVERT" describe "$GEN/small.bpt" --json "$CLOUDS"/small_*_256.npy "$CLOUDS/small_exact_64.npy" \
  >"$GEN/small.jsonl.tmp" && mv "$GEN/small.jsonl.tmp" "$GEN/small.jsonl" || die "describing small"
# views-m4: the same blob and clouds, each described over these yaw views
# (describe_views, outside the model contract; build.rs reads the views back
# from the JSON lines).
cp "$GEN/small.bpt" "$GEN/small_views.bpt" || die "copying small.bpt"
"$CONVERT" describe "$GEN/small_views.bpt" --json --yaw-views 0,10,-10 "$CLOUDS"/small_*_256.npy \
  "$CLOUDS/small_exact_64.npy" >"$GEN/small_views.jsonl.tmp" &&
  mv "$GEN/small_views.jsonl.tmp" "$GEN/small_views.jsonl" || die "describing small over views"
"$CONVERT" describe "$GEN/default.bpt" --json "$CLOUDS/uniform_4096.npy" "$CLOUDS/scene_4096.npy" \
  >"$GEN/default.jsonl.tmp" && mv "$GEN/default.jsonl.tmp" "$GEN/default.jsonl" || die "describing default"
# The host submap of the raw scan, its statistics and its descriptor; the argv
# for build.rs one item a line (the scan first).
printf '%s\n' "$SUBMAP_SCAN" "${SUBMAP_OPTS[@]}" >"$GEN/submap.args"
"$CONVERT" submap "$SUBMAP_SCAN" "${SUBMAP_OPTS[@]}" -o "$GEN/submap.npy" --json \
  >"$GEN/submap.json" 2>/dev/null || die "building the host submap"
"$CONVERT" describe "$GEN/default.bpt" --json "$GEN/submap.npy" \
  >"$GEN/submap.jsonl.tmp" && mv "$GEN/submap.jsonl.tmp" "$GEN/submap.jsonl" || die "describing the submap"
# placedb-m4: the shipped model as it is now, the frames' submaps as f32 .npy
# (frame_FFF.npy; exact, the sequence stores float16), their host descriptors,
# and the argv for build.rs (the sequence first).
cp "$TRAINED" "$GEN/trained.bpt.tmp" && mv "$GEN/trained.bpt.tmp" "$GEN/trained.bpt" ||
  die "copying $TRAINED"
mkdir -p "$GEN/placedb"
python3 - "$PLACEDB_SEQ" "$GEN/placedb" "${PLACEDB_FRAMES[@]}" <<'PY' || die "extracting the placedb frames (python3 with numpy)"
import json, pathlib, sys
import numpy as np
seq, out = pathlib.Path(sys.argv[1]), pathlib.Path(sys.argv[2])
per = json.loads((seq / "sequence.json").read_text())["points_per_submap"]
sub = np.load(seq / "submaps.npy", mmap_mode="r")
for f in map(int, sys.argv[3:]):
    np.save(out / f"frame_{f:03d}.npy", np.asarray(sub[f * per:(f + 1) * per, :3], dtype="<f4"))
PY
frames_npy=()
for f in "${PLACEDB_FRAMES[@]}"; do frames_npy+=("$(printf '%s/placedb/frame_%03d.npy' "$GEN" "$f")"); done
"$CONVERT" describe "$GEN/trained.bpt" --json "${frames_npy[@]}" \
  >"$GEN/trained.jsonl.tmp" && mv "$GEN/trained.jsonl.tmp" "$GEN/trained.jsonl" ||
  die "describing the placedb frames"
printf '%s\n' "$PLACEDB_SEQ" --frames "$(IFS=,; echo "${PLACEDB_FRAMES[*]}")" "${PLACEDB_OPTS[@]}" \
  >"$GEN/placedb.args"

failed=()
passed=0

step "defmt build check (bpt-rt --features defmt, thumbv7em-none-eabihf)"
if (cd "$ROOT" && cargo build -q -p bpt-rt --target thumbv7em-none-eabihf --features defmt); then
  echo "check: defmt build ok"
  passed=$((passed + 1))
else
  echo "check: defmt build FAILED"
  failed+=(defmt-build)
fi

# Cargo invocation for an image: the M7 build is tuned for the M7 (FPv5 with
# double precision, its scheduling) and so has its own target directory.
cargo_args() { # target extra -> args
  local args=(--release -q --target "$1")
  if [ "${2:-}" = m7 ]; then
    args+=(--config "target.$1.rustflags=['-C','target-cpu=cortex-m7']")
  fi
  printf '%s\n' "${args[@]}"
}
target_dir() { # target extra -> dir
  if [ "${2:-}" = m7 ]; then echo "$FW/target/cortex-m7"; else echo "$FW/target"; fi
}

step "build images"
declare -A built
for row in "${IMAGES[@]}"; do
  read -r name target machine cpu tmo extra <<<"$row"
  mapfile -t args < <(cargo_args "$target" "$extra")
  if (cd "$FW" && BPT_FW_GEN=$GEN CARGO_TARGET_DIR=$(target_dir "$target" "$extra") \
    cargo build "${args[@]}" --bin "$name"); then
    built[$name]=1
  else
    echo "error: building $name failed" >&2
  fi
done

for row in "${IMAGES[@]}"; do
  read -r name target machine cpu tmo extra <<<"$row"
  echo "image: $name"
  if [ -z "${built[$name]:-}" ]; then
    echo "result: FAIL (build)"
    failed+=("$name")
    continue
  fi
  elf=$(target_dir "$target" "$extra")/$target/release/$name
  step "run $name on $machine ($cpu), timeout ${tmo}s"
  t0=$(date +%s)
  out=$(timeout "$tmo" qemu-system-arm -machine "$machine" -cpu "$cpu" "${QEMU_FLAGS[@]}" \
    -kernel "$elf" </dev/null 2>&1)
  rc=$?
  t1=$(date +%s)
  echo "$out"
  echo "machine: $machine ($cpu)"
  echo "wall_seconds: $((t1 - t0))"
  if [[ $EXPECT_FAIL == *" $name "* ]]; then
    if [ $rc -eq 1 ] && grep -q "^error: HardFault" <<<"$out"; then
      echo "expected: HardFault reported, exit 1: ok"
      passed=$((passed + 1))
    else
      echo "expected: HardFault reported, exit 1: got exit $rc"
      failed+=("$name")
    fi
    continue
  fi
  if [ $rc -eq 124 ]; then
    echo "result: FAIL (timeout after ${tmo}s)"
    failed+=("$name")
  elif [ $rc -ne 0 ] || ! grep -q "^result: PASS" <<<"$out"; then
    echo "exit: $rc"
    failed+=("$name")
  else
    passed=$((passed + 1))
  fi
done

echo "run_seconds: $(($(date +%s) - t_start))"
if [ ${#failed[@]} -gt 0 ]; then
  echo "failed: ${failed[*]}"
fi
echo "firmware: $passed passed, ${#failed[@]} failed"
[ ${#failed[@]} -eq 0 ]
