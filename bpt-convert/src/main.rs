//! `bpt-convert`: convert checkpoints to BPT blobs and run them on the host.

use anyhow::{bail, Context, Result};
use bpt_convert::blobfile::{write_atomic, AlignedBytes};
use bpt_convert::checkpoint::Checkpoint;
use bpt_convert::cloud::{self, CloudFormat};
use bpt_convert::convert::{self, Options};
use bpt_convert::outln;
use bpt_convert::reference;
use bpt_core::{Precision, RealDtype};
use bpt_rt::Model;
use clap::{Parser, Subcommand, ValueEnum};
use std::path::{Path, PathBuf};

#[derive(Parser)]
#[command(
    name = "bpt-convert",
    version,
    about = "Binary Point Cloud Transformer: convert checkpoints, compute place descriptors"
)]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Clone, Copy, ValueEnum)]
enum PrecisionArg {
    Binary,
    Fp,
}

#[derive(Clone, Copy, ValueEnum)]
enum RealArg {
    F32,
    F16,
    I8,
}

#[derive(Subcommand)]
enum Cmd {
    /// PointNetVLAD evaluation (recall@N, recall@1%) of a model on a benchmark folder.
    Eval(bpt_convert::eval::EvalArgs),
    /// Loop closure on a sample sequence through PlaceDb, against ground truth; draws a PNG.
    Demo(bpt_convert::demo::DemoArgs),
    /// Convert a safetensors checkpoint (PCT state-dict names) into a model blob.
    Convert {
        /// Input checkpoint (.safetensors).
        input: PathBuf,
        /// Output blob (.bpt).
        #[arg(short, long)]
        output: PathBuf,
        /// binary: BPT (1-bit transformer); fp: every weight in f32 (PCT).
        #[arg(long, value_enum, default_value = "binary")]
        precision: PrecisionArg,
        /// Storage of the real-valued layers (embedding, grouping, head).
        #[arg(long, value_enum, default_value = "f32")]
        real_weights: RealArg,
        /// Stage-1 centroids.
        #[arg(long, default_value_t = 512)]
        s1_points: u32,
        /// Stage-1 neighbours.
        #[arg(long, default_value_t = 32)]
        s1_k: u32,
        /// Stage-2 centroids.
        #[arg(long, default_value_t = 256)]
        s2_points: u32,
        /// Stage-2 neighbours.
        #[arg(long, default_value_t = 32)]
        s2_k: u32,
        /// Negative slope of the activation after conv_fuse (0 = ReLU).
        #[arg(long, default_value_t = 0.2)]
        fuse_slope: f32,
        /// Threshold of the {0,1} binarizer of the binary layers.
        #[arg(long, default_value_t = 0.5)]
        act_threshold: f32,
        /// Threshold of H(A) on the column-normalised attention map
        /// (default: --act-threshold).
        #[arg(long)]
        attn_threshold: Option<f32>,
    },
    /// Memory budget of a blob: flash per layer, arena for N points, work per stage.
    Report {
        /// Model blob.
        model: PathBuf,
        /// Points per cloud.
        #[arg(long, default_value_t = 4096)]
        points: usize,
        /// Print one JSON object.
        #[arg(long)]
        json: bool,
    },
    /// End-to-end latency per descriptor and per stage, single thread.
    Bench {
        /// Model blob.
        model: PathBuf,
        /// Cloud to describe (default: a deterministic synthetic cloud of --points points).
        cloud: Option<PathBuf>,
        /// Points per cloud (with CLOUD: its first N points).
        #[arg(long)]
        points: Option<usize>,
        /// Timed runs.
        #[arg(long, default_value_t = 10)]
        runs: usize,
        /// Untimed warm-up runs.
        #[arg(long, default_value_t = 2)]
        warmup: usize,
        /// Print one JSON object.
        #[arg(long)]
        json: bool,
        /// Read a .bin CLOUD as a KITTI scan.
        #[arg(long)]
        kitti: bool,
        /// Run the compact plan (least memory) instead of the fast plan.
        #[arg(long)]
        compact: bool,
    },
    /// Print the descriptor of each cloud.
    Describe {
        /// Model blob.
        model: PathBuf,
        /// Clouds: .npy, .pcd, PointNetVLAD .bin (float64 xyz), KITTI .bin with --kitti.
        #[arg(required = true)]
        clouds: Vec<PathBuf>,
        /// One JSON object per line: {"cloud": PATH, "descriptor": [...]}.
        #[arg(long)]
        json: bool,
        /// Compute with the float reference instead of the runtime (debugging).
        #[arg(long)]
        reference: bool,
        /// Read .bin files as KITTI velodyne scans (float32 x, y, z, intensity).
        #[arg(long)]
        kitti: bool,
        /// The clouds are raw sensor scans (.bin = KITTI, .pcd, .npy; NaN returns
        /// dropped): build the submap first (default submap options).
        #[arg(long)]
        raw: bool,
        /// Each descriptor the mean over these yaw views (degrees,
        /// comma-separated, e.g. `0,10,-10`; `Model::describe_views`, outside
        /// the model contract). Default: one view, the contract's descriptor.
        #[arg(long, value_delimiter = ',', allow_hyphen_values = true)]
        yaw_views: Option<Vec<f32>>,
    },
    /// Raw LiDAR scan(s) to one PointNetVLAD submap (accumulated with --poses).
    Submap(bpt_convert::submap_cmd::SubmapArgs),
    /// A KITTI odometry sequence in the PointNetVLAD layout (submaps + locations).
    Dataset(bpt_convert::dataset::DatasetArgs),
}

fn main() {
    let cli = match Cli::try_parse() {
        Ok(c) => c,
        Err(e) => {
            let code = if e.use_stderr() { 1 } else { 0 };
            let _ = e.print();
            std::process::exit(code);
        }
    };
    if let Err(e) = run(cli) {
        if bpt_convert::is_broken_pipe(&e) {
            // the reader of our stdout has gone (`| head`): not an error
            std::process::exit(0);
        }
        let msg: Vec<String> = e.chain().map(|c| c.to_string()).collect();
        eprintln!("error: {}", msg.join(": "));
        std::process::exit(1);
    }
}

fn run(cli: Cli) -> Result<()> {
    match cli.cmd {
        Cmd::Eval(args) => bpt_convert::eval::run(&args),
        Cmd::Demo(args) => bpt_convert::demo::run(&args),
        Cmd::Convert {
            input,
            output,
            precision,
            real_weights,
            s1_points,
            s1_k,
            s2_points,
            s2_k,
            fuse_slope,
            act_threshold,
            attn_threshold,
        } => {
            let opts = Options {
                precision: match precision {
                    PrecisionArg::Binary => Precision::Binary,
                    PrecisionArg::Fp => Precision::Fp,
                },
                real_dtype: match real_weights {
                    RealArg::F32 => RealDtype::F32,
                    RealArg::F16 => RealDtype::F16,
                    RealArg::I8 => RealDtype::I8,
                },
                s1_points,
                s1_k,
                s2_points,
                s2_k,
                fuse_slope,
                act_threshold,
                attn_threshold,
            };
            cmd_convert(&input, &output, &opts)
        }
        Cmd::Bench {
            model,
            cloud,
            points,
            runs,
            warmup,
            json,
            kitti,
            compact,
        } => {
            let bytes = load_model(&model)?;
            let m = Model::from_bytes(bytes.bytes()).map_err(|e| anyhow::anyhow!("{e}"))?;
            let pts = match (&cloud, points) {
                (Some(c), n) => {
                    let mut p = read_cloud(c, kitti)?;
                    if let Some(n) = n {
                        if n > p.len() {
                            bail!(
                                "--points {n} exceeds the {} points of {}",
                                p.len(),
                                c.display()
                            );
                        }
                        p.truncate(n);
                    }
                    p
                }
                (None, n) => bpt_convert::bench::synthetic_cloud(n.unwrap_or(4096)),
            };
            let r = bpt_convert::bench::bench(&m, &pts, runs, warmup, !compact)?;
            if json {
                outln!("{r}");
            } else {
                bpt_convert::bench::print_text(&r)?;
            }
            Ok(())
        }
        Cmd::Report {
            model,
            points,
            json,
        } => {
            let bytes = load_model(&model)?;
            let m = Model::from_bytes(bytes.bytes()).map_err(|e| anyhow::anyhow!("{e}"))?;
            if points < m.config().s1_points as usize {
                bail!(
                    "--points {points} is below the model's s1_points ({})",
                    m.config().s1_points
                );
            }
            let r = bpt_convert::report::report(&m, points);
            if json {
                outln!("{r}");
            } else {
                bpt_convert::report::print_text(&r)?;
            }
            Ok(())
        }
        Cmd::Describe {
            model,
            clouds,
            json,
            reference,
            kitti,
            raw,
            yaw_views,
        } => cmd_describe(
            &model,
            &clouds,
            json,
            reference,
            kitti,
            raw,
            yaw_views.as_deref(),
        ),
        Cmd::Submap(a) => bpt_convert::submap_cmd::run(&a),
        Cmd::Dataset(a) => bpt_convert::dataset::run(&a),
    }
}

fn cmd_convert(input: &Path, output: &Path, opts: &Options) -> Result<()> {
    let ck = Checkpoint::load(input)?;
    let out =
        convert::convert(&ck, opts).with_context(|| format!("converting {}", input.display()))?;
    if !out.unused.is_empty() {
        eprintln!(
            "warning: {} tensor(s) not used by the model: {}",
            out.unused.len(),
            out.unused.join(", ")
        );
    }
    // Check what we wrote loads, before it replaces anything.
    Model::from_bytes(AlignedBytes::new(&out.blob).bytes())
        .map_err(|e| anyhow::anyhow!("internal error: written blob does not load: {e}"))?;
    write_atomic(output, &out.blob)?;
    let c = &out.config;
    eprintln!(
        "wrote {} ({} bytes): {:?}, c_emb {}, c1 {}, c2 {}, n_sa {}, c_qk {}, c_fuse {}, d_out {}{}",
        output.display(),
        out.blob.len(),
        c.precision,
        c.c_emb,
        c.c1,
        c.c2,
        c.n_sa,
        c.c_qk,
        c.c_fuse,
        c.d_out,
        if c.has_head { " (head)" } else { "" }
    );
    Ok(())
}

/// Reads a cloud with the CLI's format rules.
fn read_cloud(path: &Path, kitti: bool) -> Result<Vec<[f32; 3]>> {
    let is_bin = path
        .extension()
        .is_some_and(|e| e.eq_ignore_ascii_case("bin"));
    let format = if kitti && is_bin {
        CloudFormat::KittiBin
    } else {
        CloudFormat::Auto
    };
    cloud::read_cloud(path, format).with_context(|| format!("reading cloud {}", path.display()))
}

fn load_model(path: &Path) -> Result<AlignedBytes> {
    let bytes = AlignedBytes::read(path)?;
    Model::from_bytes(bytes.bytes()).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
    Ok(bytes)
}

fn cmd_describe(
    model_path: &Path,
    clouds: &[PathBuf],
    json: bool,
    use_reference: bool,
    kitti: bool,
    raw: bool,
    yaw_views_deg: Option<&[f32]>,
) -> Result<()> {
    if use_reference && yaw_views_deg.is_some() {
        bail!("--yaw-views runs on the runtime only, not with --reference");
    }
    let views = bpt_convert::views::Views::from_degrees(yaw_views_deg);
    let bytes = load_model(model_path)?;
    let model = Model::from_bytes(bytes.bytes()).map_err(|e| anyhow::anyhow!("{e}"))?;
    let mut arena = Vec::new();
    let mut desc = vec![0f32; model.d_out()];
    for path in clouds {
        let points = if raw {
            let scan = bpt_convert::accumulate::read_scan(path, Default::default())?;
            let n = (model.config().s1_points as usize).max(4096);
            bpt_convert::accumulate::raw_to_submap_n(&scan, n)
                .with_context(|| format!("submap of {}", path.display()))?
        } else {
            read_cloud(path, kitti)?
        };
        if use_reference {
            // The reference has no arena; run the runtime's input checks first.
            let need = model.config().s1_points as usize;
            if points.len() < need {
                bail!(
                    "{}: cloud has {} points, the model needs at least {need}",
                    path.display(),
                    points.len()
                );
            }
            desc = reference::describe(model.blob(), &points);
        } else {
            // The fast plan (same result) while its tables stay modest.
            let n = points.len();
            let fast = views.arena_bytes_fast(&model, n);
            let need = if fast <= 256 << 20 {
                fast
            } else {
                views.arena_bytes(&model, n)
            };
            if arena.len() < need {
                arena.resize(need, 0);
            }
            views
                .describe(&model, &points, &mut arena, &mut desc)
                .map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
        }
        if json {
            let mut line =
                serde_json::json!({ "cloud": path.to_string_lossy(), "descriptor": desc });
            if let Some(v) = yaw_views_deg {
                line["yaw_views_deg"] = serde_json::json!(v);
            }
            outln!("{line}");
        } else {
            let vals: Vec<String> = desc.iter().map(|v| format!("{v:.6}")).collect();
            outln!("{}: {}", path.display(), vals.join(" "));
        }
    }
    Ok(())
}
