//! `Model::describe_views` (the mean over yaw views, outside the model
//! contract) against its naive twin: `describe` on rotated copies of the
//! cloud made here, summed in view order and divided by the count; the view
//! 0 is `describe` itself; the arena it reports is enough and one byte less
//! is a typed error; bad view lists and output lengths are typed errors.

mod common;
use bpt_core::Precision;
use bpt_rt::views::MAX_VIEWS;
use bpt_rt::{Error, Model};
use common::*;

/// The naive twin: each view rotated here, described, summed, divided.
fn naive(model: &Model<'_>, points: &[[f32; 3]], yaws: &[f32]) -> Vec<f32> {
    let mut sum: Vec<f32> = Vec::new();
    for &y in yaws {
        let (s, c) = (libm::sinf(y), libm::cosf(y));
        let turned: Vec<[f32; 3]> = if y == 0.0 {
            points.to_vec()
        } else {
            points
                .iter()
                .map(|p| [c * p[0] - s * p[1], s * p[0] + c * p[1], p[2]])
                .collect()
        };
        let d = describe(model, &turned);
        if sum.is_empty() {
            sum = d;
        } else {
            for (a, v) in sum.iter_mut().zip(d) {
                *a += v;
            }
        }
    }
    sum.iter().map(|a| a / yaws.len() as f32).collect()
}

fn views(model: &Model<'_>, points: &[[f32; 3]], yaws: &[f32], arena: usize) -> Vec<f32> {
    let mut a = vec![0u8; arena];
    let mut out = vec![0f32; model.d_out()];
    model
        .describe_views(points, yaws, &mut a, &mut out)
        .expect("describe_views");
    out
}

fn bits(v: &[f32]) -> Vec<u32> {
    v.iter().map(|x| x.to_bits()).collect()
}

#[test]
fn views_equal_the_naive_mean_and_view_zero_is_describe() {
    for (ckpt, opts, path) in three_models() {
        let bytes = blob(ckpt, &opts);
        let model = Model::from_bytes(bytes.bytes()).unwrap();
        let points = cloud(path);
        let n = points.len();
        let one = describe(&model, &points);
        let compact = model.arena_bytes_views(n);
        assert_eq!(bits(&views(&model, &points, &[0.0], compact)), bits(&one));
        let yaws = [0.0f32, 0.1745, -0.1745];
        let got = views(&model, &points, &yaws, compact);
        assert_eq!(bits(&got), bits(&naive(&model, &points, &yaws)), "{path}");
        assert!(
            rel_l2(&got, &one) > 1e-6,
            "{path}: the views changed nothing"
        );
        // the fast plan (a larger arena): the same bits
        let fast = model.arena_bytes_views_fast(n);
        assert!(fast > compact);
        assert_eq!(bits(&views(&model, &points, &yaws, fast)), bits(&got));
        // one view that turns: not the unturned descriptor
        let turned = views(&model, &points, &[1.0], compact);
        assert_eq!(bits(&turned), bits(&naive(&model, &points, &[1.0])));
        assert!(rel_l2(&turned, &one) > 1e-6);
    }
}

#[test]
fn views_arena_and_errors() {
    let bytes = blob("small.safetensors", &small_opts(Precision::Binary));
    let model = Model::from_bytes(bytes.bytes()).unwrap();
    let pts = cloud("tests/fixtures/clouds/small_uniform_256.npy");
    let n = pts.len();
    let needed = model.arena_bytes_views(n);
    assert_eq!(
        needed,
        model.arena_bytes(n) + model.views_extra_bytes(n),
        "the views' arena is the single view's plus the extra"
    );
    assert!(model.views_extra_bytes(n) >= 12 * n + 4 * model.d_out());
    let mut out = vec![0f32; model.d_out()];
    let mut arena = vec![0u8; needed];
    assert_eq!(
        model.describe_views(&pts, &[0.5], &mut arena[..needed - 1], &mut out),
        Err(Error::ArenaTooSmall {
            needed,
            got: needed - 1
        })
    );
    // a misaligned arena of the reported size still works (the slack covers it)
    let mut wide = vec![0u8; needed + 1];
    model
        .describe_views(&pts, &[0.5], &mut wide[1..], &mut out)
        .unwrap();
    assert_eq!(bits(&out), bits(&naive(&model, &pts, &[0.5])));
    assert_eq!(
        model.describe_views(&pts, &[], &mut arena, &mut out),
        Err(Error::BadViews {
            count: 0,
            index: None
        })
    );
    let many = vec![0.0f32; MAX_VIEWS + 1];
    assert_eq!(
        model.describe_views(&pts, &many, &mut arena, &mut out),
        Err(Error::BadViews {
            count: MAX_VIEWS + 1,
            index: None
        })
    );
    for bad in [f32::NAN, f32::INFINITY] {
        assert_eq!(
            model.describe_views(&pts, &[0.0, 0.2, bad], &mut arena, &mut out),
            Err(Error::BadViews {
                count: 3,
                index: Some(2)
            })
        );
    }
    let mut short = vec![0f32; model.d_out() - 1];
    assert!(matches!(
        model.describe_views(&pts, &[0.0], &mut arena, &mut short),
        Err(Error::OutputLength { .. })
    ));
    // the cloud's own errors are describe's
    assert!(matches!(
        model.describe_views(&pts[..10], &[0.0], &mut arena, &mut out),
        Err(Error::TooFewPoints { .. })
    ));
    let mut nan = pts.clone();
    nan[7][0] = f32::NAN;
    assert_eq!(
        model.describe_views(&nan, &[0.3], &mut arena, &mut out),
        Err(Error::BadPoint { index: 7 })
    );
    assert!(!format!(
        "{}",
        Error::BadViews {
            count: 3,
            index: Some(2)
        }
    )
    .is_empty());
}

/// `bpt-convert describe --yaw-views` prints the naive mean (degrees in,
/// the same radians as `to_radians`), says which views in its JSON, and
/// refuses `--reference` (the float reference has no views).
#[test]
fn describe_cli_yaw_views() {
    let (ckpt, opts, path) = three_models()[0];
    let bytes = blob(ckpt, &opts);
    let model = Model::from_bytes(bytes.bytes()).unwrap();
    let dir = std::env::temp_dir().join(format!("bpt-views-cli-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let model_path = dir.join("small.bpt");
    std::fs::write(&model_path, bytes.bytes()).unwrap();
    let cloud_path = root().join(path);
    let out = run_ok(bin().args([
        "describe",
        model_path.to_str().unwrap(),
        cloud_path.to_str().unwrap(),
        "--json",
        "--yaw-views",
        "0,10,-10",
    ]));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["yaw_views_deg"], serde_json::json!([0.0, 10.0, -10.0]));
    let got = json_descriptor(&v);
    let yaws = [0f32, 10f32.to_radians(), -10f32.to_radians()];
    assert_eq!(bits(&got), bits(&naive(&model, &cloud(path), &yaws)));
    let e = run_err(bin().args([
        "describe",
        model_path.to_str().unwrap(),
        cloud_path.to_str().unwrap(),
        "--reference",
        "--yaw-views",
        "0,10",
    ]));
    assert!(e.contains("--yaw-views"), "{e}");
    let _ = std::fs::remove_dir_all(&dir);
}
