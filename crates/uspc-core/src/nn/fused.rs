//! One candle op per dense layer: `y = act(x @ w + b)`, forward and backward on host buffers.
//!
//! candle runs a layer as `matmul` + `broadcast_add` + `relu`, three fresh buffers and three
//! passes, and its backward adds a `sum_keepdim` for the bias and a mask-and-multiply for the
//! ReLU. [`linear`] does it as one [`CustomOp3`]: the output is prefilled with the bias, the GEMM
//! accumulates into it and the ReLU runs in place; the backward masks the incoming gradient once
//! and gets `dx = gz w^T`, `dw = x^T gz` and `db = sum_rows gz` from GEMMs that read the
//! transposes through strides (no copies).
//!
//! Shapes (`M` members, `N` rows):
//! - `x`: `[N, in]` (shared by all members) or `[M, N, in]`,
//! - `w`: `[in, out]` (shared) or `[M, in, out]`,
//! - `b`: `[out]` / `[1, out]` (shared) or `[M, 1, out]` / `[M, out]`,
//! - `y`: `[M, N, out]` when `x` or `w` is 3-D, else `[N, out]`.
//!
//! Members run in parallel on rayon with single-threaded GEMMs; a single large product (M = 1)
//! is split into row spans (forward, `dx`) or left to gemm's own rayon parallelism (`dw`); small
//! ops stay on the calling thread. f32 on CPU only.
//!
//! [`polyak_inplace`] is the target-network EMA as one in-place pass.

use candle_core::backend::BackendStorage;
use candle_core::{CpuStorage, CustomOp3, DType, Layout, Shape, Storage, Tensor};
use gemm::{gemm, Parallelism};
use rayon::prelude::*;

type CResult<T> = candle_core::Result<T>;

/// Above this many multiply-adds a single (M = 1) product is split across threads.
const PAR_MACS: usize = 1 << 21;

/// Below this many multiply-adds an op runs on the calling thread (waking workers costs more).
const PAR_MIN_MACS: usize = 1 << 18;

/// Fewest rows a parallel row span of a single product gets (keeps each GEMM efficient).
const MIN_SPAN_ROWS: usize = 64;

fn err(msg: impl Into<String>) -> candle_core::Error {
    candle_core::Error::Msg(msg.into()).bt()
}

/// `y = x @ w + b`, then ReLU if `relu`, as one differentiable op (see the module docs).
/// Gradients flow to every argument that tracks them.
pub fn linear(x: &Tensor, w: &Tensor, b: &Tensor, relu: bool) -> CResult<Tensor> {
    x.contiguous()?
        .apply_op3(&w.contiguous()?, &b.contiguous()?, FusedLinear { relu })
}

/// The op behind [`linear`].
#[derive(Debug, Clone, Copy)]
pub struct FusedLinear {
    /// Apply a ReLU to the output.
    pub relu: bool,
}

/// Sizes of one fused product. A member stride of 0 means the operand is shared.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct Dims {
    members: usize,
    rows: usize,
    din: usize,
    dout: usize,
    /// Element stride between members in x (`rows * din` or 0).
    x_ms: usize,
    /// Element stride between members in w (`din * dout` or 0).
    w_ms: usize,
    /// Element stride between members in b (`dout` or 0).
    b_ms: usize,
    /// Whether the output has a leading member dimension.
    batched: bool,
}

impl Dims {
    fn new(x: &[usize], w: &[usize], b: &[usize]) -> CResult<Self> {
        let bad = || {
            err(format!(
                "fused linear: incompatible shapes x {x:?}, w {w:?}, b {b:?}"
            ))
        };
        let (xm, rows, din) = match *x {
            [n, i] => (None, n, i),
            [m, n, i] => (Some(m), n, i),
            _ => return Err(bad()),
        };
        let (wm, win, dout) = match *w {
            [i, o] => (None, i, o),
            [m, i, o] => (Some(m), i, o),
            _ => return Err(bad()),
        };
        if win != din {
            return Err(bad());
        }
        let members = match (xm, wm) {
            (Some(a), Some(c)) if a != c => return Err(bad()),
            (Some(a), _) | (None, Some(a)) => a,
            (None, None) => 1,
        };
        let b_count: usize = b.iter().product();
        let b_ms = if b_count == dout && b.last() == Some(&dout) {
            0
        } else if members > 1
            && b_count == members * dout
            && b.first() == Some(&members)
            && b.last() == Some(&dout)
        {
            dout
        } else {
            return Err(bad());
        };
        Ok(Self {
            members,
            rows,
            din,
            dout,
            x_ms: if xm.is_some() { rows * din } else { 0 },
            w_ms: if wm.is_some() { din * dout } else { 0 },
            b_ms,
            batched: xm.is_some() || wm.is_some(),
        })
    }

    fn out_shape(&self) -> Shape {
        if self.batched {
            Shape::from((self.members, self.rows, self.dout))
        } else {
            Shape::from((self.rows, self.dout))
        }
    }

    /// Multiply-adds of the whole forward product.
    fn macs(&self) -> usize {
        self.members * self.rows * self.din * self.dout
    }

    /// Whether the op is worth spreading over threads at all.
    fn parallel(&self) -> bool {
        rayon::current_num_threads() > 1 && self.macs() > PAR_MIN_MACS
    }

    /// Whether a single-member product is large enough to split its rows across threads.
    fn solo_split(&self) -> bool {
        self.members == 1
            && rayon::current_num_threads() > 1
            && self.macs() > PAR_MACS
            && self.rows >= 2 * MIN_SPAN_ROWS
    }

    /// gemm's own parallelism for a single-member product.
    fn solo_par(&self) -> Parallelism {
        let threads = rayon::current_num_threads();
        if self.members == 1 && threads > 1 && self.macs() > PAR_MACS {
            Parallelism::Rayon(threads)
        } else {
            Parallelism::None
        }
    }
}

/// Runs `f(index, chunk)` over `size`-element chunks of `buf`, on rayon if `parallel`.
fn each_chunk<F>(buf: &mut [f32], size: usize, parallel: bool, f: F) -> CResult<()>
where
    F: Fn(usize, &mut [f32]) -> CResult<()> + Sync + Send,
{
    if size == 0 {
        return Err(err("fused linear: empty chunk"));
    }
    if parallel {
        buf.par_chunks_mut(size)
            .enumerate()
            .try_for_each(|(i, c)| f(i, c))
    } else {
        buf.chunks_mut(size)
            .enumerate()
            .try_for_each(|(i, c)| f(i, c))
    }
}

/// A read-only row/column-strided matrix inside a slice.
#[derive(Debug, Clone, Copy)]
struct View<'a> {
    data: &'a [f32],
    off: usize,
    rows: usize,
    cols: usize,
    rs: usize,
    cs: usize,
}

impl<'a> View<'a> {
    /// Row-major `rows x cols` starting at `off`.
    fn rm(data: &'a [f32], off: usize, rows: usize, cols: usize) -> Self {
        Self {
            data,
            off,
            rows,
            cols,
            rs: cols,
            cs: 1,
        }
    }

    /// The transpose of a row-major `rows x cols` matrix at `off` (a `cols x rows` view).
    fn rm_t(data: &'a [f32], off: usize, rows: usize, cols: usize) -> Self {
        Self {
            data,
            off,
            rows: cols,
            cols: rows,
            rs: 1,
            cs: cols,
        }
    }

    /// Whether every element lies inside `data`.
    fn in_bounds(&self) -> bool {
        if self.rows == 0 || self.cols == 0 {
            return true;
        }
        let last = (self.rows - 1)
            .checked_mul(self.rs)
            .zip((self.cols - 1).checked_mul(self.cs))
            .and_then(|(a, c)| a.checked_add(c))
            .and_then(|v| v.checked_add(self.off));
        matches!(last, Some(l) if l < self.data.len())
    }
}

/// `dst = (accumulate ? dst : 0) + a @ b`, `dst` row-major `a.rows x b.cols`.
fn matmul_into(
    dst: &mut [f32],
    accumulate: bool,
    a: View<'_>,
    b: View<'_>,
    par: Parallelism,
) -> CResult<()> {
    let (m, k, n) = (a.rows, a.cols, b.cols);
    if b.rows != k || dst.len() != m * n || !a.in_bounds() || !b.in_bounds() {
        return Err(err(format!(
            "fused linear: bad gemm operands ({m}x{k} @ {}x{n} into {})",
            b.rows,
            dst.len()
        )));
    }
    if m == 0 || n == 0 {
        return Ok(());
    }
    if k == 0 {
        if !accumulate {
            dst.fill(0.0);
        }
        return Ok(());
    }
    // SAFETY: `dst` is an exclusive row-major m x n buffer (length checked above); every element
    // a gemm reads from `a` (m x k) and `b` (k x n) lies inside its slice (`in_bounds`), and the
    // read-only inputs cannot alias `dst` since it is borrowed mutably. Strides fit in isize
    // because they index allocated slices.
    unsafe {
        gemm(
            m,
            n,
            k,
            dst.as_mut_ptr(),
            1,
            n as isize,
            accumulate,
            a.data.as_ptr().add(a.off),
            a.cs as isize,
            a.rs as isize,
            b.data.as_ptr().add(b.off),
            b.cs as isize,
            b.rs as isize,
            1.0f32,
            1.0f32,
            false,
            false,
            false,
            par,
        );
    }
    Ok(())
}

/// The f32 values of a contiguous CPU storage as laid out by `layout`.
fn cpu_slice<'a>(s: &'a CpuStorage, layout: &Layout, what: &str) -> CResult<&'a [f32]> {
    let data = match s {
        CpuStorage::F32(v) => v.as_slice(),
        other => {
            return Err(err(format!(
                "fused linear: {what} must be f32, got {:?}",
                other.dtype()
            )))
        }
    };
    let (start, end) = layout
        .contiguous_offsets()
        .ok_or_else(|| err(format!("fused linear: {what} must be contiguous")))?;
    data.get(start..end)
        .ok_or_else(|| err(format!("fused linear: {what} layout out of range")))
}

/// Runs `f` on the host values of `t` (contiguous, f32, CPU), copying only if `t` is strided.
fn with_host<R>(t: &Tensor, what: &str, f: impl FnOnce(&[f32]) -> CResult<R>) -> CResult<R> {
    if t.dtype() != DType::F32 {
        return Err(err(format!(
            "fused linear: {what} must be f32, got {:?}",
            t.dtype()
        )));
    }
    if !t.is_contiguous() {
        return with_host(&t.contiguous()?, what, f);
    }
    let (storage, layout) = t.storage_and_layout();
    match &*storage {
        Storage::Cpu(s) => f(cpu_slice(s, layout, what)?),
        _ => Err(err(format!("fused linear: {what} must be on the CPU"))),
    }
}

/// The forward product on host slices: `[members, rows, dout]` (or `[rows, dout]`) values.
fn forward(d: &Dims, x: &[f32], w: &[f32], b: &[f32], relu: bool) -> CResult<Vec<f32>> {
    let per = d.rows * d.dout;
    // The output starts as the bias, row after row (one write pass, no zeroing).
    let mut out = Vec::with_capacity(d.members * per);
    for m in 0..d.members {
        let bias = b
            .get(m * d.b_ms..m * d.b_ms + d.dout)
            .ok_or_else(|| err("fused linear: bias too short"))?;
        for _ in 0..d.rows {
            out.extend_from_slice(bias);
        }
    }
    if per == 0 || d.din == 0 {
        if relu {
            out.iter_mut().for_each(|v| *v = v.max(0.0));
        }
        return Ok(out);
    }
    // `dst` is rows `r0..` of member `m`; GEMM accumulates onto the bias, then the ReLU.
    let unit = |m: usize, r0: usize, dst: &mut [f32]| -> CResult<()> {
        let rows = dst.len() / d.dout;
        let xv = View::rm(x, m * d.x_ms + r0 * d.din, rows, d.din);
        let wv = View::rm(w, m * d.w_ms, d.din, d.dout);
        matmul_into(dst, true, xv, wv, Parallelism::None)?;
        if relu {
            dst.iter_mut().for_each(|v| *v = v.max(0.0));
        }
        Ok(())
    };
    if d.members > 1 {
        each_chunk(&mut out, per, d.parallel(), |m, dst| unit(m, 0, dst))?;
    } else if d.solo_split() {
        // One large product: row spans in parallel, each with its bias and ReLU in cache.
        let span = d
            .rows
            .div_ceil(rayon::current_num_threads())
            .max(MIN_SPAN_ROWS);
        each_chunk(&mut out, span * d.dout, true, |s, dst| {
            unit(0, s * span, dst)
        })?;
    } else {
        unit(0, 0, &mut out)?;
    }
    Ok(out)
}

/// Gradients on host slices given `gz`, the gradient of the pre-activation
/// (`[members, rows, dout]`). Each is `None` when not wanted.
struct Grads {
    dx: Option<Vec<f32>>,
    dw: Option<Vec<f32>>,
    db: Option<Vec<f32>>,
}

/// The gradients `want`ed (x, w, b) of one fused layer, in that order.
fn backward(d: &Dims, x: &[f32], w: &[f32], gz: &[f32], want: [bool; 3]) -> CResult<Grads> {
    let dx = if want[0] {
        Some(grad_x(d, w, gz)?)
    } else {
        None
    };
    let dw = if want[1] {
        Some(grad_w(d, x, gz)?)
    } else {
        None
    };
    let db = if want[2] { Some(grad_b(d, gz)) } else { None };
    Ok(Grads { dx, dw, db })
}

/// `dx = gz @ w^T`: `[rows, din]` for a shared input, else `[members, rows, din]`.
fn grad_x(d: &Dims, w: &[f32], gz: &[f32]) -> CResult<Vec<f32>> {
    let (mm, n, din, dout) = (d.members, d.rows, d.din, d.dout);
    let per_gz = n * dout;
    let parallel = d.parallel();
    let per_dx = n * din;
    let mut dx = vec![0f32; if d.x_ms == 0 { per_dx } else { mm * per_dx }];
    if per_dx > 0 {
        if d.x_ms == 0 {
            // Shared input: dx = sum_m gz_m @ w_m^T. Rows are independent, so threads take
            // row spans and each accumulates over members.
            let split = (mm > 1 && parallel) || d.solo_split();
            let span = if split {
                n.div_ceil(rayon::current_num_threads())
            } else {
                n
            };
            each_chunk(&mut dx, span.max(1) * din, split, |s, dst| {
                let (r0, rows) = (s * span, dst.len() / din);
                for m in 0..mm {
                    let g = View::rm(gz, m * per_gz + r0 * dout, rows, dout);
                    let wt = View::rm_t(w, m * d.w_ms, din, dout);
                    matmul_into(dst, m > 0, g, wt, Parallelism::None)?;
                }
                Ok(())
            })?;
        } else {
            let par = if mm > 1 {
                Parallelism::None
            } else {
                d.solo_par()
            };
            each_chunk(&mut dx, per_dx, parallel && mm > 1, |m, dst| {
                let g = View::rm(gz, m * per_gz, n, dout);
                let wt = View::rm_t(w, m * d.w_ms, din, dout);
                matmul_into(dst, false, g, wt, par)
            })?;
        }
    }
    Ok(dx)
}

/// `dw = x^T @ gz`: `[din, dout]` for a shared weight, else `[members, din, dout]`.
fn grad_w(d: &Dims, x: &[f32], gz: &[f32]) -> CResult<Vec<f32>> {
    let (mm, n, din, dout) = (d.members, d.rows, d.din, d.dout);
    let per_gz = n * dout;
    let parallel = d.parallel();
    let per_dw = din * dout;
    let mut dw = vec![0f32; if d.w_ms == 0 { per_dw } else { mm * per_dw }];
    if per_dw > 0 {
        if d.w_ms == 0 {
            // Shared weight: members > 1 only come from a 3-D x, whose members stack into
            // one product over mm * n rows (mm is 1 when x is shared too).
            let k = mm * n;
            let xt = View::rm_t(x, 0, k, din);
            let g = View::rm(gz, 0, k, dout);
            let par = if parallel && k * din * dout > PAR_MACS {
                Parallelism::Rayon(rayon::current_num_threads())
            } else {
                Parallelism::None
            };
            matmul_into(&mut dw, false, xt, g, par)?;
        } else {
            let par = if mm > 1 {
                Parallelism::None
            } else {
                d.solo_par()
            };
            each_chunk(&mut dw, per_dw, parallel && mm > 1, |m, dst| {
                let xt = View::rm_t(x, m * d.x_ms, n, din);
                let g = View::rm(gz, m * per_gz, n, dout);
                matmul_into(dst, false, xt, g, par)
            })?;
        }
    }
    Ok(dw)
}

/// `db` = sum of `gz` over rows (and over members when the bias is shared).
fn grad_b(d: &Dims, gz: &[f32]) -> Vec<f32> {
    let (mm, dout) = (d.members, d.dout);
    let per_gz = d.rows * dout;
    let mut db = vec![0f32; if d.b_ms == 0 { dout } else { mm * dout }];
    if dout > 0 {
        for (m, g) in gz.chunks_exact(per_gz.max(1)).take(mm).enumerate() {
            let off = if d.b_ms == 0 { 0 } else { m * dout };
            let acc = &mut db[off..off + dout];
            for row in g.chunks_exact(dout) {
                acc.iter_mut().zip(row).for_each(|(a, v)| *a += v);
            }
        }
    }
    db
}

impl CustomOp3 for FusedLinear {
    fn name(&self) -> &'static str {
        if self.relu {
            "fused-linear-relu"
        } else {
            "fused-linear"
        }
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> CResult<(CpuStorage, Shape)> {
        let d = Dims::new(l1.dims(), l2.dims(), l3.dims())?;
        let x = cpu_slice(s1, l1, "x")?;
        let w = cpu_slice(s2, l2, "w")?;
        let b = cpu_slice(s3, l3, "b")?;
        let out = forward(&d, x, w, b, self.relu)?;
        Ok((CpuStorage::F32(out), d.out_shape()))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        b: &Tensor,
        res: &Tensor,
        grad: &Tensor,
    ) -> CResult<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let want = [x.track_op(), w.track_op(), b.track_op()];
        if !want.iter().any(|&t| t) {
            return Ok((None, None, None));
        }
        let d = Dims::new(x.dims(), w.dims(), b.dims())?;
        if grad.dims() != d.out_shape().dims() || res.dims() != grad.dims() {
            return Err(err(format!(
                "fused linear: gradient shape {:?} does not match the output {:?}",
                grad.dims(),
                d.out_shape()
            )));
        }
        let grads = with_host(grad, "grad", |g| {
            let gz_owned;
            let gz: &[f32] = if self.relu {
                gz_owned = with_host(res, "output", |y| {
                    Ok(g.iter()
                        .zip(y)
                        .map(|(&g, &y)| if y > 0.0 { g } else { 0.0 })
                        .collect::<Vec<f32>>())
                })?;
                &gz_owned
            } else {
                g
            };
            with_host(x, "x", |xs| {
                with_host(w, "w", |ws| backward(&d, xs, ws, gz, want))
            })
        })?;
        let dev = x.device();
        let to_t = |v: Option<Vec<f32>>, like: &Tensor| -> CResult<Option<Tensor>> {
            v.map(|v| Tensor::from_vec(v, like.shape().clone(), dev))
                .transpose()
        };
        Ok((to_t(grads.dx, x)?, to_t(grads.dw, w)?, to_t(grads.db, b)?))
    }
}

/// `target <- (1 - tau) * target + tau * source` in place, in one pass with no allocation
/// (candle would take three ops and two fresh buffers). Both must be contiguous f32 CPU
/// tensors of the same shape.
pub fn polyak_inplace(target: &Tensor, source: &Tensor, tau: f64) -> CResult<()> {
    if target.dims() != source.dims() {
        return Err(err(format!(
            "polyak: target shape {:?} differs from source {:?}",
            target.dims(),
            source.dims()
        )));
    }
    if target.id() == source.id() {
        // Mixing a tensor with itself leaves it unchanged (and cannot be done in place).
        return Ok(());
    }
    target.inplace_op2(&source.contiguous()?, &Polyak { tau: tau as f32 })
}

/// The in-place op behind [`polyak_inplace`].
struct Polyak {
    tau: f32,
}

/// Elements per parallel chunk of [`Polyak`].
const POLYAK_CHUNK: usize = 1 << 15;

impl candle_core::InplaceOp2 for Polyak {
    fn name(&self) -> &'static str {
        "polyak"
    }

    fn cpu_fwd(
        &self,
        s1: &mut CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> CResult<()> {
        let src = cpu_slice(s2, l2, "polyak source")?;
        let (start, end) = l1
            .contiguous_offsets()
            .ok_or_else(|| err("polyak: target must be contiguous"))?;
        let dst = match s1 {
            CpuStorage::F32(v) => v
                .get_mut(start..end)
                .ok_or_else(|| err("polyak: target layout out of range"))?,
            other => {
                return Err(err(format!(
                    "polyak: target must be f32, got {:?}",
                    other.dtype()
                )))
            }
        };
        if dst.len() != src.len() {
            return Err(err("polyak: target and source sizes differ"));
        }
        let (keep, tau) = (1.0 - self.tau, self.tau);
        let mix = |d: &mut [f32], s: &[f32]| {
            d.iter_mut()
                .zip(s)
                .for_each(|(d, &s)| *d = keep * *d + tau * s)
        };
        if dst.len() > 2 * POLYAK_CHUNK {
            dst.par_chunks_mut(POLYAK_CHUNK)
                .zip(src.par_chunks(POLYAK_CHUNK))
                .for_each(|(d, s)| mix(d, s));
        } else {
            mix(dst, src);
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests;
