//! `Predict`, the acting policy's open-loop prediction over an episode a client sends
//! back (its observations and the actions Act gave it), computed off the acting thread.
//! A 1000-step pixel prediction takes seconds; on the acting thread it held up every
//! session's `Act` meanwhile. The acting thread now only checks the request and hands
//! it, with the weights it acts with, to a `predict` thread that holds a model of its
//! own; one prediction at a time, and a second one meanwhile is told to come back.
use std::panic::{self, AssertUnwindSafe};
use std::sync::mpsc;

use tch::{Kind, Tensor};

use super::{Engine, Reply};
use crate::agent::{to_vec, Agent, Policy, Taken};
use crate::config::Config;
use crate::error::Error;
use crate::publish::Snapshot;
use crate::spec::{EnvSpec, RawObs};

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

/// A checked request on its way to the predict thread. `weights` is `None` where that
/// thread has this version already (copying the weights is the acting thread's cost).
struct Job {
    spec: EnvSpec,
    version: u64,
    weights: Option<Snapshot>,
    request: PredictIn,
    reply: Reply<PredictOut>,
}

/// The acting thread's end of the predict thread.
pub(super) struct Predictor {
    jobs: mpsc::SyncSender<Job>,
    /// The weights' version last handed over.
    sent: Option<u64>,
}

impl Predictor {
    /// Starts the thread; it ends when the acting thread drops this.
    pub(super) fn spawn<A: Agent>(cfg: Config) -> Predictor {
        // One waiting beside the one computed: each holds up to MAX_STEPS observations.
        let (jobs, rx) = mpsc::sync_channel::<Job>(1);
        std::thread::Builder::new()
            .name("predict".into())
            .spawn(move || {
                crate::torch_threads::set_for_this_thread(cfg.act.threads);
                let mut model: Option<A::Policy> = None;
                for job in rx {
                    let Job { spec, version, weights, request, reply } = job;
                    let policy = model.get_or_insert_with(|| A::Policy::with_random_weights(&cfg, &spec));
                    if let Some(w) = &weights {
                        policy.load(w);
                    }
                    debug_assert_eq!(policy.version(), version);
                    // libtorch's errors (out of memory on a long pixel episode) are panics in
                    // tch: that request fails and the thread, whose weights are intact, goes on.
                    let out = panic::catch_unwind(AssertUnwindSafe(|| compute(policy, &spec, cfg.device(), request)))
                        .unwrap_or_else(|panic| {
                            let msg = crate::error::panic_message(&*panic);
                            tracing::error!("Predict failed: {msg}");
                            Err(Error::Internal(format!("Predict failed: {msg}")))
                        });
                    let _ = reply.send(out);
                }
            })
            .expect("spawn predict thread");
        Predictor { jobs, sent: None }
    }
}

impl<A: Agent> Engine<A> {
    /// Checks `req` against the acting spec and queues it for the predict thread, which
    /// answers `reply`.
    pub(super) fn predict(&mut self, req: PredictIn, reply: Reply<PredictOut>) {
        if let Err(e) = self.check_predict(&req) {
            let _ = reply.send(Err(e));
            return;
        }
        let acting = self.acting.as_ref().expect("checked: a model is there");
        let version = acting.policy.version();
        let fresh = self.predictor.sent != Some(version);
        let weights = fresh.then(|| acting.policy.weights());
        let job = Job { spec: acting.spec.clone(), version, weights, request: req, reply };
        match self.predictor.jobs.try_send(job) {
            Ok(()) => self.predictor.sent = Some(version),
            Err(mpsc::TrySendError::Full(job)) => {
                let _ = job.reply.send(Err(Error::ResourceExhausted(
                    "the server computes one Predict at a time and one waits: try again once one has returned".into(),
                )));
            }
            Err(mpsc::TrySendError::Disconnected(job)) => {
                let _ = job.reply.send(Err(Error::Internal("the predict thread is gone".into())));
            }
        }
    }

    fn check_predict(&self, req: &PredictIn) -> Result<(), Error> {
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
        Ok(())
    }
}

/// On the predict thread: the prediction of a checked request, in raw units.
fn compute<P: Policy>(policy: &P, spec: &EnvSpec, device: tch::Device, req: PredictIn) -> Result<PredictOut, Error> {
    let obs = Tensor::cat(&req.obs.iter().map(|o| spec.obs.tensor(o, device)).collect::<Vec<_>>(), 0);
    let p = policy.predict(&obs, &req.taken, req.context).map_err(Error::precondition)?;
    let (mut uint8, mut float) = (vec![], vec![]);
    for t in 0..req.obs.len() as i64 {
        let row = p.obs.get(t);
        if row.kind() == Kind::Uint8 {
            let mut bytes = vec![0u8; row.numel()];
            row.contiguous().to_device(tch::Device::Cpu).copy_data(&mut bytes, row.numel());
            uint8.push(bytes);
        } else {
            float.push(to_vec(&row));
        }
    }
    Ok(PredictOut { shape: spec.obs.shape(), uint8, float, errors: p.errors, version: policy.version() })
}
