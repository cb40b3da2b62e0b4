//! Image augmentation for pretraining (`pretrain --shift PX`): a random translation of
//! every frame by up to PX pixels in each direction, the borders filled by replicating
//! the edge (the release's random-shift augmentation: pad by PX with edge values, crop
//! back at a random offset). Seeded: the same seed shifts the same frames the same way.

use crate::rng::SplitMix64;

/// Shifts each (h, w, 3) rgb8 frame of `frames` in place by its own random offset in
/// [−pad, pad]² (one offset per frame, drawn in frame order).
pub fn random_shift(frames: &mut [u8], h: usize, w: usize, pad: usize, rng: &mut SplitMix64) {
    if pad == 0 {
        return;
    }
    let px = h * w * 3;
    let mut src = vec![0u8; px];
    let span = 2 * pad as u64 + 1;
    for f in frames.chunks_exact_mut(px) {
        let dy = (rng.next_u64() % span) as isize - pad as isize;
        let dx = (rng.next_u64() % span) as isize - pad as isize;
        if dx == 0 && dy == 0 {
            continue;
        }
        src.copy_from_slice(f);
        for y in 0..h {
            let sy = (y as isize + dy).clamp(0, h as isize - 1) as usize;
            for x in 0..w {
                let sx = (x as isize + dx).clamp(0, w as isize - 1) as usize;
                let (d, s) = ((y * w + x) * 3, (sy * w + sx) * 3);
                f[d..d + 3].copy_from_slice(&src[s..s + 3]);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shift_moves_content_and_replicates_edges() {
        // a 5×5 frame whose red channel is the column index
        let (h, w) = (5, 5);
        let frame: Vec<u8> = (0..h * w).flat_map(|i| [(i % w) as u8, 0, 0]).collect();
        let mut shifted = frame.repeat(64);
        random_shift(&mut shifted, h, w, 2, &mut SplitMix64::new(3));
        let mut moved = 0;
        for f in shifted.chunks(h * w * 3) {
            let row: Vec<u8> = (0..w).map(|x| f[x * 3]).collect();
            // a clamped translation of 0..5: non-decreasing, steps of at most one, within 0..5
            assert!(row.windows(2).all(|p| p[1] == p[0] || p[1] == p[0] + 1), "{row:?}");
            moved += usize::from(row != [0, 1, 2, 3, 4]);
        }
        assert!(moved > 32, "{moved} of 64 frames moved sideways");
        // seeded
        let mut again = frame.repeat(64);
        random_shift(&mut again, h, w, 2, &mut SplitMix64::new(3));
        assert_eq!(shifted, again);
        let mut none = frame.clone();
        random_shift(&mut none, h, w, 0, &mut SplitMix64::new(3));
        assert_eq!(none, frame);
    }
}
