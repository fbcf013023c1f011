//! `bpt-convert eval`: the PointNetVLAD place-recognition protocol, computed
//! through the Rust runtime.
//!
//! # Protocol (PointNetVLAD `evaluate.py`)
//!
//! Every test run is a database; the queries come from every other run. For
//! an ordered pair (database run `m`, query run `n != m`), a query's
//! positives are the database entries of run `m` within 25 m (northing /
//! easting, inclusive, as `KDTree.query_radius`); queries without any
//! positive are skipped. Database entries are ranked by the L2 distance
//! between descriptors (ties: the lower database index first). For the pair,
//! recall@N (N = 1..25) is the share of the evaluated queries with a
//! positive among the first N, and recall@1% the share with a positive
//! among the first `max(1, round(|db| / 100))` ([`one_percent_count`]). Both are averaged over the
//! pairs, in percent. Pairs with no evaluated query are left out of the
//! average (PointNetVLAD would divide by zero).
//!
//! # Layouts
//!
//! * **bpt benchmark** (`DIR/benchmark.json` from `models/benchmark.py`):
//!   the test runs and their test submaps come from the json
//!   (`test_runs`, `runs[].test_timestamps`); the database of a run is its
//!   test submaps (the benchmark's protocol, `pnv_dataset.evaluate_recall`).
//! * **PointNetVLAD csv** (Oxford RobotCar / in-house benchmark folders,
//!   e.g. `benchmark_datasets/oxford`): every sub-folder holding
//!   `pointcloud_locations_20m.csv` (+ `pointcloud_20m/`) or, for the
//!   in-house sets, `pointcloud_centroids_25.csv` (+ `pointcloud_25m_25/`)
//!   is a run. PointNetVLAD's evaluation pickles are replaced by the rule of
//!   its `generating_queries/generate_test_sets.py`: a submap is a query
//!   when its (northing, easting) lies strictly inside one of the square
//!   test regions (`|northing - N_c| < w` and `|easting - E_c| < w`,
//!   `w = 150 m`); the database is the whole run. See `docs/EVAL.md`.

use crate::baseline::{self, ScanContext};
use crate::cloud::{self, CloudFormat};
use crate::views::Views;
use anyhow::{anyhow, bail, Context, Result};
use bpt_rt::Model;
use clap::{Args, ValueEnum};
use serde_json::json;
use std::collections::HashSet;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

/// Number of ranks of the recall@N curve.
pub const N_TOP: usize = 25;

/// PointNetVLAD's Oxford test-region centres (northing, easting), from
/// `generating_queries/generate_test_sets.py` (`p1..p4`).
pub const OXFORD_REGIONS: [[f64; 2]; 4] = [
    [5735712.768124, 620084.402381],
    [5735611.299219, 620540.270327],
    [5735237.358209, 620543.094379],
    [5734749.303802, 619932.693364],
];
/// PointNetVLAD's in-house University Sector test-region centres (`p5..p7`).
pub const UNIVERSITY_REGIONS: [[f64; 2]; 3] = [
    [363621.292362, 142864.19756],
    [364788.795462, 143125.746609],
    [363597.507711, 144011.414174],
];
/// PointNetVLAD's in-house Residential Area test-region centres (`p8..p10`).
pub const RESIDENTIAL_REGIONS: [[f64; 2]; 3] = [
    [360895.486453, 144999.915143],
    [362357.024536, 144894.825301],
    [361368.907155, 145209.663042],
];
/// Indices, into the sorted run folders of `oxford/`, of PointNetVLAD's 23
/// Oxford test runs (`generate_test_sets.py`).
pub const OXFORD_TEST_RUN_INDICES: [usize; 23] = [
    5, 6, 7, 9, 10, 11, 12, 13, 14, 15, 16, 17, 18, 19, 22, 24, 31, 32, 33, 38, 39, 43, 44,
];

/// Which handcrafted baseline to evaluate next to the network.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum BaselineKind {
    /// Scan Context (Kim & Kim 2018), 20 rings x 60 sectors, shift-invariant distance.
    ScanContext,
    /// M2DP (He et al. 2016), 192-d, L2.
    M2dp,
    /// No baseline.
    None,
}

impl BaselineKind {
    /// Name used in the output.
    pub fn name(self) -> &'static str {
        match self {
            BaselineKind::ScanContext => "scan-context",
            BaselineKind::M2dp => "m2dp",
            BaselineKind::None => "none",
        }
    }
}

/// Which submaps of a run form its database.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum DbMode {
    /// The run's test submaps only (the bpt benchmark's protocol).
    Test,
    /// Every submap of the run (PointNetVLAD's `generate_test_sets.py`).
    All,
}

/// Arguments of `bpt-convert eval`.
#[derive(Args, Debug, Clone)]
pub struct EvalArgs {
    /// Model blob (.bpt).
    pub model: PathBuf,
    /// Dataset folder: a bpt benchmark (with benchmark.json) or a folder of
    /// PointNetVLAD runs (e.g. benchmark_datasets/oxford).
    #[arg(long)]
    pub dataset: PathBuf,
    /// Print one JSON object instead of the text summary.
    #[arg(long)]
    pub json: bool,
    /// Draw the recall@N curves (BPT and baseline) into this PNG.
    #[arg(long)]
    pub plot: Option<PathBuf>,
    /// Handcrafted baseline evaluated on the same data.
    #[arg(long, value_enum, default_value = "scan-context")]
    pub baseline: BaselineKind,
    /// Worker threads for describing and ranking (0 = all cores).
    #[arg(long, default_value_t = 1)]
    pub threads: usize,
    /// PointNetVLAD csv layout: the test rule. `oxford`, `university`,
    /// `residential` (PointNetVLAD's region centres), `business` (every
    /// submap is a query), or centres "N,E;N,E;..." (northing,easting).
    /// Default: oxford for pointcloud_locations_20m.csv runs.
    #[arg(long)]
    pub test_region: Option<String>,
    /// Half-width of the square test regions, metres (PointNetVLAD: 150).
    #[arg(long, default_value_t = 150.0)]
    pub region_width: f64,
    /// Runs to use: comma-separated folder names, `all`, or `pnv` for
    /// PointNetVLAD's test runs of the chosen --test-region set (Oxford:
    /// sorted folder indices 5,6,7,9,...; in-house: its index ranges).
    /// Default: the json's test runs, or every run folder.
    #[arg(long)]
    pub runs: Option<String>,
    /// Database of a run: its test submaps or all its submaps.
    /// Default: test for a bpt benchmark, all for a PointNetVLAD folder.
    #[arg(long, value_enum)]
    pub database: Option<DbMode>,
    /// Positive radius, metres.
    #[arg(long, default_value_t = 25.0)]
    pub positive_radius: f64,
    /// Scan Context: re-rank only the this many nearest by ring key with
    /// the full distance, the rest in ring-key order (the authors' code
    /// uses 10; 0 = rank the whole database by the full distance).
    #[arg(long, default_value_t = 10)]
    pub sc_candidates: usize,
    /// Scan Context: minimise over all 60 column shifts (the paper's eq. 6
    /// literally) instead of +-3 sectors around the shift estimated from the
    /// sector keys (the authors' code).
    #[arg(long)]
    pub sc_all_shifts: bool,
    /// Describe every submap as the mean of its descriptors turned by these
    /// yaw angles (degrees, comma-separated, e.g. `0,10,-10`;
    /// `Model::describe_views`, outside the model contract). Default: one
    /// view, the contract's descriptor.
    #[arg(long, value_delimiter = ',', allow_hyphen_values = true)]
    pub yaw_views: Option<Vec<f32>>,
}

/// One submap of a run.
#[derive(Clone, Debug)]
pub struct Submap {
    /// The cloud file.
    pub path: PathBuf,
    /// Timestamp (the file stem).
    pub timestamp: String,
    /// Northing, metres.
    pub northing: f64,
    /// Easting, metres.
    pub easting: f64,
}

/// One run of the evaluation.
#[derive(Clone, Debug)]
pub struct EvalRun {
    /// Run (folder) name.
    pub name: String,
    /// Database entries, in csv order.
    pub database: Vec<Submap>,
    /// Indices into `database` of the query submaps.
    pub queries: Vec<usize>,
}

/// A dataset ready for the protocol.
#[derive(Clone, Debug)]
pub struct Dataset {
    /// `bpt-benchmark` or `pointnetvlad-csv`.
    pub layout: &'static str,
    /// The runs, each a database and a query set.
    pub runs: Vec<EvalRun>,
    /// How the database was formed.
    pub database: DbMode,
    /// Human-readable test rule.
    pub rule: String,
}

/// Positions of one run for [`evaluate`]: database and query entries
/// (northing, easting).
#[derive(Clone, Debug, Default)]
pub struct RunPositions {
    /// Database positions.
    pub db: Vec<[f64; 2]>,
    /// Query positions.
    pub queries: Vec<[f64; 2]>,
}

/// Protocol result.
#[derive(Clone, Debug, PartialEq)]
pub struct Recall {
    /// Recall@N for N = 1..=25, percent, averaged over pairs.
    pub recall_at_n: Vec<f64>,
    /// Recall@1 %, percent, averaged over pairs.
    pub recall_at_1pct: f64,
    /// Mean over pairs of the candidate count used for recall@1 %.
    pub one_percent_n: f64,
    /// Pairs that entered the average.
    pub n_pairs: usize,
    /// Pairs left out because no query had a positive.
    pub n_pairs_empty: usize,
    /// Evaluated queries, summed over pairs.
    pub n_queries: usize,
    /// Queries skipped for want of a positive, summed over pairs.
    pub n_queries_skipped: usize,
    /// Mean number of positives of an evaluated query.
    pub mean_positives: f64,
}

impl Recall {
    /// Recall@1, percent.
    pub fn at_1(&self) -> f64 {
        self.recall_at_n.first().copied().unwrap_or(f64::NAN)
    }

    /// JSON object of the figures.
    pub fn to_json(&self) -> serde_json::Value {
        let r = |v: f64| (v * 1000.0).round() / 1000.0;
        json!({
            "recall_at_1": r(self.at_1()),
            "recall_at_5": r(self.recall_at_n.get(4).copied().unwrap_or(f64::NAN)),
            "recall_at_10": r(self.recall_at_n.get(9).copied().unwrap_or(f64::NAN)),
            "recall_at_1pct": r(self.recall_at_1pct),
            "recall_at_n": self.recall_at_n.iter().map(|&v| r(v)).collect::<Vec<_>>(),
            "one_percent_n": r(self.one_percent_n),
            "n_pairs": self.n_pairs,
            "n_pairs_empty": self.n_pairs_empty,
            "n_queries": self.n_queries,
            "n_queries_skipped": self.n_queries_skipped,
            "mean_positives": r(self.mean_positives),
        })
    }
}

/// Number of workers for `threads` (0 = available parallelism).
pub fn worker_count(threads: usize) -> usize {
    if threads == 0 {
        std::thread::available_parallelism().map_or(1, |n| n.get())
    } else {
        threads
    }
}

/// The PointNetVLAD protocol over `runs`, with any distance:
/// `dist(qr, q, dr, d)` is the distance between query `q` of run `qr` and
/// database entry `d` of run `dr` (smaller = more similar). Runs `threads`
/// workers (0 = all cores).
pub fn evaluate<F>(runs: &[RunPositions], dist: F, radius: f64, threads: usize) -> Recall
where
    F: Fn(usize, usize, usize, usize) -> f32 + Sync,
{
    evaluate_ranked(
        runs,
        |qr, q, dr| {
            let n = runs[dr].db.len();
            let d: Vec<f32> = (0..n).map(|i| dist(qr, q, dr, i)).collect();
            rank_by(&d, n)
        },
        radius,
        threads,
    )
}

/// Candidates counted for recall@1 % with a database of `n` entries:
/// `max(1, round(n / 100))` with Python 3's `round` (ties to even), as
/// `int(round(len(database_output) / 100.0))` in PointNetVLAD's evaluation.
pub fn one_percent_count(n: usize) -> usize {
    ((n as f64 / 100.0).round_ties_even() as usize).max(1)
}

/// Indices `0..d.len()` sorted by `d` ascending (ties: lower index), the
/// first `k` of them.
pub fn rank_by(d: &[f32], k: usize) -> Vec<usize> {
    let mut idx: Vec<usize> = (0..d.len()).collect();
    idx.sort_by(|&a, &b| d[a].total_cmp(&d[b]).then(a.cmp(&b)));
    idx.truncate(k);
    idx
}

/// The protocol with a ranking function: `rank(qr, q, dr)` returns database
/// indices of run `dr`, best first, at least `max(25, 1 %)` of them (or the
/// whole database).
pub fn evaluate_ranked<F>(runs: &[RunPositions], rank: F, radius: f64, threads: usize) -> Recall
where
    F: Fn(usize, usize, usize) -> Vec<usize> + Sync,
{
    let r2 = radius * radius;
    // Jobs: (pair index, query index); pairs: (db run m, query run n).
    let mut pairs = Vec::new();
    for m in 0..runs.len() {
        for n in 0..runs.len() {
            if m != n && !runs[m].db.is_empty() {
                pairs.push((m, n));
            }
        }
    }
    struct Job {
        pair: usize,
        q: usize,
        positives: Vec<usize>,
    }
    let mut jobs = Vec::new();
    let mut skipped = vec![0usize; pairs.len()];
    for (pi, &(m, n)) in pairs.iter().enumerate() {
        for (qi, qp) in runs[n].queries.iter().enumerate() {
            let positives: Vec<usize> = runs[m]
                .db
                .iter()
                .enumerate()
                .filter(|(_, p)| (p[0] - qp[0]).powi(2) + (p[1] - qp[1]).powi(2) <= r2)
                .map(|(i, _)| i)
                .collect();
            if positives.is_empty() {
                skipped[pi] += 1;
            } else {
                jobs.push(Job {
                    pair: pi,
                    q: qi,
                    positives,
                });
            }
        }
    }
    let one_pct: Vec<usize> = pairs
        .iter()
        .map(|&(m, _)| one_percent_count(runs[m].db.len()))
        .collect();
    // Per job: the rank of the first positive (None if beyond the list).
    let first_hit = |job: &Job| -> Option<usize> {
        let (m, n) = pairs[job.pair];
        let order = rank(n, job.q, m);
        let pos: HashSet<usize> = job.positives.iter().copied().collect();
        order.iter().position(|i| pos.contains(i))
    };
    let workers = worker_count(threads).max(1).min(jobs.len().max(1));
    let hits: Vec<Option<usize>> = if workers <= 1 {
        jobs.iter().map(first_hit).collect()
    } else {
        let chunk = jobs.len().div_ceil(workers);
        std::thread::scope(|s| {
            let handles: Vec<_> = jobs
                .chunks(chunk)
                .map(|c| s.spawn(|| c.iter().map(first_hit).collect::<Vec<_>>()))
                .collect();
            handles
                .into_iter()
                .flat_map(|h| h.join().expect("ranking worker panicked"))
                .collect()
        })
    };
    let mut counts = vec![vec![0usize; N_TOP]; pairs.len()];
    let mut pct_hits = vec![0usize; pairs.len()];
    let mut evaluated = vec![0usize; pairs.len()];
    let mut n_pos_sum = 0usize;
    for (job, hit) in jobs.iter().zip(&hits) {
        evaluated[job.pair] += 1;
        n_pos_sum += job.positives.len();
        if let Some(h) = *hit {
            if h < N_TOP {
                counts[job.pair][h] += 1;
            }
            if h < one_pct[job.pair] {
                pct_hits[job.pair] += 1;
            }
        }
    }
    let mut curve = [0f64; N_TOP];
    let mut pct = 0f64;
    let mut pct_n = 0f64;
    let mut n_pairs = 0usize;
    for pi in 0..pairs.len() {
        if evaluated[pi] == 0 {
            continue;
        }
        n_pairs += 1;
        let e = evaluated[pi] as f64;
        let mut acc = 0usize;
        for (k, c) in counts[pi].iter().enumerate() {
            acc += c;
            curve[k] += acc as f64 / e * 100.0;
        }
        pct += pct_hits[pi] as f64 / e * 100.0;
        pct_n += one_pct[pi] as f64;
    }
    let np = n_pairs.max(1) as f64;
    Recall {
        recall_at_n: curve
            .iter()
            .map(|v| if n_pairs == 0 { f64::NAN } else { v / np })
            .collect(),
        recall_at_1pct: if n_pairs == 0 { f64::NAN } else { pct / np },
        one_percent_n: if n_pairs == 0 { f64::NAN } else { pct_n / np },
        n_pairs,
        n_pairs_empty: pairs.len() - n_pairs,
        n_queries: jobs.len(),
        n_queries_skipped: skipped.iter().sum(),
        mean_positives: if jobs.is_empty() {
            f64::NAN
        } else {
            n_pos_sum as f64 / jobs.len() as f64
        },
    }
}

/// [`evaluate`] with L2 between descriptors: `db[r][i]` and `q[r][i]` are the
/// descriptors of run `r`'s database and query entries.
pub fn evaluate_descriptors(
    runs: &[RunPositions],
    db: &[Vec<Vec<f32>>],
    q: &[Vec<Vec<f32>>],
    radius: f64,
    threads: usize,
) -> Recall {
    evaluate(
        runs,
        |qr, qi, dr, di| l2_sq(&q[qr][qi], &db[dr][di]),
        radius,
        threads,
    )
}

/// Squared L2 distance.
pub fn l2_sq(a: &[f32], b: &[f32]) -> f32 {
    a.iter().zip(b).map(|(x, y)| (x - y) * (x - y)).sum()
}

// ---------------------------------------------------------------------------
// Layout

const BPT_JSON: &str = "benchmark.json";
const CSV_LAYOUTS: [(&str, &str); 2] = [
    ("pointcloud_locations_20m.csv", "pointcloud_20m"),
    ("pointcloud_centroids_25.csv", "pointcloud_25m_25"),
];

/// Options of [`load_dataset`] (the layout part of [`EvalArgs`]).
#[derive(Clone, Debug, Default)]
pub struct LayoutOptions {
    /// `--test-region`.
    pub test_region: Option<String>,
    /// `--region-width`.
    pub region_width: f64,
    /// `--runs`.
    pub runs: Option<String>,
    /// `--database`.
    pub database: Option<DbMode>,
}

fn read_csv(path: &Path) -> Result<Vec<(String, f64, f64)>> {
    let t = crate::csv::Table::read(path)?;
    let (ct, cn, ce) = (t.col("timestamp")?, t.col("northing")?, t.col("easting")?);
    t.rows()
        .map(|r| Ok((r.str(ct)?.to_string(), r.num(cn)?, r.num(ce)?)))
        .collect()
}

/// Reads a dataset folder (see the module documentation).
pub fn load_dataset(dir: &Path, opts: &LayoutOptions) -> Result<Dataset> {
    if !dir.is_dir() {
        bail!("dataset {} is not a folder", dir.display());
    }
    if dir.join(BPT_JSON).is_file() && opts.test_region.is_none() {
        load_bpt(dir, opts)
    } else {
        load_pnv(dir, opts)
    }
}

fn load_bpt(dir: &Path, opts: &LayoutOptions) -> Result<Dataset> {
    let jp = dir.join(BPT_JSON);
    let meta: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(&jp).with_context(|| format!("cannot read {}", jp.display()))?,
    )
    .with_context(|| format!("{}: not JSON", jp.display()))?;
    let layout = &meta["layout"];
    let csv_name = layout["locations_csv"]
        .as_str()
        .unwrap_or("pointcloud_locations_20m.csv");
    let sub_dir = layout["submap_dir"].as_str().unwrap_or("pointcloud_20m");
    let runs_meta = meta["runs"]
        .as_array()
        .ok_or_else(|| anyhow!("{}: no 'runs' list", jp.display()))?;
    let mut names: Vec<String> = match meta["test_runs"].as_array() {
        Some(a) => a
            .iter()
            .filter_map(|v| v.as_str().map(String::from))
            .collect(),
        None => runs_meta
            .iter()
            .filter(|r| r["test"].as_bool().unwrap_or(true))
            .filter_map(|r| r["name"].as_str().map(String::from))
            .collect(),
    };
    if let Some(sel) = opts.runs.as_deref() {
        if sel != "all" && sel != "pnv" {
            let want: Vec<&str> = sel.split(',').map(str::trim).collect();
            for w in &want {
                if !names.iter().any(|n| n == w) {
                    bail!("--runs: '{w}' is not a test run of {}", jp.display());
                }
            }
            names.retain(|n| want.contains(&n.as_str()));
        }
    }
    let mode = opts.database.unwrap_or(DbMode::Test);
    let mut runs = Vec::new();
    for name in &names {
        let rm = runs_meta
            .iter()
            .find(|r| r["name"].as_str() == Some(name))
            .ok_or_else(|| anyhow!("{}: test run {name} is not in 'runs'", jp.display()))?;
        let test: HashSet<String> = rm["test_timestamps"]
            .as_array()
            .ok_or_else(|| anyhow!("{}: run {name} has no test_timestamps", jp.display()))?
            .iter()
            .map(|v| match v {
                serde_json::Value::String(s) => s.clone(),
                other => other.to_string(),
            })
            .collect();
        let rows = read_csv(&dir.join(name).join(csv_name))?;
        let mut database = Vec::new();
        let mut queries = Vec::new();
        for (ts, n, e) in rows {
            let is_test = test.contains(&ts);
            if mode == DbMode::Test && !is_test {
                continue;
            }
            if is_test {
                queries.push(database.len());
            }
            database.push(Submap {
                path: dir.join(name).join(sub_dir).join(format!("{ts}.bin")),
                timestamp: ts,
                northing: n,
                easting: e,
            });
        }
        runs.push(EvalRun {
            name: name.clone(),
            database,
            queries,
        });
    }
    let rule = format!(
        "bpt benchmark: test submaps listed in {BPT_JSON} (centres inside split.test_regions)"
    );
    Ok(Dataset {
        layout: "bpt-benchmark",
        runs,
        database: mode,
        rule,
    })
}

/// A resolved test rule of the csv layout.
#[derive(Clone, Debug)]
pub struct TestRule {
    /// Region centres (northing, easting); empty with `all`.
    pub centres: Vec<[f64; 2]>,
    /// Every submap is a query (PointNetVLAD's business district).
    pub all: bool,
    /// Half-width of the squares.
    pub width: f64,
    /// Name of the preset, if any.
    pub preset: Option<&'static str>,
}

impl TestRule {
    /// PointNetVLAD's `check_in_test_set`: strictly inside one of the squares.
    pub fn contains(&self, northing: f64, easting: f64) -> bool {
        self.all
            || self.centres.iter().any(|c| {
                c[0] - self.width < northing
                    && northing < c[0] + self.width
                    && c[1] - self.width < easting
                    && easting < c[1] + self.width
            })
    }

    /// Parses `--test-region` (see [`EvalArgs::test_region`]).
    pub fn parse(spec: &str, width: f64) -> Result<TestRule> {
        let preset = |name: &'static str, c: &[[f64; 2]]| TestRule {
            centres: c.to_vec(),
            all: false,
            width,
            preset: Some(name),
        };
        Ok(match spec.trim().to_ascii_lowercase().as_str() {
            "oxford" => preset("oxford", &OXFORD_REGIONS),
            "university" => preset("university", &UNIVERSITY_REGIONS),
            "residential" => preset("residential", &RESIDENTIAL_REGIONS),
            "business" | "all" => TestRule {
                centres: Vec::new(),
                all: true,
                width,
                preset: Some("business"),
            },
            _ => {
                let mut centres = Vec::new();
                for part in spec.split(';').filter(|p| !p.trim().is_empty()) {
                    let v: Vec<f64> = part
                        .split(',')
                        .map(|s| s.trim().parse::<f64>())
                        .collect::<Result<_, _>>()
                        .with_context(|| format!("--test-region: bad centre '{part}'"))?;
                    if v.len() != 2 {
                        bail!("--test-region: centre '{part}' is not 'northing,easting'");
                    }
                    centres.push([v[0], v[1]]);
                }
                if centres.is_empty() {
                    bail!(
                        "--test-region: expected oxford, university, residential, business or \
                         'N,E;N,E;...'"
                    );
                }
                TestRule {
                    centres,
                    all: false,
                    width,
                    preset: None,
                }
            }
        })
    }

    /// PointNetVLAD's test-run indices into the sorted run folders.
    fn pnv_run_indices(&self) -> Option<Vec<usize>> {
        match self.preset? {
            "oxford" => Some(OXFORD_TEST_RUN_INDICES.to_vec()),
            "university" => Some((10..15).collect()),
            "residential" => Some((5..10).collect()),
            "business" => Some((1..5).collect()),
            _ => None,
        }
    }
}

fn load_pnv(dir: &Path, opts: &LayoutOptions) -> Result<Dataset> {
    // Sorted folder entries, as `sorted(os.listdir(...))` in PointNetVLAD.
    let mut entries: Vec<String> = std::fs::read_dir(dir)
        .with_context(|| format!("cannot list {}", dir.display()))?
        .filter_map(|e| e.ok())
        .filter(|e| e.path().is_dir())
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .collect();
    entries.sort();
    let layout_of = |name: &str| {
        CSV_LAYOUTS
            .iter()
            .find(|(csv, _)| dir.join(name).join(csv).is_file())
            .copied()
    };
    let run_dirs: Vec<&String> = entries.iter().filter(|n| layout_of(n).is_some()).collect();
    if run_dirs.is_empty() {
        bail!(
            "{}: neither benchmark.json nor run folders with {} or {}",
            dir.display(),
            CSV_LAYOUTS[0].0,
            CSV_LAYOUTS[1].0
        );
    }
    let spec = match &opts.test_region {
        Some(s) => s.clone(),
        None => {
            if layout_of(run_dirs[0]).map(|l| l.0) == Some(CSV_LAYOUTS[0].0) {
                "oxford".to_string()
            } else {
                bail!(
                    "{}: in-house layout: choose --test-region university, residential, business \
                     or N,E;N,E",
                    dir.display()
                )
            }
        }
    };
    let rule = TestRule::parse(&spec, opts.region_width)?;
    let names: Vec<String> = match opts.runs.as_deref() {
        None | Some("all") => run_dirs.iter().map(|s| s.to_string()).collect(),
        Some("pnv") => {
            let idx = rule
                .pnv_run_indices()
                .ok_or_else(|| anyhow!("--runs pnv needs a preset --test-region"))?;
            let max = *idx.iter().max().unwrap_or(&0);
            if max >= entries.len() {
                bail!(
                    "--runs pnv: PointNetVLAD's {} test runs are the sorted folder indices {:?}, \
                     but {} has only {} folders",
                    rule.preset.unwrap_or("?"),
                    idx,
                    dir.display(),
                    entries.len()
                );
            }
            idx.iter().map(|&i| entries[i].clone()).collect()
        }
        Some(list) => list.split(',').map(|s| s.trim().to_string()).collect(),
    };
    let mode = opts.database.unwrap_or(DbMode::All);
    let mut runs = Vec::new();
    for name in &names {
        let (csv, sub) = layout_of(name).ok_or_else(|| {
            anyhow!(
                "run {name}: {} has no {} or {}",
                dir.join(name).display(),
                CSV_LAYOUTS[0].0,
                CSV_LAYOUTS[1].0
            )
        })?;
        let rows = read_csv(&dir.join(name).join(csv))?;
        let mut database = Vec::new();
        let mut queries = Vec::new();
        for (ts, n, e) in rows {
            let is_test = rule.contains(n, e);
            if mode == DbMode::Test && !is_test {
                continue;
            }
            if is_test {
                queries.push(database.len());
            }
            database.push(Submap {
                path: dir.join(name).join(sub).join(format!("{ts}.bin")),
                timestamp: ts,
                northing: n,
                easting: e,
            });
        }
        runs.push(EvalRun {
            name: name.clone(),
            database,
            queries,
        });
    }
    let desc = if rule.all {
        "every submap is a query".to_string()
    } else {
        format!(
            "query if strictly inside a {}x{} m square around {} centre(s){}",
            2.0 * rule.width,
            2.0 * rule.width,
            rule.centres.len(),
            rule.preset.map(|p| format!(" ({p})")).unwrap_or_default()
        )
    };
    Ok(Dataset {
        layout: "pointnetvlad-csv",
        runs,
        database: mode,
        rule: desc,
    })
}

// ---------------------------------------------------------------------------
// Describing

/// Descriptors of every database entry of every run.
pub struct Described {
    /// `bpt[r][i]`: BPT descriptor of database entry `i` of run `r`.
    pub bpt: Vec<Vec<Vec<f32>>>,
    /// Baseline descriptors (same indexing), if any.
    pub baseline: Option<BaselineDescs>,
    /// Summed time inside `Model::describe`.
    pub bpt_time: Duration,
    /// Summed baseline time.
    pub baseline_time: Duration,
    /// Wall time of the whole pass (reading included).
    pub wall: Duration,
    /// Number of submaps described.
    pub count: usize,
    /// Points per submap (first submap).
    pub points: usize,
    /// Arena bytes per worker.
    pub arena_bytes: usize,
}

/// Baseline descriptors.
pub enum BaselineDescs {
    /// Scan Context per entry.
    ScanContext(Vec<Vec<ScanContext>>),
    /// M2DP per entry.
    M2dp(Vec<Vec<Vec<f32>>>),
}

enum BaseOne {
    Sc(ScanContext),
    M2(Vec<f32>),
    None,
}

/// Describes every database entry of `ds` with `model` (and the baseline),
/// `threads` workers (0 = all cores), one arena per worker.
pub fn describe_dataset(
    model: &Model<'_>,
    ds: &Dataset,
    baseline: BaselineKind,
    threads: usize,
    progress: bool,
) -> Result<Described> {
    describe_dataset_views(model, ds, baseline, threads, progress, &Views::default())
}

/// [`describe_dataset`] over `views` (each descriptor the mean over yaw
/// views, `Model::describe_views`, unless it is the default one view).
pub fn describe_dataset_views(
    model: &Model<'_>,
    ds: &Dataset,
    baseline: BaselineKind,
    threads: usize,
    progress: bool,
    views: &Views,
) -> Result<Described> {
    let jobs: Vec<(usize, usize)> = ds
        .runs
        .iter()
        .enumerate()
        .flat_map(|(r, run)| (0..run.database.len()).map(move |i| (r, i)))
        .collect();
    let pb = if progress {
        let pb = indicatif::ProgressBar::new(jobs.len() as u64);
        pb.set_style(
            indicatif::ProgressStyle::with_template(
                "{msg} [{elapsed_precise}] {wide_bar} {pos}/{len} submaps ({per_sec}, eta {eta})",
            )
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
        );
        pb.set_message("describing");
        pb
    } else {
        indicatif::ProgressBar::hidden()
    };
    let workers = worker_count(threads).max(1).min(jobs.len().max(1));
    let start = Instant::now();
    type Out = (usize, usize, Vec<f32>, BaseOne, Duration, Duration, usize);
    let work = |chunk: &[(usize, usize)]| -> Result<Vec<Out>> {
        let mut arena: Vec<u8> = Vec::new();
        let mut out = Vec::with_capacity(chunk.len());
        for &(r, i) in chunk {
            let sm = &ds.runs[r].database[i];
            let pts = cloud::read_cloud(&sm.path, CloudFormat::Auto)
                .with_context(|| format!("reading {}", sm.path.display()))?;
            let need = views.arena_bytes(model, pts.len());
            if arena.len() < need {
                arena.resize(need, 0);
            }
            let mut desc = vec![0f32; model.d_out()];
            let t0 = Instant::now();
            views
                .describe(model, &pts, &mut arena, &mut desc)
                .map_err(|e| anyhow!("{}: {e}", sm.path.display()))?;
            let tb = t0.elapsed();
            let t1 = Instant::now();
            let base = match baseline {
                BaselineKind::ScanContext => BaseOne::Sc(ScanContext::new(&pts)),
                BaselineKind::M2dp => BaseOne::M2(baseline::m2dp(&pts)),
                BaselineKind::None => BaseOne::None,
            };
            let tbase = t1.elapsed();
            out.push((r, i, desc, base, tb, tbase, pts.len()));
            pb.inc(1);
        }
        Ok(out)
    };
    let results: Vec<Out> = if workers <= 1 {
        work(&jobs)?
    } else {
        let chunk = jobs.len().div_ceil(workers);
        let parts: Vec<Result<Vec<Out>>> = std::thread::scope(|s| {
            let hs: Vec<_> = jobs.chunks(chunk).map(|c| s.spawn(|| work(c))).collect();
            hs.into_iter()
                .map(|h| h.join().unwrap_or_else(|_| Err(anyhow!("worker panicked"))))
                .collect()
        });
        let mut all = Vec::with_capacity(jobs.len());
        for p in parts {
            all.extend(p?);
        }
        all
    };
    pb.finish_and_clear();
    let wall = start.elapsed();
    let mut bpt: Vec<Vec<Vec<f32>>> = ds
        .runs
        .iter()
        .map(|r| vec![Vec::new(); r.database.len()])
        .collect();
    let mut sc: Vec<Vec<Option<ScanContext>>> = ds
        .runs
        .iter()
        .map(|r| vec![None; r.database.len()])
        .collect();
    let mut m2: Vec<Vec<Vec<f32>>> = ds
        .runs
        .iter()
        .map(|r| vec![Vec::new(); r.database.len()])
        .collect();
    let (mut tb, mut tbase) = (Duration::ZERO, Duration::ZERO);
    let mut points = 0;
    for (r, i, d, base, t1, t2, np) in results {
        bpt[r][i] = d;
        tb += t1;
        tbase += t2;
        if points == 0 {
            points = np;
        }
        match base {
            BaseOne::Sc(s) => sc[r][i] = Some(s),
            BaseOne::M2(v) => m2[r][i] = v,
            BaseOne::None => {}
        }
    }
    let baseline = match baseline {
        BaselineKind::ScanContext => Some(BaselineDescs::ScanContext(
            sc.into_iter()
                .map(|v| v.into_iter().map(|s| s.expect("described")).collect())
                .collect(),
        )),
        BaselineKind::M2dp => Some(BaselineDescs::M2dp(m2)),
        BaselineKind::None => None,
    };
    Ok(Described {
        bpt,
        baseline,
        bpt_time: tb,
        baseline_time: tbase,
        wall,
        count: jobs.len(),
        points,
        arena_bytes: views.arena_bytes(model, points.max(1)),
    })
}

/// Positions of the runs for [`evaluate`].
pub fn positions(ds: &Dataset) -> Vec<RunPositions> {
    ds.runs
        .iter()
        .map(|r| RunPositions {
            db: r.database.iter().map(|s| [s.northing, s.easting]).collect(),
            queries: r
                .queries
                .iter()
                .map(|&i| [r.database[i].northing, r.database[i].easting])
                .collect(),
        })
        .collect()
}

/// Evaluates Scan Context descriptors: the whole database ranked by the
/// full distance (`candidates == 0`), or a ring-key shortlist of
/// `candidates` entries re-ranked by it, followed by the rest in ring-key
/// order; `fast` uses [`ScanContext::distance_fast`].
pub fn evaluate_scan_context(
    ds: &Dataset,
    sc: &[Vec<ScanContext>],
    radius: f64,
    candidates: usize,
    fast: bool,
    threads: usize,
) -> Recall {
    let pos = positions(ds);
    let dist = |a: &ScanContext, b: &ScanContext| {
        if fast {
            a.distance_fast(b).0
        } else {
            a.distance(b).0
        }
    };
    evaluate_ranked(
        &pos,
        |qr, q, dr| {
            let qd = &sc[qr][ds.runs[qr].queries[q]];
            let db = &sc[dr];
            if candidates == 0 || candidates >= db.len() {
                let d: Vec<f32> = db.iter().map(|c| dist(qd, c)).collect();
                rank_by(&d, db.len())
            } else {
                let rk: Vec<f32> = db.iter().map(|c| qd.ring_key_distance(c)).collect();
                let order = rank_by(&rk, db.len());
                let (head, tail) = order.split_at(candidates);
                let d: Vec<f32> = head.iter().map(|&i| dist(qd, &db[i])).collect();
                let mut out: Vec<usize> =
                    rank_by(&d, d.len()).into_iter().map(|k| head[k]).collect();
                out.extend_from_slice(tail);
                out
            }
        },
        radius,
        threads,
    )
}

/// Evaluates per-entry vector descriptors (BPT, M2DP) by L2.
pub fn evaluate_vectors(
    ds: &Dataset,
    descs: &[Vec<Vec<f32>>],
    radius: f64,
    threads: usize,
) -> Recall {
    let pos = positions(ds);
    evaluate(
        &pos,
        |qr, q, dr, d| l2_sq(&descs[qr][ds.runs[qr].queries[q]], &descs[dr][d]),
        radius,
        threads,
    )
}

// ---------------------------------------------------------------------------
// Plot

/// Registers the embedded DejaVu Sans font with plotters (once).
pub fn register_font() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| {
        let _ = plotters::style::register_font(
            "sans-serif",
            plotters::style::FontStyle::Normal,
            dejavu::sans::regular(),
        );
    });
}

/// Draws recall@N curves (`(label, curve)`, N = 1..) into a PNG.
pub fn plot_recall(path: &Path, title: &str, curves: &[(String, Vec<f64>)]) -> Result<()> {
    use plotters::prelude::*;
    register_font();
    let draw = || -> std::result::Result<(), Box<dyn std::error::Error>> {
        let root = BitMapBackend::new(path, (900, 600)).into_drawing_area();
        root.fill(&WHITE)?;
        let n = curves
            .iter()
            .map(|c| c.1.len())
            .max()
            .unwrap_or(N_TOP)
            .max(2);
        let lo = curves
            .iter()
            .flat_map(|c| c.1.iter().copied())
            .filter(|v| v.is_finite())
            .fold(100f64, f64::min);
        let y0 = ((lo / 10.0).floor() * 10.0 - 5.0).clamp(0.0, 90.0);
        let mut chart = ChartBuilder::on(&root)
            .caption(title, ("sans-serif", 22))
            .margin(16)
            .x_label_area_size(45)
            .y_label_area_size(60)
            .build_cartesian_2d(1f64..n as f64, y0..100.5f64)?;
        chart
            .configure_mesh()
            .x_desc("N (number of top database candidates)")
            .y_desc("recall@N (%)")
            .x_labels(13)
            .x_label_formatter(&|x| format!("{x:.0}"))
            .y_label_formatter(&|y| format!("{y:.0}"))
            .label_style(("sans-serif", 15))
            .axis_desc_style(("sans-serif", 17))
            .draw()?;
        let colors = [
            RGBColor(31, 119, 180),
            RGBColor(214, 39, 40),
            RGBColor(44, 160, 44),
            RGBColor(148, 103, 189),
        ];
        for (k, (label, curve)) in curves.iter().enumerate() {
            let c = colors[k % colors.len()];
            let pts: Vec<(f64, f64)> = curve
                .iter()
                .enumerate()
                .filter(|(_, v)| v.is_finite())
                .map(|(i, &v)| ((i + 1) as f64, v))
                .collect();
            chart
                .draw_series(LineSeries::new(pts.clone(), c.stroke_width(3)))?
                .label(label.as_str())
                .legend(move |(x, y)| {
                    PathElement::new(vec![(x, y), (x + 24, y)], c.stroke_width(3))
                });
            chart.draw_series(pts.iter().map(|&p| Circle::new(p, 3, c.filled())))?;
        }
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::LowerRight)
            .label_font(("sans-serif", 16))
            .background_style(WHITE.mix(0.9))
            .border_style(BLACK)
            .draw()?;
        root.present()?;
        Ok(())
    };
    draw().map_err(|e| anyhow!("drawing {}: {e}", path.display()))
}

// ---------------------------------------------------------------------------
// The command

/// Runs `bpt-convert eval`.
pub fn run(args: &EvalArgs) -> Result<()> {
    let bytes = crate::blobfile::AlignedBytes::read(&args.model)?;
    let model =
        Model::from_bytes(bytes.bytes()).map_err(|e| anyhow!("{}: {e}", args.model.display()))?;
    let opts = LayoutOptions {
        test_region: args.test_region.clone(),
        region_width: args.region_width,
        runs: args.runs.clone(),
        database: args.database,
    };
    let ds = load_dataset(&args.dataset, &opts)?;
    if ds.runs.len() < 2 {
        bail!(
            "{}: the protocol needs at least 2 test runs, found {}",
            args.dataset.display(),
            ds.runs.len()
        );
    }
    let n_db: usize = ds.runs.iter().map(|r| r.database.len()).sum();
    let n_q: usize = ds.runs.iter().map(|r| r.queries.len()).sum();
    if n_q == 0 {
        bail!(
            "{}: no query submap in the test set ({})",
            args.dataset.display(),
            ds.rule
        );
    }
    if !args.json {
        eprintln!(
            "{}: {} layout, {} runs, {} database / {} query submaps; {}",
            args.dataset.display(),
            ds.layout,
            ds.runs.len(),
            n_db,
            n_q,
            ds.rule
        );
    }
    let threads = worker_count(args.threads);
    let views = Views::from_degrees(args.yaw_views.as_deref());
    let d = describe_dataset_views(&model, &ds, args.baseline, threads, true, &views)?;
    let t_rank = Instant::now();
    let bpt = evaluate_vectors(&ds, &d.bpt, args.positive_radius, threads);
    let rank_bpt = t_rank.elapsed();
    let t_rank = Instant::now();
    let base = match &d.baseline {
        Some(BaselineDescs::ScanContext(sc)) => Some(evaluate_scan_context(
            &ds,
            sc,
            args.positive_radius,
            args.sc_candidates,
            !args.sc_all_shifts,
            threads,
        )),
        Some(BaselineDescs::M2dp(v)) => {
            Some(evaluate_vectors(&ds, v, args.positive_radius, threads))
        }
        None => None,
    };
    let rank_base = t_rank.elapsed();
    let ms = |t: Duration, n: usize| t.as_secs_f64() * 1e3 / n.max(1) as f64;
    let c = model.config();
    if args.json {
        let mut o = json!({
            "model": args.model.to_string_lossy(),
            "dataset": args.dataset.to_string_lossy(),
            "layout": ds.layout,
            "test_rule": ds.rule,
            "database": match ds.database { DbMode::Test => "test", DbMode::All => "all" },
            "runs": ds.runs.iter().map(|r| json!({
                "name": r.name, "database": r.database.len(), "queries": r.queries.len()
            })).collect::<Vec<_>>(),
            "positive_radius_m": args.positive_radius,
            "n_submaps_described": d.count,
            "points_per_submap": d.points,
            "d_out": model.d_out(),
            "precision": format!("{:?}", c.precision),
            "threads": threads,
            "ms_per_descriptor": (ms(d.bpt_time, d.count) * 1e3).round() / 1e3,
            "describe_wall_s": (d.wall.as_secs_f64() * 1e3).round() / 1e3,
            "ranking_s": (rank_bpt.as_secs_f64() * 1e3).round() / 1e3,
            "arena_bytes": d.arena_bytes,
            "blob_bytes": bytes.bytes().len(),
            "yaw_views_deg": args.yaw_views,
        });
        if let serde_json::Value::Object(m) = &mut o {
            if let serde_json::Value::Object(r) = bpt.to_json() {
                m.extend(r);
            }
            if let Some(b) = &base {
                let mut bj = b.to_json();
                if let serde_json::Value::Object(bm) = &mut bj {
                    bm.insert("name".into(), json!(args.baseline.name()));
                    if args.baseline == BaselineKind::ScanContext {
                        bm.insert(
                            "options".into(),
                            json!({"rings": baseline::SC_RINGS, "sectors": baseline::SC_SECTORS,
                                   "max_radius": baseline::SC_MAX_RADIUS,
                                   "candidates": args.sc_candidates, "all_shifts": args.sc_all_shifts}),
                        );
                    }
                    bm.insert(
                        "ms_per_descriptor".into(),
                        json!((ms(d.baseline_time, d.count) * 1e3).round() / 1e3),
                    );
                    bm.insert(
                        "ranking_s".into(),
                        json!((rank_base.as_secs_f64() * 1e3).round() / 1e3),
                    );
                }
                m.insert("baseline".into(), bj);
            } else {
                m.insert("baseline".into(), serde_json::Value::Null);
            }
        }
        outln!("{o}");
    } else {
        outln!(
            "model {} ({:?}, d_out {}), {} submaps of {} points described in {:.1} s with {} thread(s): \
             {:.2} ms per descriptor, arena {} bytes",
            args.model.display(),
            c.precision,
            model.d_out(),
            d.count,
            d.points,
            d.wall.as_secs_f64(),
            threads,
            ms(d.bpt_time, d.count),
            d.arena_bytes
        );
        if let Some(v) = &args.yaw_views {
            outln!(
                "each descriptor is the mean over the yaw views {v:?} degrees \
                 (describe_views, outside the model contract)"
            );
        }
        outln!(
            "{} queries evaluated over {} (database, query) run pairs ({} skipped without a positive \
             within {} m; 1% = {:.1} candidates)",
            bpt.n_queries,
            bpt.n_pairs,
            bpt.n_queries_skipped,
            args.positive_radius,
            bpt.one_percent_n
        );
        let line = |name: &str, r: &Recall| {
            outln!(
                "{name:<14} recall@1 {:6.2} %   recall@1% {:6.2} %   recall@5 {:6.2} %   recall@10 {:6.2} %   recall@25 {:6.2} %",
                r.at_1(),
                r.recall_at_1pct,
                r.recall_at_n[4],
                r.recall_at_n[9],
                r.recall_at_n[N_TOP - 1]
            );
            Ok::<(), std::io::Error>(())
        };
        line("BPT", &bpt)?;
        if let Some(b) = &base {
            line(args.baseline.name(), b)?;
            outln!(
                "{}: {:.2} ms per descriptor, ranking {:.1} s",
                args.baseline.name(),
                ms(d.baseline_time, d.count),
                rank_base.as_secs_f64()
            );
        }
    }
    if let Some(png) = &args.plot {
        let mut curves = vec![(
            format!(
                "BPT ({:?}): R@1 {:.1} %, R@1% {:.1} %",
                c.precision,
                bpt.at_1(),
                bpt.recall_at_1pct
            ),
            bpt.recall_at_n.clone(),
        )];
        if let Some(b) = &base {
            curves.push((
                format!(
                    "{}: R@1 {:.1} %, R@1% {:.1} %",
                    args.baseline.name(),
                    b.at_1(),
                    b.recall_at_1pct
                ),
                b.recall_at_n.clone(),
            ));
        }
        let name = args
            .dataset
            .file_name()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_default();
        plot_recall(
            png,
            &format!(
                "Recall@N on {name} ({} runs, {} queries)",
                ds.runs.len(),
                bpt.n_queries
            ),
            &curves,
        )?;
        if !args.json {
            outln!("wrote {}", png.display());
        }
    }
    Ok(())
}
