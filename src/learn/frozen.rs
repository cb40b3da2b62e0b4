//! `frozen_linear`: y = x·Wᵀ + b for a frozen weight W (d_out, d_in) and bias b (d_out),
//! whose backward pass returns the gradient for x only (grad_x = grad_y · W).
//!
//! candle 0.11's matmul backward computes the gradient of both operands, even when one is
//! a plain `Tensor` that no `Var` depends on, so a frozen base weight costs a full extra
//! matmul (and a grad-store entry) per backward pass. This custom op skips it: its `bwd`
//! returns `None` for W and b.
//!
//! On the CPU, f32 and f64 products are candle's own `gemm` call (the weight read
//! transposed through its layout, no copy) into an output that is not zero-filled first,
//! with the bias written into it before the product is added (`ops::kernel::product_new`):
//! two fewer passes over the output than `x.matmul(&w.t())?.broadcast_add(b)`, and one
//! fewer for the backward's grad_y · W. f16 and bf16 take candle's CPU matmul and
//! broadcast add; other devices (CUDA, Metal) fall back to that plain composition
//! (correct, but the W gradient is computed and discarded as before): no GPU forward is
//! written.

use candle_core::backend::BackendStorage;
use candle_core::op::Add;
use candle_core::{CpuStorage, CustomOp2, CustomOp3, DType, Layout, Shape, Storage, Tensor};

use super::{shape_err, Result};
use crate::ops::kernel::{product_new, slice, supported, Real, Start};

/// y = x·Wᵀ + b; x (…, d_in), w (d_out, d_in), b (d_out) → y (…, d_out). Backward gives
/// the gradient of x only; W and b get none (no grad-store entry, no work).
pub fn frozen_linear(x: &Tensor, w: &Tensor, b: Option<&Tensor>) -> Result<Tensor> {
    let (d_out, d_in) = w.dims2()?;
    let dims = x.dims();
    if dims.last() != Some(&d_in) {
        return Err(shape_err("frozen_linear", format!("x is {:?}, weight expects {d_in} features", dims)));
    }
    if let Some(b) = b {
        if b.dims() != [d_out] {
            return Err(shape_err("frozen_linear", format!("bias is {:?}, expected [{d_out}]", b.dims())));
        }
    }
    let mut out_dims = dims.to_vec();
    if let Some(last) = out_dims.last_mut() {
        *last = d_out;
    }
    let m = x.elem_count() / d_in.max(1);
    let custom = x.device().is_cpu()
        && matches!(x.dtype(), DType::F16 | DType::BF16 | DType::F32 | DType::F64)
        && w.dtype() == x.dtype()
        && b.is_none_or(|b| b.dtype() == x.dtype());
    let x2 = x.reshape((m, d_in))?; // (M, d_in); copies only if x is not contiguous
    let y2 = if custom {
        match b {
            Some(b) => x2.apply_op3_arc(w, b, std::sync::Arc::new(Box::new(FrozenLinear)))?,
            None => x2.apply_op2_arc(w, std::sync::Arc::new(Box::new(FrozenLinear)))?,
        }
    } else {
        let y = x2.matmul(&w.t()?)?;
        match b {
            Some(b) => y.broadcast_add(b)?,
            None => y,
        }
    };
    Ok(y2.reshape(out_dims)?)
}

/// y = x·Wᵀ + b with gradients for x, W and b (candle's matmul): for trained layers.
pub fn trainable_linear(x: &Tensor, w: &Tensor, b: Option<&Tensor>) -> Result<Tensor> {
    let y = x.broadcast_matmul(&w.t()?)?;
    Ok(match b {
        Some(b) => y.broadcast_add(b)?,
        None => y,
    })
}

/// A linear layer (PyTorch layout) that is either trained ([`trainable_linear`]) or
/// frozen ([`frozen_linear`], no gradient work for its weights).
#[derive(Clone, Debug)]
pub struct Lin {
    pub weight: Tensor,       // (d_out, d_in)
    pub bias: Option<Tensor>, // (d_out)
    pub trainable: bool,
}

impl Lin {
    pub fn new(vb: candle_nn::VarBuilder, d_in: usize, d_out: usize, with_bias: bool) -> Result<Self> {
        let weight = vb.get((d_out, d_in), "weight")?;
        let bias = if with_bias { Some(vb.get(d_out, "bias")?) } else { None };
        Ok(Lin { weight, bias, trainable: false })
    }

    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        if self.trainable {
            trainable_linear(x, &self.weight, self.bias.as_ref())
        } else {
            frozen_linear(x, &self.weight, self.bias.as_ref())
        }
    }
}

/// The op: arg1 x (M, d_in), arg2 w (d_out, d_in), optional arg3 b (d_out).
struct FrozenLinear;

/// The forward on CPU storages: x (M, d_in) · Wᵀ (W read transposed through its layout,
/// no copy) + b. f32 and f64 go through [`product_new`]: candle's `gemm` call, but with
/// no zero fill of the output, and the bias written into it first, so that the bias
/// costs no pass of its own. Other dtypes take candle's CPU matmul and broadcast add.
/// Also the base product of the fused LoRA layer (`super::mixture`).
pub(crate) fn cpu_forward(
    x: &CpuStorage,
    lx: &Layout,
    w: &CpuStorage,
    lw: &Layout,
    b: Option<(&CpuStorage, &Layout)>,
) -> candle_core::Result<(CpuStorage, Shape)> {
    let (m, k) = match lx.dims() {
        [m, k] => (*m, *k),
        d => candle_core::bail!("frozen_linear: x must be 2-D here, got {d:?}"),
    };
    let (n, kw) = match lw.dims() {
        [n, kw] => (*n, *kw),
        d => candle_core::bail!("frozen_linear: weight must be 2-D, got {d:?}"),
    };
    if k != kw {
        candle_core::bail!("frozen_linear: x has {k} features, weight has {kw}");
    }
    let bias_contiguous = b.is_none_or(|(_, lb)| lb.is_contiguous());
    let y = match (x, w) {
        (CpuStorage::F32(_), CpuStorage::F32(_)) if bias_contiguous => {
            CpuStorage::F32(forward_real::<f32>(x, lx, w, lw, b, (m, n, k))?)
        }
        (CpuStorage::F64(_), CpuStorage::F64(_)) if bias_contiguous => {
            CpuStorage::F64(forward_real::<f64>(x, lx, w, lw, b, (m, n, k))?)
        }
        _ => {
            // Wᵀ (d_in, d_out) as a transposed view of W's layout: candle's CPU gemm reads
            // it in place.
            let lwt = lw.transpose(0, 1)?;
            let mut y = x.matmul(w, (1, m, n, k), lx, &lwt)?; // contiguous (M, d_out)
            if let Some((bs, lb)) = b {
                // + b broadcast over rows, with candle's CPU binary kernel.
                y = y.binary_impl::<Add>(bs, &Layout::contiguous((m, n)), &lb.broadcast_as((m, n))?)?;
            }
            y
        }
    };
    Ok((y, Shape::from((m, n))))
}

/// A strided 2-D operand: its elements from the layout's start, row and column strides.
fn operand<'a, T: Real>(s: &'a CpuStorage, l: &Layout) -> candle_core::Result<(&'a [T], usize, usize)> {
    let st = l.stride();
    Ok((&T::cpu_storage_as_slice(s)?[l.start_offset()..], st[0], st[1]))
}

fn forward_real<T: Real>(
    x: &CpuStorage,
    lx: &Layout,
    w: &CpuStorage,
    lw: &Layout,
    b: Option<(&CpuStorage, &Layout)>,
    (m, n, k): (usize, usize, usize),
) -> candle_core::Result<Vec<T>> {
    let (xs, x_rs, x_cs) = operand::<T>(x, lx)?;
    // Wᵀ (k × n): row stride W's column stride, column stride W's row stride
    let (ws, w_rs, w_cs) = operand::<T>(w, lw)?;
    let start = match b {
        Some((bs, lb)) => Start::Rows(slice::<T>(bs, lb, "frozen_linear")?),
        None => Start::Empty,
    };
    Ok(product_new((m, n, k), (xs, x_rs, x_cs), (ws, w_cs, w_rs), start))
}

/// grad_x = grad_y · W, (M, d_out)·(d_out, d_in); nothing for W. f32 and f64 on the CPU
/// through [`grad_x_cpu`] (candle's product without its zero fill, also the base part of
/// the fused LoRA layer's x gradient), others through candle's matmul.
pub(crate) fn grad_x(w: &Tensor, grad_res: &Tensor) -> candle_core::Result<Tensor> {
    if !supported(&[w, grad_res]) || grad_res.rank() != 2 {
        return grad_res.matmul(w);
    }
    let g = grad_res.contiguous()?;
    let m = g.dim(0)?;
    let d_in = w.dim(1)?;
    let (gs, gl) = g.storage_and_layout();
    let (ws, wl) = w.storage_and_layout();
    let (Storage::Cpu(gs), Storage::Cpu(ws)) = (&*gs, &*ws) else { return grad_res.matmul(w) };
    let dev = &candle_core::Device::Cpu;
    match gs {
        CpuStorage::F32(_) => Tensor::from_vec(grad_x_cpu::<f32>(gs, gl, ws, wl)?, (m, d_in), dev),
        CpuStorage::F64(_) => Tensor::from_vec(grad_x_cpu::<f64>(gs, gl, ws, wl)?, (m, d_in), dev),
        _ => grad_res.matmul(w),
    }
}

/// grad_y (M, d_out, contiguous) · W (d_out, d_in) as a new row-major (M, d_in) buffer.
pub(crate) fn grad_x_cpu<T: Real>(
    g: &CpuStorage,
    lg: &Layout,
    w: &CpuStorage,
    lw: &Layout,
) -> candle_core::Result<Vec<T>> {
    let (m, d_out) = lg.shape().dims2()?;
    let d_in = lw.dims()[1];
    let gs = slice::<T>(g, lg, "frozen_linear backward")?;
    let (ws, w_rs, w_cs) = operand::<T>(w, lw)?;
    Ok(product_new((m, d_in, d_out), (gs, d_out, 1), (ws, w_rs, w_cs), Start::Empty))
}

impl CustomOp2 for FrozenLinear {
    fn name(&self) -> &'static str {
        "frozen-linear"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        cpu_forward(s1, l1, s2, l2, None)
    }

    fn bwd(
        &self,
        _x: &Tensor,
        w: &Tensor,
        _res: &Tensor,
        grad_res: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>)> {
        Ok((Some(grad_x(w, grad_res)?), None))
    }
}

impl CustomOp3 for FrozenLinear {
    fn name(&self) -> &'static str {
        "frozen-linear-bias"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        cpu_forward(s1, l1, s2, l2, Some((s3, l3)))
    }

    fn bwd(
        &self,
        _x: &Tensor,
        w: &Tensor,
        _b: &Tensor,
        _res: &Tensor,
        grad_res: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        Ok((Some(grad_x(w, grad_res)?), None, None))
    }
}
