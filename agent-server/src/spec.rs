//! The env spec as the server uses it, converted from (and back to) the wire type.
use std::fmt;

use serde::{Deserialize, Serialize};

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

impl ActionSpace {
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
        let obs = spec
            .observation
            .as_ref()
            .ok_or_else(|| Error::invalid("spec.observation is missing"))?;
        let shape: Vec<i64> = obs.shape.iter().map(|&d| d as i64).collect();
        if shape.iter().any(|&d| d == 0) {
            return Err(Error::invalid(format!("spec.observation.shape has a zero: {shape:?}")));
        }
        let obs = match (pb::DType::try_from(obs.dtype), shape.as_slice()) {
            (Ok(pb::DType::Uint8), &[height, width, channels]) => {
                // Four stride-2 convolutions and their transposes: sides must divide by 16.
                if height % 16 != 0 || width % 16 != 0 || height > 1024 || width > 1024 {
                    return Err(Error::invalid(format!(
                        "pixel observations need height and width that are multiples of 16 \
                         and at most 1024, got {height}x{width}"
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
                    return Err(Error::invalid(format!(
                        "discrete action space needs 2 to 1024 actions, got {}",
                        d.n
                    )));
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
            ActionSpace::Discrete { n } => {
                pb::env_spec::ActionSpace::Discrete(pb::DiscreteSpace { n: *n as u32 })
            }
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
