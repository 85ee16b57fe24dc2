//! The one matrix product every convolution lowers to: single-threaded gemm kernels split
//! over the rayon threads so that the result is bit-identical for any thread count.

use rayon::prelude::*;

use super::timed;

/// A row-major `rows × cols` operand, used as is or transposed.
#[derive(Clone, Copy)]
pub(crate) struct Mat<'a> {
    pub data: &'a [f32],
    pub rows: usize,
    pub cols: usize,
    pub t: bool,
}

impl<'a> Mat<'a> {
    pub fn n(data: &'a [f32], rows: usize, cols: usize) -> Self {
        Self {
            data,
            rows,
            cols,
            t: false,
        }
    }
    pub fn t(data: &'a [f32], rows: usize, cols: usize) -> Self {
        Self {
            data,
            rows,
            cols,
            t: true,
        }
    }
    /// Logical shape and (row stride, column stride) of op(self).
    pub fn view(&self) -> (usize, usize, isize, isize) {
        if self.t {
            (self.cols, self.rows, 1, self.cols as isize)
        } else {
            (self.rows, self.cols, self.cols as isize, 1)
        }
    }
}

/// `op(a) · op(b)` into a new row-major matrix (see [`gemm_into`]).
pub(super) fn matmul_inner(a: Mat, b: Mat) -> Vec<f32> {
    let (m, n) = (a.view().0, b.view().1);
    let mut c = vec![0f32; m * n];
    gemm_split(&mut c, a, b, false, &mut Vec::new());
    c
}

/// Raw single-threaded gemm: `dst[m×n] (+)= A·B` with `A(i,l) = a[i·ars + l·acs]`,
/// `B(l,j) = b[l·brs + j·bcs]` and `dst(i,j) = dst[i·drs + j]`.
///
/// # Safety
/// Every addressed element of `a`, `b` and `dst` must be in bounds, and `dst` must not be
/// written concurrently by anyone else in the addressed region.
#[allow(clippy::too_many_arguments)]
unsafe fn gemm_raw(
    (m, n, k): (usize, usize, usize),
    dst: *mut f32,
    drs: isize,
    acc: bool,
    (a, ars, acs): (*const f32, isize, isize),
    (b, brs, bcs): (*const f32, isize, isize),
) {
    gemm::gemm(
        m,
        n,
        k,
        dst,
        1,
        drs,
        acc,
        a,
        acs,
        ars,
        b,
        bcs,
        brs,
        if acc { 1.0 } else { 0.0 },
        1.0,
        false,
        false,
        false,
        gemm::Parallelism::None,
    )
}

/// `dst = op(a)·op(b)` (or `dst += …` with `acc`), `dst` row-major. The work is split over the
/// rayon threads along its largest dimension: rows, columns, or the inner dimension (partial
/// products in `scratch`, summed in a fixed order), each part a single-threaded gemm. Row and
/// column parts compute every output element with the same sequence of operations whatever
/// the split, and the inner-dimension parts are fixed by `k` alone, so the result is
/// bit-identical for any number of threads. This
/// beats the gemm crate's own threading on the skinny products of small layers and weight
/// gradients (measured on a 64×512 weight gradient over 16k pixels: 120 GFLOP/s with its
/// threading, 160–200 with two single-threaded halves of the inner dimension).
pub(crate) fn gemm_into(dst: &mut [f32], a: Mat, b: Mat, acc: bool, scratch: &mut Vec<f32>) {
    timed("gemm", || gemm_split(dst, a, b, acc, scratch))
}

/// Below this many multiply-adds a gemm runs on one thread.
const SPLIT_MIN_WORK: usize = 1 << 18;
/// A gemm whose inner dimension dominates is cut into at most this many parts along it.
const K_SPLIT_PARTS: usize = 8;
/// Least inner-dimension length of one part.
const K_SPLIT_MIN: usize = 256;
/// Elements per work item of the final sum of a k-split gemm.
const SUM_CHUNK: usize = 1 << 14;

pub(super) fn gemm_split(dst: &mut [f32], a: Mat, b: Mat, acc: bool, scratch: &mut Vec<f32>) {
    let (m, k, ars, acs) = a.view();
    let (k2, n, brs, bcs) = b.view();
    assert_eq!(k, k2, "gemm inner dimensions");
    assert!(a.data.len() >= a.rows * a.cols && b.data.len() >= b.rows * b.cols);
    assert_eq!(dst.len(), m * n, "gemm output size");
    let (pa, pb) = (a.data.as_ptr() as usize, b.data.as_ptr() as usize);
    let pd = dst.as_mut_ptr() as usize;
    let threads = rayon::current_num_threads();
    let k_split = k > m && k > n && m * n * k >= SPLIT_MIN_WORK;
    if m * n * k < SPLIT_MIN_WORK || (threads == 1 && !k_split) {
        // SAFETY: shapes and lengths asserted above; `dst` is borrowed mutably.
        unsafe {
            gemm_raw(
                (m, n, k),
                pd as *mut f32,
                n as isize,
                acc,
                (pa as *const f32, ars, acs),
                (pb as *const f32, brs, bcs),
            )
        };
        return;
    }
    let f = |x: usize| x as *const f32;
    if k_split {
        // The number of parts depends on k only, never on the thread count, so the partial
        // sums (and the rounding) are the same on any machine.
        let parts = K_SPLIT_PARTS.min(k.div_ceil(K_SPLIT_MIN));
        let step = k.div_ceil(parts);
        scratch.resize(scratch.len().max((parts - 1) * m * n), 0.0);
        let ps = scratch.as_mut_ptr() as usize;
        (0..parts).into_par_iter().for_each(|t| {
            let (k0, k1) = (t * step, ((t + 1) * step).min(k));
            if k0 >= k1 {
                // SAFETY: part t ≥ 1 owns its scratch block; zero it so the sum is right.
                if t > 0 {
                    unsafe {
                        std::slice::from_raw_parts_mut((ps as *mut f32).add((t - 1) * m * n), m * n)
                            .fill(0.0)
                    };
                }
                return;
            }
            let (out, add) = if t == 0 {
                (pd as *mut f32, acc)
            } else {
                // SAFETY: scratch holds (parts − 1)·m·n elements.
                (unsafe { (ps as *mut f32).add((t - 1) * m * n) }, false)
            };
            // SAFETY: part t reads columns k0..k1 of A and rows k0..k1 of B (in bounds) and
            // writes its own output block.
            unsafe {
                gemm_raw(
                    (m, n, k1 - k0),
                    out,
                    n as isize,
                    add,
                    (f(pa).offset(k0 as isize * acs), ars, acs),
                    (f(pb).offset(k0 as isize * brs), brs, bcs),
                )
            };
        });
        let sc = &scratch[..(parts - 1) * m * n];
        dst.par_chunks_mut(SUM_CHUNK)
            .enumerate()
            .for_each(|(ci, d)| {
                let o = ci * SUM_CHUNK;
                for p in 0..parts - 1 {
                    let s = &sc[p * m * n + o..p * m * n + o + d.len()];
                    for (dv, sv) in d.iter_mut().zip(s) {
                        *dv += sv;
                    }
                }
            });
    } else if m >= n {
        let step = m.div_ceil(threads);
        (0..threads).into_par_iter().for_each(|t| {
            let (r0, r1) = (t * step, ((t + 1) * step).min(m));
            if r0 >= r1 {
                return;
            }
            // SAFETY: part t writes rows r0..r1 of dst only and reads rows r0..r1 of A.
            unsafe {
                gemm_raw(
                    (r1 - r0, n, k),
                    (pd as *mut f32).add(r0 * n),
                    n as isize,
                    acc,
                    (f(pa).offset(r0 as isize * ars), ars, acs),
                    (f(pb), brs, bcs),
                )
            };
        });
    } else {
        let step = n.div_ceil(threads).div_ceil(16) * 16;
        (0..threads).into_par_iter().for_each(|t| {
            let (c0, c1) = (t * step, ((t + 1) * step).min(n));
            if c0 >= c1 {
                return;
            }
            // SAFETY: part t writes columns c0..c1 of dst only and reads columns c0..c1 of B.
            unsafe {
                gemm_raw(
                    (m, c1 - c0, k),
                    (pd as *mut f32).add(c0),
                    n as isize,
                    acc,
                    (f(pa), ars, acs),
                    (f(pb).offset(c0 as isize * bcs), brs, bcs),
                )
            };
        });
    }
}
