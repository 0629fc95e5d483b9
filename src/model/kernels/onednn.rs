//! oneDNN's row-major f32 GEMM (`dnnl_sgemm`), linked where build.rs found the library
//! (`cfg(msg_dnnl)`). MKL dispatches its AVX-512 kernels on Intel CPUs only: on an AMD CPU
//! with AVX-512 it runs its AVX2 "zen" kernels at under half of oneDNN's rate (75 vs 200
//! GFLOP/s per core on the 6400 x 2048 x 256 encoder FFN product). Which library runs the
//! f32 products is chosen once per process by [`crate::model::kernels::gemm::f32_kernel`].

use std::ffi::{c_char, c_int, c_uint, c_void, CStr};

/// `dnnl_version_t`, the same in oneDNN 2.x and 3.x.
#[repr(C)]
struct DnnlVersion {
    major: c_int,
    minor: c_int,
    patch: c_int,
    hash: *const c_char,
    cpu_runtime: c_uint,
    gpu_runtime: c_uint,
}

extern "C" {
    fn dnnl_version() -> *const DnnlVersion;
    fn dnnl_sgemm(
        transa: c_char,
        transb: c_char,
        m: i64,
        n: i64,
        k: i64,
        alpha: f32,
        a: *const f32,
        lda: i64,
        b: *const f32,
        ldb: i64,
        beta: f32,
        c: *mut f32,
        ldc: i64,
    ) -> i32;
    fn dlsym(handle: *mut c_void, symbol: *const c_char) -> *mut c_void;
}

/// The linked library's version and commit, e.g. "3.2.0 (04b180b)": which oneDNN build.rs
/// found (fetched from PyPI, a `DNNL_ROOT` or the system's) is only known at run time.
pub(crate) fn version() -> String {
    // SAFETY: dnnl_version returns a pointer to a static struct, never null.
    let v = unsafe { &*dnnl_version() };
    let hash = if v.hash.is_null() {
        String::new()
    } else {
        // SAFETY: a non-null hash is a static NUL-terminated string.
        unsafe { CStr::from_ptr(v.hash) }.to_string_lossy().chars().take(7).collect()
    };
    format!("{}.{}.{} ({hash})", v.major, v.minor, v.patch)
}

/// The threading is ours (rayon splits the rows, each part one call), so an OpenMP build
/// of oneDNN (Debian's) must not start its own team inside each rayon thread: OpenMP's
/// thread count is per calling thread, set once on each. A TBB or sequential build has no
/// `omp_set_num_threads` in the process, and needs nothing.
fn single_threaded_here() {
    thread_local! {
        static DONE: std::cell::Cell<bool> = const { std::cell::Cell::new(false) };
    }
    DONE.with(|done| {
        if done.get() {
            return;
        }
        done.set(true);
        static SET_THREADS: std::sync::OnceLock<Option<unsafe extern "C" fn(i32)>> = std::sync::OnceLock::new();
        let set = SET_THREADS.get_or_init(|| {
            // SAFETY: RTLD_DEFAULT (null) lookup of a NUL-terminated name; a non-null
            // result is libgomp's / libomp's `void omp_set_num_threads(int)`.
            let sym = unsafe { dlsym(std::ptr::null_mut(), c"omp_set_num_threads".as_ptr()) };
            // SAFETY: as above, the symbol has that signature.
            (!sym.is_null()).then(|| unsafe { std::mem::transmute::<*mut c_void, unsafe extern "C" fn(i32)>(sym) })
        });
        if let Some(set) = set {
            // SAFETY: sets this thread's OpenMP thread count; no memory is passed.
            unsafe { set(1) };
        }
    });
}

/// C (m x n) = A (m x k) . B' + beta C, row-major; B' is B (k x n), or with `b_transposed`
/// B is (n x k). The caller has bounds-checked every operand for its extent.
///
/// # Safety
/// `a` must hold `m` rows at stride `lda` of `k` values, `b` the rows of B at `ldb`, and
/// `c` `m` rows at `ldc` of `n` values.
#[allow(clippy::too_many_arguments)]
pub(crate) unsafe fn sgemm(
    m: usize,
    n: usize,
    k: usize,
    a: *const f32,
    lda: usize,
    b: *const f32,
    ldb: usize,
    b_transposed: bool,
    beta: f32,
    c: *mut f32,
    ldc: usize,
) {
    single_threaded_here();
    let tb = if b_transposed { b'T' } else { b'N' } as c_char;
    let d = |v: usize| v as i64;
    let status = dnnl_sgemm(b'N' as c_char, tb, d(m), d(n), d(k), 1.0, a, d(lda), b, d(ldb), beta, c, d(ldc));
    // Only invalid arguments fail, and the caller checked them: a bug, not an input error.
    assert_eq!(status, 0, "dnnl_sgemm({m}, {n}, {k}) failed with status {status}");
}

#[cfg(test)]
mod tests {
    /// 2.x (Debian's) and 3.x (PyPI's, the default) are the versions whose `dnnl_sgemm` and
    /// `dnnl_version` this module declares.
    #[test]
    fn version_is_a_supported_major() {
        let v = super::version();
        let major: u32 = v.split('.').next().unwrap().parse().unwrap();
        assert!((2..=3).contains(&major), "oneDNN {v}");
        assert!(v.contains(" ("), "{v}");
    }

    /// Against a naive triple loop, whichever kernel the process chose: both transposes,
    /// a beta that keeps C, strides wider than the rows, and from several rayon threads.
    #[test]
    fn sgemm_matches_naive() {
        use rayon::prelude::*;
        let (m, n, k, ld) = (37usize, 23usize, 50usize, 64usize);
        let a: Vec<f32> = (0..m * ld).map(|i| ((i * 7919) % 97) as f32 / 50.0 - 1.0).collect();
        let b: Vec<f32> = (0..n.max(k) * ld).map(|i| ((i * 104_729) % 89) as f32 / 40.0 - 1.0).collect();
        (0..8usize).into_par_iter().for_each(|round| {
            let b_transposed = round % 2 == 0;
            let beta = if round < 4 { 0.0 } else { 0.5 };
            let c0: Vec<f32> = (0..m * ld).map(|i| (i % 13) as f32).collect();
            let mut c = c0.clone();
            // SAFETY: a is m x k at ld, b is n x k or k x n at ld, c is m x n at ld.
            unsafe {
                super::sgemm(m, n, k, a.as_ptr(), ld, b.as_ptr(), ld, b_transposed, beta, c.as_mut_ptr(), ld);
            }
            for i in 0..m {
                for j in 0..n {
                    let want: f64 = (0..k)
                        .map(|p| {
                            let bv = if b_transposed { b[j * ld + p] } else { b[p * ld + j] };
                            a[i * ld + p] as f64 * bv as f64
                        })
                        .sum::<f64>()
                        + beta as f64 * c0[i * ld + j] as f64;
                    let got = c[i * ld + j] as f64;
                    assert!((got - want).abs() <= 1e-4 * (1.0 + want.abs()), "[{i},{j}] {got} vs {want}");
                }
                // Columns past n are not C's: untouched.
                assert_eq!(&c[i * ld + n..(i + 1) * ld], &c0[i * ld + n..(i + 1) * ld]);
            }
        });
    }
}
