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

fn backward(d: &Dims, x: &[f32], w: &[f32], gz: &[f32], want: [bool; 3]) -> CResult<Grads> {
    let (mm, n, din, dout) = (d.members, d.rows, d.din, d.dout);
    let per_gz = n * dout;
    let parallel = d.parallel();

    // dx = gz @ w^T.
    let dx = if want[0] {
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
        Some(dx)
    } else {
        None
    };

    // dw = x^T @ gz.
    let dw = if want[1] {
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
        Some(dw)
    } else {
        None
    };

    // db = sum over rows (and over members when the bias is shared).
    let db = if want[2] {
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
        Some(db)
    } else {
        None
    };
    Ok(Grads { dx, dw, db })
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
mod tests {
    use super::*;
    use crate::rng::{fill_uniform, rng_for};
    use candle_core::{Device, Var};

    fn rand_vec(seed: u64, n: usize) -> Vec<f32> {
        let mut rng = rng_for(seed, 11);
        let mut v = vec![0f32; n];
        fill_uniform(&mut rng, -1.0, 1.0, &mut v);
        v
    }

    fn rand_var(seed: u64, dims: &[usize]) -> Var {
        let v = rand_vec(seed, dims.iter().product());
        Var::from_tensor(&Tensor::from_vec(v, dims, &Device::Cpu).unwrap()).unwrap()
    }

    fn unfused(x: &Tensor, w: &Tensor, b: &Tensor, relu: bool) -> Tensor {
        // candle's batched matmul needs matching ranks: broadcast a shared operand.
        let (x, w) = match (x.rank(), w.rank()) {
            (2, 3) => (
                x.unsqueeze(0)
                    .unwrap()
                    .broadcast_as((w.dim(0).unwrap(), x.dim(0).unwrap(), x.dim(1).unwrap()))
                    .unwrap(),
                w.clone(),
            ),
            (3, 2) => (
                x.clone(),
                w.unsqueeze(0)
                    .unwrap()
                    .broadcast_as((x.dim(0).unwrap(), w.dim(0).unwrap(), w.dim(1).unwrap()))
                    .unwrap(),
            ),
            _ => (x.clone(), w.clone()),
        };
        let y = x
            .contiguous()
            .unwrap()
            .matmul(&w.contiguous().unwrap())
            .unwrap()
            .broadcast_add(b)
            .unwrap();
        if relu {
            y.relu().unwrap()
        } else {
            y
        }
    }

    /// Max |a - b| / max(1, max |b|): relative to the scale of the reference.
    fn rel_err(a: &Tensor, b: &Tensor) -> f32 {
        assert_eq!(a.dims(), b.dims());
        let a: Vec<f32> = a.flatten_all().unwrap().to_vec1().unwrap();
        let b: Vec<f32> = b.flatten_all().unwrap().to_vec1().unwrap();
        let scale = b.iter().fold(1e-6f32, |m, v| m.max(v.abs()));
        let diff = a
            .iter()
            .zip(&b)
            .fold(0f32, |m, (x, y)| m.max((x - y).abs()));
        diff / scale
    }

    /// (x dims, w dims, b dims)
    fn cases() -> Vec<(Vec<usize>, Vec<usize>, Vec<usize>)> {
        vec![
            (vec![5, 3], vec![3, 4], vec![4]),
            (vec![1, 3], vec![3, 1], vec![1]),
            (vec![7, 6], vec![6, 1], vec![1]),
            (vec![1, 8], vec![8, 5], vec![5]),
            (vec![64, 40], vec![40, 70], vec![70]),
            (vec![256, 256], vec![256, 256], vec![256]),
            (vec![301, 128], vec![128, 64], vec![64]),
            (vec![3, 5, 4], vec![3, 4, 6], vec![3, 1, 6]),
            (vec![2, 1, 4], vec![2, 4, 1], vec![2, 1, 1]),
            (vec![6, 33, 20], vec![6, 20, 1], vec![6, 1, 1]),
            (vec![9, 5], vec![4, 5, 7], vec![4, 1, 7]),
            (vec![1, 5], vec![3, 5, 2], vec![3, 1, 2]),
            (vec![3, 9, 5], vec![5, 7], vec![7]),
            (vec![2, 9, 5], vec![2, 5, 7], vec![7]),
        ]
    }

    #[test]
    fn forward_matches_unfused() {
        for (i, (xd, wd, bd)) in cases().into_iter().enumerate() {
            let s = 10 * i as u64;
            let (x, w, b) = (rand_var(s, &xd), rand_var(s + 1, &wd), rand_var(s + 2, &bd));
            for relu in [false, true] {
                let y = linear(x.as_tensor(), w.as_tensor(), b.as_tensor(), relu).unwrap();
                let r = unfused(x.as_tensor(), w.as_tensor(), b.as_tensor(), relu);
                let e = rel_err(&y, &r);
                assert!(e < 1e-5, "case {i} relu {relu}: rel err {e}");
                if relu {
                    let v: Vec<f32> = y.flatten_all().unwrap().to_vec1().unwrap();
                    assert!(v.iter().all(|&v| v >= 0.0));
                }
            }
        }
    }

    #[test]
    fn forward_accepts_strided_inputs() {
        let x = rand_var(1, &[4, 6]);
        let w = rand_var(2, &[5, 6]);
        let b = rand_var(3, &[5]);
        let wt = w.as_tensor().t().unwrap();
        assert!(!wt.is_contiguous());
        let y = linear(x.as_tensor(), &wt, b.as_tensor(), true).unwrap();
        let r = unfused(x.as_tensor(), &wt, b.as_tensor(), true);
        assert!(rel_err(&y, &r) < 1e-5);
    }

    #[test]
    fn rejects_bad_shapes_and_dtypes() {
        let x = rand_var(1, &[4, 6]);
        let w = rand_var(2, &[5, 6]);
        let b = rand_var(3, &[6]);
        assert!(linear(x.as_tensor(), w.as_tensor(), b.as_tensor(), false).is_err());
        let w = rand_var(2, &[6, 5]);
        assert!(linear(x.as_tensor(), w.as_tensor(), b.as_tensor(), false).is_err());
        let b = rand_var(3, &[5]);
        let x64 = x.as_tensor().to_dtype(DType::F64).unwrap();
        assert!(linear(&x64, w.as_tensor(), b.as_tensor(), false).is_err());
        assert!(linear(x.as_tensor(), w.as_tensor(), b.as_tensor(), false).is_ok());
    }

    #[test]
    fn gradients_match_unfused() {
        for (i, (xd, wd, bd)) in cases().into_iter().enumerate() {
            let s = 100 + 10 * i as u64;
            let (x, w, b) = (rand_var(s, &xd), rand_var(s + 1, &wd), rand_var(s + 2, &bd));
            for relu in [false, true] {
                let y = linear(x.as_tensor(), w.as_tensor(), b.as_tensor(), relu).unwrap();
                let r = Tensor::from_vec(rand_vec(s + 3, y.elem_count()), y.shape(), &Device::Cpu)
                    .unwrap();
                let g1 = (&y * &r).unwrap().sum_all().unwrap().backward().unwrap();
                let y2 = unfused(x.as_tensor(), w.as_tensor(), b.as_tensor(), relu);
                let g2 = (&y2 * &r).unwrap().sum_all().unwrap().backward().unwrap();
                for (name, v) in [("x", &x), ("w", &w), ("b", &b)] {
                    let a = g1.get(v.as_tensor()).unwrap();
                    let e = g2.get(v.as_tensor()).unwrap();
                    assert!(!a.track_op(), "grad of {name} must be a plain tensor");
                    let err = rel_err(a, e);
                    assert!(err < 1e-4, "case {i} relu {relu} d{name}: rel err {err}");
                }
            }
        }
    }

    #[test]
    fn gradients_of_non_contiguous_upstream() {
        // mean_all's backward hands a broadcast (stride 0) gradient to the op.
        let (x, w, b) = (
            rand_var(1, &[6, 4]),
            rand_var(2, &[4, 3]),
            rand_var(3, &[3]),
        );
        let y = linear(x.as_tensor(), w.as_tensor(), b.as_tensor(), true).unwrap();
        let g1 = y.mean_all().unwrap().backward().unwrap();
        let y2 = unfused(x.as_tensor(), w.as_tensor(), b.as_tensor(), true);
        let g2 = y2.mean_all().unwrap().backward().unwrap();
        for v in [&x, &w, &b] {
            assert!(
                rel_err(
                    g1.get(v.as_tensor()).unwrap(),
                    g2.get(v.as_tensor()).unwrap()
                ) < 1e-4
            );
        }
    }

    #[test]
    fn untracked_input_gets_no_gradient() {
        let x = Tensor::from_vec(rand_vec(1, 12), (3, 4), &Device::Cpu).unwrap();
        let (w, b) = (rand_var(2, &[4, 2]), rand_var(3, &[2]));
        let y = linear(&x, w.as_tensor(), b.as_tensor(), false).unwrap();
        let g = y.sum_all().unwrap().backward().unwrap();
        assert!(g.get(&x).is_none());
        // d sum(x w + b) / db = rows.
        let db: Vec<f32> = g.get(b.as_tensor()).unwrap().to_vec1().unwrap();
        assert_eq!(db, vec![3.0, 3.0]);
    }

    /// The unfused reference of `Mlp::forward`.
    fn mlp_unfused(net: &crate::nn::Mlp, x: &Tensor) -> Tensor {
        let mut h = x.clone();
        for (i, l) in net.layers.iter().enumerate() {
            h = h
                .matmul(l.w.as_tensor())
                .unwrap()
                .broadcast_add(l.b.as_tensor())
                .unwrap();
            if i + 1 < net.layers.len() {
                h = h.relu().unwrap();
            }
        }
        h
    }

    /// The unfused reference of `EnsembleMlp::forward`.
    fn ens_unfused(net: &crate::nn::EnsembleMlp, x: &Tensor) -> Tensor {
        let (n, din) = x.dims2().unwrap();
        let mut h = x
            .unsqueeze(0)
            .unwrap()
            .broadcast_as((net.members(), n, din))
            .unwrap()
            .contiguous()
            .unwrap();
        for (i, (w, b)) in net.ws.iter().zip(&net.bs).enumerate() {
            h = h
                .matmul(w.as_tensor())
                .unwrap()
                .broadcast_add(b.as_tensor())
                .unwrap();
            if i + 1 < net.ws.len() {
                h = h.relu().unwrap();
            }
        }
        h
    }

    /// The gradients of `mean((y - t)^2)` for the fused `y1` and the unfused `y2` agree at
    /// every var of `vars`.
    fn assert_mse_grads_match(y1: &Tensor, y2: &Tensor, t: &Tensor, vars: &[Var], what: &str) {
        let grads = |y: &Tensor| {
            (y - t)
                .unwrap()
                .sqr()
                .unwrap()
                .mean_all()
                .unwrap()
                .backward()
                .unwrap()
        };
        let (g1, g2) = (grads(y1), grads(y2));
        for v in vars {
            let a = g1.get(v.as_tensor()).unwrap();
            let e = g2.get(v.as_tensor()).unwrap();
            let err = rel_err(a, e);
            assert!(err < 1e-4, "{what} var {:?}: rel err {err}", v.dims());
        }
    }

    #[test]
    fn mlp_end_to_end_gradients_match() {
        let dev = Device::Cpu;
        let mut rng = rng_for(5, 1);
        for sizes in [vec![7, 16, 1], vec![30, 64, 64, 2]] {
            let net = crate::nn::Mlp::new(&sizes, &mut rng, &dev).unwrap();
            let x = rand_var(9, &[33, sizes[0]]);
            let t = Tensor::from_vec(
                rand_vec(10, 33 * sizes[sizes.len() - 1]),
                (33, sizes[sizes.len() - 1]),
                &dev,
            )
            .unwrap();
            let y1 = net.forward(x.as_tensor()).unwrap();
            let y2 = mlp_unfused(&net, x.as_tensor());
            assert!(rel_err(&y1, &y2) < 1e-5);
            let mut vars: Vec<Var> = net.vars();
            vars.push(x.clone());
            assert_mse_grads_match(&y1, &y2, &t, &vars, &format!("sizes {sizes:?}"));
        }
    }

    #[test]
    fn ensemble_end_to_end_gradients_match() {
        let dev = Device::Cpu;
        let mut rng = rng_for(6, 1);
        for (m, sizes) in [
            (1, vec![5, 8, 1]),
            (2, vec![30, 32, 1]),
            (6, vec![9, 24, 24, 1]),
        ] {
            let net = crate::nn::EnsembleMlp::new(m, &sizes, &mut rng, &dev).unwrap();
            let x = rand_var(19, &[17, sizes[0]]);
            let t = Tensor::from_vec(rand_vec(20, m * 17), (m, 17, 1), &dev).unwrap();
            let y1 = net.forward(x.as_tensor()).unwrap();
            let y2 = ens_unfused(&net, x.as_tensor());
            assert_eq!(y1.dims(), &[m, 17, 1]);
            assert!(rel_err(&y1, &y2) < 1e-5);
            let mut vars: Vec<Var> = net.vars();
            vars.push(x.clone());
            assert_mse_grads_match(&y1, &y2, &t, &vars, &format!("m {m} sizes {sizes:?}"));
        }
    }

    #[test]
    fn actor_through_critic_gradient_matches() {
        // The actor's loss reaches the actor's weights through the critic's input.
        let dev = Device::Cpu;
        let mut rng = rng_for(8, 1);
        let actor = crate::nn::Mlp::new(&[6, 16, 2], &mut rng, &dev).unwrap();
        let critic = crate::nn::EnsembleMlp::new(2, &[8, 16, 1], &mut rng, &dev).unwrap();
        let obs = Tensor::from_vec(rand_vec(3, 10 * 6), (10, 6), &dev).unwrap();
        let fused = {
            let a = actor.forward(&obs).unwrap().tanh().unwrap();
            let q = critic
                .forward(&Tensor::cat(&[&obs, &a], 1).unwrap())
                .unwrap();
            q.get(0).unwrap().mean_all().unwrap().backward().unwrap()
        };
        let reference = {
            let a = mlp_unfused(&actor, &obs).tanh().unwrap();
            let q = ens_unfused(&critic, &Tensor::cat(&[&obs, &a], 1).unwrap());
            q.get(0).unwrap().mean_all().unwrap().backward().unwrap()
        };
        for v in actor.vars().iter().chain(critic.vars().iter()) {
            let err = rel_err(
                fused.get(v.as_tensor()).unwrap(),
                reference.get(v.as_tensor()).unwrap(),
            );
            assert!(err < 1e-4, "var {:?}: rel err {err}", v.dims());
        }
    }

    #[test]
    fn polyak_inplace_matches_formula() {
        for n in [5usize, 3 * POLYAK_CHUNK + 7] {
            let t0 = rand_vec(1, n);
            let s0 = rand_vec(2, n);
            let t =
                Var::from_tensor(&Tensor::from_vec(t0.clone(), n, &Device::Cpu).unwrap()).unwrap();
            let s =
                Var::from_tensor(&Tensor::from_vec(s0.clone(), n, &Device::Cpu).unwrap()).unwrap();
            polyak_inplace(t.as_tensor(), s.as_tensor(), 0.25).unwrap();
            let got: Vec<f32> = t.as_tensor().to_vec1().unwrap();
            for i in 0..n {
                let want = 0.75 * t0[i] + 0.25 * s0[i];
                assert!(
                    (got[i] - want).abs() < 1e-6,
                    "element {i}: {} vs {want}",
                    got[i]
                );
            }
            // The source is untouched.
            assert_eq!(s.as_tensor().to_vec1::<f32>().unwrap(), s0);
        }
        let a = rand_var(1, &[4]);
        let b = rand_var(2, &[5]);
        assert!(polyak_inplace(a.as_tensor(), b.as_tensor(), 0.5).is_err());
    }
}
