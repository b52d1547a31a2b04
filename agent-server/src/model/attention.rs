//! The paper's attention maps: where an encoder looks. The channel-wise mean of the
//! absolute activations of its last conv layer (for the ODL, of the difference the FC
//! reads), then a softmax over positions, so that each map sums to 1.
use tch::{Kind, Tensor};

/// Feature maps [B, C, h, w] → attention [B, h, w], each summing to 1.
pub fn attention(maps: &Tensor) -> Tensor {
    let s = maps.size();
    let energy = maps.abs().mean_dim(1, false, Kind::Float).view([s[0], -1]);
    energy.softmax(-1, Kind::Float).view([s[0], s[2], s[3]])
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::Device;

    #[test]
    fn maps_sum_to_one_and_peak_where_activations_are_largest() {
        let maps = Tensor::zeros([2, 4, 3, 5], (Kind::Float, Device::Cpu));
        // Sample 0: a strong negative activation at (1, 3) in one channel; sample 1: (2, 0).
        let _ = maps.get(0).get(2).get(1).get(3).fill_(-6.0);
        let _ = maps.get(1).get(0).get(2).get(0).fill_(4.0);
        let a = attention(&maps);
        assert_eq!(a.size(), vec![2, 3, 5]);
        let sums: Vec<f32> = a.sum_dim_intlist(&[1i64, 2][..], false, Kind::Float).try_into().unwrap();
        assert!(sums.iter().all(|s| (s - 1.0).abs() < 1e-6));
        let peaks: Vec<i64> = a.view([2, -1]).argmax(-1, false).try_into().unwrap();
        assert_eq!(peaks, vec![5 + 3, 2 * 5]);
    }
}
