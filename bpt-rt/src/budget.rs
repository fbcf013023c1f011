//! The work of one descriptor, counted from the configuration: real
//! (float) and binary multiply-accumulates per stage, as the runtime
//! executes them (the grouping split included; see `group`).

use bpt_core::{ModelConfig, Precision};

/// Multiply-accumulates of one stage.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct Macs {
    /// f32 multiply-accumulates.
    pub real: u64,
    /// 1-bit multiply-accumulates (one weight bit times one activation bit).
    pub binary: u64,
}

/// Per-stage work of one descriptor.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct Work {
    /// Stage 1: embedding (recomputed for every neighbour) and local op.
    pub stage1: Macs,
    /// Stage 2 local op.
    pub stage2: Macs,
    /// pt_last convs and the attention blocks (energy, `R`, convs).
    pub transformer: Macs,
    /// conv_fuse and head.
    pub fuse_head: Macs,
}

impl Work {
    /// Sum over the stages.
    pub fn total(&self) -> Macs {
        let s = [self.stage1, self.stage2, self.transformer, self.fuse_head];
        Macs {
            real: s.iter().map(|m| m.real).sum(),
            binary: s.iter().map(|m| m.binary).sum(),
        }
    }
}

/// The work of one descriptor under `cfg` (independent of the point count,
/// except for FPS and kNN distance computations, which are not MACs).
pub const fn work(cfg: &ModelConfig) -> Work {
    let (e, c1, c2) = (cfg.c_emb as u64, cfg.c1 as u64, cfg.c2 as u64);
    let (s1, k1, s2, k2) = (
        cfg.s1_points as u64,
        cfg.s1_k as u64,
        cfg.s2_points as u64,
        cfg.s2_k as u64,
    );
    let (qk, cf, n_sa) = (cfg.c_qk as u64, cfg.c_fuse as u64, cfg.n_sa as u64);
    let embed = 3 * e + e * e;
    // Per centroid: its embedding and the split projection (V f_c and U f_c);
    // per neighbour: embedding, U f_j, conv_b.
    let stage1 = s1 * (embed + 2 * e * c1) + s1 * k1 * (embed + e * c1 + c1 * c1);
    let stage2 = s2 * (2 * c1 * c2) + s2 * k2 * (c1 * c2 + c2 * c2);
    let n = s2;
    // pt_last.conv1/2; per block q, v, trans_conv, energy (two passes), R.
    let convs = 2 * n * c2 * c2 + n_sa * (n * c2 * qk + 2 * n * c2 * c2);
    let attention = n_sa * (2 * n * n * qk + n * n * c2);
    let fuse = n * (n_sa + 1) * c2 * cf;
    let head = if cfg.has_head {
        cf * cfg.d_out as u64
    } else {
        0
    };
    let (transformer, fuse_head) = match cfg.precision {
        Precision::Binary => (
            Macs {
                real: 0,
                binary: convs + attention,
            },
            Macs {
                real: head,
                binary: fuse,
            },
        ),
        Precision::Fp => (
            Macs {
                real: convs + attention,
                binary: 0,
            },
            Macs {
                real: head + fuse,
                binary: 0,
            },
        ),
    };
    Work {
        stage1: Macs {
            real: stage1,
            binary: 0,
        },
        stage2: Macs {
            real: stage2,
            binary: 0,
        },
        transformer,
        fuse_head,
    }
}
