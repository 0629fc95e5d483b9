//! `model.input_proj_vision`: projects the backbone maps to `d_model` (conv + GroupNorm(32))
//! and adds the extra lower-resolution levels, each with its pixel mask.

use candle_core::{Module, Result, Tensor};
use candle_nn::{Conv2d, Conv2dConfig, VarBuilder};

use crate::model::detector::norm::{group_norm, GroupNorm};
use crate::model::detector::swin::mask_for;

const GROUPS: usize = 32;
/// `nn.GroupNorm(32, d_model)` uses torch's default eps.
const GN_EPS: f64 = 1e-5;

enum Proj {
    /// 1x1 conv as a `[out, in]` matrix applied to `[B, in, H*W]` (one batched matmul).
    Pointwise { weight: Tensor, bias: Tensor },
    /// 3x3 stride-2 padding-1 conv of the extra levels.
    Conv(Conv2d),
}

struct Level {
    proj: Proj,
    norm: GroupNorm,
}

impl Level {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let y = match &self.proj {
            Proj::Pointwise { weight, bias } => {
                let (b, c, h, w) = x.dims4()?;
                let x = x.reshape((b, c, h * w))?;
                // Materialised: candle 0.9.2's CPU matmul reads a stride-0 (broadcast) batch of
                // the left operand wrongly for B > 1 (every row after the first is garbage).
                weight.broadcast_left(b)?.contiguous()?.matmul(&x)?.broadcast_add(bias)?.reshape((b, (), h, w))?
            }
            Proj::Conv(conv) => conv.forward(x)?,
        };
        self.norm.forward(&y)
    }
}

/// `input_proj_vision` of `GroundingDinoModel`.
pub struct VisionNeck {
    levels: Vec<Level>,
    num_backbone_levels: usize,
}

impl VisionNeck {
    /// `vb` at `model.input_proj_vision`; `in_channels` the backbone's out channels
    /// (`SwinBackbone::out_channels()`); `num_feature_levels` from the config (4).
    pub fn new(vb: VarBuilder, in_channels: &[usize], d_model: usize, num_feature_levels: usize) -> Result<Self> {
        if num_feature_levels < in_channels.len() || in_channels.is_empty() {
            candle_core::bail!("neck: {num_feature_levels} levels for {} backbone maps", in_channels.len());
        }
        let mut levels = Vec::with_capacity(num_feature_levels);
        for (l, &cin) in in_channels.iter().enumerate() {
            let lv = vb.pp(l);
            let weight = lv.pp("0").get((d_model, cin, 1, 1), "weight")?.reshape((d_model, cin))?;
            let bias = lv.pp("0").get(d_model, "bias")?.reshape((d_model, 1))?;
            let norm = group_norm(GROUPS, d_model, GN_EPS, lv.pp("1"))?;
            levels.push(Level { proj: Proj::Pointwise { weight, bias }, norm });
        }
        let conv_cfg = Conv2dConfig { padding: 1, stride: 2, ..Default::default() };
        let mut cin = in_channels[in_channels.len() - 1];
        for l in in_channels.len()..num_feature_levels {
            let lv = vb.pp(l);
            let conv = candle_nn::conv2d(cin, d_model, 3, conv_cfg, lv.pp("0"))?;
            let norm = group_norm(GROUPS, d_model, GN_EPS, lv.pp("1"))?;
            levels.push(Level { proj: Proj::Conv(conv), norm });
            cin = d_model;
        }
        Ok(Self { levels, num_backbone_levels: in_channels.len() })
    }

    /// `features`: the backbone maps (NCHW); `pixel_mask`: `[B, H, W]` (nonzero = valid pixel).
    /// Returns per level (feature `[B, d_model, h, w]`, mask `[B, h, w]` u8).
    pub fn forward(&self, features: &[Tensor], pixel_mask: &Tensor) -> Result<Vec<(Tensor, Tensor)>> {
        if features.len() != self.num_backbone_levels {
            candle_core::bail!("neck: expected {} backbone maps, got {}", self.num_backbone_levels, features.len());
        }
        let mut out: Vec<(Tensor, Tensor)> = Vec::with_capacity(self.levels.len());
        for (l, level) in self.levels.iter().enumerate() {
            // The first extra level reads the raw last backbone map, later ones the previous
            // projected level (HF: `input_proj_vision[level](vision_features[-1][0])`).
            let source = if l < self.num_backbone_levels {
                &features[l]
            } else if l == self.num_backbone_levels {
                &features[l - 1]
            } else {
                &out[l - 1].0
            };
            let y = level.forward(source)?;
            let (_, _, h, w) = y.dims4()?;
            let m = mask_for(pixel_mask, h, w)?;
            out.push((y, m));
        }
        Ok(out)
    }
}
