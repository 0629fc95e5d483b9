//! Row-major GEMM kernels on CPU slices for the ViT's large products, where candle's generic
//! matmul is slowest: Intel MKL (`cfg(msg_mkl)`, set by build.rs) in f32, or in bf16 with f32 accumulation,
//! which MKL runs on AMX tiles where the CPU has them; the f32 products go to oneDNN instead
//! where it is linked and the CPU is not Intel's ([`f32_kernel`], `onednn.rs`). Threading is
//! ours: the M rows are split across rayon's pool and each part calls a single-threaded GEMM.
//!
//! Without MKL (a portable build) only [`GemmPrecision::F32`] exists in name: callers fall back
//! to candle's matmul (see `dense.rs`).

#[cfg(msg_mkl)]
use rayon::prelude::*;

/// The arithmetic of the large GEMMs; everything else (norms, softmax, GELU, residuals)
/// stays f32 in both.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum GemmPrecision {
    /// f32 inputs and accumulation: the published numerics.
    #[default]
    F32,
    /// Inputs rounded to bf16 (nearest even), products accumulated in f32: PyTorch's bf16
    /// autocast for linear layers, but with f32 outputs.
    Bf16,
}

/// The nonlinearity between a fused MLP's two projections.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Activation {
    /// torch's default `nn.GELU` (DINOv2, Swin).
    GeluErf,
    /// `nn.ReLU` (GroundingDINO's encoder and decoder FFNs).
    Relu,
}

/// The dtype the model's tensors are held in, and the arithmetic of its large GEMMs.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Numerics {
    pub dtype: candle_core::DType,
    pub gemm: GemmPrecision,
}

impl From<candle_core::DType> for Numerics {
    fn from(dtype: candle_core::DType) -> Self {
        Self { dtype, gemm: GemmPrecision::F32 }
    }
}

/// Why a precision cannot run in this build on this CPU, if it cannot.
pub fn unavailable_reason(p: GemmPrecision) -> Option<String> {
    refusal(p, cfg!(msg_mkl), super::cpu::has_bf16())
}

/// Why `p` cannot run given what the build and the CPU have: a function of its inputs, so
/// every build's refusal is unit-tested in every build (CI builds only the MKL one).
fn refusal(p: GemmPrecision, built_with_mkl: bool, cpu_bf16: bool) -> Option<String> {
    match p {
        GemmPrecision::F32 => None,
        GemmPrecision::Bf16 if !built_with_mkl => {
            Some("bf16 on the CPU needs MKL's bf16 GEMM, and this binary was built without MKL (MSG_NO_MKL, or MKL could not be found or fetched: see the build's warning and docs/performance.md)".into())
        }
        GemmPrecision::Bf16 if !cpu_bf16 => {
            Some("bf16 on the CPU needs AVX512-BF16 or AMX-BF16 (this CPU has neither)".into())
        }
        GemmPrecision::Bf16 => None,
    }
}

/// True when this build carries the MKL kernels.
pub const HAS_MKL: bool = cfg!(msg_mkl);

/// True when build.rs linked oneDNN for the f32 products (see `onednn.rs`).
pub const HAS_ONEDNN: bool = cfg!(msg_dnnl);

/// The linked oneDNN's version ("3.2.0 (04b180b)"), or None in a build without it.
pub fn onednn_version() -> Option<String> {
    #[cfg(msg_dnnl)]
    return Some(super::onednn::version());
    #[cfg(not(msg_dnnl))]
    None
}

/// The library that runs the f32 products of an MKL build.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum F32Kernel {
    Mkl,
    OneDnn,
}

impl F32Kernel {
    pub fn name(self) -> &'static str {
        match self {
            F32Kernel::Mkl => "mkl",
            F32Kernel::OneDnn => "onednn",
        }
    }
}

/// Chosen once per process: `MSG_F32_GEMM=mkl|onednn` where set (oneDNN only if linked),
/// else oneDNN where linked and the CPU is not Intel's (MKL keeps its AVX-512 kernels for
/// Intel CPUs), else MKL. Both give the f32 products to within rounding order.
pub fn f32_kernel() -> F32Kernel {
    static KERNEL: std::sync::OnceLock<F32Kernel> = std::sync::OnceLock::new();
    *KERNEL.get_or_init(|| {
        let wanted = std::env::var("MSG_F32_GEMM").ok();
        let kernel = match wanted.as_deref().map(str::trim) {
            Some("mkl") => F32Kernel::Mkl,
            Some("onednn") if HAS_ONEDNN => F32Kernel::OneDnn,
            Some("onednn") => {
                tracing::warn!("MSG_F32_GEMM=onednn, but this binary was built without oneDNN: using MKL");
                F32Kernel::Mkl
            }
            Some(other) if !other.is_empty() => {
                tracing::warn!(value = other, "MSG_F32_GEMM is neither mkl nor onednn: choosing by CPU");
                default_f32_kernel()
            }
            _ => default_f32_kernel(),
        };
        let onednn = onednn_version().unwrap_or_else(|| "not linked".into());
        tracing::info!(kernel = kernel.name(), onednn, "f32 GEMM kernel");
        kernel
    })
}

fn default_f32_kernel() -> F32Kernel {
    if HAS_ONEDNN && !super::cpu::is_intel() {
        F32Kernel::OneDnn
    } else {
        F32Kernel::Mkl
    }
}

pub use super::rows::{bf16_bits, to_bf16};

/// A matrix operand: row-major rows of `cols` values, `ld` apart.
#[derive(Clone, Copy)]
pub struct Operand<'a, T> {
    pub data: &'a [T],
    pub ld: usize,
}

#[cfg(msg_mkl)]
pub mod mkl {
    //! The MKL entry points used (LP64: MKL_INT is i32), and safe row-major wrappers.
    use super::Operand;

    const ROW_MAJOR: i32 = 101;
    const NO_TRANS: i32 = 111;
    const TRANS: i32 = 112;

    extern "C" {
        fn syscall(number: i64, ...) -> i64;
        fn cblas_sgemm(
            layout: i32,
            ta: i32,
            tb: i32,
            m: i32,
            n: i32,
            k: i32,
            alpha: f32,
            a: *const f32,
            lda: i32,
            b: *const f32,
            ldb: i32,
            beta: f32,
            c: *mut f32,
            ldc: i32,
        );
        fn cblas_sgemm_pack_get_size(identifier: i32, m: i32, n: i32, k: i32) -> usize;
        fn cblas_sgemm_pack(
            layout: i32,
            identifier: i32,
            trans: i32,
            m: i32,
            n: i32,
            k: i32,
            alpha: f32,
            src: *const f32,
            ld: i32,
            dest: *mut f32,
        );
        fn cblas_sgemm_compute(
            layout: i32,
            ta: i32,
            tb: i32,
            m: i32,
            n: i32,
            k: i32,
            a: *const f32,
            lda: i32,
            b: *const f32,
            ldb: i32,
            beta: f32,
            c: *mut f32,
            ldc: i32,
        );
        fn cblas_gemm_bf16bf16f32_pack_get_size(identifier: i32, m: i32, n: i32, k: i32) -> usize;
        fn cblas_gemm_bf16bf16f32_pack(
            layout: i32,
            identifier: i32,
            trans: i32,
            m: i32,
            n: i32,
            k: i32,
            src: *const u16,
            ld: i32,
            dest: *mut u16,
        );
        fn cblas_gemm_bf16bf16f32_compute(
            layout: i32,
            ta: i32,
            tb: i32,
            m: i32,
            n: i32,
            k: i32,
            alpha: f32,
            a: *const u16,
            lda: i32,
            b: *const u16,
            ldb: i32,
            beta: f32,
            c: *mut f32,
            ldc: i32,
        );
        fn cblas_gemm_bf16bf16f32(
            layout: i32,
            ta: i32,
            tb: i32,
            m: i32,
            n: i32,
            k: i32,
            alpha: f32,
            a: *const u16,
            lda: i32,
            b: *const u16,
            ldb: i32,
            beta: f32,
            c: *mut f32,
            ldc: i32,
        );
    }

    /// Linux hands out AMX tile state only to processes that ask (arch_prctl
    /// ARCH_REQ_XCOMP_PERM for XTILEDATA); without it MKL quietly runs AVX512-BF16 at a
    /// fraction of the speed. Asked once; a refusal just leaves that fallback.
    pub fn request_amx() -> bool {
        static GRANTED: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
        *GRANTED.get_or_init(|| {
            #[cfg(all(target_os = "linux", target_arch = "x86_64"))]
            {
                const SYS_ARCH_PRCTL: i64 = 158;
                const ARCH_REQ_XCOMP_PERM: i64 = 0x1023;
                const XFEATURE_XTILEDATA: i64 = 18;
                // SAFETY: a plain syscall with integer arguments; it touches no memory.
                let rc = unsafe { syscall(SYS_ARCH_PRCTL, ARCH_REQ_XCOMP_PERM, XFEATURE_XTILEDATA) };
                rc == 0
            }
            #[cfg(not(all(target_os = "linux", target_arch = "x86_64")))]
            {
                false
            }
        })
    }

    fn i(v: usize) -> i32 {
        i32::try_from(v).expect("GEMM dimension exceeds MKL's LP64 range")
    }

    /// Checks that `op` holds `rows` rows of `cols` values at stride `op.ld`.
    fn check<T>(op: &Operand<T>, rows: usize, cols: usize, what: &str) {
        assert!(op.ld >= cols, "{what}: ld {} < cols {cols}", op.ld);
        assert!(
            rows == 0 || op.data.len() >= (rows - 1) * op.ld + cols,
            "{what}: {} values for {rows}x{cols} at ld {}",
            op.data.len(),
            op.ld
        );
    }

    /// Bounds of an unpacked product's operands; false when there is nothing to compute.
    #[allow(clippy::too_many_arguments)]
    fn check_unpacked<T>(
        m: usize,
        n: usize,
        k: usize,
        a: &Operand<T>,
        b: &Operand<T>,
        b_transposed: bool,
        c: &[f32],
        ldc: usize,
    ) -> bool {
        check(a, m, k, "A");
        if b_transposed {
            check(b, n, k, "B")
        } else {
            check(b, k, n, "B")
        }
        assert!(ldc >= n && (m == 0 || c.len() >= (m - 1) * ldc + n), "C too small");
        m > 0 && n > 0
    }

    /// C (m x n) = A (m x k) . B' + beta C, where B' is B (k x n) or, with `b_transposed`,
    /// B is (n x k) and B' its transpose.
    #[allow(clippy::too_many_arguments)]
    pub fn sgemm(
        m: usize,
        n: usize,
        k: usize,
        a: Operand<f32>,
        b: Operand<f32>,
        b_transposed: bool,
        beta: f32,
        c: &mut [f32],
        ldc: usize,
    ) {
        if !check_unpacked(m, n, k, &a, &b, b_transposed, c, ldc) {
            return;
        }
        #[cfg(msg_dnnl)]
        if super::f32_kernel() == super::F32Kernel::OneDnn {
            // SAFETY: every operand was bounds-checked above for its row-major extent.
            return unsafe {
                crate::model::kernels::onednn::sgemm(
                    m,
                    n,
                    k,
                    a.data.as_ptr(),
                    a.ld,
                    b.data.as_ptr(),
                    b.ld,
                    b_transposed,
                    beta,
                    c.as_mut_ptr(),
                    ldc,
                )
            };
        }
        let tb = if b_transposed { TRANS } else { NO_TRANS };
        // SAFETY: every operand was bounds-checked above for its row-major extent.
        unsafe {
            cblas_sgemm(
                ROW_MAJOR,
                NO_TRANS,
                tb,
                i(m),
                i(n),
                i(k),
                1.0,
                a.data.as_ptr(),
                i(a.ld),
                b.data.as_ptr(),
                i(b.ld),
                beta,
                c.as_mut_ptr(),
                i(ldc),
            )
        }
    }

    const B_MATRIX: i32 = 162;
    const PACKED: i32 = 151;

    /// A weight B (n x k, row-major, used transposed) in MKL's internal layout for A
    /// operands of up to `m` rows: packed once, so no call re-lays it out.
    pub enum Packed {
        F32 {
            data: Vec<f32>,
            m: usize,
            n: usize,
            k: usize,
        },
        /// B as given (n x k), for oneDNN, which has no packed-B entry point in its C API.
        F32Plain {
            data: Vec<f32>,
            m: usize,
            n: usize,
            k: usize,
        },
        Bf16 {
            data: Vec<u16>,
            m: usize,
            n: usize,
            k: usize,
        },
    }

    impl Packed {
        pub fn f32(m: usize, n: usize, k: usize, b_nk: &[f32]) -> Self {
            assert_eq!(b_nk.len(), n * k);
            if super::f32_kernel() == super::F32Kernel::OneDnn {
                return Packed::F32Plain { data: b_nk.to_vec(), m, n, k };
            }
            // SAFETY: integer-only query.
            let bytes = unsafe { cblas_sgemm_pack_get_size(B_MATRIX, i(m), i(n), i(k)) };
            let mut data = vec![0f32; bytes.div_ceil(4)];
            // SAFETY: src holds n x k values at ld k; dest has the size MKL asked for.
            unsafe {
                cblas_sgemm_pack(
                    ROW_MAJOR,
                    B_MATRIX,
                    TRANS,
                    i(m),
                    i(n),
                    i(k),
                    1.0,
                    b_nk.as_ptr(),
                    i(k),
                    data.as_mut_ptr(),
                )
            };
            Packed::F32 { data, m, n, k }
        }

        pub fn bf16(m: usize, n: usize, k: usize, b_nk: &[u16]) -> Self {
            assert_eq!(b_nk.len(), n * k);
            request_amx();
            // SAFETY: integer-only query.
            let bytes = unsafe { cblas_gemm_bf16bf16f32_pack_get_size(B_MATRIX, i(m), i(n), i(k)) };
            let mut data = vec![0u16; bytes.div_ceil(2)];
            // SAFETY: as in `f32`.
            unsafe {
                cblas_gemm_bf16bf16f32_pack(
                    ROW_MAJOR,
                    B_MATRIX,
                    TRANS,
                    i(m),
                    i(n),
                    i(k),
                    b_nk.as_ptr(),
                    i(k),
                    data.as_mut_ptr(),
                )
            };
            Packed::Bf16 { data, m, n, k }
        }

        /// (max rows, n, k).
        pub fn dims(&self) -> (usize, usize, usize) {
            match *self {
                Packed::F32 { m, n, k, .. } | Packed::F32Plain { m, n, k, .. } | Packed::Bf16 { m, n, k, .. } => {
                    (m, n, k)
                }
            }
        }

        /// As [`Packed::gemm`] for A already rounded to bf16 (bf16 weights only).
        pub fn gemm_bf16_input(&self, rows: usize, a: Operand<u16>, beta: f32, c: &mut [f32], ldc: usize) {
            let Packed::Bf16 { data, m, n, k } = self else { panic!("gemm_bf16_input on f32 weights") };
            let (m, n, k) = (*m, *n, *k);
            check(&a, rows, k, "A");
            assert!(rows <= m, "packed for {m} rows, called with {rows}");
            assert!(ldc >= n && (rows == 0 || c.len() >= (rows - 1) * ldc + n), "C too small");
            if rows == 0 {
                return;
            }
            // SAFETY: operands bounds-checked; B is MKL's own packed buffer for n, k.
            unsafe {
                cblas_gemm_bf16bf16f32_compute(
                    ROW_MAJOR,
                    NO_TRANS,
                    PACKED,
                    i(rows),
                    i(n),
                    i(k),
                    1.0,
                    a.data.as_ptr(),
                    i(a.ld),
                    data.as_ptr(),
                    i(k),
                    beta,
                    c.as_mut_ptr(),
                    i(ldc),
                )
            }
        }

        /// C (rows x n) = A (rows x k) . B^T + beta C. `a` is f32; the bf16 form rounds it
        /// into `scratch` first.
        pub fn gemm(&self, rows: usize, a: Operand<f32>, scratch: &mut Vec<u16>, beta: f32, c: &mut [f32], ldc: usize) {
            let (m, n, k) = self.dims();
            check(&a, rows, k, "A");
            assert!(rows <= m, "packed for {m} rows, called with {rows}");
            assert!(ldc >= n && (rows == 0 || c.len() >= (rows - 1) * ldc + n), "C too small");
            if rows == 0 {
                return;
            }
            match self {
                // SAFETY: operands bounds-checked; B is MKL's own packed buffer for n, k.
                Packed::F32 { data, .. } => unsafe {
                    cblas_sgemm_compute(
                        ROW_MAJOR,
                        NO_TRANS,
                        PACKED,
                        i(rows),
                        i(n),
                        i(k),
                        a.data.as_ptr(),
                        i(a.ld),
                        data.as_ptr(),
                        i(k),
                        beta,
                        c.as_mut_ptr(),
                        i(ldc),
                    )
                },
                Packed::F32Plain { data, .. } => sgemm(rows, n, k, a, Operand { data, ld: k }, true, beta, c, ldc),
                Packed::Bf16 { data, .. } => {
                    // Every element is overwritten below: grow without re-zeroing each call.
                    if scratch.len() < rows * k {
                        scratch.resize(rows * k, 0);
                    }
                    let scratch = &mut scratch[..rows * k];
                    for (dst, src) in scratch.chunks_mut(k).zip(a.data.chunks(a.ld)) {
                        super::to_bf16(&src[..k], dst);
                    }
                    // SAFETY: as above; scratch holds rows x k at ld k.
                    unsafe {
                        cblas_gemm_bf16bf16f32_compute(
                            ROW_MAJOR,
                            NO_TRANS,
                            PACKED,
                            i(rows),
                            i(n),
                            i(k),
                            1.0,
                            scratch.as_ptr(),
                            i(k),
                            data.as_ptr(),
                            i(k),
                            beta,
                            c.as_mut_ptr(),
                            i(ldc),
                        )
                    }
                }
            }
        }
    }

    /// As [`sgemm`] with bf16 operands and f32 accumulation and output.
    #[allow(clippy::too_many_arguments)]
    pub fn gemm_bf16(
        m: usize,
        n: usize,
        k: usize,
        a: Operand<u16>,
        b: Operand<u16>,
        b_transposed: bool,
        beta: f32,
        c: &mut [f32],
        ldc: usize,
    ) {
        if !check_unpacked(m, n, k, &a, &b, b_transposed, c, ldc) {
            return;
        }
        request_amx();
        let tb = if b_transposed { TRANS } else { NO_TRANS };
        // SAFETY: as in sgemm.
        unsafe {
            cblas_gemm_bf16bf16f32(
                ROW_MAJOR,
                NO_TRANS,
                tb,
                i(m),
                i(n),
                i(k),
                1.0,
                a.data.as_ptr(),
                i(a.ld),
                b.data.as_ptr(),
                i(b.ld),
                beta,
                c.as_mut_ptr(),
                i(ldc),
            )
        }
    }
}

/// Rows of A per GEMM call for an `m`-row product: an equal number of near-equal blocks
/// per thread, so no thread idles at the end, of about [`BLOCK_ROWS`] rows, or up to
/// [`MAX_BLOCK_ROWS`] when that saves a round. One image (257 rows) on two threads is two
/// blocks of 129: every call streams all of W, so 65-row blocks ran ~10% slower. A batch of
/// 8 (2056 rows) is 18 blocks of 115.
#[cfg(msg_mkl)]
pub fn block_rows(m: usize) -> usize {
    let threads = rayon::current_num_threads().max(1);
    let per_thread = m.div_ceil(threads);
    let rounds = if per_thread <= MAX_BLOCK_ROWS { 1 } else { per_thread.div_ceil(BLOCK_ROWS) };
    m.div_ceil(threads * rounds).max(1)
}

/// Weights of one projection, `n` outputs of `k` inputs given as (n x k) rows like
/// PyTorch's `Linear.weight`, packed for MKL in the arithmetic they will be used in.
#[cfg(msg_mkl)]
pub struct PackedWeight(mkl::Packed);

#[cfg(msg_mkl)]
impl PackedWeight {
    pub fn new(weight_nk: &[f32], n: usize, k: usize, precision: GemmPrecision) -> Self {
        PackedWeight(match precision {
            GemmPrecision::F32 => mkl::Packed::f32(MAX_BLOCK_ROWS, n, k, weight_nk),
            GemmPrecision::Bf16 => {
                let mut bits = vec![0u16; weight_nk.len()];
                to_bf16(weight_nk, &mut bits);
                mkl::Packed::bf16(MAX_BLOCK_ROWS, n, k, &bits)
            }
        })
    }
}

#[cfg(msg_mkl)]
thread_local! {
    /// Per-thread buffer for A rounded to bf16: reused across calls, never re-zeroed.
    static BF16_SCRATCH: std::cell::RefCell<Vec<u16>> = const { std::cell::RefCell::new(Vec::new()) };
}

/// Rows of A per GEMM call: the (rows x n) f32 output block stays in L2 while the bias is
/// written into it and MKL accumulates onto it, instead of streaming a 25 MB output three
/// times through memory.
#[cfg(msg_mkl)]
const BLOCK_ROWS: usize = 128;

/// The most rows per GEMM call (and the row count weights are packed for): a 160-row fc1
/// output block is 2 MB, about one core's L2.
#[cfg(msg_mkl)]
const MAX_BLOCK_ROWS: usize = 160;

/// `y (m x n) = x (m x k) . W' + bias`, row blocks spread over the pool.
#[cfg(msg_mkl)]
pub fn linear(x: &[f32], m: usize, w: &PackedWeight, bias: Option<&[f32]>) -> Vec<f32> {
    let (_, n, k) = w.0.dims();
    assert_eq!(x.len(), m * k, "linear: input is not m x k");
    let rows = block_rows(m);
    let mut y: Vec<f32> = Vec::with_capacity(m * n);
    y.spare_capacity_mut()[..m * n].par_chunks_mut(rows * n).zip(x.par_chunks(rows * k)).for_each(|(block, x)| {
        project_rows(x, w, bias, block);
    });
    // SAFETY: the blocks cover all m * n elements, each initialised by project_rows.
    unsafe { y.set_len(m * n) };
    y
}

/// `out = x W' + bias` for one block of at most [`MAX_BLOCK_ROWS`] rows, on this thread.
#[cfg(msg_mkl)]
pub fn project_rows<'a>(
    x: &[f32],
    w: &PackedWeight,
    bias: Option<&[f32]>,
    out: &'a mut [std::mem::MaybeUninit<f32>],
) -> &'a mut [f32] {
    let (_, n, k) = w.0.dims();
    assert!(
        x.len().is_multiple_of(k) && out.len() == x.len() / k * n,
        "project_rows: {} inputs and {} outputs for {k} -> {n}",
        x.len(),
        out.len()
    );
    if let Some(b) = bias {
        assert_eq!(b.len(), n, "project_rows: bias length");
    }
    if let mkl::Packed::Bf16 { .. } = w.0 {
        // The fused layer adds a bf16 projection's bias after the product, in the pass
        // that reads it; so does this path, for the same arithmetic.
        let out = fill_rows(out, n, None);
        BF16_SCRATCH.with_borrow_mut(|scratch| w.0.gemm(x.len() / k, Operand { data: x, ld: k }, scratch, 0.0, out, n));
        if let Some(b) = bias {
            super::rows::add_bias_rows_in_place(out, b);
        }
        return out;
    }
    let out = fill_rows(out, n, bias);
    BF16_SCRATCH.with_borrow_mut(|scratch| w.0.gemm(x.len() / k, Operand { data: x, ld: k }, scratch, 1.0, out, n));
    out
}

/// `out = x W'` (no bias) for one block of rows already in bf16, bf16 weights: MKL writes
/// every element of `out` (beta 0), so it needs no fill.
#[cfg(msg_mkl)]
pub fn product_bf16_rows(x: &[u16], w: &PackedWeight, out: &mut [f32]) {
    let (_, n, k) = w.0.dims();
    assert!(
        x.len().is_multiple_of(k) && out.len() == x.len() / k * n,
        "product_bf16_rows: {} inputs and {} outputs for {k} -> {n}",
        x.len(),
        out.len()
    );
    w.0.gemm_bf16_input(x.len() / k, Operand { data: x, ld: k }, 0.0, out, n);
}

/// `out = fc2(act(fc1(x) + b1))` without fc2's bias, for rows already in bf16 and bf16
/// weights: the fused layer adds that bias in its residual pass.
#[cfg(msg_mkl)]
pub fn mlp_bf16_rows(
    x: &[u16],
    fc1: &PackedWeight,
    b1: Option<&[f32]>,
    act: Activation,
    fc2: &PackedWeight,
    out: &mut [f32],
) {
    let (_, hidden, k) = fc1.0.dims();
    let (_, n, k2) = fc2.0.dims();
    assert_eq!(k2, hidden, "mlp: fc2 takes {k2}, fc1 gives {hidden}");
    let r = x.len() / k;
    MLP_HIDDEN.with_borrow_mut(|(h, hb)| {
        if h.len() < r * hidden {
            h.resize(r * hidden, 0.0);
        }
        if hb.len() < r * hidden {
            hb.resize(r * hidden, 0);
        }
        let (h, hb) = (&mut h[..r * hidden], &mut hb[..r * hidden]);
        product_bf16_rows(x, fc1, h);
        match (act, b1) {
            (Activation::GeluErf, Some(b)) => super::rows::gelu_erf_bias_to_bf16_rows(h, b, hb),
            (Activation::GeluErf, None) => super::rows::gelu_erf_to_bf16(h, hb),
            (Activation::Relu, b) => {
                if let Some(b) = b {
                    super::rows::add_bias_rows_in_place(h, b);
                }
                super::rows::relu_in_place(h);
                to_bf16(h, hb);
            }
        }
        fc2.0.gemm_bf16_input(r, Operand { data: hb, ld: hidden }, 0.0, out, n);
    })
}

/// Fills each row of `block` (rows of `bias.len()` values) with `bias`, or zeros.
#[cfg(msg_mkl)]
fn fill_rows<'a>(block: &'a mut [std::mem::MaybeUninit<f32>], n: usize, bias: Option<&[f32]>) -> &'a mut [f32] {
    for row in block.chunks_mut(n) {
        match bias {
            // SAFETY: `row` and `b` are both n long and do not overlap.
            Some(b) => unsafe { std::ptr::copy_nonoverlapping(b.as_ptr(), row.as_mut_ptr() as *mut f32, n) },
            None => row.iter_mut().for_each(|o| {
                o.write(0.0);
            }),
        }
    }
    // SAFETY: every element was written just above.
    unsafe { super::rows::assume_init_mut(block) }
}

#[cfg(msg_mkl)]
thread_local! {
    /// Per-thread hidden activations of one row block of the fused MLP.
    static MLP_HIDDEN: std::cell::RefCell<(Vec<f32>, Vec<u16>)> = const { std::cell::RefCell::new((Vec::new(), Vec::new())) };
}

/// `fc2(act(fc1(x)))` one row block at a time, so the 4x-wide hidden activations of a
/// block stay in cache between the two GEMMs instead of going through memory three times.
#[cfg(msg_mkl)]
pub fn mlp(
    x: &[f32],
    m: usize,
    fc1: &PackedWeight,
    b1: Option<&[f32]>,
    act: Activation,
    fc2: &PackedWeight,
    b2: Option<&[f32]>,
) -> Vec<f32> {
    let (_, _, k) = fc1.0.dims();
    let (_, n, _) = fc2.0.dims();
    assert_eq!(x.len(), m * k, "mlp: input is not m x k");
    let rows = block_rows(m);
    let mut y: Vec<f32> = Vec::with_capacity(m * n);
    y.spare_capacity_mut()[..m * n].par_chunks_mut(rows * n).zip(x.par_chunks(rows * k)).for_each(|(block, x)| {
        mlp_rows(x, fc1, b1, act, fc2, b2, block);
    });
    // SAFETY: the blocks cover all m * n elements, each initialised by mlp_rows.
    unsafe { y.set_len(m * n) };
    y
}

/// `out = fc2(act(fc1(x)))` for one block of at most [`MAX_BLOCK_ROWS`] rows, on this thread.
#[cfg(msg_mkl)]
pub fn mlp_rows<'a>(
    x: &[f32],
    fc1: &PackedWeight,
    b1: Option<&[f32]>,
    act: Activation,
    fc2: &PackedWeight,
    b2: Option<&[f32]>,
    out: &'a mut [std::mem::MaybeUninit<f32>],
) -> &'a mut [f32] {
    let (_, hidden, k) = fc1.0.dims();
    let (_, n, k2) = fc2.0.dims();
    assert_eq!(k2, hidden, "mlp: fc2 takes {k2}, fc1 gives {hidden}");
    let r = x.len() / k;
    if let mkl::Packed::Bf16 { .. } = fc1.0 {
        // As the fused layer: rows rounded once, fc2's bias added after its product.
        let out = fill_rows(out, n, None);
        BF16_SCRATCH.with_borrow_mut(|xb| {
            if xb.len() < x.len() {
                xb.resize(x.len(), 0);
            }
            let xb = &mut xb[..x.len()];
            to_bf16(x, xb);
            mlp_bf16_rows(xb, fc1, b1, act, fc2, out);
        });
        if let Some(b) = b2 {
            super::rows::add_bias_rows_in_place(out, b);
        }
        return out;
    }
    MLP_HIDDEN.with_borrow_mut(|(h, _)| {
        if h.len() < r * hidden {
            h.resize(r * hidden, 0.0);
        }
        let h = project_rows(x, fc1, b1, super::rows::as_uninit_mut(&mut h[..r * hidden]));
        match &fc2.0 {
            mkl::Packed::F32 { .. } | mkl::Packed::F32Plain { .. } => {
                match act {
                    Activation::GeluErf => super::rows::gelu_erf_in_place(h),
                    Activation::Relu => super::rows::relu_in_place(h),
                }
                project_rows(h, fc2, b2, out)
            }
            mkl::Packed::Bf16 { .. } => unreachable!("bf16 MLPs take mlp_bf16_rows"),
        }
    })
}

/// The q|k|v projection of (b, n) tokens, (b, n, 3d) rows, in the arithmetic of the
/// attention products that read it.
#[cfg(msg_mkl)]
pub enum Qkv {
    F32(Vec<f32>),
    /// Rounded to bf16 (bits).
    Bf16(Vec<u16>),
}

#[cfg(msg_mkl)]
impl Qkv {
    pub fn rows(&self) -> QkvRows<'_> {
        match self {
            Qkv::F32(v) => QkvRows::F32(v),
            Qkv::Bf16(v) => QkvRows::Bf16(v),
        }
    }
}

#[cfg(msg_mkl)]
#[derive(Clone, Copy)]
pub enum QkvRows<'a> {
    F32(&'a [f32]),
    Bf16(&'a [u16]),
}

/// Self-attention over a packed (b, n, 3d) q|k|v buffer, d = heads * head_dim: per (image,
/// head) `softmax(q k^T / sqrt(head_dim)) v`, read straight out of the packed rows (no
/// head permutes) and returned as (b, n, d) with heads concatenated.
#[cfg(msg_mkl)]
pub fn self_attention(
    qkv: &[f32],
    b: usize,
    n: usize,
    heads: usize,
    head_dim: usize,
    precision: GemmPrecision,
) -> Vec<f32> {
    match precision {
        GemmPrecision::F32 => attention(QkvRows::F32(qkv), b, n, heads, head_dim),
        GemmPrecision::Bf16 => {
            let mut v = vec![0u16; qkv.len()];
            v.par_chunks_mut(1 << 16).zip(qkv.par_chunks(1 << 16)).for_each(|(d, s)| to_bf16(s, d));
            attention(QkvRows::Bf16(&v), b, n, heads, head_dim)
        }
    }
}

/// The output of parallel tasks that each write a disjoint set of its elements.
#[cfg(msg_mkl)]
#[derive(Clone, Copy)]
struct DisjointOut(*mut f32);

#[cfg(msg_mkl)]
impl DisjointOut {
    /// A method, not a field access, so closures capture the whole (Sync) wrapper.
    fn at(self, offset: usize) -> *mut f32 {
        self.0.wrapping_add(offset)
    }
}

// SAFETY: only used by tasks that write pairwise-disjoint elements (see `attention`).
#[cfg(msg_mkl)]
unsafe impl Send for DisjointOut {}
#[cfg(msg_mkl)]
unsafe impl Sync for DisjointOut {}

/// As [`self_attention`] on q|k|v already in the products' arithmetic. Each (image, head)
/// task writes its context rows straight into its columns of the output.
#[cfg(msg_mkl)]
pub fn attention(qkv: QkvRows, b: usize, n: usize, heads: usize, head_dim: usize) -> Vec<f32> {
    let d = heads * head_dim;
    let row = 3 * d;
    let len = match qkv {
        QkvRows::F32(v) => v.len(),
        QkvRows::Bf16(v) => v.len(),
    };
    assert_eq!(len, b * n * row, "attention: qkv is not (b, n, 3d)");
    let scale = 1.0 / (head_dim as f32).sqrt();
    struct Scratch {
        scores: Vec<f32>,
        probs_bf16: Vec<u16>,
        ctx: Vec<f32>,
    }
    let mut out: Vec<f32> = Vec::with_capacity(b * n * d);
    let dst = DisjointOut(out.as_mut_ptr());
    (0..b * heads).into_par_iter().for_each_init(
        || Scratch { scores: vec![0f32; n * n], probs_bf16: Vec::new(), ctx: vec![0f32; n * head_dim] },
        |s, task| {
            let (img, h) = (task / heads, task % heads);
            let base = img * n * row + h * head_dim;
            match qkv {
                QkvRows::F32(qkv) => {
                    let at = |off: usize| Operand { data: &qkv[base + off..], ld: row };
                    mkl::sgemm(n, n, head_dim, at(0), at(d), true, 0.0, &mut s.scores, n);
                    for r in s.scores.chunks_mut(n) {
                        super::rows::scaled_softmax_row_in_place(r, scale);
                    }
                    mkl::sgemm(
                        n,
                        head_dim,
                        n,
                        Operand { data: &s.scores, ld: n },
                        at(2 * d),
                        false,
                        0.0,
                        &mut s.ctx,
                        head_dim,
                    );
                }
                QkvRows::Bf16(qkv) => {
                    let at = |off: usize| Operand { data: &qkv[base + off..], ld: row };
                    mkl::gemm_bf16(n, n, head_dim, at(0), at(d), true, 0.0, &mut s.scores, n);
                    s.probs_bf16.resize(n * n, 0);
                    for (pb, r) in s.probs_bf16.chunks_mut(n).zip(s.scores.chunks_mut(n)) {
                        super::rows::scaled_softmax_row_in_place(r, scale);
                        to_bf16(r, pb);
                    }
                    mkl::gemm_bf16(
                        n,
                        head_dim,
                        n,
                        Operand { data: &s.probs_bf16, ld: n },
                        at(2 * d),
                        false,
                        0.0,
                        &mut s.ctx,
                        head_dim,
                    );
                }
            }
            for (t, src) in s.ctx.chunks(head_dim).enumerate() {
                let at = (img * n + t) * d + h * head_dim;
                // SAFETY: `out` has capacity b * n * d; task (img, h) alone writes rows
                // img * n .. (img + 1) * n at columns h * head_dim .. (h + 1) * head_dim.
                unsafe { std::ptr::copy_nonoverlapping(src.as_ptr(), dst.at(at), head_dim) };
            }
        },
    );
    // SAFETY: the b * heads tasks together wrote every (row, column) of the b * n x d output.
    unsafe { out.set_len(b * n * d) };
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bf16_rounding_is_nearest_even() {
        for x in [
            1.0f32,
            -2.5,
            3.0e-3,
            65504.0,
            f32::INFINITY,
            f32::MIN_POSITIVE,
            0.0,
            -0.0,
            1.0 + 1.0 / 256.0,
            1.0 + 3.0 / 256.0,
        ] {
            assert_eq!(bf16_bits(x), half::bf16::from_f32(x).to_bits(), "{x}");
        }
        assert!(half::bf16::from_bits(bf16_bits(f32::NAN)).is_nan());
        let mut state = 0x1234_5678u32;
        for _ in 0..100_000 {
            state = state.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
            let x = f32::from_bits(state);
            if !x.is_nan() {
                assert_eq!(bf16_bits(x), half::bf16::from_f32(x).to_bits(), "{x:e}");
            }
        }
    }

    #[cfg(msg_mkl)]
    #[test]
    fn row_blocks_are_bounded_and_balanced_across_threads() {
        let threads = rayon::current_num_threads();
        for m in [1, 15, 16, 17, 257, 1000, 2056, 8 * 1370] {
            let r = block_rows(m);
            assert!((1..=MAX_BLOCK_ROWS).contains(&r), "m {m}: {r} rows");
            let blocks = m.div_ceil(r);
            // Per thread, the busiest and the idlest differ by at most one block.
            let per_thread = blocks.div_ceil(threads);
            assert!(per_thread * threads - blocks < threads || blocks < threads, "m {m}: {blocks} blocks of {r}");
        }
        // The published batch shapes: 257 and 2056 rows on two threads.
        if threads == 2 {
            assert_eq!(block_rows(257), 129);
            assert_eq!(block_rows(2056), 115);
            assert_eq!(block_rows(320), 160);
            assert_eq!(block_rows(321), 81);
        }
    }

    #[test]
    fn bf16_reported_unavailable_without_mkl() {
        if !HAS_MKL {
            assert!(unavailable_reason(GemmPrecision::Bf16).unwrap().contains("built without MKL"));
        }
        assert!(unavailable_reason(GemmPrecision::F32).is_none());
    }

    #[test]
    fn bf16_refusal_names_what_is_missing() {
        for (mkl, cpu) in [(false, false), (false, true), (true, false), (true, true)] {
            assert_eq!(refusal(GemmPrecision::F32, mkl, cpu), None, "f32 always runs");
            let why = refusal(GemmPrecision::Bf16, mkl, cpu);
            match (mkl, cpu) {
                // Without MKL the build is the reason, whatever the CPU has.
                (false, _) => assert!(why.unwrap().contains("built without MKL")),
                (true, false) => assert!(why.unwrap().contains("AVX512-BF16 or AMX-BF16")),
                (true, true) => assert_eq!(why, None),
            }
        }
    }

    #[cfg(msg_mkl)]
    #[test]
    fn mkl_linear_matches_naive() {
        // m spans two blocks and ends in a short one; n, k are not multiples of 16.
        let (m, k, n) = (37 + 2 * MAX_BLOCK_ROWS * rayon::current_num_threads(), 50, 23);
        let x: Vec<f32> = (0..m * k).map(|i| ((i * 7919) % 101) as f32 / 50.0 - 1.0).collect();
        let w: Vec<f32> = (0..n * k).map(|i| ((i * 104_729) % 97) as f32 / 48.0 - 1.0).collect();
        let bias: Vec<f32> = (0..n).map(|i| i as f32 * 0.1).collect();
        let want: Vec<f64> = (0..m * n)
            .map(|idx| {
                let (r, c) = (idx / n, idx % n);
                bias[c] as f64 + (0..k).map(|j| x[r * k + j] as f64 * w[c * k + j] as f64).sum::<f64>()
            })
            .collect();
        let f = linear(&x, m, &PackedWeight::new(&w, n, k, GemmPrecision::F32), Some(&bias));
        let err = f.iter().zip(&want).map(|(a, b)| (*a as f64 - b).abs()).fold(0.0, f64::max);
        assert!(err < 1e-4, "f32 error {err}");
        if unavailable_reason(GemmPrecision::Bf16).is_none() {
            let h = linear(&x, m, &PackedWeight::new(&w, n, k, GemmPrecision::Bf16), Some(&bias));
            let err = h.iter().zip(&want).map(|(a, b)| (*a as f64 - b).abs()).fold(0.0, f64::max);
            // bf16 keeps 8 significant bits: |x|,|w| <= 1 over k = 50 terms.
            assert!(err < 0.2 && err > 0.0, "bf16 error {err}");
        }
    }
}
