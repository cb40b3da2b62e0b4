//! CLIP's image preprocessing, done here on raw frames: orientation, optional resize,
//! RGB scaled to [0, 1] and normalised with CLIP's mean and std, channels first.

use serde::{Deserialize, Serialize};

/// CLIP's per-channel normalisation (RGB).
pub const CLIP_MEAN: [f64; 3] = [0.48145466, 0.4578275, 0.40821073];
pub const CLIP_STD: [f64; 3] = [0.26862954, 0.26130258, 0.27577711];

/// Resampling weights: `out × in` (f64, so that rounding to 8 bits between the passes
/// does not depend on summation error).
pub type Matrix = Vec<Vec<f64>>;

/// How frames reach the image tower.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum ImageSize {
    /// At their own size (LIBERO: 128×128 → 8×8 patches + class token), the position
    /// embeddings resampled to that grid, as the DMPEL release does.
    Native,
    /// Resized (shortest side, then centre crop) to the encoder's training size
    /// (224 for ViT-B/16), as CLIP's own image processor does.
    #[value(name = "224")]
    #[serde(rename = "224")]
    Train,
}

impl ImageSize {
    pub fn name(self) -> &'static str {
        match self {
            ImageSize::Native => "native",
            ImageSize::Train => "224",
        }
    }
}

/// Row order of the stored frames.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Flip {
    /// Stored top row first (`opencv` convention): used as they are.
    None,
    /// Stored bottom row first (robosuite's `opengl` convention): flipped vertically.
    Vertical,
}

impl Flip {
    /// From a prepared file's `image_convention`.
    pub fn for_convention(convention: &str) -> Option<Flip> {
        match convention {
            "opengl" => Some(Flip::Vertical),
            "opencv" => Some(Flip::None),
            _ => None,
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Flip::None => "none",
            Flip::Vertical => "vertical",
        }
    }
}

/// Everything that decides the tower's input, fixed per prepared file.
#[derive(Clone, Debug)]
pub struct Preprocess {
    pub flip: Flip,
    /// Side of the square image fed to the tower.
    pub side: usize,
    /// Source frame size (H, W).
    pub frame: (usize, usize),
    /// Resampling matrices (PIL bicubic) when resizing: rows (side × H) and columns (side × W) of the crop.
    resize: Option<(Matrix, Matrix)>,
}

impl Preprocess {
    /// `train_size`: the encoder's `image_size`; `patch`: its patch size.
    pub fn new(
        mode: ImageSize,
        flip: Flip,
        frame: (usize, usize),
        train_size: usize,
        patch: usize,
    ) -> Result<Self, String> {
        let (h, w) = frame;
        match mode {
            ImageSize::Native => {
                if h != w || h % patch != 0 || h == 0 {
                    return Err(format!(
                        "frames of {h}x{w} cannot be fed natively (square, a multiple of the patch size {patch}); hint: pass --image-size 224"
                    ));
                }
                Ok(Preprocess { flip, side: h, frame, resize: None })
            }
            ImageSize::Train => {
                if h == 0 || w == 0 {
                    return Err(format!("frames of {h}x{w} are empty"));
                }
                // Shortest side to `train_size`, the other scaled alike (truncated, as HF's
                // processor does), then the centre `train_size` square.
                let s = train_size;
                let (rh, rw) = if h <= w { (s, (s * w) / h) } else { ((s * h) / w, s) };
                let rows = pil_bicubic(h, rh);
                let cols = pil_bicubic(w, rw);
                let (top, left) = ((rh - s) / 2, (rw - s) / 2);
                let rows = rows[top..top + s].to_vec();
                let cols = cols[left..left + s].to_vec();
                Ok(Preprocess { flip, side: s, frame, resize: Some((rows, cols)) })
            }
        }
    }

    /// One (H, W, 3) rgb8 frame → (3, side, side) f32, CLIP-normalised, appended to `out`.
    pub fn frame_into(&self, rgb: &[u8], out: &mut Vec<f32>) {
        let (h, w) = self.frame;
        let s = self.side;
        let src_row = |y: usize| if self.flip == Flip::Vertical { h - 1 - y } else { y };
        let px = |y: usize, x: usize, c: usize| rgb[(src_row(y) * w + x) * 3 + c];
        let base = out.len();
        out.resize(base + 3 * s * s, 0.0);
        let plane = &mut out[base..];
        match &self.resize {
            None => {
                for y in 0..s {
                    for x in 0..s {
                        for c in 0..3 {
                            plane[c * s * s + y * s + x] = norm(px(y, x, c) as f32, c);
                        }
                    }
                }
            }
            Some((rows, cols)) => {
                // Horizontal pass first, rounded to 8 bits, then vertical, as PIL does.
                let mut tmp = vec![0f64; h * s * 3];
                for y in 0..h {
                    for (x, wts) in cols.iter().enumerate() {
                        for c in 0..3 {
                            let v: f64 = wts.iter().enumerate().map(|(j, &k)| k * px(y, j, c) as f64).sum();
                            tmp[(y * s + x) * 3 + c] = v.round().clamp(0.0, 255.0);
                        }
                    }
                }
                for (y, wts) in rows.iter().enumerate() {
                    for x in 0..s {
                        for c in 0..3 {
                            let v: f64 = wts.iter().enumerate().map(|(j, &k)| k * tmp[(j * s + x) * 3 + c]).sum();
                            plane[c * s * s + y * s + x] = norm(v.round().clamp(0.0, 255.0) as f32, c);
                        }
                    }
                }
            }
        }
    }
}

fn norm(v: f32, c: usize) -> f32 {
    ((v as f64 / 255.0 - CLIP_MEAN[c]) / CLIP_STD[c]) as f32
}

/// Keys' cubic convolution kernel with parameter `a` (PIL and PyTorch bicubic use
/// a = −0.5 and −0.75). At |x| = 1 both pieces are 0, so the boundary choice is moot.
pub fn keys_cubic(x: f64, a: f64) -> f64 {
    let x = x.abs();
    if x <= 1.0 {
        ((a + 2.0) * x - (a + 3.0)) * x * x + 1.0
    } else if x < 2.0 {
        ((a * x - 5.0 * a) * x + 8.0 * a) * x - 4.0 * a
    } else {
        0.0
    }
}

/// PIL's bicubic resampling weights (a = −0.5; widened by the scale when shrinking,
/// taps outside the image dropped and the rest renormalised): `n_out × n_in`.
pub fn pil_bicubic(n_in: usize, n_out: usize) -> Matrix {
    let a = -0.5f64;
    let k = |x: f64| keys_cubic(x, a);
    let scale = n_in as f64 / n_out as f64;
    let ss = scale.max(1.0);
    let support = 2.0 * ss;
    (0..n_out)
        .map(|i| {
            let center = (i as f64 + 0.5) * scale;
            let lo = ((center - support + 0.5).floor().max(0.0)) as usize;
            let hi = ((center + support + 0.5).floor() as usize).min(n_in);
            let mut row = vec![0f64; n_in];
            let ws: Vec<f64> = (lo..hi).map(|j| k((j as f64 - center + 0.5) / ss)).collect();
            let total: f64 = ws.iter().sum();
            for (j, w) in (lo..hi).zip(ws) {
                row[j] = if total != 0.0 { w / total } else { 0.0 };
            }
            row
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn opengl_frames_are_flipped_and_normalised() {
        // 2x2 frame, row 0 (bottom in OpenGL) all 255, row 1 all 0
        let rgb = [255u8, 255, 255, 255, 255, 255, 0, 0, 0, 0, 0, 0];
        let p = Preprocess::new(ImageSize::Native, Flip::Vertical, (2, 2), 4, 2).expect("native");
        let mut out = Vec::new();
        p.frame_into(&rgb, &mut out);
        assert_eq!(out.len(), 12);
        // top row of the tower's input is the stored bottom row: black
        assert!((out[0] - norm(0.0, 0)).abs() < 1e-6);
        assert!((out[2] - norm(255.0, 0)).abs() < 1e-6);
        assert!(Preprocess::new(ImageSize::Native, Flip::None, (6, 6), 4, 4).is_err());
    }

    #[test]
    fn resizing_a_constant_frame_keeps_it_constant() {
        let rgb = vec![100u8; 5 * 7 * 3];
        let p = Preprocess::new(ImageSize::Train, Flip::None, (5, 7), 8, 4).expect("resize");
        let mut out = Vec::new();
        p.frame_into(&rgb, &mut out);
        assert_eq!(out.len(), 3 * 8 * 8);
        assert!(out[..64].iter().all(|v| (v - norm(100.0, 0)).abs() < 1e-6));
    }
}
