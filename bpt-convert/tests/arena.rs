//! The arena: the size reported is enough and nearly all of it is used, too
//! small an arena is a typed error with the size needed, and `describe`
//! performs no heap allocation (a counting global allocator).

mod common;
use bpt_core::Precision;
use common::*;
use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicUsize, Ordering};

struct Counting;
static ALLOCS: AtomicUsize = AtomicUsize::new(0);
std::thread_local! {
    // Only allocations of the thread under test count (tests run in parallel).
    static WATCHED: std::cell::Cell<bool> = const { std::cell::Cell::new(false) };
}

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, l: Layout) -> *mut u8 {
        if WATCHED.with(|w| w.get()) {
            ALLOCS.fetch_add(1, Ordering::SeqCst);
        }
        // SAFETY: forwarding the caller's layout to the system allocator.
        unsafe { System.alloc(l) }
    }
    unsafe fn dealloc(&self, p: *mut u8, l: Layout) {
        // SAFETY: `p` was returned by `System.alloc` with layout `l`.
        unsafe { System.dealloc(p, l) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

const PATTERN: u8 = 0xA5;

fn check_arena(ckpt: &str, opts: bpt_convert::convert::Options, cloud_path: &str) {
    let bytes = blob(ckpt, &opts);
    let model = bpt_rt::Model::from_bytes(bytes.bytes()).unwrap();
    let points = cloud(cloud_path);
    let needed = model.arena_bytes(points.len());
    let mut out = vec![0f32; model.d_out()];

    let mut small = vec![0u8; needed - 1];
    assert_eq!(
        model.describe(&points, &mut small, &mut out),
        Err(bpt_rt::Error::ArenaTooSmall {
            needed,
            got: needed - 1
        })
    );

    // A painted arena of exactly the reported size: the run succeeds, and
    // the highest byte it touched is within the reported size.
    let mut arena = vec![PATTERN; needed + 4096];
    let before = ALLOCS.load(Ordering::SeqCst);
    model
        .describe(&points, &mut arena[..needed], &mut out)
        .unwrap();
    let after = ALLOCS.load(Ordering::SeqCst);
    assert_eq!(after, before, "describe allocated on the heap");
    let last = arena.iter().rposition(|&b| b != PATTERN).unwrap();
    assert!(last < needed);
    assert!(arena[needed..].iter().all(|&b| b == PATTERN));
    // The plan is tight: less than 64 bytes of slack (alignment) beyond the last buffer.
    assert!(
        needed - last <= 64,
        "arena plan has {} unused bytes",
        needed - last
    );
}

#[test]
fn small_binary_arena() {
    check_arena(
        "small.safetensors",
        small_opts(Precision::Binary),
        "tests/fixtures/clouds/small_uniform_256.npy",
    );
}

#[test]
fn small_fp_arena() {
    check_arena(
        "small.safetensors",
        small_opts(Precision::Fp),
        "tests/fixtures/clouds/small_scene_256.npy",
    );
}

#[test]
fn default_binary_arena() {
    check_arena(
        "default.safetensors",
        default_opts(Precision::Binary),
        "tests/fixtures/clouds/uniform_4096.npy",
    );
}

#[test]
fn any_point_count_from_s1_points_up() {
    let bytes = blob("small.safetensors", &small_opts(Precision::Binary));
    let model = bpt_rt::Model::from_bytes(bytes.bytes()).unwrap();
    let all = cloud("tests/fixtures/clouds/small_uniform_256.npy");
    let mut out = vec![0f32; model.d_out()];
    for n in [64, 65, 100, 256] {
        let mut arena = vec![0u8; model.arena_bytes(n)];
        model.describe(&all[..n], &mut arena, &mut out).unwrap();
        assert!(out.iter().all(|v| v.is_finite()));
    }
    let mut arena = vec![0u8; model.arena_bytes(256)];
    assert_eq!(
        model.describe(&all[..63], &mut arena, &mut out),
        Err(bpt_rt::Error::TooFewPoints { got: 63, need: 64 })
    );
    // Arena sizes grow with the point count (FPS distances), never shrink.
    assert!(model.arena_bytes(64) <= model.arena_bytes(256));
}

#[test]
fn bad_points_and_output_length_are_errors() {
    let bytes = blob("small.safetensors", &small_opts(Precision::Binary));
    let model = bpt_rt::Model::from_bytes(bytes.bytes()).unwrap();
    let mut pts = cloud("tests/fixtures/clouds/small_uniform_256.npy");
    let mut arena = vec![0u8; model.arena_bytes(pts.len())];
    let mut out = vec![0f32; model.d_out()];
    let mut short = vec![0f32; model.d_out() - 1];
    assert_eq!(
        model.describe(&pts, &mut arena, &mut short),
        Err(bpt_rt::Error::OutputLength {
            expected: 80,
            got: 79
        })
    );
    for bad in [f32::NAN, f32::INFINITY, f32::NEG_INFINITY, 1e30] {
        pts[17][1] = bad;
        assert_eq!(
            model.describe(&pts, &mut arena, &mut out),
            Err(bpt_rt::Error::BadPoint { index: 17 })
        );
    }
    // All-identical and duplicated points are valid input with a finite descriptor.
    let same = vec![[0.25f32, -0.5, 0.75]; 256];
    model.describe(&same, &mut arena, &mut out).unwrap();
    assert!(out.iter().all(|v| v.is_finite()));
}

/// The fast plan (per-point `U f_j` tables) gives the compact plan's result bit for bit.
#[test]
fn fast_plan_is_bit_identical() {
    for (ckpt, opts, path) in three_models() {
        let bytes = blob(ckpt, &opts);
        let model = bpt_rt::Model::from_bytes(bytes.bytes()).unwrap();
        let points = cloud(path);
        let (compact, fast) = (
            model.arena_bytes(points.len()),
            model.arena_bytes_fast(points.len()),
        );
        assert!(fast > compact);
        let mut a = vec![0f32; model.d_out()];
        let mut b = vec![0f32; model.d_out()];
        model
            .describe(&points, &mut vec![0u8; compact], &mut a)
            .unwrap();
        model
            .describe(&points, &mut vec![0u8; fast], &mut b)
            .unwrap();
        let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(&a), bits(&b), "{ckpt} {path}");
    }
}
