//! The converter's checkpoint reader: `Checkpoint::parse` (safetensors) and
//! `convert` with the small options (binary and fp; f16 and i8 real
//! weights). No panic; any blob the converter produces must load
//! (`Model::from_bytes`) - the CLI reports the opposite as an internal error.
//!
//! Finding (docs/FUZZING.md, `fuzz/artifacts-found/checkpoint_convert-*`):
//! weights that folded past f32 / f16 used to give a blob rejected with
//! `NonFinite`; the converter now reports the tensor instead.
#![no_main]

use bpt_convert::blobfile::AlignedBytes;
use bpt_convert::checkpoint::Checkpoint;
use bpt_convert::convert::{convert, Options};
use bpt_core::{Precision, RealDtype};
use libfuzzer_sys::fuzz_target;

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
        if let Err(e) = bpt_rt::Model::from_bytes(blob.bytes()) {
            panic!("the converter wrote a blob that does not load: {e}");
        }
    }
});
