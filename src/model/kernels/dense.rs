//! The ViT's projections (`y = x W^T + b`) and its attention core, each run by the fastest
//! kernel this build has: MKL (f32 or bf16, see `gemm.rs`) for f32 CPU tensors in an MKL
//! build (the default, `cfg(msg_mkl)`), else candle's matmul. One type per job so the
//! layers need not know which.

use candle_core::{CpuStorage, CustomOp1, DType, Layout, Result, Shape, Tensor};
use candle_nn::VarBuilder;

use super::gemm::{Activation, GemmPrecision};

/// Whether `t` can take the MKL path: f32 on the CPU in an MKL build.
fn mkl_capable(t: &Tensor) -> bool {
    super::gemm::HAS_MKL && t.device().is_cpu() && t.dtype() == DType::F32
}

enum Kernel {
    /// candle matmul against W^T (k x n), contiguous.
    Candle { weight_t: Tensor, bias: Option<Tensor> },
    /// MKL on CPU slices; the weight packed in its arithmetic.
    #[cfg(msg_mkl)]
    Mkl { weight: super::gemm::PackedWeight, bias: Option<Vec<f32>> },
}

pub struct Dense {
    n: usize,
    k: usize,
    kernel: Kernel,
}

impl Dense {
    /// `weight` is (n, k) as PyTorch stores `Linear.weight`. bf16 needs the MKL kernels
    /// (callers check `gemm::unavailable_reason` first, so this is an internal error).
    pub fn new(weight: &Tensor, bias: Option<&Tensor>, precision: GemmPrecision) -> Result<Self> {
        let (n, k) = weight.dims2()?;
        if let Some(b) = bias {
            if b.dims1()? != n {
                candle_core::bail!("dense: bias of {} for {n} outputs", b.dims1()?);
            }
        }
        #[cfg(msg_mkl)]
        if mkl_capable(weight) {
            let w: Vec<f32> = weight.flatten_all()?.to_vec1()?;
            let bias = bias.map(|b| b.to_dtype(DType::F32)?.to_vec1::<f32>()).transpose()?;
            return Ok(Self {
                n,
                k,
                kernel: Kernel::Mkl { weight: super::gemm::PackedWeight::new(&w, n, k, precision), bias },
            });
        }
        if precision != GemmPrecision::F32 {
            candle_core::bail!("dense: {precision:?} GEMM needs f32 CPU tensors in an mkl build");
        }
        Ok(Self { n, k, kernel: Kernel::Candle { weight_t: weight.t()?.contiguous()?, bias: bias.cloned() } })
    }

    /// `nn.Linear(inp, out)` with bias, from `weight` (out x inp) and `bias` under `vb`.
    pub fn linear(vb: VarBuilder, inp: usize, out: usize, precision: GemmPrecision) -> Result<Self> {
        Self::new(&vb.get((out, inp), "weight")?, Some(&vb.get(out, "bias")?), precision)
    }

    /// The packed weight and bias, when this projection runs on MKL.
    #[cfg(msg_mkl)]
    pub fn mkl_projection(&self) -> Option<super::fused_layer::Projection<'_>> {
        match &self.kernel {
            Kernel::Mkl { weight, bias } => Some(super::fused_layer::Projection { weight, bias: bias.as_deref() }),
            Kernel::Candle { .. } => None,
        }
    }

    /// (..., k) -> (..., n).
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let dims = x.dims().to_vec();
        if dims.last() != Some(&self.k) {
            candle_core::bail!("dense: input {:?}, expected last dim {}", dims, self.k);
        }
        let m = x.elem_count() / self.k;
        let x2 = x.reshape((m, self.k))?;
        let y = match &self.kernel {
            Kernel::Candle { weight_t, bias } => {
                let y = x2.matmul(weight_t)?;
                match bias {
                    Some(b) => y.broadcast_add(b)?,
                    None => y,
                }
            }
            #[cfg(msg_mkl)]
            Kernel::Mkl { .. } => x2.contiguous()?.apply_op1_no_bwd(self)?,
        };
        let mut out = dims;
        *out.last_mut().expect("checked above") = self.n;
        y.reshape(out)
    }
}

fn contiguous_f32<'a>(s: &'a CpuStorage, l: &Layout, what: &str) -> Result<&'a [f32]> {
    match (s, l.contiguous_offsets()) {
        (CpuStorage::F32(v), Some((a, b))) => Ok(&v[a..b]),
        _ => Err(candle_core::Error::Msg(format!("{what}: needs contiguous f32 CPU input"))),
    }
}

impl CustomOp1 for Dense {
    fn name(&self) -> &'static str {
        "dense-mkl"
    }

    #[cfg(msg_mkl)]
    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = contiguous_f32(s, l, "dense")?;
        let m = x.len() / self.k;
        let Kernel::Mkl { weight, bias } = &self.kernel else { candle_core::bail!("dense: not an MKL projection") };
        let y = super::gemm::linear(x, m, weight, bias.as_deref());
        Ok((CpuStorage::F32(y), Shape::from((m, self.n))))
    }

    #[cfg(not(msg_mkl))]
    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let _ = contiguous_f32(s, l, "dense")?;
        candle_core::bail!("dense: MKL kernel in a build without mkl")
    }
}

/// `fc2(act(fc1(x)))`, fused per row block when both projections run on MKL.
pub struct Mlp {
    pub fc1: Dense,
    pub act: Activation,
    pub fc2: Dense,
}

impl Mlp {
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        #[cfg(msg_mkl)]
        if let (Kernel::Mkl { .. }, Kernel::Mkl { .. }) = (&self.fc1.kernel, &self.fc2.kernel) {
            let dims = x.dims().to_vec();
            if dims.last() != Some(&self.fc1.k) {
                candle_core::bail!("mlp: input {:?}, expected last dim {}", dims, self.fc1.k);
            }
            let m = x.elem_count() / self.fc1.k;
            let y = x.reshape((m, self.fc1.k))?.contiguous()?.apply_op1_no_bwd(self)?;
            let mut out = dims;
            *out.last_mut().expect("checked above") = self.fc2.n;
            return y.reshape(out);
        }
        let h = self.fc1.forward(x)?;
        let h = match self.act {
            Activation::GeluErf => super::ops::gelu_erf(&h)?,
            Activation::Relu => h.relu()?,
        };
        self.fc2.forward(&h)
    }
}

impl CustomOp1 for Mlp {
    fn name(&self) -> &'static str {
        "fused-mlp-mkl"
    }

    #[cfg(msg_mkl)]
    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = contiguous_f32(s, l, "mlp")?;
        let m = x.len() / self.fc1.k;
        let (Kernel::Mkl { weight: w1, bias: b1 }, Kernel::Mkl { weight: w2, bias: b2 }) =
            (&self.fc1.kernel, &self.fc2.kernel)
        else {
            candle_core::bail!("mlp: not MKL projections")
        };
        let y = super::gemm::mlp(x, m, w1, b1.as_deref(), self.act, w2, b2.as_deref());
        Ok((CpuStorage::F32(y), Shape::from((m, self.fc2.n))))
    }

    #[cfg(not(msg_mkl))]
    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let _ = contiguous_f32(s, l, "mlp")?;
        candle_core::bail!("mlp: MKL kernel in a build without mkl")
    }
}

/// Multi-head self-attention core over a packed projection: `qkv` is (b, n, 3 * heads *
/// head_dim) with q, k, v blocks in that order; returns softmax(q k^T * scale) v as
/// (b, n, heads * head_dim), heads concatenated.
pub struct SelfAttention {
    pub heads: usize,
    pub head_dim: usize,
    pub precision: GemmPrecision,
}

impl SelfAttention {
    pub fn forward(&self, qkv: &Tensor) -> Result<Tensor> {
        let (b, n, three_d) = qkv.dims3()?;
        let d = self.heads * self.head_dim;
        if three_d != 3 * d {
            candle_core::bail!("attention: qkv width {three_d}, expected {}", 3 * d);
        }
        if mkl_capable(qkv) {
            return qkv.contiguous()?.apply_op1_no_bwd(self);
        }
        if self.precision != GemmPrecision::F32 {
            candle_core::bail!("attention: {:?} needs f32 CPU tensors in an mkl build", self.precision);
        }
        let qkv = qkv.reshape((b, n, 3, self.heads, self.head_dim))?.permute((2, 0, 3, 1, 4))?;
        let q = qkv.get(0)?.contiguous()?;
        let k = qkv.get(1)?.contiguous()?;
        let v = qkv.get(2)?.contiguous()?;
        let scale = 1.0 / (self.head_dim as f64).sqrt();
        let probs = super::ops::scaled_softmax_last_dim(&q.matmul(&k.t()?)?, scale)?;
        probs.matmul(&v)?.transpose(1, 2)?.reshape((b, n, d))
    }
}

impl CustomOp1 for SelfAttention {
    fn name(&self) -> &'static str {
        "self-attention-mkl"
    }

    #[cfg(msg_mkl)]
    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let qkv = contiguous_f32(s, l, "attention")?;
        let (b, n, _) = l.shape().dims3()?;
        let out = super::gemm::self_attention(qkv, b, n, self.heads, self.head_dim, self.precision);
        Ok((CpuStorage::F32(out), Shape::from((b, n, self.heads * self.head_dim))))
    }

    #[cfg(not(msg_mkl))]
    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let _ = contiguous_f32(s, l, "attention")?;
        candle_core::bail!("attention: MKL kernel in a build without mkl")
    }
}

#[cfg(all(test, msg_mkl))]
mod tests {
    use super::*;
    use candle_core::Device;

    fn rel_err(a: &Tensor, b: &Tensor) -> f32 {
        let d = (a - b).unwrap().sqr().unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap();
        let n = b.sqr().unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap();
        (d / n).sqrt()
    }

    /// bf16 rounds inputs to 8 significant bits: relative error ~ 2^-9 per product, far
    /// below 1e-2 over a sum; f32 MKL matches candle's matmul to rounding.
    #[test]
    fn mkl_kernels_match_candle_in_f32_and_approximately_in_bf16() {
        if super::super::gemm::unavailable_reason(GemmPrecision::Bf16).is_some() {
            return;
        }
        let (b, n, heads, hd) = (3, 257, 4, 16);
        let d = heads * hd;
        let x = Tensor::randn(0f32, 1.0, (b, n, d), &Device::Cpu).unwrap();
        let w = Tensor::randn(0f32, 0.2, (3 * d, d), &Device::Cpu).unwrap();
        let bias = Tensor::randn(0f32, 0.1, 3 * d, &Device::Cpu).unwrap();
        let reference = x
            .reshape((b * n, d))
            .unwrap()
            .matmul(&w.t().unwrap())
            .unwrap()
            .broadcast_add(&bias)
            .unwrap()
            .reshape((b, n, 3 * d))
            .unwrap();
        let f = Dense::new(&w, Some(&bias), GemmPrecision::F32).unwrap().forward(&x).unwrap();
        let h = Dense::new(&w, Some(&bias), GemmPrecision::Bf16).unwrap().forward(&x).unwrap();
        assert!(rel_err(&f, &reference) < 1e-6, "f32 linear {}", rel_err(&f, &reference));
        assert!(rel_err(&h, &reference) < 1e-2, "bf16 linear {}", rel_err(&h, &reference));
        let core = |p| SelfAttention { heads, head_dim: hd, precision: p };
        // candle's path: permute heads, matmul, softmax, matmul.
        let qkv = reference.reshape((b, n, 3, heads, hd)).unwrap().permute((2, 0, 3, 1, 4)).unwrap();
        let (q, k, v) = (
            qkv.get(0).unwrap().contiguous().unwrap(),
            qkv.get(1).unwrap().contiguous().unwrap(),
            qkv.get(2).unwrap().contiguous().unwrap(),
        );
        let probs = candle_nn::ops::softmax_last_dim(
            &(q.matmul(&k.t().unwrap()).unwrap() * (1.0 / (hd as f64).sqrt())).unwrap(),
        )
        .unwrap();
        let want = probs.matmul(&v).unwrap().transpose(1, 2).unwrap().reshape((b, n, d)).unwrap();
        let af = core(GemmPrecision::F32).forward(&reference).unwrap();
        let ab = core(GemmPrecision::Bf16).forward(&reference).unwrap();
        assert!(rel_err(&af, &want) < 1e-5, "f32 attention {}", rel_err(&af, &want));
        assert!(rel_err(&ab, &want) < 2e-2, "bf16 attention {}", rel_err(&ab, &want));
        // The fused MLP equals its two projections with GELU between.
        let w1 = Tensor::randn(0f32, 0.2, (4 * d, d), &Device::Cpu).unwrap();
        let w2 = Tensor::randn(0f32, 0.2, (d, 4 * d), &Device::Cpu).unwrap();
        let (b1, b2) = (
            Tensor::randn(0f32, 0.1, 4 * d, &Device::Cpu).unwrap(),
            Tensor::randn(0f32, 0.1, d, &Device::Cpu).unwrap(),
        );
        // The fused MLP equals its two projections with the activation between, on both
        // activations and both precisions (an odd row count leaves a short last block).
        let x = Tensor::randn(0f32, 1.0, (b, n + 3, d), &Device::Cpu).unwrap();
        for act in [Activation::GeluErf, Activation::Relu] {
            let h = x.reshape((b * (n + 3), d)).unwrap().matmul(&w1.t().unwrap()).unwrap().broadcast_add(&b1).unwrap();
            let h = match act {
                Activation::GeluErf => h.gelu_erf().unwrap(),
                Activation::Relu => h.relu().unwrap(),
            };
            let plain = h.matmul(&w2.t().unwrap()).unwrap().broadcast_add(&b2).unwrap().reshape((b, n + 3, d)).unwrap();
            for (p, tol) in [(GemmPrecision::F32, 1e-5), (GemmPrecision::Bf16, 1e-2)] {
                let mlp = Mlp {
                    fc1: Dense::new(&w1, Some(&b1), p).unwrap(),
                    act,
                    fc2: Dense::new(&w2, Some(&b2), p).unwrap(),
                };
                let got = mlp.forward(&x).unwrap();
                assert!(rel_err(&got, &plain) < tol, "{p:?} {act:?} mlp {}", rel_err(&got, &plain));
            }
        }
    }
}
