//! `bpt-convert report`: the memory budget of a blob for a point count.

use bpt_core::format::{self, layer_name};
use bpt_rt::{budget, Model};
use serde_json::{json, Value};

/// An f32 as the f64 of its shortest decimal (0.2, not 0.20000000298023224).
fn f32_value(x: f32) -> f64 {
    x.to_string().parse().unwrap_or(f64::from(x))
}

fn encoding_name(e: u8) -> &'static str {
    match e {
        0 => "f32",
        1 => "f16",
        2 => "i8",
        3 => "binary",
        _ => "?",
    }
}

/// The report as JSON (the text form is printed from it).
pub fn report(model: &Model<'_>, n: usize) -> Value {
    let blob = model.blob();
    let cfg = model.config();
    let mut layers = Vec::new();
    let mut weights_total = 0usize;
    for r in blob.records() {
        let (name, block) = layer_name(r.kind, r.block);
        let name = match block {
            Some(b) => format!("pt_last.sa{b}.{name}"),
            None => name.to_string(),
        };
        let pad = |l: u32| format::align_up(l as usize);
        let bytes = pad(r.weight_len) + pad(r.scale_len) + pad(r.shift_len);
        weights_total += bytes;
        layers.push(json!({
            "layer": name, "encoding": encoding_name(r.encoding), "c_in": r.c_in, "c_out": r.c_out,
            "weight_bytes": r.weight_len, "scale_bytes": r.scale_len, "shift_bytes": r.shift_len, "flash_bytes": bytes,
        }));
    }
    let total = blob.bytes.len();
    let p = model.arena_plan(n, false);
    let groups = p.stage1_tokens + p.stage1_scratch.max(p.stage2_scratch);
    let (peak_phase, live) = if groups >= p.transformer_scratch {
        let s = if p.stage1_scratch >= p.stage2_scratch {
            "stage1_scratch"
        } else {
            "stage2_scratch"
        };
        (
            if s == "stage1_scratch" {
                "stage 1"
            } else {
                "stage 2"
            },
            vec!["transformer_input", "stage1_tokens", s],
        )
    } else {
        (
            "transformer",
            vec!["transformer_input", "transformer_scratch"],
        )
    };
    let w = budget::work(cfg);
    let m = |x: budget::Macs| json!({"real_macs": x.real, "binary_macs": x.binary});
    json!({
        "precision": format!("{:?}", cfg.precision).to_lowercase(),
        "config": {
            "c_emb": cfg.c_emb, "s1_points": cfg.s1_points, "s1_k": cfg.s1_k, "c1": cfg.c1,
            "s2_points": cfg.s2_points, "s2_k": cfg.s2_k, "c2": cfg.c2, "n_sa": cfg.n_sa, "c_qk": cfg.c_qk,
            "c_fuse": cfg.c_fuse, "d_out": cfg.d_out, "has_head": cfg.has_head,
            "real_weights": format!("{:?}", cfg.real_dtype).to_lowercase(),
            "fuse_slope": f32_value(cfg.fuse_slope), "attention_threshold": f32_value(cfg.act_threshold),
        },
        "flash": {"total_bytes": total, "header_bytes": total - weights_total - 4, "crc_bytes": 4, "layers": layers},
        "arena": {
            "points": n, "total_bytes": p.total,
            "phases": {
                "transformer_input": p.transformer_input, "stage1_tokens": p.stage1_tokens,
                "stage1_scratch": p.stage1_scratch, "stage2_scratch": p.stage2_scratch,
                "transformer_scratch": p.transformer_scratch,
            },
            "peak_phase": peak_phase, "live_at_peak": live, "alignment_slack": 16,
            "fast_plan_total_bytes": model.arena_bytes_fast(n),
        },
        "work": {
            "stage1": m(w.stage1), "stage2": m(w.stage2), "transformer": m(w.transformer),
            "fuse_head": m(w.fuse_head), "total": m(w.total()),
        },
        "descriptor": {"floats": cfg.d_out, "bytes": 4 * cfg.d_out},
    })
}

/// A JSON value as plain text (strings unquoted), so it pads with `{:>w}`.
fn t(v: &Value) -> String {
    v.as_str().map_or_else(|| v.to_string(), str::to_string)
}

/// Prints the report as text (an error only if stdout is closed).
pub fn print_text(r: &Value) -> std::io::Result<()> {
    let c = &r["config"];
    outln!(
        "model: {} precision, real weights {}",
        r["precision"].as_str().unwrap_or("?"),
        c["real_weights"].as_str().unwrap_or("?")
    );
    outln!(
        "config: c_emb {} | stage 1: {} x {} nn -> {} | stage 2: {} x {} nn -> {} | {} attention blocks (c_qk {}) | conv_fuse {} | d_out {}{}",
        c["c_emb"], c["s1_points"], c["s1_k"], c["c1"], c["s2_points"], c["s2_k"], c["c2"], c["n_sa"], c["c_qk"], c["c_fuse"], c["d_out"],
        if c["has_head"].as_bool() == Some(true) { " (head)" } else { "" }
    );
    outln!(
        "        fuse slope {} | attention map H(A >= {})",
        c["fuse_slope"],
        c["attention_threshold"]
    );
    let f = &r["flash"];
    outln!(
        "\nflash: {} bytes ({:.1} KiB), of which header + config + layer table {} bytes, CRC 4",
        f["total_bytes"],
        f["total_bytes"].as_f64().unwrap_or(0.0) / 1024.0,
        f["header_bytes"]
    );
    outln!(
        "  {:<28} {:>7} {:>6} {:>6} {:>10} {:>8} {:>8} {:>10}",
        "layer",
        "enc",
        "c_in",
        "c_out",
        "weights",
        "scale",
        "shift",
        "flash"
    );
    for l in f["layers"].as_array().into_iter().flatten() {
        outln!(
            "  {:<28} {:>7} {:>6} {:>6} {:>10} {:>8} {:>8} {:>10}",
            t(&l["layer"]),
            t(&l["encoding"]),
            t(&l["c_in"]),
            t(&l["c_out"]),
            t(&l["weight_bytes"]),
            t(&l["scale_bytes"]),
            t(&l["shift_bytes"]),
            t(&l["flash_bytes"])
        );
    }
    let a = &r["arena"];
    outln!(
        "\narena for {} points: {} bytes ({:.1} KiB)",
        a["points"],
        a["total_bytes"],
        a["total_bytes"].as_f64().unwrap_or(0.0) / 1024.0
    );
    for (k, v) in a["phases"].as_object().into_iter().flatten() {
        outln!("  {k:<22} {:>10} bytes", t(v));
    }
    let live: Vec<&str> = a["live_at_peak"]
        .as_array()
        .into_iter()
        .flatten()
        .filter_map(|v| v.as_str())
        .collect();
    outln!(
        "  peak during {}: live together: {} (+16 bytes alignment slack)",
        a["peak_phase"].as_str().unwrap_or(""),
        live.join(" + ")
    );
    outln!("\nwork per descriptor (MACs):");
    for s in ["stage1", "stage2", "transformer", "fuse_head", "total"] {
        let w = &r["work"][s];
        outln!(
            "  {:<12} real {:>14}   binary {:>14}",
            s,
            t(&w["real_macs"]),
            t(&w["binary_macs"])
        );
    }
    outln!(
        "\ndescriptor: {} floats ({} bytes)",
        r["descriptor"]["floats"],
        r["descriptor"]["bytes"]
    );
    Ok(())
}
