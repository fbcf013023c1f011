//! Checkpoint to blob: configuration from the shapes, BatchNorm folded,
//! binary layers as packed sign bits of `W - mean(W)` with alpha, the real
//! layers in f32, f16 or i8 (`docs/FORMAT.md`).

use crate::checkpoint::Checkpoint;
use anyhow::{bail, Result};
use bpt_core::format::{self, Binarizer, Encoding, LayerKind, LayerRecord};
use bpt_core::{bits, crc32, ModelConfig, Precision, RealDtype};

/// Converter options (the CLI's flags), defaults from the model contract.
#[derive(Clone, Copy, Debug)]
pub struct Options {
    /// Binary (BPT) or full precision.
    pub precision: Precision,
    /// Storage of the real-valued layers.
    pub real_dtype: RealDtype,
    /// Stage-1 centroids.
    pub s1_points: u32,
    /// Stage-1 neighbours.
    pub s1_k: u32,
    /// Stage-2 centroids.
    pub s2_points: u32,
    /// Stage-2 neighbours.
    pub s2_k: u32,
    /// Negative slope after conv_fuse.
    pub fuse_slope: f32,
    /// Threshold of the {0,1} binarizer of every binary layer with a
    /// non-negative input.
    pub act_threshold: f32,
    /// Threshold of `H(A)` on the column-normalised attention map (the blob
    /// header's `act_threshold`); `None`: `act_threshold`.
    pub attn_threshold: Option<f32>,
}

impl Default for Options {
    fn default() -> Self {
        let d = ModelConfig::DEFAULT;
        Options {
            precision: Precision::Binary,
            real_dtype: RealDtype::F32,
            s1_points: d.s1_points,
            s1_k: d.s1_k,
            s2_points: d.s2_points,
            s2_k: d.s2_k,
            fuse_slope: d.fuse_slope,
            act_threshold: d.act_threshold,
            attn_threshold: None,
        }
    }
}

/// A layer ready to be written.
#[derive(Clone, Debug)]
pub struct LayerData {
    /// Table record; offsets are filled in by [`write_blob`].
    pub record: LayerRecord,
    /// Weight section bytes.
    pub weight: Vec<u8>,
    /// Scale section bytes.
    pub scale: Vec<u8>,
    /// Shift section bytes.
    pub shift: Vec<u8>,
}

fn f32_bytes(v: &[f32]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

/// A linear `W` (`[c_out][c_in]`), optional bias and BatchNorm, as read.
struct Linear {
    /// The weight tensor's name (and the BatchNorm's, if any), for errors.
    name: String,
    w: Vec<f32>,
    c_in: usize,
    c_out: usize,
    bias: Option<Vec<f32>>,
    /// Per output channel `(s, t)` with `bn(y) = s y + t`.
    bn: Option<(Vec<f64>, Vec<f64>)>,
}

impl Linear {
    /// `(scale, shift)` per output channel of `bn(y + b)`.
    fn folded(&self) -> (Vec<f64>, Vec<f64>) {
        (0..self.c_out)
            .map(|o| {
                let b = self.bias.as_ref().map_or(0.0, |b| b[o] as f64);
                match &self.bn {
                    Some((s, t)) => (s[o], s[o] * b + t[o]),
                    None => (1.0, b),
                }
            })
            .unzip()
    }
}

fn read_bn(ck: &Checkpoint, prefix: &str, c: usize) -> Result<(Vec<f64>, Vec<f64>)> {
    let g = ck.get(&format!("{prefix}.weight"), &[c])?;
    let b = ck.get(&format!("{prefix}.bias"), &[c])?;
    let m = ck.get(&format!("{prefix}.running_mean"), &[c])?;
    let v = ck.get(&format!("{prefix}.running_var"), &[c])?;
    if let Some(i) = v.iter().position(|&x| x < 0.0) {
        bail!("tensor `{prefix}.running_var` is negative at index {i}");
    }
    let s: Vec<f64> = (0..c)
        .map(|i| g[i] as f64 / (v[i] as f64 + 1e-5).sqrt())
        .collect();
    let t: Vec<f64> = (0..c).map(|i| b[i] as f64 - s[i] * m[i] as f64).collect();
    Ok((s, t))
}

fn read_linear(
    ck: &Checkpoint,
    weight: &str,
    bias: Option<&str>,
    bn: Option<&str>,
    c_in: usize,
    c_out: usize,
) -> Result<Linear> {
    let name = match bn {
        Some(p) => format!("`{weight}` (folded with `{p}`)"),
        None => format!("`{weight}`"),
    };
    let w = ck.get(weight, &[c_out, c_in])?.to_vec();
    let bias = match bias {
        Some(b) => Some(ck.get(b, &[c_out])?.to_vec()),
        None => None,
    };
    let bn = match bn {
        Some(p) => Some(read_bn(ck, p, c_out)?),
        None => None,
    };
    Ok(Linear {
        name,
        w,
        c_in,
        c_out,
        bias,
        bn,
    })
}

fn record(
    kind: LayerKind,
    block: u8,
    encoding: Encoding,
    binarizer: Binarizer,
    c_in: usize,
    c_out: usize,
) -> LayerRecord {
    LayerRecord {
        kind: kind as u8,
        block,
        encoding: encoding as u8,
        binarizer: binarizer as u8,
        c_in: c_in as u32,
        c_out: c_out as u32,
        ..bytemuck::Zeroable::zeroed()
    }
}

/// Fails naming the layer if a folded value does not fit the storage type.
fn check_range(l: &Linear, what: &str, v: &[f32], max: f32) -> Result<()> {
    if let Some(i) = v.iter().position(|x| !x.is_finite() || x.abs() > max) {
        bail!(
            "tensor {}: folded {what} {} at index {i} does not fit {} (BatchNorm variance too small or weights too large)",
            l.name,
            v[i],
            if max < f32::MAX { "f16; use --real-weights f32" } else { "f32" }
        );
    }
    Ok(())
}

fn real_layer(kind: LayerKind, block: u8, l: &Linear, dtype: RealDtype) -> Result<LayerData> {
    let (s, t) = l.folded();
    // Folded weights, transposed to [c_in][c_out].
    let mut wt = vec![0f32; l.c_in * l.c_out];
    for o in 0..l.c_out {
        for i in 0..l.c_in {
            wt[i * l.c_out + o] = (s[o] * l.w[o * l.c_in + i] as f64) as f32;
        }
    }
    let bias: Vec<f32> = t.iter().map(|&v| v as f32).collect();
    let wmax = if dtype == RealDtype::F16 {
        65504.0
    } else {
        f32::MAX
    };
    check_range(l, "weight", &wt, wmax)?;
    check_range(l, "bias", &bias, f32::MAX)?;
    let encoding = format::real_encoding(dtype);
    let (weight, scale) = match dtype {
        RealDtype::F32 => (f32_bytes(&wt), Vec::new()),
        RealDtype::F16 => (
            wt.iter()
                .flat_map(|&x| half::f16::from_f32(x).to_le_bytes())
                .collect(),
            Vec::new(),
        ),
        RealDtype::I8 => {
            let mut scale = vec![0f32; l.c_out];
            for (o, sc) in scale.iter_mut().enumerate() {
                let m = (0..l.c_in)
                    .map(|i| wt[i * l.c_out + o].abs())
                    .fold(0f32, f32::max);
                *sc = if m > 0.0 { m / 127.0 } else { 1.0 };
            }
            let q: Vec<u8> = wt
                .iter()
                .enumerate()
                .map(|(k, &x)| ((x / scale[k % l.c_out]).round().clamp(-127.0, 127.0) as i8) as u8)
                .collect();
            (q, f32_bytes(&scale))
        }
    };
    Ok(LayerData {
        record: record(kind, block, encoding, Binarizer::None, l.c_in, l.c_out),
        weight,
        scale,
        shift: f32_bytes(&bias),
    })
}

fn binary_layer(kind: LayerKind, block: u8, l: &Linear, threshold: f32) -> Result<LayerData> {
    let n = l.w.len() as f64;
    let mu = l.w.iter().map(|&x| x as f64).sum::<f64>() / n;
    let alpha = (l.w.iter().map(|&x| (x as f64).abs()).sum::<f64>() / n) as f32;
    let stride = bits::words(l.c_in);
    let mut words = vec![0u32; l.c_out * stride];
    for o in 0..l.c_out {
        for i in 0..l.c_in {
            if l.w[o * l.c_in + i] as f64 - mu >= 0.0 {
                bits::set(&mut words[o * stride..(o + 1) * stride], i);
            }
        }
    }
    let (s, t) = l.folded();
    let binarizer = format::binarizer_of(kind);
    let mut rec = record(kind, block, Encoding::Binary, binarizer, l.c_in, l.c_out);
    rec.alpha = alpha;
    rec.threshold = if binarizer == Binarizer::Step {
        threshold
    } else {
        0.0
    };
    let (s, t): (Vec<f32>, Vec<f32>) = (
        s.iter().map(|&x| x as f32).collect(),
        t.iter().map(|&x| x as f32).collect(),
    );
    check_range(l, "BatchNorm scale", &s, f32::MAX)?;
    check_range(l, "shift", &t, f32::MAX)?;
    Ok(LayerData {
        record: rec,
        weight: words.iter().flat_map(|w| w.to_le_bytes()).collect(),
        scale: f32_bytes(&s),
        shift: f32_bytes(&t),
    })
}

fn dim(ck: &Checkpoint, name: &str, axis: usize) -> Result<usize> {
    match ck.shape(name) {
        Some(s) if s.len() > axis && s[axis] > 0 => Ok(s[axis]),
        Some(s) => bail!("tensor `{name}` has shape {s:?}, which gives no size"),
        None => bail!("missing tensor `{name}`"),
    }
}

/// The result of a conversion: the blob and the tensors it ignored.
pub struct Converted {
    /// The blob bytes.
    pub blob: Vec<u8>,
    /// The configuration written.
    pub config: ModelConfig,
    /// Checkpoint tensors that the model does not use.
    pub unused: Vec<String>,
}

/// Converts a checkpoint with `opts`.
pub fn convert(ck: &Checkpoint, opts: &Options) -> Result<Converted> {
    let c_emb = dim(ck, "conv1.weight", 0)?;
    let c1 = dim(ck, "gather_local_0.conv1.weight", 0)?;
    let c2 = dim(ck, "gather_local_1.conv1.weight", 0)?;
    let c_fuse = dim(ck, "conv_fuse.0.weight", 0)?;
    let mut n_sa = 0;
    while ck.has(&format!("pt_last.sa{}.v_conv.weight", n_sa + 1))
        || ck.has(&format!("pt_last.sa{}.q_conv.weight", n_sa + 1))
        || ck.has(&format!("pt_last.sa{}.k_conv.weight", n_sa + 1))
    {
        n_sa += 1;
    }
    if n_sa == 0 {
        bail!("missing tensor `pt_last.sa1.q_conv.weight` (no attention block found)");
    }
    let qk_name = |i: usize| {
        let q = format!("pt_last.sa{i}.q_conv.weight");
        if ck.has(&q) {
            q
        } else {
            format!("pt_last.sa{i}.k_conv.weight")
        }
    };
    let c_qk = dim(ck, &qk_name(1), 0)?;
    let has_head = ck.has("head.weight") || ck.has("head.bias");
    let d_out = if has_head {
        dim(ck, "head.weight", 0)?
    } else {
        c_fuse
    };
    let config = ModelConfig {
        precision: opts.precision,
        real_dtype: if opts.precision == Precision::Fp {
            RealDtype::F32
        } else {
            opts.real_dtype
        },
        c_emb: c_emb as u32,
        s1_points: opts.s1_points,
        s1_k: opts.s1_k,
        c1: c1 as u32,
        s2_points: opts.s2_points,
        s2_k: opts.s2_k,
        c2: c2 as u32,
        n_sa: n_sa as u32,
        c_qk: c_qk as u32,
        c_fuse: c_fuse as u32,
        d_out: d_out as u32,
        has_head,
        fuse_slope: opts.fuse_slope,
        act_threshold: opts.attn_threshold.unwrap_or(opts.act_threshold),
    };
    if opts.precision == Precision::Fp && opts.real_dtype != RealDtype::F32 {
        bail!("--precision fp keeps every weight in f32; --real-weights must be f32");
    }
    config.validate().map_err(|e| anyhow::anyhow!("{e}"))?;

    let rd = config.real_dtype;
    let thr = opts.act_threshold;
    let mut layers = Vec::new();
    let real = |kind, l: &Linear| real_layer(kind, 0, l, rd);
    layers.push(real(
        LayerKind::Embed1,
        &read_linear(ck, "conv1.weight", None, Some("bn1"), 3, c_emb)?,
    )?);
    layers.push(real(
        LayerKind::Embed2,
        &read_linear(ck, "conv2.weight", None, Some("bn2"), c_emb, c_emb)?,
    )?);
    for (g, (ci, co), ka, kb) in [
        (0, (c_emb, c1), LayerKind::Local0A, LayerKind::Local0B),
        (1, (c1, c2), LayerKind::Local1A, LayerKind::Local1B),
    ] {
        let p = format!("gather_local_{g}");
        layers.push(real(
            ka,
            &read_linear(
                ck,
                &format!("{p}.conv1.weight"),
                None,
                Some(&format!("{p}.bn1")),
                2 * ci,
                co,
            )?,
        )?);
        layers.push(real(
            kb,
            &read_linear(
                ck,
                &format!("{p}.conv2.weight"),
                None,
                Some(&format!("{p}.bn2")),
                co,
                co,
            )?,
        )?);
    }
    let tf = |kind: LayerKind, block: u8, l: &Linear| match opts.precision {
        Precision::Binary => binary_layer(kind, block, l, thr),
        Precision::Fp => real_layer(kind, block, l, RealDtype::F32),
    };
    layers.push(tf(
        LayerKind::Pt1,
        0,
        &read_linear(
            ck,
            "pt_last.conv1.weight",
            None,
            Some("pt_last.bn1"),
            c2,
            c2,
        )?,
    )?);
    layers.push(tf(
        LayerKind::Pt2,
        0,
        &read_linear(
            ck,
            "pt_last.conv2.weight",
            None,
            Some("pt_last.bn2"),
            c2,
            c2,
        )?,
    )?);
    for i in 1..=n_sa {
        let p = format!("pt_last.sa{i}");
        let (q, k) = (format!("{p}.q_conv.weight"), format!("{p}.k_conv.weight"));
        if ck.has(&q) && ck.has(&k) {
            let qv = ck.get(&q, &[c_qk, c2])?;
            let kv = ck.get(&k, &[c_qk, c2])?;
            if qv != kv {
                bail!("tensor `{k}` differs from `{q}`: the model shares one weight for both");
            }
        }
        let block = (i - 1) as u8;
        layers.push(tf(
            LayerKind::SaQ,
            block,
            &read_linear(ck, &qk_name(i), None, None, c2, c_qk)?,
        )?);
        layers.push(tf(
            LayerKind::SaV,
            block,
            &read_linear(
                ck,
                &format!("{p}.v_conv.weight"),
                Some(&format!("{p}.v_conv.bias")),
                None,
                c2,
                c2,
            )?,
        )?);
        layers.push(tf(
            LayerKind::SaT,
            block,
            &read_linear(
                ck,
                &format!("{p}.trans_conv.weight"),
                Some(&format!("{p}.trans_conv.bias")),
                Some(&format!("{p}.after_norm")),
                c2,
                c2,
            )?,
        )?);
    }
    layers.push(tf(
        LayerKind::Fuse,
        0,
        &read_linear(
            ck,
            "conv_fuse.0.weight",
            None,
            Some("conv_fuse.1"),
            config.z_channels(),
            c_fuse,
        )?,
    )?);
    if has_head {
        layers.push(real(
            LayerKind::Head,
            &read_linear(ck, "head.weight", Some("head.bias"), None, c_fuse, d_out)?,
        )?);
    }
    let blob = write_blob(&config, &mut layers)?;
    Ok(Converted {
        blob,
        config,
        unused: ck.unused(),
    })
}

/// Lays out and serialises a blob (see `docs/FORMAT.md`).
pub fn write_blob(config: &ModelConfig, layers: &mut [LayerData]) -> Result<Vec<u8>> {
    let mut cfg_buf = [0u8; format::MAX_CONFIG_LEN];
    let cfg_bytes = postcard::to_slice(config, &mut cfg_buf)
        .map_err(|e| anyhow::anyhow!("encoding the configuration: {e}"))?;
    let table_off = format::align_up(format::HEADER_LEN + cfg_bytes.len());
    let data_off = format::align_up(table_off + layers.len() * format::RECORD_LEN);
    let mut data = Vec::new();
    let mut place = |bytes: &[u8]| -> Result<(u32, u32)> {
        if bytes.is_empty() {
            return Ok((0, 0));
        }
        let off = data_off + data.len();
        data.extend_from_slice(bytes);
        data.resize(format::align_up(data.len()), 0);
        Ok((u32::try_from(off)?, u32::try_from(bytes.len())?))
    };
    for l in layers.iter_mut() {
        (l.record.weight_off, l.record.weight_len) = place(&l.weight)?;
        (l.record.scale_off, l.record.scale_len) = place(&l.scale)?;
        (l.record.shift_off, l.record.shift_len) = place(&l.shift)?;
    }
    let total = data_off + data.len() + 4;
    let header = format::Header {
        magic: format::MAGIC,
        version: format::VERSION,
        flags: 0,
        total_len: u32::try_from(total)?,
        config_len: cfg_bytes.len() as u32,
        layer_count: layers.len() as u32,
        layer_table_off: table_off as u32,
        data_off: data_off as u32,
        reserved: 0,
    };
    let mut out = Vec::with_capacity(total);
    out.extend_from_slice(bytemuck::bytes_of(&header));
    out.extend_from_slice(cfg_bytes);
    out.resize(table_off, 0);
    for l in layers.iter() {
        out.extend_from_slice(bytemuck::bytes_of(&l.record));
    }
    out.resize(data_off, 0);
    out.extend_from_slice(&data);
    let crc = crc32::crc32(&out);
    out.extend_from_slice(&crc.to_le_bytes());
    Ok(out)
}
