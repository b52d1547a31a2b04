//! The observations of one episode, flat and row-major, as uint8 frames or float32 vectors.
use crate::spec::ObsSpec;

/// Observations of one episode, flat and row-major.
#[derive(Debug, Clone, PartialEq)]
pub enum Frames {
    U8(Vec<u8>),
    F32(Vec<f32>),
}

impl Frames {
    pub fn empty_for(obs: &ObsSpec) -> Self {
        match obs {
            ObsSpec::Pixels { .. } => Frames::U8(Vec::new()),
            ObsSpec::Vector { .. } => Frames::F32(Vec::new()),
        }
    }

    /// Appends `other` (of the same kind) to `self`.
    pub fn extend(&mut self, other: &Frames) {
        match (self, other) {
            (Frames::U8(a), Frames::U8(b)) => a.extend_from_slice(b),
            (Frames::F32(a), Frames::F32(b)) => a.extend_from_slice(b),
            _ => unreachable!("frames of one episode share a dtype"),
        }
    }

    pub fn bytes(&self) -> usize {
        match self {
            Frames::U8(v) => v.len(),
            Frames::F32(v) => v.len() * 4,
        }
    }

    /// Values held (bytes or floats).
    pub fn len(&self) -> usize {
        match self {
            Frames::U8(v) => v.len(),
            Frames::F32(v) => v.len(),
        }
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    pub(super) fn truncate(&mut self, values: usize) {
        match self {
            Frames::U8(v) => v.truncate(values),
            Frames::F32(v) => v.truncate(values),
        }
    }

    pub(super) fn shrink_to_fit(&mut self) {
        match self {
            Frames::U8(v) => v.shrink_to_fit(),
            Frames::F32(v) => v.shrink_to_fit(),
        }
    }
}
