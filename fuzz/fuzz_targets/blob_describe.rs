//! Blob load + describe: `Model::from_bytes`, then `describe` on a fixed
//! small cloud and on a cloud derived from the input.
//!
//! Input: one mode byte, then the blob. Mode bit 0 set: `total_len` and the
//! CRC are rewritten to match before parsing, so the fuzzer reaches the
//! validation behind the checksum (a random mutation almost never keeps a
//! valid CRC). Mode bits 1-2 (non-zero): the blob is also parsed at a
//! misaligned address, which must give `Misaligned`. Bits 3-7 vary the size
//! of the derived cloud.
//!
//! Invariants checked (a failed assert is a crash): no panic; a misaligned
//! blob is `Misaligned`; `describe` with an arena of exactly
//! `arena_bytes(n)` never reports `ArenaTooSmall`, one byte less always
//! does, and nothing past the arena is written; a successful descriptor is
//! finite and has `d_out` values; `describe_views` with the view 0 gives it
//! bit for bit, and with turned views needs no more than
//! `arena_bytes_views(n)` and writes nothing past it.
#![no_main]

use bpt_convert::blobfile::AlignedBytes;
use bpt_core::crc32::crc32;
use bpt_core::FormatError;
use bpt_rt::{Error, Model};
use libfuzzer_sys::fuzz_target;
use std::sync::LazyLock;

/// The fixed cloud: the small scene fixture (256 points).
static CLOUD: LazyLock<Vec<[f32; 3]>> = LazyLock::new(|| {
    let npy = include_bytes!("../../tests/fixtures/clouds/small_scene_256.npy");
    bpt_convert::cloud::parse_cloud(npy, bpt_convert::cloud::CloudFormat::Npy).unwrap()
});

/// Largest arena the target allocates (a valid blob may ask for more with a
/// hostile s1_points; that is the caller's budget, not a bug).
const MAX_ARENA: usize = 64 << 20;
/// Largest derived cloud.
const MAX_POINTS: usize = 2048;
const CANARY: u8 = 0xA5;

fn run(model: &Model<'_>, points: &[[f32; 3]]) {
    let n = points.len();
    let need = model.arena_bytes(n);
    let mut out = vec![0f32; model.d_out()];
    if need > MAX_ARENA {
        // Still exercises the input checks, which come before the arena's.
        let _ = model.describe(points, &mut [], &mut out);
        return;
    }
    let mut arena = vec![CANARY; need + 64];
    let r = model.describe(points, &mut arena[..need], &mut out);
    assert!(
        !matches!(r, Err(Error::ArenaTooSmall { .. })),
        "arena_bytes({n}) = {need} is not enough: {r:?}"
    );
    assert!(
        arena[need..].iter().all(|&b| b == CANARY),
        "describe wrote past the arena"
    );
    match r {
        Ok(()) => {
            assert!(out.iter().all(|v| v.is_finite()), "non-finite descriptor");
            views(model, points, &out);
            if need > 0 {
                let r = model.describe(points, &mut arena[..need - 1], &mut out);
                assert!(
                    matches!(r, Err(Error::ArenaTooSmall { needed, .. }) if needed == need),
                    "arena of {} bytes accepted or wrong error: {r:?}",
                    need - 1
                );
            }
        }
        Err(Error::TooFewPoints { .. } | Error::BadPoint { .. } | Error::NonFinite) => {}
        Err(e) => panic!("unexpected error from describe: {e:?}"),
    }
}

/// `describe_views` on a cloud `describe` accepted (its descriptor `one`):
/// the view 0 alone is `one` bit for bit; a turned view with an arena of
/// exactly `arena_bytes_views(n)` is never `ArenaTooSmall`, writes nothing
/// past the arena, and is finite when it succeeds.
fn views(model: &Model<'_>, points: &[[f32; 3]], one: &[f32]) {
    let n = points.len();
    let need = model.arena_bytes_views(n);
    if need > MAX_ARENA {
        return;
    }
    let mut arena = vec![CANARY; need + 64];
    let mut out = vec![0f32; model.d_out()];
    let r = model.describe_views(points, &[0.0], &mut arena[..need], &mut out);
    assert!(r.is_ok(), "view 0 failed where describe succeeded: {r:?}");
    assert!(
        out.iter().zip(one).all(|(a, b)| a.to_bits() == b.to_bits()),
        "view 0 is not describe"
    );
    let r = model.describe_views(points, &[0.7, -0.3], &mut arena[..need], &mut out);
    assert!(
        arena[need..].iter().all(|&b| b == CANARY),
        "describe_views wrote past the arena"
    );
    match r {
        Ok(()) => assert!(out.iter().all(|v| v.is_finite()), "non-finite views"),
        Err(Error::BadPoint { .. } | Error::NonFinite) => {}
        Err(e) => panic!("unexpected error from describe_views: {e:?}"),
    }
}

/// Points from the input bytes: 3 bytes a point, cycled so that there are
/// enough points for the model (duplicates are valid input and exercise the
/// tie rules).
fn derived_cloud(data: &[u8], want: usize) -> Vec<[f32; 3]> {
    if data.is_empty() {
        return Vec::new();
    }
    (0..want)
        .map(|i| {
            let b = |k: usize| data[(3 * i + k) % data.len()] as f32;
            [
                (b(0) - 128.0) / 32.0,
                (b(1) - 128.0) / 32.0,
                (b(2) - 128.0) / 32.0 + (i / data.len().max(1)) as f32 * 0.01,
            ]
        })
        .collect()
}

fuzz_target!(|data: &[u8]| {
    let Some((&mode, blob)) = data.split_first() else {
        return;
    };
    let mut bytes = blob.to_vec();
    if mode & 1 == 1 && bytes.len() >= 36 {
        let n = bytes.len();
        bytes[8..12].copy_from_slice(&(n as u32).to_le_bytes());
        let c = crc32(&bytes[..n - 4]);
        bytes[n - 4..].copy_from_slice(&c.to_le_bytes());
    }
    let shift = usize::from((mode >> 1) & 3);
    if shift != 0 {
        let mut padded = vec![0u8; shift];
        padded.extend_from_slice(&bytes);
        let padded = AlignedBytes::new(&padded); // 8-aligned, so +shift is not 4-aligned
        let r = Model::from_bytes(&padded.bytes()[shift..]);
        assert!(
            matches!(r, Err(Error::Blob(FormatError::Misaligned))),
            "misaligned blob: {:?}",
            r.map(|_| ())
        );
    }
    let aligned = AlignedBytes::new(&bytes);
    let Ok(model) = Model::from_bytes(aligned.bytes()) else {
        return;
    };
    run(&model, &CLOUD);
    let s1 = model.config().s1_points as usize;
    let want = (s1 + usize::from(mode >> 3)).min(MAX_POINTS);
    run(&model, &derived_cloud(blob, want));
    // Fewer points than s1_points: a typed error.
    if s1 > 1 {
        run(&model, &derived_cloud(blob, s1 - 1));
    }
});
