//! The model configuration: the sizes and constants of the model contract
//! that a blob carries in its header.

use crate::error::FormatError;
use serde::{Deserialize, Serialize};

/// Largest number of offset-attention blocks a blob may declare.
pub const MAX_SA: usize = 8;
/// Largest channel count or neighbour count a blob may declare.
pub const MAX_DIM: u32 = 1 << 14;
/// Largest `s1_points` a blob may declare.
pub const MAX_CENTROIDS: u32 = 1 << 16;

/// Whether the transformer module is binary (BPT) or full precision (PCT).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub enum Precision {
    /// 1-bit weights and activations in the transformer module and conv_fuse.
    Binary,
    /// Every layer in f32: the paper's full-precision PCT counterpart.
    Fp,
}

/// How the real-valued layers (embedding, grouping, head) store weights.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub enum RealDtype {
    /// IEEE f32.
    F32,
    /// IEEE binary16, widened to f32 when used.
    F16,
    /// Signed 8-bit with one f32 scale per output channel.
    I8,
}

/// The configuration of one model (see the model contract for each field).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct ModelConfig {
    /// Binary (BPT) or full precision (PCT).
    pub precision: Precision,
    /// Storage of the real-valued layers.
    pub real_dtype: RealDtype,
    /// Per-point embedding channels.
    pub c_emb: u32,
    /// Stage 1 centroids.
    pub s1_points: u32,
    /// Stage 1 neighbours per centroid.
    pub s1_k: u32,
    /// Stage 1 channels.
    pub c1: u32,
    /// Stage 2 centroids (the transformer's token count).
    pub s2_points: u32,
    /// Stage 2 neighbours per centroid.
    pub s2_k: u32,
    /// Stage 2 channels, the transformer width.
    pub c2: u32,
    /// Number of offset-attention blocks.
    pub n_sa: u32,
    /// Query/key channels.
    pub c_qk: u32,
    /// Channels of conv_fuse (the pooled width).
    pub c_fuse: u32,
    /// Descriptor length.
    pub d_out: u32,
    /// Whether a real `head` maps `c_fuse -> d_out`.
    pub has_head: bool,
    /// Negative slope of the activation after conv_fuse.
    pub fuse_slope: f32,
    /// Threshold of the {0,1} binarizer of the attention map.
    pub act_threshold: f32,
}

impl ModelConfig {
    /// The model contract's default configuration (the paper's sizes).
    pub const DEFAULT: ModelConfig = ModelConfig {
        precision: Precision::Binary,
        real_dtype: RealDtype::F32,
        c_emb: 64,
        s1_points: 512,
        s1_k: 32,
        c1: 128,
        s2_points: 256,
        s2_k: 32,
        c2: 256,
        n_sa: 4,
        c_qk: 64,
        c_fuse: 1024,
        d_out: 256,
        has_head: true,
        fuse_slope: 0.2,
        act_threshold: 0.5,
    };

    /// Channels of the concatenation `Z` fed to conv_fuse: `(n_sa + 1) * c2`.
    pub const fn z_channels(&self) -> usize {
        (self.n_sa as usize + 1) * self.c2 as usize
    }

    /// Checks that every size is in range and the sizes agree with each other.
    pub fn validate(&self) -> Result<(), FormatError> {
        let dims = [
            self.c_emb,
            self.s1_k,
            self.c1,
            self.s2_k,
            self.c2,
            self.c_qk,
            self.c_fuse,
            self.d_out,
        ];
        let bad = |what| Err(FormatError::InconsistentConfig { what });
        if dims.iter().any(|&d| d == 0 || d > MAX_DIM) {
            return bad("a channel or neighbour count is 0 or too large");
        }
        if self.s1_points == 0 || self.s1_points > MAX_CENTROIDS || self.s2_points == 0 {
            return bad("s1_points or s2_points out of range");
        }
        if self.s2_points > self.s1_points {
            return bad("s2_points exceeds s1_points");
        }
        if self.s1_k > self.s1_points {
            return bad("s1_k exceeds s1_points");
        }
        if self.s2_k > self.s1_points {
            return bad("s2_k exceeds s1_points");
        }
        if self.n_sa == 0 || self.n_sa as usize > MAX_SA {
            return bad("n_sa out of range");
        }
        if !self.has_head && self.d_out != self.c_fuse {
            return bad("d_out differs from c_fuse without a head");
        }
        if !self.fuse_slope.is_finite() || !self.act_threshold.is_finite() {
            return bad("fuse_slope or act_threshold not finite");
        }
        if self.precision == Precision::Fp && self.real_dtype != RealDtype::F32 {
            return bad("fp precision requires f32 real weights");
        }
        Ok(())
    }
}
