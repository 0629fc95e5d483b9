//! Sine position embeddings: the 2-d image one (`GroundingDinoSinePositionEmbedding`) and the per-coordinate
//! one (`get_sine_pos_embed`) used for text position ids in the encoder and reference boxes in the decoder.

use candle_core::{DType, Device, Result, Tensor, D};

/// `temperature ** (2 * floor(i / 2) / dim)` for i in 0..dim, as f32.
fn dim_t(dim: usize, temperature: f64, device: &Device) -> Result<Tensor> {
    let v: Vec<f32> = (0..dim).map(|i| temperature.powf((2 * (i / 2)) as f64 / dim as f64) as f32).collect();
    Tensor::from_vec(v, dim, device)
}

/// [..., n] -> [..., n]: sin on even, cos on odd indices of the last dim (interleaved, as torch's
/// `stack((x[..., 0::2].sin(), x[..., 1::2].cos()), -1).flatten(-2)`).
fn sin_cos_interleaved(x: &Tensor) -> Result<Tensor> {
    let mut dims = x.dims().to_vec();
    let n = dims.pop().unwrap_or(0);
    if !n.is_multiple_of(2) {
        candle_core::bail!("sine embedding needs an even feature count, got {n}");
    }
    let mut paired = dims.clone();
    paired.extend([n / 2, 2]);
    let x = x.reshape(paired)?;
    let sin = x.narrow(D::Minus1, 0, 1)?.sin()?;
    let cos = x.narrow(D::Minus1, 1, 1)?.cos()?;
    Tensor::cat(&[sin, cos], D::Minus1)?.flatten_from(dims.len())
}

/// `GroundingDinoSinePositionEmbedding` for a pixel mask [B, H, W] (nonzero on real pixels):
/// returns [B, 2 * embedding_dim, H, W] = cat(pos_y, pos_x) over channels. `embedding_dim` is d_model / 2 and
/// `temperature` is `config.positional_embedding_temperature` (20 for GroundingDINO).
pub fn sine_position_embedding(mask: &Tensor, embedding_dim: usize, temperature: f64) -> Result<Tensor> {
    let (_, h, w) = mask.dims3()?;
    let mask = mask.ne(0u8)?.to_dtype(DType::F32)?;
    let scale = 2.0 * std::f64::consts::PI;
    let eps = 1e-6;
    let y = mask.cumsum(1)?;
    let x = mask.cumsum(2)?;
    let y = (y.broadcast_div(&(y.narrow(1, h - 1, 1)? + eps)?)? * scale)?;
    let x = (x.broadcast_div(&(x.narrow(2, w - 1, 1)? + eps)?)? * scale)?;
    let dt = dim_t(embedding_dim, temperature, mask.device())?;
    let pos_y = sin_cos_interleaved(&y.unsqueeze(D::Minus1)?.broadcast_div(&dt)?)?;
    let pos_x = sin_cos_interleaved(&x.unsqueeze(D::Minus1)?.broadcast_div(&dt)?)?;
    Tensor::cat(&[pos_y, pos_x], D::Minus1)?.permute((0, 3, 1, 2))?.contiguous()
}

/// `get_sine_pos_embed`: positions [..., n] (any numeric dtype) -> [..., n * num_pos_feats], each coordinate
/// c giving `x * 2pi / dim_t` with sin/cos interleaved, concatenated in coordinate order; `exchange_xy` swaps the
/// first two blocks (so a box (x, y, w, h) gives (pos y, pos x, pos w, pos h)). The text enhancer uses
/// (num_pos_feats = d_model, 10000, false) on position ids [B, T, 1]; the decoder (d_model / 2, 10000, true) on
/// reference boxes [B, Q, 4].
pub fn get_sine_pos_embed(pos: &Tensor, num_pos_feats: usize, temperature: f64, exchange_xy: bool) -> Result<Tensor> {
    let pos = pos.to_dtype(DType::F32)?;
    let n = pos.dim(D::Minus1)?;
    let dt = dim_t(num_pos_feats, temperature, pos.device())?;
    let scale = 2.0 * std::f64::consts::PI;
    let mut parts = (0..n)
        .map(|c| sin_cos_interleaved(&(pos.narrow(D::Minus1, c, 1)? * scale)?.broadcast_div(&dt)?))
        .collect::<Result<Vec<_>>>()?;
    if exchange_xy && n >= 2 {
        parts.swap(0, 1);
    }
    Tensor::cat(&parts, D::Minus1)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn image_embedding_matches_formula() -> Result<()> {
        let dev = Device::Cpu;
        // 3x4 map whose last row and column are padding.
        let mask: Vec<u8> = (0..12).map(|i| u8::from(i / 4 < 2 && i % 4 < 3)).collect();
        let mask = Tensor::from_vec(mask, (1, 3, 4), &dev)?;
        let e = sine_position_embedding(&mask, 4, 20.0)?;
        assert_eq!(e.dims(), &[1, 8, 3, 4]);
        let e = e.get(0)?.to_vec3::<f32>()?;
        let two_pi = 2.0 * std::f64::consts::PI;
        // Pixel (row 1, col 2): y cumsum 2 of 2, x cumsum 3 of 3.
        let y = 2.0 / (2.0 + 1e-6) * two_pi;
        let x = 3.0 / (3.0 + 1e-6) * two_pi;
        let dt = [1.0, 1.0, 20f64.sqrt(), 20f64.sqrt()];
        let want = [
            (y / dt[0]).sin(),
            (y / dt[1]).cos(),
            (y / dt[2]).sin(),
            (y / dt[3]).cos(),
            (x / dt[0]).sin(),
            (x / dt[1]).cos(),
            (x / dt[2]).sin(),
            (x / dt[3]).cos(),
        ];
        for (c, w) in want.iter().enumerate() {
            assert!((e[c][1][2] as f64 - w).abs() < 1e-5, "channel {c}: {} vs {w}", e[c][1][2]);
        }
        Ok(())
    }

    #[test]
    fn coordinate_embedding_orders_blocks() -> Result<()> {
        let dev = Device::Cpu;
        let pos = Tensor::new(&[[[0.1f32, 0.7, 0.2, 0.3]]], &dev)?;
        let e = get_sine_pos_embed(&pos, 4, 10000.0, true)?.flatten_all()?.to_vec1::<f32>()?;
        assert_eq!(e.len(), 16);
        let two_pi = 2.0 * std::f64::consts::PI;
        // First block is y = 0.7 because of exchange_xy; dims 2,3 use dim_t = 10000^(2/4) = 100.
        assert!((e[0] as f64 - (0.7 * two_pi).sin()).abs() < 1e-6);
        assert!((e[3] as f64 - (0.7 * two_pi / 100.0).cos()).abs() < 1e-6);
        assert!((e[4] as f64 - (0.1 * two_pi).sin()).abs() < 1e-6);
        assert!((e[13] as f64 - (0.3 * two_pi).cos()).abs() < 1e-6);
        Ok(())
    }
}
