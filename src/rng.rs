//! A small seeded generator (SplitMix64), so experts' initial A, router initialisation,
//! coefficient dropout and random CLIP test weights are reproducible from a seed without
//! a new dependency. A foundation: the learner and `embed` both use it; errors are candle's.

use candle_core::{DType, Device, Result, Shape, Tensor};
use rayon::prelude::*;

/// SplitMix64's state increment (the golden ratio in 64 bits).
const GOLDEN: u64 = 0x9E37_79B9_7F4A_7C15;

/// Mask elements per parallel task: a task's draws depend on its first element's index
/// only, so the split cannot change a value.
const MASK_GRAIN: usize = 32 * 1024;

/// SplitMix64's output function: the value drawn when the state has become `z`.
fn mix(mut z: u64) -> u64 {
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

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
        self.state = self.state.wrapping_add(GOLDEN);
        mix(self.state)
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
        let keep = self.mask(x.elem_count(), p, kept);
        let mask = Tensor::from_vec(keep, x.shape(), x.device())?.to_dtype(x.dtype())?;
        x * mask
    }

    /// `n` mask values, element i `0.0` where the generator's i-th next [`SplitMix64::uniform`]
    /// is below `p` and `kept` otherwise, leaving the generator where those `n` draws
    /// would. SplitMix64 is counter-based (the i-th draw mixes `state + (i + 1)·GOLDEN`),
    /// so the mask is drawn in parallel tasks with the sequential loop's values bit for bit.
    fn mask(&mut self, n: usize, p: f64, kept: f32) -> Vec<f32> {
        // uniform() < p  ⇔  (z >> 11) < p·2⁵³ (scaling by a power of two is exact), and for
        // an integer m, m < t ⇔ m < ⌈t⌉.
        let threshold = (p * (1u64 << 53) as f64).ceil() as u64;
        let start = self.state;
        let mut keep = vec![0f32; n];
        keep.par_chunks_mut(MASK_GRAIN).enumerate().for_each(|(c, chunk)| {
            let mut state = start.wrapping_add(((c * MASK_GRAIN) as u64).wrapping_mul(GOLDEN));
            for v in chunk {
                state = state.wrapping_add(GOLDEN);
                if mix(state) >> 11 >= threshold {
                    *v = kept;
                }
            }
        });
        self.state = start.wrapping_add((n as u64).wrapping_mul(GOLDEN));
        keep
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

    /// The parallel mask gives the sequential draws' values and leaves the generator
    /// where they would, for sizes below, at and across the task size, and for rates at
    /// the edges (a threshold that is a whole number of 2⁻⁵³ steps included).
    #[test]
    fn parallel_mask_matches_sequential_draws() {
        for &n in &[0usize, 1, 7, MASK_GRAIN - 1, MASK_GRAIN, MASK_GRAIN + 1, 3 * MASK_GRAIN + 17] {
            for &p in &[0.1, 0.5, 0.25, 1e-9, 0.999] {
                let (mut fast, mut slow) = (SplitMix64::new(11 + n as u64), SplitMix64::new(11 + n as u64));
                let got = fast.mask(n, p, 2.5);
                let want: Vec<f32> = (0..n).map(|_| if slow.uniform() < p { 0.0 } else { 2.5 }).collect();
                assert_eq!(got, want, "n {n}, p {p}");
                assert_eq!(fast.next_u64(), slow.next_u64(), "state after n {n}, p {p}");
            }
        }
        // Some values of each kind, so the comparison above is not between two empty masks.
        let m = SplitMix64::new(3).mask(10_000, 0.1, 1.0);
        let dropped = m.iter().filter(|&&v| v == 0.0).count();
        assert!((800..1200).contains(&dropped), "{dropped} of 10,000 dropped at p 0.1");
    }
}
