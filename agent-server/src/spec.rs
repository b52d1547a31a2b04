//! The env spec as the server uses it, converted from (and back to) the wire type: what
//! an observation must look like (checked on every call) and how the policy's action
//! becomes the env's.
use std::fmt;

use serde::{Deserialize, Serialize};
use tch::{Device, Tensor};

use crate::error::Error;
use crate::pb;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum ObsSpec {
    /// uint8 HWC frames.
    Pixels { height: i64, width: i64, channels: i64 },
    /// float32 vectors.
    Vector { dim: i64 },
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum ActionSpace {
    Box { low: Vec<f32>, high: Vec<f32> },
    Discrete { n: i64 },
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EnvSpec {
    pub obs: ObsSpec,
    pub action: ActionSpace,
}

impl ObsSpec {
    /// Elements in one observation.
    pub fn numel(&self) -> usize {
        match *self {
            ObsSpec::Pixels { height, width, channels } => (height * width * channels) as usize,
            ObsSpec::Vector { dim } => dim as usize,
        }
    }

    pub fn shape(&self) -> Vec<u32> {
        match *self {
            ObsSpec::Pixels { height, width, channels } => {
                vec![height as u32, width as u32, channels as u32]
            }
            ObsSpec::Vector { dim } => vec![dim as u32],
        }
    }
}

/// One observation as it came off the wire, not yet checked against the spec.
#[derive(Debug)]
pub struct RawObs {
    pub shape: Vec<u32>,
    pub uint8: Vec<u8>,
    pub float: Vec<f32>,
}

impl ObsSpec {
    /// Checks an observation's shape, dtype, length and values: float values must be
    /// finite and at most `max_abs` in magnitude (`act.max_abs_value`), so that no
    /// frame can make the model's activations overflow.
    pub fn check(&self, obs: &RawObs, max_abs: f32) -> Result<(), Error> {
        let want = self.shape();
        if obs.shape != want {
            return Err(Error::invalid(format!("observation shape must be {want:?}, got {:?}", obs.shape)));
        }
        let n = self.numel();
        match self {
            ObsSpec::Pixels { .. } => {
                if !obs.float.is_empty() {
                    return Err(Error::invalid("observation must be uint8 (uint8_data), got float_data"));
                }
                if obs.uint8.len() != n {
                    return Err(Error::invalid(format!(
                        "observation must have {n} bytes for shape {want:?}, got {}",
                        obs.uint8.len()
                    )));
                }
            }
            ObsSpec::Vector { .. } => {
                if !obs.uint8.is_empty() {
                    return Err(Error::invalid("observation must be float32 (float_data), got uint8_data"));
                }
                if obs.float.len() != n {
                    return Err(Error::invalid(format!(
                        "observation must have {n} floats for shape {want:?}, got {}",
                        obs.float.len()
                    )));
                }
                if let Some(i) = obs.float.iter().position(|x| !x.is_finite()) {
                    return Err(Error::invalid(format!(
                        "observation values must be finite, got {} at index {i}",
                        obs.float[i]
                    )));
                }
                if let Some(i) = obs.float.iter().position(|x| x.abs() > max_abs) {
                    return Err(Error::invalid(format!(
                        "observation values must be within ±{max_abs:e} (act.max_abs_value), got {:e} at index {i}",
                        obs.float[i]
                    )));
                }
            }
        }
        Ok(())
    }

    /// A checked observation as a [1, ...] tensor on `device`.
    pub fn tensor(&self, obs: &RawObs, device: Device) -> Tensor {
        let mut shape = vec![1i64];
        shape.extend(self.shape().iter().map(|&d| d as i64));
        let t = match self {
            ObsSpec::Pixels { .. } => Tensor::from_slice(&obs.uint8),
            ObsSpec::Vector { .. } => Tensor::from_slice(&obs.float),
        };
        t.view(shape.as_slice()).to_device(device)
    }
}

/// An action as the env takes it.
#[derive(Debug, Clone, PartialEq)]
pub enum EnvAction {
    Box(Vec<f32>),
    Discrete(u32),
}

impl ActionSpace {
    /// The env's action for the policy's `a_t`: a box action in [-1, 1] mapped affinely
    /// onto the bounds, per dimension; a one-hot action's index.
    pub fn env_action(&self, action: &[f32]) -> EnvAction {
        match self {
            ActionSpace::Box { low, high } => EnvAction::Box(
                action
                    .iter()
                    .zip(low.iter().zip(high))
                    .map(|(a, (l, h))| l + (a.clamp(-1.0, 1.0) + 1.0) * 0.5 * (h - l))
                    .collect(),
            ),
            ActionSpace::Discrete { .. } => {
                EnvAction::Discrete(action.iter().position(|&x| x > 0.5).unwrap_or(0) as u32)
            }
        }
    }

    /// Width of the policy's action (and residual) vector.
    pub fn dim(&self) -> i64 {
        match self {
            ActionSpace::Box { low, .. } => low.len() as i64,
            ActionSpace::Discrete { n } => *n,
        }
    }

    pub fn is_discrete(&self) -> bool {
        matches!(self, ActionSpace::Discrete { .. })
    }
}

impl TryFrom<&pb::EnvSpec> for EnvSpec {
    type Error = Error;

    fn try_from(spec: &pb::EnvSpec) -> Result<Self, Error> {
        let obs = spec.observation.as_ref().ok_or_else(|| Error::invalid("spec.observation is missing"))?;
        let shape: Vec<i64> = obs.shape.iter().map(|&d| d as i64).collect();
        if shape.contains(&0) {
            return Err(Error::invalid(format!("spec.observation.shape has a zero: {shape:?}")));
        }
        let obs = match (pb::DType::try_from(obs.dtype), shape.as_slice()) {
            (Ok(pb::DType::Uint8), &[height, width, channels]) => {
                if height > 1024 || width > 1024 {
                    return Err(Error::invalid(format!(
                        "pixel observations need height and width of at most 1024, got {height}x{width}"
                    )));
                }
                if !(1..=16).contains(&channels) {
                    return Err(Error::invalid(format!(
                        "pixel observations need 1 to 16 channels (HWC), got {channels}"
                    )));
                }
                ObsSpec::Pixels { height, width, channels }
            }
            (Ok(pb::DType::Float32), &[dim]) if dim <= 65536 => ObsSpec::Vector { dim },
            (dtype, _) => {
                return Err(Error::invalid(format!(
                    "spec.observation must be uint8 [H, W, C] or float32 [D], got {:?} {shape:?}",
                    dtype.map(|d| d.as_str_name()).unwrap_or("an unknown dtype")
                )))
            }
        };
        let action = match &spec.action_space {
            Some(pb::env_spec::ActionSpace::Box(b)) => {
                if b.low.is_empty() || b.low.len() != b.high.len() || b.low.len() > 1024 {
                    return Err(Error::invalid(format!(
                        "box action space needs 1 to 1024 bounds with as many lows as highs, \
                         got {} low and {} high",
                        b.low.len(),
                        b.high.len()
                    )));
                }
                let ok = b.low.iter().zip(&b.high).all(|(l, h)| l.is_finite() && h.is_finite() && l < h);
                if !ok {
                    return Err(Error::invalid(format!(
                        "box bounds must be finite with low < high, got low {:?} high {:?}",
                        b.low, b.high
                    )));
                }
                ActionSpace::Box { low: b.low.clone(), high: b.high.clone() }
            }
            Some(pb::env_spec::ActionSpace::Discrete(d)) => {
                if !(2..=1024).contains(&d.n) {
                    return Err(Error::invalid(format!("discrete action space needs 2 to 1024 actions, got {}", d.n)));
                }
                ActionSpace::Discrete { n: d.n as i64 }
            }
            None => return Err(Error::invalid("spec.action_space is missing")),
        };
        Ok(EnvSpec { obs, action })
    }
}

impl From<&EnvSpec> for pb::EnvSpec {
    fn from(spec: &EnvSpec) -> Self {
        let dtype = match spec.obs {
            ObsSpec::Pixels { .. } => pb::DType::Uint8,
            ObsSpec::Vector { .. } => pb::DType::Float32,
        };
        let action_space = match &spec.action {
            ActionSpace::Box { low, high } => {
                pb::env_spec::ActionSpace::Box(pb::BoxSpace { low: low.clone(), high: high.clone() })
            }
            ActionSpace::Discrete { n } => pb::env_spec::ActionSpace::Discrete(pb::DiscreteSpace { n: *n as u32 }),
        };
        pb::EnvSpec {
            observation: Some(pb::ObservationSpec { shape: spec.obs.shape(), dtype: dtype as i32 }),
            action_space: Some(action_space),
        }
    }
}

impl fmt::Display for EnvSpec {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match &self.obs {
            ObsSpec::Pixels { .. } => write!(f, "obs uint8 {:?}", self.obs.shape())?,
            ObsSpec::Vector { dim } => write!(f, "obs float32 [{dim}]")?,
        }
        match &self.action {
            ActionSpace::Box { low, high } => write!(f, ", action box low {low:?} high {high:?}"),
            ActionSpace::Discrete { n } => write!(f, ", action discrete n={n}"),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn box_mapping_hits_the_bounds_and_one_hot_gives_its_index() {
        let space = ActionSpace::Box { low: vec![-2.0, 0.0, 1.0], high: vec![2.0, 10.0, 3.0] };
        assert_eq!(space.env_action(&[-1.0, 1.0, 0.0]), EnvAction::Box(vec![-2.0, 10.0, 2.0]));
        assert_eq!(space.env_action(&[-3.0, 2.0, 0.0]), EnvAction::Box(vec![-2.0, 10.0, 2.0]), "clamped");
        let space = ActionSpace::Discrete { n: 3 };
        assert_eq!(space.env_action(&[0.0, 0.0, 1.0]), EnvAction::Discrete(2));
    }

    #[test]
    fn observations_are_checked_for_shape_dtype_length_and_values() {
        let pixels = ObsSpec::Pixels { height: 16, width: 16, channels: 1 };
        let vector = ObsSpec::Vector { dim: 2 };
        let raw = |shape: Vec<u32>, uint8: Vec<u8>, float: Vec<f32>| RawObs { shape, uint8, float };
        let limit = 1e6;
        assert!(pixels.check(&raw(vec![16, 16, 1], vec![0; 256], vec![]), limit).is_ok());
        assert!(vector.check(&raw(vec![2], vec![], vec![0.5, -1e6]), limit).is_ok());
        for (spec, obs, says) in [
            (&pixels, raw(vec![16, 16, 3], vec![0; 768], vec![]), "shape must be [16, 16, 1]"),
            (&pixels, raw(vec![16, 16, 1], vec![], vec![0.0; 256]), "must be uint8"),
            (&pixels, raw(vec![16, 16, 1], vec![0; 255], vec![]), "must have 256 bytes"),
            (&vector, raw(vec![2], vec![1, 2], vec![]), "must be float32"),
            (&vector, raw(vec![2], vec![], vec![0.0]), "must have 2 floats"),
            (&vector, raw(vec![2], vec![], vec![0.0, f32::NAN]), "finite, got NaN at index 1"),
            (&vector, raw(vec![2], vec![], vec![1e20, 0.0]), "within ±1e6 (act.max_abs_value), got 1e20 at index 0"),
            (&vector, raw(vec![2], vec![], vec![0.0, -3e38]), "got -3e38 at index 1"),
        ] {
            let err = spec.check(&obs, limit).unwrap_err();
            assert!(matches!(&err, Error::InvalidArgument(m) if m.contains(says)), "{err} lacks {says:?}");
        }
    }
}
