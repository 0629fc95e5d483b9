//! From preprocessed frames to place and object vectors: the backbone, RoI features and
//! the head of the chosen mode, batched.

use candle_core::{DType, Device, Result, Tensor};

use super::aomsg::{Aomsg, FrameObjects, FrameVectors};
use super::dinov2::Dinov2;
use super::preprocess::{enlarge_box, MODEL_SIZE};
use super::roi_align::{roi_align, FeatureMap, RoiAlignParams};

/// Box enlargement before RoIAlign, as the published code uses.
pub const BOX_ENLARGE: f32 = 1.1;

/// What a session's vectors were made with: the weights (a digest of the files), the mode
/// and the vector size. Vectors of two models are not comparable, so a session keeps the
/// identity of the model that made its first vectors and refuses frames from another.
#[derive(Clone, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct ModelIdentity {
    /// SHA-256 over the digests of the weight and config files (None for a model built in
    /// memory, which only tests do).
    pub weights: Option<String>,
    pub mode: Mode,
    /// Length of the place and object vectors.
    pub output_dim: usize,
}

impl ModelIdentity {
    /// Why `self` (a session's) cannot take frames from `server`, if it cannot.
    pub fn mismatch(&self, server: &ModelIdentity) -> Option<String> {
        let mut why = Vec::new();
        if self.mode != server.mode {
            why.push(format!("mode {} vs {}", self.mode, server.mode));
        }
        if self.output_dim != server.output_dim {
            why.push(format!("{}-d vectors vs {}-d", self.output_dim, server.output_dim));
        }
        if self.weights != server.weights {
            let short =
                |w: &Option<String>| w.as_deref().map_or("in-memory".to_string(), |d| d[..12.min(d.len())].to_string());
            why.push(format!("weights {} vs {}", short(&self.weights), short(&server.weights)));
        }
        (!why.is_empty()).then(|| why.join(", "))
    }
}

/// How object and place vectors are made.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Mode {
    /// The trained AoMSG decoder over DINOv2 tokens (the published model).
    Aomsg,
    /// SepMSG-Direct: CLS token as place vector, DINOv2 on each 224x224 box crop.
    Direct,
}

impl std::str::FromStr for Mode {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Self, String> {
        match s {
            "aomsg" => Ok(Mode::Aomsg),
            "direct" => Ok(Mode::Direct),
            other => Err(format!("unknown mode {other:?} (expected \"aomsg\" or \"direct\")")),
        }
    }
}

impl std::fmt::Display for Mode {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Mode::Aomsg => "aomsg",
            Mode::Direct => "direct",
        })
    }
}

/// A frame ready for the model: normalised 3 x 224 x 224 pixels (planar) and its boxes in
/// 224 space (un-enlarged).
#[derive(Clone, Debug)]
pub struct PreparedFrame {
    pub pixels: Vec<f32>,
    pub boxes_224: Vec<[f32; 4]>,
}

// One per loaded model, never in a collection: boxing the decoder would buy nothing.
#[allow(clippy::large_enum_variant)]
pub enum Head {
    Aomsg(Aomsg),
    Direct,
}

/// The backbone and the head of one mode. Built only by [`Embedder::assemble`] (which
/// [`Embedder::load`] calls), so every caller gets the same width check and crop batch.
pub struct Embedder {
    backbone: Dinov2,
    head: Head,
    /// Digest of the files it was loaded from (None when built in memory).
    weights_digest: Option<String>,
}

/// Box crops per backbone call in direct mode: bounds the activation memory of a frame
/// with many boxes.
pub const CROP_BATCH: usize = 16;

fn pixel_batch(frames: &[&[f32]], device: &Device) -> Result<Tensor> {
    let n = frames.len();
    let mut data = Vec::with_capacity(n * 3 * MODEL_SIZE * MODEL_SIZE);
    for f in frames {
        if f.len() != 3 * MODEL_SIZE * MODEL_SIZE {
            candle_core::bail!("frame has {} pixel values, expected 3x{MODEL_SIZE}x{MODEL_SIZE}", f.len());
        }
        data.extend_from_slice(f);
    }
    Tensor::from_vec(data, (n, 3, MODEL_SIZE, MODEL_SIZE), device)
}

impl Embedder {
    /// Joins a backbone and a head; refuses a decoder whose input width is not the
    /// backbone's.
    pub fn assemble(backbone: Dinov2, head: Head) -> std::result::Result<Self, String> {
        if let Head::Aomsg(decoder) = &head {
            let width = backbone.config().hidden_size;
            if decoder.config().feature_dim != width {
                return Err(format!(
                    "the decoder takes {}-wide features but the DINOv2 backbone gives {width}",
                    decoder.config().feature_dim
                ));
            }
        }
        Ok(Self { backbone, head, weights_digest: None })
    }

    /// What its vectors are made with: sessions keep it and refuse another's frames.
    pub fn identity(&self) -> ModelIdentity {
        ModelIdentity { weights: self.weights_digest.clone(), mode: self.mode(), output_dim: self.output_dim() }
    }

    pub fn backbone(&self) -> &Dinov2 {
        &self.backbone
    }

    pub fn head(&self) -> &Head {
        &self.head
    }

    pub fn mode(&self) -> Mode {
        match self.head {
            Head::Aomsg(_) => Mode::Aomsg,
            Head::Direct => Mode::Direct,
        }
    }

    pub fn output_dim(&self) -> usize {
        match &self.head {
            Head::Aomsg(a) => a.config().output_dim,
            Head::Direct => self.backbone.config().hidden_size,
        }
    }

    /// The backbone's `last_hidden_state` for a batch of frames: (B, 257, D).
    pub fn tokens(&self, frames: &[PreparedFrame]) -> Result<Tensor> {
        let px: Vec<&[f32]> = frames.iter().map(|f| f.pixels.as_slice()).collect();
        self.backbone.forward(&pixel_batch(&px, self.backbone.device())?)
    }

    /// Place and object vectors for a batch of frames, in input order.
    pub fn embed(&self, frames: &[PreparedFrame]) -> Result<Vec<FrameVectors>> {
        if frames.is_empty() {
            return Ok(Vec::new());
        }
        let tokens = self.tokens(frames)?;
        match &self.head {
            Head::Aomsg(decoder) => {
                let rois = roi_features(&tokens, frames)?;
                let objs: Vec<FrameObjects> = frames
                    .iter()
                    .zip(&rois)
                    .map(|(f, r)| FrameObjects { boxes_224: &f.boxes_224, roi_features: r })
                    .collect();
                decoder.forward(&tokens, &objs)
            }
            Head::Direct => self.direct(&tokens, frames),
        }
    }

    fn direct(&self, tokens: &Tensor, frames: &[PreparedFrame]) -> Result<Vec<FrameVectors>> {
        let cls: Vec<Vec<f32>> = tokens.narrow(1, 0, 1)?.squeeze(1)?.to_dtype(DType::F32)?.to_vec2()?;
        let params = RoiAlignParams {
            out_h: MODEL_SIZE,
            out_w: MODEL_SIZE,
            spatial_scale: 1.0,
            sampling_ratio: -1,
            aligned: false,
        };
        let mut crops: Vec<Vec<f32>> = Vec::new();
        for f in frames {
            let map = FeatureMap::chw(&f.pixels, 3, MODEL_SIZE, MODEL_SIZE);
            for b in &f.boxes_224 {
                crops.push(roi_align(&map, enlarge_box(*b, BOX_ENLARGE), &params));
            }
        }
        let mut object_vecs: Vec<Vec<f32>> = Vec::with_capacity(crops.len());
        for chunk in crops.chunks(CROP_BATCH) {
            let refs: Vec<&[f32]> = chunk.iter().map(|c| c.as_slice()).collect();
            let t = self.backbone.forward(&pixel_batch(&refs, self.backbone.device())?)?;
            let n = t.dim(1)?;
            let mean = t.narrow(1, 1, n - 1)?.mean(1)?.to_dtype(DType::F32)?;
            object_vecs.extend(mean.to_vec2::<f32>()?);
        }
        let mut it = object_vecs.into_iter();
        Ok(frames
            .iter()
            .zip(cls)
            .map(|(f, place)| FrameVectors { place, objects: it.by_ref().take(f.boxes_224.len()).collect() })
            .collect())
    }
}

/// 1x1 RoIAlign of each frame's enlarged boxes over its patch-token map (spatial scale
/// grid/224), the AoMSG object features.
pub fn roi_features(tokens: &Tensor, frames: &[PreparedFrame]) -> Result<Vec<Vec<Vec<f32>>>> {
    let (b, l, d) = tokens.dims3()?;
    let side = ((l - 1) as f64).sqrt() as usize;
    if side * side != l - 1 {
        candle_core::bail!("{} patch tokens do not form a square grid", l - 1);
    }
    let params = RoiAlignParams {
        out_h: 1,
        out_w: 1,
        spatial_scale: (side as f64 / MODEL_SIZE as f64) as f32,
        sampling_ratio: -1,
        aligned: false,
    };
    let mut out = Vec::with_capacity(b);
    for (i, f) in frames.iter().enumerate() {
        if f.boxes_224.is_empty() {
            out.push(Vec::new());
            continue;
        }
        let patches: Vec<f32> = tokens.get(i)?.narrow(0, 1, l - 1)?.to_dtype(DType::F32)?.flatten_all()?.to_vec1()?;
        let map = FeatureMap::hwc(&patches, d, side, side);
        out.push(f.boxes_224.iter().map(|bx| roi_align(&map, enlarge_box(*bx, BOX_ENLARGE), &params)).collect());
    }
    Ok(out)
}

impl Embedder {
    /// Loads the models a mode needs: DINOv2 from `dinov2_dir`, and for AoMSG the decoder
    /// checkpoint (either form). The only way weights become an [`Embedder`].
    pub fn load(
        mode: Mode,
        dinov2_dir: &std::path::Path,
        aomsg_file: Option<&std::path::Path>,
        device: &Device,
        numerics: impl Into<super::kernels::gemm::Numerics>,
    ) -> std::result::Result<Self, super::weights::WeightsError> {
        use super::weights::{dinov2_weights_file, load_aomsg, load_dinov2, WeightsError};
        let numerics = numerics.into();
        let backbone = load_dinov2(dinov2_dir, device, numerics)?;
        let (config, weights) = (dinov2_dir.join("config.json"), dinov2_weights_file(dinov2_dir)?);
        let aomsg_sidecar = aomsg_file.and_then(|f| f.parent()).map(|d| d.join("config.json"));
        let mut files = vec![("dinov2-config", config.as_path()), ("dinov2", weights.as_path())];
        let (head, head_path) = match mode {
            Mode::Direct => (Head::Direct, dinov2_dir),
            Mode::Aomsg => {
                let file = aomsg_file.ok_or_else(|| WeightsError::Config {
                    path: dinov2_dir.to_path_buf(),
                    msg: "mode aomsg needs an AoMSG checkpoint (--aomsg)".into(),
                })?;
                files.push(("aomsg", file));
                // Its sidecar config (head count) is part of the model too.
                if let Some(sidecar) = aomsg_sidecar.as_deref().filter(|p| p.is_file()) {
                    files.push(("aomsg-config", sidecar));
                }
                (Head::Aomsg(load_aomsg(file, device, numerics.dtype)?), file)
            }
        };
        let digest = super::weights::weights_digest(&files)?;
        let mut embedder = Self::assemble(backbone, head).map_err(|msg| WeightsError::Config {
            path: head_path.to_path_buf(),
            msg: format!("{msg} (DINOv2 from {})", dinov2_dir.display()),
        })?;
        embedder.weights_digest = Some(digest);
        Ok(embedder)
    }
}

impl Mode {
    /// The published similarity thresholds of the mode, `(place, object)`: the one place
    /// they are defined.
    pub fn published_thresholds(self) -> (f32, f32) {
        match self {
            Mode::Aomsg => (0.3, 0.2),
            Mode::Direct => (0.5, 0.3),
        }
    }
}

#[cfg(test)]
mod identity_tests {
    use super::*;

    fn id(weights: Option<&str>, mode: Mode, dim: usize) -> ModelIdentity {
        ModelIdentity { weights: weights.map(str::to_string), mode, output_dim: dim }
    }

    #[test]
    fn every_difference_is_named() {
        let a = id(Some("aaaaaaaaaaaaaaaa"), Mode::Aomsg, 1024);
        assert_eq!(a.mismatch(&a.clone()), None);
        let why = a.mismatch(&id(Some("bbbbbbbbbbbbbbbb"), Mode::Direct, 768)).unwrap();
        assert!(why.contains("mode aomsg vs direct") && why.contains("1024-d vectors vs 768-d"), "{why}");
        assert!(why.contains("weights aaaaaaaaaaaa vs bbbbbbbbbbbb"), "{why}");
        assert!(a.mismatch(&id(None, Mode::Aomsg, 1024)).unwrap().contains("in-memory"));
    }
}
