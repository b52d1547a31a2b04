//! RAD's augmentation: a random crop. RAD found crop the best of its augmentations on
//! DMControl; the frames are rendered larger than the encoder's input (RAD: 100 → 84; we
//! render 76 for a 64 crop, the same ratio) and each sample is cut at a random place.
//! Acting, and the agents without augmentation, take the centre.
use tch::Tensor;

use crate::rng::Rng;

/// The centre `side` x `side` of frames [B, ..., H, W, C].
pub fn center_crop(frames: &Tensor, side: i64) -> Tensor {
    let s = frames.size();
    let (h, w) = (s[s.len() - 3], s[s.len() - 2]);
    crop_at(frames, (h - side) / 2, (w - side) / 2, side)
}

/// One random `side` x `side` window per sample of frames [B, ..., H, W, C]: every frame
/// of a sample is cut at the same place, so that its stacks (and their difference, for
/// the ODL) stay aligned.
pub fn random_crop(frames: &Tensor, side: i64, rng: &mut Rng) -> Tensor {
    let s = frames.size();
    let (h, w) = (s[s.len() - 3], s[s.len() - 2]);
    let rows: Vec<Tensor> = (0..s[0])
        .map(|i| {
            let (dy, dx) = (rng.below((h - side + 1) as u64) as i64, rng.below((w - side + 1) as u64) as i64);
            crop_at(&frames.get(i), dy, dx, side)
        })
        .collect();
    Tensor::stack(&rows, 0)
}

fn crop_at(frames: &Tensor, dy: i64, dx: i64, side: i64) -> Tensor {
    let d = frames.dim() as i64;
    frames.narrow(d - 3, dy, side).narrow(d - 2, dx, side)
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::{Device, Kind};

    /// Frames [B, 2, 6, 6, 1] whose pixel (y, x) is 10·y + x.
    fn frames(b: i64) -> Tensor {
        let grid = Tensor::arange(6, (Kind::Int64, Device::Cpu));
        let img = (grid.view([6, 1]) * 10 + grid.view([1, 6])).view([1, 1, 6, 6, 1]);
        img.expand([b, 2, 6, 6, 1], false).contiguous()
    }

    #[test]
    fn crops_keep_a_samples_frames_aligned_and_vary_across_samples() {
        let f = frames(64);
        let c = center_crop(&f, 4);
        assert_eq!(c.size(), vec![64, 2, 4, 4, 1]);
        assert_eq!(c.get(0).get(0).get(0).get(0).int64_value(&[0]), 11);
        let r = random_crop(&f, 4, &mut Rng::new(0));
        let corners: Vec<i64> = (0..64).map(|i| r.get(i).get(0).get(0).get(0).int64_value(&[0])).collect();
        // Both frames of a sample share the window; windows differ across samples.
        for i in 0..64 {
            let same = r.get(i).get(0).eq_tensor(&r.get(i).get(1)).all().int64_value(&[]);
            assert_eq!(same, 1);
        }
        let distinct: std::collections::BTreeSet<i64> = corners.iter().copied().collect();
        assert_eq!(distinct.len(), 9, "offsets 0-2 in each direction: {distinct:?}");
        assert!(corners.iter().all(|&v| [0, 1, 2, 10, 11, 12, 20, 21, 22].contains(&v)));
    }
}
