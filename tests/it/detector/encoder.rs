//! Encoder against the fixture case 41069025_589.877, fed with the reference's own input projections.

use super::common;

use candle_core::{DType, Device, Module, Tensor};
use candle_nn::VarBuilder;
use msg_server::model::detector::config::GroundingDinoConfig;
use msg_server::model::detector::encoder::Encoder;
use msg_server::model::kernels::gemm::GemmPrecision;

/// `F.interpolate(mask[None].float(), size=(h, w))` (mode "nearest"): source index floor(dst * in / out) in f32.
fn nearest_mask(mask: &Tensor, h: usize, w: usize) -> anyhow::Result<Tensor> {
    let (b, ih, iw) = mask.dims3()?;
    let m: Vec<Vec<Vec<u8>>> = mask.to_dtype(DType::U8)?.to_vec3()?;
    let index = |dst: usize, inp: usize, out: usize| -> usize {
        let scale = inp as f32 / out as f32;
        ((dst as f32 * scale).floor() as usize).min(inp - 1)
    };
    let mut out = Vec::with_capacity(b * h * w);
    for plane in &m {
        for y in 0..h {
            for x in 0..w {
                out.push(plane[index(y, ih, h)][index(x, iw, w)]);
            }
        }
    }
    Ok(Tensor::from_vec(out, (b, h, w), mask.device())?)
}

#[test]
fn encoder_matches_fixture() -> anyhow::Result<()> {
    if crate::common::shared_dir().is_none() {
        return Ok(());
    }
    let dev = Device::Cpu;
    let cfg = GroundingDinoConfig::from_file(&common::model_dir().join("config.json"))?;
    let weights = common::model_dir().join("model.safetensors");
    let vb = unsafe { VarBuilder::from_mmaped_safetensors(&[weights], DType::F32, &dev)? };
    let ex = common::expected("41069025_589.877");
    let get = |k: &str| ex.get(k).cloned().unwrap_or_else(|| panic!("fixture tensor {k}"));

    let features: Vec<Tensor> = (0..4).map(|l| get(&format!("input_proj_level{l}"))).collect();
    let (_, _, h3, w3) = features[3].dims4()?;
    let mut masks: Vec<Tensor> = (2..5).map(|s| get(&format!("backbone_mask{s}"))).collect();
    masks.push(nearest_mask(&get("pixel_mask"), h3, w3)?);

    let proj = candle_nn::linear(cfg.text_config.hidden_size, cfg.d_model, vb.pp("model.text_projection"))?;
    let text = proj.forward(&get("text_backbone_last_hidden_state"))?;

    let encoder = Encoder::new(vb.pp("model.encoder"), &cfg, GemmPrecision::F32)?;
    let t0 = std::time::Instant::now();
    let out = encoder.forward(
        &features,
        &masks,
        &text,
        &get("attention_mask"),
        &get("text_self_attention_mask"),
        &get("text_position_ids"),
    )?;
    eprintln!("encoder forward: {:?}", t0.elapsed());

    assert_eq!(out.spatial_shapes, vec![(100, 134), (50, 67), (25, 34), (13, 17)]);
    assert_eq!(out.level_start_index, vec![0, 13400, 16750, 17600]);
    assert_eq!(out.mask_flatten.dims(), &[1, 17821]);

    let (max_v, mean_v) = common::errors(&out.vision, &get("encoder_last_hidden_state_vision"));
    let (max_t, mean_t) = common::errors(&out.text, &get("encoder_last_hidden_state_text"));
    eprintln!("encoder_last_hidden_state_vision: max {max_v:.3e} mean {mean_v:.3e}");
    eprintln!("encoder_last_hidden_state_text:   max {max_t:.3e} mean {mean_t:.3e}");
    assert!(max_v <= 1e-3 && mean_v <= 5e-5, "vision: max {max_v} mean {mean_v}");
    assert!(max_t <= 1e-3 && mean_t <= 5e-5, "text: max {max_t} mean {mean_t}");
    Ok(())
}
