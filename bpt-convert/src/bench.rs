//! `bpt-convert bench`: end-to-end latency of one descriptor and its
//! per-stage breakdown, single thread.

use anyhow::{bail, Result};
use bpt_rt::{Model, Stage};
use serde_json::{json, Value};
use std::time::Instant;

/// A deterministic synthetic cloud: `n` points uniform in `[-1, 1]^3`.
pub fn synthetic_cloud(n: usize) -> Vec<[f32; 3]> {
    let mut s = 0x2545_F491_4F6C_DD1Du64;
    let mut next = move || {
        s ^= s << 13;
        s ^= s >> 7;
        s ^= s << 17;
        ((s >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
    };
    (0..n).map(|_| [next(), next(), next()]).collect()
}

fn stats(mut v: Vec<f64>) -> Value {
    v.sort_by(f64::total_cmp);
    let med = if v.is_empty() { 0.0 } else { v[v.len() / 2] };
    json!({"median_ms": med, "min_ms": v.first().copied().unwrap_or(0.0), "max_ms": v.last().copied().unwrap_or(0.0)})
}

/// Runs `runs` timed descriptors after `warmup` untimed ones.
pub fn bench(
    model: &Model<'_>,
    points: &[[f32; 3]],
    runs: usize,
    warmup: usize,
    fast: bool,
) -> Result<Value> {
    if runs == 0 {
        bail!("--runs must be at least 1");
    }
    let n = points.len();
    let mut arena = vec![
        0u8;
        if fast {
            model.arena_bytes_fast(n)
        } else {
            model.arena_bytes(n)
        }
    ];
    let mut out = vec![0f32; model.d_out()];
    for _ in 0..warmup {
        model
            .describe(points, &mut arena, &mut out)
            .map_err(|e| anyhow::anyhow!("{e}"))?;
    }
    let names = ["stage1", "stage2", "transformer", "fuse_head"];
    let mut per_stage: Vec<Vec<f64>> = vec![Vec::new(); names.len()];
    let mut total = Vec::new();
    for _ in 0..runs {
        let mut marks: Vec<(Stage, Instant)> = Vec::with_capacity(8);
        let t0 = Instant::now();
        model
            .describe_probed(points, &mut arena, &mut out, &mut |s| {
                marks.push((s, Instant::now()))
            })
            .map_err(|e| anyhow::anyhow!("{e}"))?;
        total.push(t0.elapsed().as_secs_f64() * 1e3);
        for w in marks.windows(2) {
            let i = match w[1].0 {
                Stage::Stage1 => 0,
                Stage::Stage2 => 1,
                Stage::Transformer => 2,
                _ => 3,
            };
            per_stage[i].push((w[1].1 - w[0].1).as_secs_f64() * 1e3);
        }
    }
    let cfg = model.config();
    let mut stages = serde_json::Map::new();
    for (n, v) in names.iter().zip(per_stage) {
        stages.insert(n.to_string(), stats(v));
    }
    Ok(json!({
        "precision": format!("{:?}", cfg.precision).to_lowercase(),
        "points": points.len(),
        "runs": runs,
        "warmup": warmup,
        "threads": 1,
        "plan": if fast { "fast" } else { "compact" },
        "arena_bytes": arena.len(),
        "blob_bytes": model.blob().bytes.len(),
        "total": stats(total),
        "stages": Value::Object(stages),
        "note": "stage1 includes the embedding (compact plan: recomputed per neighbour; fast plan: once per point)",
    }))
}

/// Prints the result as text (an error only if stdout is closed).
pub fn print_text(r: &Value) -> std::io::Result<()> {
    let f = |v: &Value| v.as_f64().unwrap_or(0.0);
    let t = &r["total"];
    outln!(
        "{} model, {} points, {} runs (after {} warm-up), 1 thread: median {:.2} ms, min {:.2} ms, max {:.2} ms",
        r["precision"].as_str().unwrap_or("?"),
        r["points"],
        r["runs"],
        r["warmup"],
        f(&t["median_ms"]),
        f(&t["min_ms"]),
        f(&t["max_ms"])
    );
    outln!(
        "  {:<12} {:>10} {:>10} {:>10}",
        "stage",
        "median ms",
        "min ms",
        "max ms"
    );
    for s in ["stage1", "stage2", "transformer", "fuse_head"] {
        let v = &r["stages"][s];
        outln!(
            "  {:<12} {:>10.2} {:>10.2} {:>10.2}",
            s,
            f(&v["median_ms"]),
            f(&v["min_ms"]),
            f(&v["max_ms"])
        );
    }
    outln!("  (stage1 includes the embedding)");
    outln!(
        "  {} plan: arena {} bytes, blob {} bytes",
        r["plan"].as_str().unwrap_or("?"),
        r["arena_bytes"],
        r["blob_bytes"]
    );
    Ok(())
}
