//! Acting: the policy with the weights it acts with (swapped for the trainer's newest
//! between batches), and one batch of checked `Act`s through it. Once the replies are
//! out, the policy prepares these sessions' next steps while their clients step their envs.
use std::collections::HashSet;

use super::batching::{unique, Call};
use super::recorder::frames;
use super::session::unknown;
use super::{ActionOut, Engine};
use crate::agent::{Agent, Policy, Step};
use crate::error::Error;
use crate::learn::trainer::Request;
use crate::publish::Snapshot;
use crate::spec::{EnvAction, EnvSpec, RawObs};

/// The one model this server holds, for the one env spec the first session fixed.
pub struct Acting<P> {
    pub spec: EnvSpec,
    pub policy: P,
}

impl<A: Agent> Engine<A> {
    /// Builds the policy for `spec`: from `weights` when resuming, else fresh from the
    /// seed, and then the trainer starts from the same weights.
    pub(super) fn install(&mut self, spec: &EnvSpec, weights: Option<&Snapshot>) {
        let mut policy = A::Policy::build(&self.cfg, spec);
        match weights {
            Some(w) => policy.load(w),
            None => self.trainer.send(Request::Start { spec: spec.clone(), weights: policy.weights() }),
        }
        *self.store.stats.spec.lock().expect("stats lock") = Some(spec.clone());
        tracing::info!(
            "acting model ({}) for [{spec}]: {} parameters, version {}",
            A::NAME,
            policy.parameters(),
            policy.version()
        );
        self.store.stats.model_version.store(policy.version(), std::sync::atomic::Ordering::SeqCst);
        self.acting = Some(Acting { spec: spec.clone(), policy });
    }

    /// Takes the trainer's newest weights, if it left any.
    pub(super) fn take_weights(&mut self) {
        let Some(acting) = &mut self.acting else { return };
        if let Some(snap) = self.publication.take() {
            acting.policy.load(&snap);
            self.store.stats.model_version.store(snap.version, std::sync::atomic::Ordering::SeqCst);
        }
    }

    /// Answers each call: a bad one alone gets its error, the others share one forward pass.
    pub(super) fn act(&mut self, calls: Vec<Call>) {
        let mut good = Vec::with_capacity(calls.len());
        for (reply, items) in calls {
            match self.check_act(&items) {
                Ok(()) => good.push((reply, items)),
                Err(e) => {
                    let _ = reply.send(Err(e));
                }
            }
        }
        if good.is_empty() {
            return;
        }
        let sizes: Vec<usize> = good.iter().map(|(_, items)| items.len()).collect();
        let (replies, items): (Vec<_>, Vec<_>) = good.into_iter().unzip();
        let items: Vec<(u64, RawObs)> = items.into_iter().flatten().collect();
        // Batching merges only calls of sessions not in the batch yet.
        debug_assert!(unique(&items));
        let actions = self.forward(items);
        let ids: HashSet<u64> = actions.iter().map(|a| a.session).collect();
        let mut actions = actions.into_iter();
        for (reply, n) in replies.into_iter().zip(sizes) {
            let _ = reply.send(Ok(actions.by_ref().take(n).collect()));
        }
        let acting = self.acting.as_ref().expect("checked");
        acting.policy.prepare(self.sessions.memories(&ids));
    }

    /// Everything about an `Act` that can be wrong, checked before any state changes.
    fn check_act(&self, items: &[(u64, RawObs)]) -> Result<(), Error> {
        let acting = self.acting.as_ref().ok_or_else(|| Error::precondition("no session is open"))?;
        if items.is_empty() {
            return Err(Error::invalid("Act needs at least one item"));
        }
        if !unique(items) {
            return Err(Error::invalid("a session appears twice in one Act"));
        }
        for (id, obs) in items {
            self.sessions.get(*id).map_err(|_| unknown(*id))?.check_act(*id)?;
            acting.spec.obs.check(obs).map_err(|e| e.for_session(*id))?;
        }
        Ok(())
    }

    /// One forward pass for items that passed [`Engine::check_act`]; records each step.
    fn forward(&mut self, items: Vec<(u64, RawObs)>) -> Vec<ActionOut> {
        let acting = self.acting.as_ref().expect("checked");
        let (spec, device) = (&acting.spec, self.cfg.device());
        let steps: Vec<Step<'_, _>> = items
            .iter()
            .map(|(id, raw)| {
                let s = self.sessions.get(*id).expect("checked");
                Step { obs: spec.obs.tensor(raw, device), memory: s.memory.as_ref(), deterministic: s.eval }
            })
            .collect();
        let choices = acting.policy.act(&steps);
        drop(steps);
        self.store.count_pass(items.len());
        let version = acting.policy.version();
        let mut out = Vec::with_capacity(items.len());
        let mut chunks = Vec::new();
        for ((id, raw), choice) in items.into_iter().zip(choices) {
            let (env_action, discrete) = match spec.action.env_action(&choice.action) {
                EnvAction::Box(v) => (v, 0),
                EnvAction::Discrete(k) => (vec![], k),
            };
            let session = self.sessions.get_mut(id).expect("checked");
            if let Some(recorder) = &mut session.recorder {
                chunks.extend(recorder.step(frames(raw), &choice.action, &choice.input));
            }
            out.push(ActionOut {
                session: id,
                action: choice.action,
                residual: choice.residual,
                env_action,
                discrete,
                version,
            });
            session.acted(choice.memory);
        }
        for chunk in chunks {
            self.store.add(chunk);
        }
        out
    }
}
