//! Acting: the policy with the weights it acts with (swapped for the trainer's newest
//! between batches), and one batch of checked `Act`s through it. Once the replies are
//! out, the policy prepares these sessions' next steps while their clients step their envs.
use std::collections::HashSet;
use std::panic::{self, AssertUnwindSafe};

use super::batching::{unique, Call};
use super::recorder::frames;
use super::{ActionOut, Engine};
use crate::agent::{Agent, Choice, Policy, Step};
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
            self.cfg.agent.name(),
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

    /// Answers each call: a bad one alone gets its error, the others share one forward
    /// pass. Once the replies are out, the policy prepares these sessions' next steps.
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
        // Batching merges only calls of sessions not in the batch yet.
        debug_assert!({
            let ids: Vec<u64> = good.iter().flat_map(|(_, items)| items.iter().map(|(s, _)| *s)).collect();
            ids.iter().collect::<HashSet<_>>().len() == ids.len()
        });
        // libtorch's errors (out of memory in a large batch) are panics in tch. The forward
        // pass changes no session, so its calls fail alone and acting goes on.
        let choices = match panic::catch_unwind(AssertUnwindSafe(|| self.forward(&good))) {
            Ok(choices) => choices,
            Err(panic) => {
                let msg = crate::error::panic_message(&*panic);
                tracing::error!("the acting model failed on a batch of {} calls: {msg}", good.len());
                for (reply, _) in good {
                    let _ = reply.send(Err(Error::Internal(format!(
                        "the acting model failed on this Act ({msg}); nothing of it was stored, act again"
                    ))));
                }
                return;
            }
        };
        let mut choices = choices.into_iter();
        let mut acted = HashSet::new();
        for (reply, items) in good {
            let choices: Vec<_> = choices.by_ref().take(items.len()).collect();
            // A model that blew up must not reach an env, nor replay: the whole call fails.
            let bad =
                items.iter().zip(&choices).find(|(_, c)| !c.action.iter().chain(&c.residual).all(|x| x.is_finite()));
            if let Some(((id, _), _)) = bad {
                let _ = reply.send(Err(Error::Internal(format!(
                    "session {id}: the model produced a non-finite action; nothing of this call was stored"
                ))));
                continue;
            }
            acted.extend(items.iter().map(|(id, _)| *id));
            let _ = reply.send(Ok(self.apply(items, choices)));
        }
        let acting = self.acting.as_ref().expect("checked");
        // A prepared step is only a head start: one that failed (its panic is caught by the
        // thread's loop, the replies are out) is computed whole at the next Act.
        acting.policy.prepare(self.sessions.memories(&acted));
    }

    /// Everything about an `Act` that can be wrong, checked before any state changes.
    fn check_act(&self, items: &[(u64, RawObs)]) -> Result<(), Error> {
        if items.is_empty() {
            return Err(Error::invalid("Act needs at least one item"));
        }
        if !unique(items) {
            return Err(Error::invalid("a session appears twice in one Act"));
        }
        for (id, obs) in items {
            // Unknown sessions first: after a restart the model may not exist yet, and the
            // client must hear that its session is gone.
            self.sessions.get(*id)?.check_act(*id)?;
            let acting = self.acting.as_ref().ok_or_else(|| Error::precondition("no session is open"))?;
            acting.spec.obs.check(obs, self.cfg.act.max_abs_value as f32).map_err(|e| e.for_session(*id))?;
        }
        Ok(())
    }

    /// One forward pass for every item of calls that passed [`Engine::check_act`].
    fn forward(&self, calls: &[Call]) -> Vec<Choice<<A::Policy as Policy>::Memory>> {
        let acting = self.acting.as_ref().expect("checked");
        let (spec, device) = (&acting.spec, self.device);
        let steps: Vec<Step<'_, _>> = calls
            .iter()
            .flat_map(|(_, items)| items)
            .map(|(id, raw)| {
                let s = self.sessions.get(*id).expect("checked");
                Step { obs: spec.obs.tensor(raw, device), memory: s.memory.as_ref(), deterministic: s.eval }
            })
            .collect();
        self.store.count_pass(steps.len());
        acting.policy.act(&steps)
    }

    /// Moves each session on with what the policy chose, records the step, and gives
    /// the reply's actions.
    fn apply(
        &mut self,
        items: Vec<(u64, RawObs)>,
        choices: Vec<Choice<<A::Policy as Policy>::Memory>>,
    ) -> Vec<ActionOut> {
        let acting = self.acting.as_ref().expect("checked");
        let (spec, version) = (&acting.spec, acting.policy.version());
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
