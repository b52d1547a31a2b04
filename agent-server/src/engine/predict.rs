//! `Predict` on the acting thread: the acting policy's open-loop prediction over an
//! episode a client sends back (its observations and the actions Act gave it).
use tch::{Kind, Tensor};

use super::Engine;
use crate::agent::{to_vec, Agent, Policy, Taken};
use crate::error::Error;
use crate::spec::RawObs;

/// Longest episode a `Predict` may send.
pub const MAX_STEPS: usize = 1000;

#[derive(Debug)]
pub struct PredictIn {
    pub obs: Vec<RawObs>,
    pub taken: Vec<Taken>,
    pub context: usize,
}

/// The model's observations (raw, one per step, of `shape`), their errors, the version.
#[derive(Debug)]
pub struct PredictOut {
    pub shape: Vec<u32>,
    pub uint8: Vec<Vec<u8>>,
    pub float: Vec<Vec<f32>>,
    pub errors: Vec<f32>,
    pub version: u64,
}

impl<A: Agent> Engine<A> {
    pub(super) fn predict(&self, req: PredictIn) -> Result<PredictOut, Error> {
        let acting = self.acting.as_ref().ok_or_else(|| Error::precondition("no model yet: open a session first"))?;
        let (spec, steps) = (&acting.spec, req.obs.len());
        if !(1..=MAX_STEPS).contains(&steps) {
            return Err(Error::invalid(format!("Predict takes 1 to {MAX_STEPS} observations, got {steps}")));
        }
        if !(1..=steps).contains(&req.context) {
            return Err(Error::invalid(format!(
                "context must be 1 to {steps} (the observations sent), got {}",
                req.context
            )));
        }
        if req.taken.len() + 1 != steps {
            return Err(Error::invalid(format!(
                "{} observations need the {} actions taken between them, got {}",
                steps,
                steps - 1,
                req.taken.len()
            )));
        }
        for (t, obs) in req.obs.iter().enumerate() {
            spec.obs
                .check(obs, self.cfg.act.max_abs_value as f32)
                .map_err(|e| e.within(&format!("observations[{t}]")))?;
        }
        let a = spec.action.dim() as usize;
        for (t, step) in req.taken.iter().enumerate() {
            if step.action.len() != a || step.residual.len() != a {
                return Err(Error::invalid(format!(
                    "steps[{t}]: action and residual need {a} values each (what Act answered), got {} and {}",
                    step.action.len(),
                    step.residual.len()
                )));
            }
            if !step.action.iter().chain(&step.residual).all(|x| x.is_finite() && x.abs() <= 1e6) {
                return Err(Error::invalid(format!("steps[{t}]: values must be finite")));
            }
        }
        let obs = Tensor::cat(&req.obs.iter().map(|o| spec.obs.tensor(o, self.device)).collect::<Vec<_>>(), 0);
        let p = acting.policy.predict(&obs, &req.taken, req.context).map_err(Error::precondition)?;
        let shape = spec.obs.shape();
        let (mut uint8, mut float) = (vec![], vec![]);
        for t in 0..steps as i64 {
            let row = p.obs.get(t);
            if row.kind() == Kind::Uint8 {
                let mut bytes = vec![0u8; row.numel()];
                row.contiguous().to_device(tch::Device::Cpu).copy_data(&mut bytes, row.numel());
                uint8.push(bytes);
            } else {
                float.push(to_vec(&row));
            }
        }
        Ok(PredictOut { shape, uint8, float, errors: p.errors, version: acting.policy.version() })
    }
}
