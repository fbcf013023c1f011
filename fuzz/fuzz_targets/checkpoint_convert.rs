//! The converter's checkpoint reader: `Checkpoint::parse` (safetensors) and
//! `convert` with the small options (binary and fp; f16 and i8 real
//! weights). No panic; any blob the converter produces must load
//! (`Model::from_bytes`) - the CLI reports the opposite as an internal error.
//!
//! Known finding (docs/FUZZING.md, `fuzz/artifacts-found/checkpoint_convert-*`):
//! the converter does not check that folded weights stay finite (f32
//! overflow of `s * W`, or f16 overflow past 65504), so it writes a blob
//! that is then rejected with `NonFinite`. The CLI still exits 1 (with an
//! "internal error" message, no output file). Until the converter checks
//! this itself, that one outcome is tolerated here so the fuzzer keeps
//! looking for others; set BPT_FUZZ_STRICT=1 to make it a crash again.
#![no_main]

use bpt_convert::blobfile::AlignedBytes;
use bpt_convert::checkpoint::Checkpoint;
use bpt_convert::convert::{convert, Options};
use bpt_core::{FormatError, Precision, RealDtype};
use libfuzzer_sys::fuzz_target;
use std::sync::LazyLock;

static STRICT: LazyLock<bool> = LazyLock::new(|| std::env::var_os("BPT_FUZZ_STRICT").is_some());

fn opts(precision: Precision, real_dtype: RealDtype) -> Options {
    Options {
        precision,
        real_dtype,
        s1_points: 16,
        s1_k: 4,
        s2_points: 8,
        s2_k: 4,
        ..Options::default()
    }
}

fuzz_target!(|data: &[u8]| {
    let Ok(ck) = Checkpoint::parse(data) else {
        return;
    };
    let _ = ck.unused();
    for (p, d) in [
        (Precision::Binary, RealDtype::F32),
        (Precision::Fp, RealDtype::F32),
        (Precision::Binary, RealDtype::F16),
        (Precision::Binary, RealDtype::I8),
    ] {
        let Ok(out) = convert(&ck, &opts(p, d)) else {
            return;
        };
        let blob = AlignedBytes::new(&out.blob);
        match bpt_rt::Model::from_bytes(blob.bytes()) {
            Ok(_) => {}
            Err(bpt_rt::Error::Blob(FormatError::NonFinite { .. })) if !*STRICT => {}
            Err(e) => panic!("the converter wrote a blob that does not load: {e}"),
        }
    }
});
