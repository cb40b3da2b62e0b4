//! A small seeded generator (SplitMix64), so experts' initial A, router initialisation,
//! coefficient dropout and random CLIP test weights are reproducible from a seed without
//! a new dependency. A foundation: the learner and `embed` both use it; errors are candle's.

use candle_core::{DType, Device, Result, Shape, Tensor};

/// SplitMix64 (Steele, Lea, Flood 2014): 64-bit state, one multiply-xorshift per draw.
#[derive(Clone, Debug)]
pub struct SplitMix64 {
    state: u64,
}

impl SplitMix64 {
    pub fn new(seed: u64) -> Self {
        SplitMix64 { state: seed }
    }

    pub fn next_u64(&mut self) -> u64 {
        self.state = self.state.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.state;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Uniform in [0, 1) with 53 random bits.
    pub fn uniform(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
    }

    /// Standard normal (Box–Muller; one of the pair is discarded).
    pub fn normal(&mut self) -> f64 {
        let u1 = 1.0 - self.uniform(); // (0, 1]
        let u2 = self.uniform();
        (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
    }

    /// Uniform in (0, 1) in f32: 24 random bits, each value the middle of its interval
    /// (never 0 or 1). The random CLIP weights of `embed::clip::random_weights` use it.
    pub fn uniform_f32(&mut self) -> f32 {
        ((self.next_u64() >> 40) as f32 + 0.5) / (1u64 << 24) as f32
    }

    /// Standard normal in f32 (Box–Muller on two [`SplitMix64::uniform_f32`]; one of the
    /// pair is discarded).
    pub fn normal_f32(&mut self) -> f32 {
        let (u, v) = (self.uniform_f32(), self.uniform_f32());
        (-2.0 * u.ln()).sqrt() * (2.0 * std::f32::consts::PI * v).cos()
    }

    /// Inverted dropout: each value zeroed with probability `p`, the kept ones scaled by
    /// 1/(1−p), as `torch.nn.Dropout` in training. `p` = 0 returns `x`.
    pub fn dropout(&mut self, x: &Tensor, p: f64) -> Result<Tensor> {
        self.masked(x, p, (1.0 / (1.0 - p)) as f32)
    }

    /// Dropout without the rescale: each value zeroed with probability `p`, the kept ones
    /// unchanged. For values a layer uses non-linearly (the router's coefficients, which
    /// mix both A and B of a LoRA expert, so its delta grows with c²), where the 1/(1−p)
    /// of [`SplitMix64::dropout`] would not keep the expectation and leaves inference at
    /// (1−p)² of the gain a kept sample trained with.
    pub fn drop_entries(&mut self, x: &Tensor, p: f64) -> Result<Tensor> {
        self.masked(x, p, 1.0)
    }

    fn masked(&mut self, x: &Tensor, p: f64, kept: f32) -> Result<Tensor> {
        if p <= 0.0 {
            return Ok(x.clone());
        }
        let keep: Vec<f32> = (0..x.elem_count()).map(|_| if self.uniform() < p { 0.0 } else { kept }).collect();
        let mask = Tensor::from_vec(keep, x.shape(), x.device())?.to_dtype(x.dtype())?;
        x * mask
    }

    /// A tensor of standard normal values.
    pub fn normal_tensor<S: Into<Shape>>(&mut self, shape: S, dtype: DType, device: &Device) -> Result<Tensor> {
        let shape = shape.into();
        let data: Vec<f64> = (0..shape.elem_count()).map(|_| self.normal()).collect();
        Tensor::from_vec(data, shape, device)?.to_dtype(dtype)
    }

    /// A tensor uniform in [-bound, bound).
    pub fn uniform_tensor<S: Into<Shape>>(
        &mut self,
        shape: S,
        bound: f64,
        dtype: DType,
        device: &Device,
    ) -> Result<Tensor> {
        let shape = shape.into();
        let data: Vec<f64> = (0..shape.elem_count()).map(|_| (2.0 * self.uniform() - 1.0) * bound).collect();
        Tensor::from_vec(data, shape, device)?.to_dtype(dtype)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The f32 normals behind `embed::clip::random_weights` (the tiny CLIP weights of the
    /// tests): seeded values, bit for bit, so test weights stay the same.
    #[test]
    fn f32_normals_are_stable() {
        let mut r = SplitMix64::new(7);
        let bits: Vec<u32> = (0..4).map(|_| r.normal_f32().to_bits()).collect();
        assert_eq!(bits, [0x3fae_b812, 0xbecb_0530, 0x3b93_6818, 0xbf14_a310]);
    }
}
