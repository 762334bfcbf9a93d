//! Architecture configuration and its presets.
//!
//! The configuration is part of the shared blob (as canonical JSON), so a loaded model is
//! rebuilt from exactly the architecture it was trained with.

use serde::{Deserialize, Serialize};

use crate::Error;

/// Residual block type of the four stages.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum BlockKind {
    /// Two 3x3 convolutions (ResNet18/34).
    Basic,
    /// 1x1 -> 3x3 -> 1x1 with expansion 4 (ResNet50).
    Bottleneck,
}

impl BlockKind {
    pub fn expansion(self) -> usize {
        match self {
            BlockKind::Basic => 1,
            BlockKind::Bottleneck => 4,
        }
    }
}

/// Which backbone parameters are shared between scenes (the paper's Table "diverse sharing").
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Sharing {
    /// EXP1: every conv and BN parameter is shared, no scores.
    AllShared,
    /// EXP2: convs and BN layers each carry a score that picks w or w~.
    ScoredConvAndBn,
    /// EXP3 (the paper's choice): convs carry scores, BN is task-specific.
    ScoredConvSceneBn,
}

/// The network architecture.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct NetConfig {
    /// Network input size; callers resize frames to it (and scale intrinsics to match).
    pub input_height: usize,
    pub input_width: usize,
    pub stem_channels: usize,
    /// Kernel of the stride-2 stem conv (7 in the paper).
    pub stem_kernel: usize,
    pub block: BlockKind,
    /// Width of each stage (for bottlenecks the inner width; the output is 4x).
    pub widths: Vec<usize>,
    pub depths: Vec<usize>,
    /// Stride of each stage's first block; with the stem's 2 their product must be 8.
    pub strides: Vec<usize>,
    /// Trunk of the regression head: conv-BN-ReLU layers of these widths.
    pub head_widths: Vec<usize>,
    pub head_kernel: usize,
    /// Width of the conv-BN-ReLU layer in each of the two output branches.
    pub branch_width: usize,
    pub branch_kernel: usize,
    pub sharing: Sharing,
    /// Task-specific SE attention in every residual block (TSAM).
    pub tsam: bool,
    /// Threshold lambda on scores: s >= lambda selects the task-specific weight.
    pub threshold: f32,
}

/// Parameter counts of an architecture (see [`NetConfig::param_counts`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct ParamCounts {
    /// All backbone conv weights (stem, blocks, downsampling): what layer-adaptive sharing
    /// can share.
    pub backbone_convs: usize,
    /// Backbone BatchNorm affine parameters (per scene unless shared).
    pub backbone_bn: usize,
    /// SE attention parameters (per scene).
    pub se: usize,
    /// Regression head parameters including its BN (per scene).
    pub head: usize,
    /// Number of scores (active layers that can be shared or not).
    pub scores: usize,
}

impl ParamCounts {
    /// Parameters a scene adds when every scored layer is shared.
    pub fn per_scene_min(&self, sharing: Sharing) -> usize {
        let bn = if sharing == Sharing::ScoredConvSceneBn { self.backbone_bn } else { 0 };
        self.se + self.head + bn
    }
    /// Parameters a scene adds when every scored layer is task-specific.
    pub fn per_scene_max(&self, sharing: Sharing) -> usize {
        match sharing {
            Sharing::AllShared => self.se + self.head,
            _ => self.se + self.head + self.backbone_bn + self.backbone_convs,
        }
    }
}

impl NetConfig {
    /// The CPU default: 640x480 frames resized to 256x192, output 32x24 cells.
    pub fn cpu_default() -> Self {
        NetConfig {
            input_height: 192,
            input_width: 256,
            stem_channels: 16,
            stem_kernel: 5,
            block: BlockKind::Basic,
            widths: vec![32, 64, 96, 128],
            depths: vec![1, 1, 1, 1],
            strides: vec![2, 2, 1, 1],
            head_widths: vec![128, 128],
            head_kernel: 1,
            branch_width: 64,
            branch_kernel: 1,
            sharing: Sharing::ScoredConvSceneBn,
            tsam: true,
            threshold: 0.5,
        }
    }

    /// The paper's OFVL-MS18 at 640x480.
    pub fn resnet18() -> Self {
        NetConfig {
            input_height: 480,
            input_width: 640,
            stem_channels: 16,
            stem_kernel: 7,
            block: BlockKind::Basic,
            widths: vec![64, 128, 256, 512],
            depths: vec![2, 2, 2, 2],
            strides: vec![1, 1, 2, 2],
            head_widths: vec![512, 256, 128],
            head_kernel: 3,
            branch_width: 64,
            branch_kernel: 3,
            sharing: Sharing::ScoredConvSceneBn,
            tsam: true,
            threshold: 0.5,
        }
    }

    /// The paper's OFVL-MS34 at 640x480.
    pub fn resnet34() -> Self {
        NetConfig { depths: vec![3, 4, 6, 3], ..Self::resnet18() }
    }

    /// A very small network for tests (input 32x48, a few thousand parameters).
    pub fn tiny() -> Self {
        NetConfig {
            input_height: 32,
            input_width: 48,
            stem_channels: 8,
            stem_kernel: 3,
            block: BlockKind::Basic,
            widths: vec![8, 16, 16, 16],
            depths: vec![1, 1, 1, 1],
            strides: vec![2, 2, 1, 1],
            head_widths: vec![32],
            head_kernel: 1,
            branch_width: 16,
            branch_kernel: 1,
            sharing: Sharing::ScoredConvSceneBn,
            tsam: true,
            threshold: 0.5,
        }
    }

    /// Looks a preset up by name: `default`, `resnet18`, `resnet34`, `tiny`.
    pub fn preset(name: &str) -> Result<Self, Error> {
        match name {
            "default" => Ok(Self::cpu_default()),
            "resnet18" => Ok(Self::resnet18()),
            "resnet34" => Ok(Self::resnet34()),
            "tiny" => Ok(Self::tiny()),
            _ => Err(Error::InvalidInput(format!(
                "unknown preset {name:?} (expected default, resnet18, resnet34 or tiny)"
            ))),
        }
    }

    /// Output stride of the backbone (always 8 for a valid configuration).
    pub const OUTPUT_STRIDE: usize = 8;

    /// Size (height, width) of the output grid.
    pub fn output_size(&self) -> (usize, usize) {
        (self.input_height / Self::OUTPUT_STRIDE, self.input_width / Self::OUTPUT_STRIDE)
    }

    /// Output channels of the backbone.
    pub fn feature_channels(&self) -> usize {
        self.widths.last().copied().unwrap_or(self.stem_channels) * self.block.expansion()
    }

    /// Checks the configuration. Input sizes must be multiples of 8, so that the output grid
    /// is exactly H/8 x W/8 (the ground-truth grid) and every stride-2 conv sees even sizes.
    pub fn validate(&self) -> Result<(), Error> {
        let bad = |m: String| Err(Error::InvalidInput(format!("network config: {m}")));
        let n = self.widths.len();
        if n == 0 || self.depths.len() != n || self.strides.len() != n {
            return bad("widths, depths and strides need the same non-zero length".into());
        }
        if self.strides.iter().any(|&s| s != 1 && s != 2) {
            return bad(format!("stage strides must be 1 or 2, got {:?}", self.strides));
        }
        if 2 * self.strides.iter().product::<usize>() != Self::OUTPUT_STRIDE {
            return bad(format!("stem stride 2 times {:?} must give 8", self.strides));
        }
        if !self.input_height.is_multiple_of(8)
            || !self.input_width.is_multiple_of(8)
            || self.input_height == 0
        {
            return bad(format!(
                "input {}x{} must be a non-zero multiple of 8 in both dimensions",
                self.input_width, self.input_height
            ));
        }
        let odd = |k: usize| k % 2 == 1;
        if !odd(self.stem_kernel) || !odd(self.head_kernel) || !odd(self.branch_kernel) {
            return bad("kernel sizes must be odd".into());
        }
        let zero = self.widths.iter().chain(&self.depths).chain(&self.head_widths).any(|&v| v == 0);
        if zero || self.stem_channels == 0 || self.branch_width == 0 {
            return bad("widths, depths and channel counts must be positive".into());
        }
        if !(self.threshold.is_finite()) {
            return bad("threshold must be finite".into());
        }
        Ok(())
    }

    /// Squeeze width of an SE block on `c` channels: C/16 rounded to a multiple of 8, at
    /// least 8.
    pub fn se_width(c: usize) -> usize {
        (((c / 16) + 4) / 8 * 8).max(8)
    }

    /// Parameter counts, computed from the same layer plan the network is built from.
    pub fn param_counts(&self) -> Result<ParamCounts, Error> {
        self.validate()?;
        let mut c = ParamCounts { backbone_convs: 0, backbone_bn: 0, se: 0, head: 0, scores: 0 };
        let scored_bn = self.sharing == Sharing::ScoredConvAndBn;
        let scored_conv = self.sharing != Sharing::AllShared;
        let conv = |c: &mut ParamCounts, cin: usize, cout: usize, k: usize| {
            c.backbone_convs += cin * cout * k * k;
            c.backbone_bn += 2 * cout;
            c.scores += usize::from(scored_conv) + usize::from(scored_bn);
        };
        conv(&mut c, 3, self.stem_channels, self.stem_kernel);
        for block in crate::net::backbone::plan(self) {
            for (cin, cout, k, _) in block.convs(self.block) {
                conv(&mut c, cin, cout, k);
            }
            if self.tsam {
                let r = Self::se_width(block.out_channels);
                c.se += 2 * block.out_channels * r + r + block.out_channels;
            }
        }
        let mut cin = self.feature_channels();
        for &w in &self.head_widths {
            c.head += cin * w * self.head_kernel * self.head_kernel + 2 * w;
            cin = w;
        }
        let branch = cin * self.branch_width * self.branch_kernel * self.branch_kernel
            + 2 * self.branch_width;
        c.head += 2 * branch + (self.branch_width * 3 + 3) + (self.branch_width + 1);
        Ok(c)
    }
}
