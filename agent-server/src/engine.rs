//! The acting engine: one OS thread that owns the acting model, every session's
//! state and the episodes being assembled. Handlers talk to it over a channel,
//! so no tensor is ever shared between threads and no lock guards a session.
//! `Act` calls of different sessions share one forward pass (dynamic batching, `gather`);
//! sessions nobody calls are reclaimed, their partial episodes kept (`reap_idle`).
use std::collections::{HashMap, HashSet};
use std::sync::atomic::Ordering;
use std::sync::mpsc;
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use tch::{nn, Device, Kind, Tensor};
use tokio::sync::oneshot;

use crate::config::Config;
use crate::error::Error;
use crate::learn::replay::{Episode, EpisodeBuilder, Frames, Replay};
use crate::learn::trainer::{Mailbox, Request, TrainerHandle};
use crate::model::rssm::State;
use crate::model::{self, residual, Prepared, ResWm, Snapshot};
use crate::spec::{ActionSpace, EnvSpec, ObsSpec};
use crate::stats::Stats;

/// One observation as it came off the wire, not yet checked against the spec.
#[derive(Debug)]
pub struct RawObs {
    pub shape: Vec<u32>,
    pub uint8: Vec<u8>,
    pub float: Vec<f32>,
}

#[derive(Debug)]
pub struct TransitionIn {
    pub session: u64,
    pub reward: f32,
    pub terminated: bool,
    pub truncated: bool,
    pub final_obs: Option<RawObs>,
}

#[derive(Debug, Clone)]
pub struct ActionOut {
    pub session: u64,
    pub action: Vec<f32>,
    pub residual: Vec<f32>,
    pub env_action: Vec<f32>,
    pub discrete: u32,
    pub version: u64,
}

type Reply<T> = oneshot::Sender<Result<T, Error>>;

pub enum Command {
    Open { spec: EnvSpec, eval: bool, reply: Reply<(u64, EnvSpec)> },
    Close { session: u64, reply: Reply<()> },
    Act { items: Vec<(u64, RawObs)>, reply: Reply<Vec<ActionOut>> },
    Observe { items: Vec<TransitionIn>, reply: Reply<u64> },
}

/// Cloneable handle the gRPC handlers use.
#[derive(Clone)]
pub struct EngineHandle {
    tx: mpsc::Sender<Command>,
}

impl EngineHandle {
    pub async fn call<T>(&self, make: impl FnOnce(Reply<T>) -> Command) -> Result<T, Error> {
        let (reply, rx) = oneshot::channel();
        self.tx.send(make(reply)).map_err(|_| Error::ShuttingDown)?;
        rx.await.map_err(|_| Error::ShuttingDown)?
    }
}

/// The model state a session carries from one `Act` to the next.
struct Carry {
    state: State,
    prev_input: Tensor,
    prev_action: Tensor,
    prev_obs: Tensor,
    /// The next step prepared ahead, with the weights' version it was computed with.
    ahead: Option<(u64, Prepared)>,
}

/// What an answered batch of `Act`s leaves for [`Engine::prepare_ahead`].
struct Ahead {
    ids: Vec<u64>,
    state: State,
    input: Tensor,
    obs: Tensor,
    version: u64,
}

struct Session {
    eval: bool,
    /// `None` at an episode's start.
    carry: Option<Carry>,
    /// An `Act` has been answered and its `Observe` has not come yet.
    awaiting_observe: bool,
    /// `None` for eval sessions, which store nothing.
    episode: Option<EpisodeBuilder>,
    /// When a call last named this session (idle sessions are reclaimed).
    last_call: Instant,
}

struct Acting {
    spec: EnvSpec,
    vs: nn::VarStore,
    model: ResWm,
    version: u64,
}

pub struct Engine {
    cfg: Config,
    device: Device,
    acting: Option<Acting>,
    sessions: HashMap<u64, Session>,
    next_id: u64,
    replay: Arc<Mutex<Replay>>,
    stats: Arc<Stats>,
    mailbox: Mailbox,
    trainer: TrainerHandle,
    last_reap: Instant,
}

/// How often idle sessions are looked for.
const REAP_EVERY: Duration = Duration::from_secs(1);

impl Engine {
    pub fn spawn(
        cfg: Config,
        replay: Arc<Mutex<Replay>>,
        stats: Arc<Stats>,
        mailbox: Mailbox,
        trainer: TrainerHandle,
        resumed: Option<(EnvSpec, Snapshot)>,
    ) -> (EngineHandle, JoinHandle<()>) {
        let (tx, rx) = mpsc::channel();
        let device = cfg.device();
        let mut engine = Engine {
            cfg,
            device,
            acting: None,
            sessions: HashMap::new(),
            next_id: 1,
            replay,
            stats,
            mailbox,
            trainer,
            last_reap: Instant::now(),
        };
        if let Some((spec, weights)) = resumed {
            engine.install_model(&spec, &weights);
        }
        let thread = std::thread::Builder::new()
            .name("acting".into())
            .spawn(move || {
                tch::set_num_threads(engine.cfg.act.threads);
                engine.run(rx)
            })
            .expect("spawn acting thread");
        (EngineHandle { tx }, thread)
    }

    /// Serves commands until every handle is dropped.
    fn run(&mut self, rx: mpsc::Receiver<Command>) {
        let mut pending: Option<Command> = None;
        loop {
            if self.last_reap.elapsed() >= REAP_EVERY {
                self.reap_idle();
            }
            if pending.is_none() {
                pending = self.poll(&rx);
            }
            let cmd = match pending.take() {
                Some(c) => c,
                None => match rx.recv_timeout(REAP_EVERY) {
                    Ok(c) => c,
                    Err(mpsc::RecvTimeoutError::Timeout) => continue,
                    Err(mpsc::RecvTimeoutError::Disconnected) => return,
                },
            };
            self.take_snapshot();
            match cmd {
                Command::Act { items, reply } => {
                    let (items, replies) = self.gather(items, reply, &rx, &mut pending);
                    self.act_merged(items, replies);
                }
                other => self.serve(other),
            }
        }
    }

    /// Waits `act.poll_us` for a command without sleeping: on an idle machine a
    /// sleeping thread's wake-up is the largest cost of `Act` after the model itself.
    /// Never while the trainer computes: then the cores are busy anyway, and polling
    /// would only take time from it and from the clients (in a one-off 30 s run of Acts
    /// beside the trainer, before this check: Act p50 1.5 → 1.9 ms, fewer gradient steps).
    fn poll(&self, rx: &mpsc::Receiver<Command>) -> Option<Command> {
        let until = Instant::now() + Duration::from_micros(self.cfg.act.poll_us);
        while Instant::now() < until && !self.stats.trainer_busy.load(Ordering::Relaxed) {
            if let Ok(cmd) = rx.try_recv() {
                return Some(cmd);
            }
            std::thread::yield_now();
        }
        None
    }

    fn serve(&mut self, cmd: Command) {
        match cmd {
            Command::Act { items, reply } => {
                let n = items.len();
                self.act_merged(items, vec![(reply, n)]);
            }
            Command::Open { spec, eval, reply } => {
                let _ = reply.send(self.open(spec, eval));
            }
            Command::Close { session, reply } => {
                let _ = reply.send(self.close(session));
            }
            Command::Observe { items, reply } => {
                let _ = reply.send(self.observe(items));
            }
        }
    }

    /// Dynamic batching: merges other sessions' Acts into this one's forward pass,
    /// those already queued and those that arrive within `act.batch_window_us`, up to
    /// `act.max_batch` sessions. It stops waiting as soon as no other open session
    /// could send an Act (each is in the batch or owes an Observe), so a lone client
    /// never waits. Observe, Open and Close that arrive meanwhile are served at once,
    /// which lets their sessions' next Acts join. An Act that cannot join (a session
    /// already in the batch) is left for the next round.
    fn gather(
        &mut self,
        mut items: Vec<(u64, RawObs)>,
        reply: Reply<Vec<ActionOut>>,
        rx: &mpsc::Receiver<Command>,
        pending: &mut Option<Command>,
    ) -> (Vec<(u64, RawObs)>, Vec<(Reply<Vec<ActionOut>>, usize)>) {
        let window = Duration::from_micros(self.cfg.act.batch_window_us);
        let deadline = Instant::now() + window;
        let max = self.cfg.act.max_batch;
        let mut replies = vec![(reply, items.len())];
        let mut seen: HashSet<u64> = items.iter().map(|(s, _)| *s).collect();
        while seen.len() < max {
            let next = match rx.try_recv() {
                Ok(c) => c,
                Err(_) if !self.others_may_act(&seen) => break,
                Err(_) => {
                    let left = deadline.saturating_duration_since(Instant::now());
                    match rx.recv_timeout(left) {
                        Ok(c) => c,
                        Err(_) => break,
                    }
                }
            };
            match next {
                Command::Act { items: more, reply }
                    if seen.len() + more.len() <= max
                        && more.iter().all(|(s, _)| !seen.contains(s))
                        && unique(&more) =>
                {
                    seen.extend(more.iter().map(|(s, _)| *s));
                    replies.push((reply, more.len()));
                    items.extend(more);
                }
                act @ Command::Act { .. } => {
                    *pending = Some(act);
                    break;
                }
                other => self.serve(other),
            }
        }
        (items, replies)
    }

    /// Whether an open session outside `batch` could still send an Act now.
    fn others_may_act(&self, batch: &HashSet<u64>) -> bool {
        self.sessions.iter().any(|(id, s)| !s.awaiting_observe && !batch.contains(id))
    }

    fn take_snapshot(&mut self) {
        let Some(acting) = &mut self.acting else { return };
        let snap = self.mailbox.lock().expect("mailbox lock").take();
        if let Some(snap) = snap {
            snap.load_into(&acting.vs);
            acting.version = snap.version;
            self.stats.model_version.store(snap.version, Ordering::SeqCst);
        }
    }

    fn open(&mut self, spec: EnvSpec, eval: bool) -> Result<(u64, EnvSpec), Error> {
        match &self.acting {
            Some(acting) if acting.spec != spec => {
                return Err(Error::precondition(format!(
                    "this server holds a model for [{}]; the session's env spec is [{}]",
                    acting.spec, spec
                )))
            }
            Some(_) => {}
            None => self.build_model(&spec)?,
        }
        let id = self.next_id;
        self.next_id += 1;
        let episode = (!eval).then(|| EpisodeBuilder::new(&spec.obs));
        let session = Session { eval, carry: None, awaiting_observe: false, episode, last_call: Instant::now() };
        self.sessions.insert(id, session);
        self.stats.open_sessions.store(self.sessions.len() as u32, Ordering::SeqCst);
        Ok((id, spec))
    }

    /// The first session fixes the spec: build the acting model from the seed and
    /// start the trainer from the same weights.
    fn build_model(&mut self, spec: &EnvSpec) -> Result<(), Error> {
        tch::manual_seed(self.cfg.seed as i64);
        let (vs, model) = model::build(&self.cfg.model, spec, self.device);
        let weights = Snapshot::of(&vs, 0);
        self.install(spec, vs, model, 0);
        self.trainer.send(Request::Start { spec: spec.clone(), weights });
        Ok(())
    }

    /// A server resumed from a checkpoint starts with its spec and weights.
    fn install_model(&mut self, spec: &EnvSpec, weights: &Snapshot) {
        let (vs, model) = model::build(&self.cfg.model, spec, self.device);
        weights.load_into(&vs);
        self.install(spec, vs, model, weights.version);
    }

    fn install(&mut self, spec: &EnvSpec, vs: nn::VarStore, model: ResWm, version: u64) {
        *self.stats.spec.lock().expect("stats lock") = Some(spec.clone());
        tracing::info!(
            "acting model for [{spec}]: {} parameters, version {}",
            vs.trainable_variables().iter().map(|t| t.numel()).sum::<usize>(),
            version
        );
        self.stats.model_version.store(version, Ordering::SeqCst);
        self.acting = Some(Acting { spec: spec.clone(), vs, model, version });
    }

    fn close(&mut self, session: u64) -> Result<(), Error> {
        self.end_session(session).ok_or_else(|| unknown(session))
    }

    /// Removes a session. An episode it left unfinished is stored as truncated, up to
    /// its last complete transition.
    fn end_session(&mut self, id: u64) -> Option<()> {
        let session = self.sessions.remove(&id)?;
        self.stats.open_sessions.store(self.sessions.len() as u32, Ordering::SeqCst);
        if let Some(partial) = session.episode.and_then(EpisodeBuilder::into_partial) {
            tracing::debug!(session = id, steps = partial.len(), "stored a partial episode as truncated");
            self.store(partial);
        }
        Some(())
    }

    /// Sessions no call has named for `act.session_idle_s` (their client is gone).
    fn reap_idle(&mut self) {
        self.last_reap = Instant::now();
        let limit = self.cfg.act.session_idle_s;
        if limit == 0 {
            return;
        }
        let idle: Vec<u64> = self
            .sessions
            .iter()
            .filter(|(_, s)| s.last_call.elapsed() >= Duration::from_secs(limit))
            .map(|(id, _)| *id)
            .collect();
        for id in idle {
            tracing::info!(session = id, "reclaiming a session idle for {limit} s");
            self.end_session(id);
            self.stats.sessions_reclaimed.fetch_add(1, Ordering::Relaxed);
        }
    }

    fn store(&self, episode: Episode) {
        let mut replay = self.replay.lock().expect("replay lock");
        replay.add(episode);
        self.stats.episodes_stored.store(replay.episodes_added(), Ordering::SeqCst);
        self.stats.replay_steps.store(replay.steps(), Ordering::SeqCst);
    }

    fn act_merged(&mut self, items: Vec<(u64, RawObs)>, replies: Vec<(Reply<Vec<ActionOut>>, usize)>) {
        // Check each call on its own, so one bad call does not fail its neighbours.
        let mut groups = Vec::new();
        let mut rest = items.into_iter();
        for (reply, n) in replies {
            let group: Vec<_> = rest.by_ref().take(n).collect();
            match self.check_act(&group) {
                Ok(()) => groups.push((reply, group)),
                Err(e) => {
                    let _ = reply.send(Err(e));
                }
            }
        }
        if groups.is_empty() {
            return;
        }
        let sizes: Vec<usize> = groups.iter().map(|(_, g)| g.len()).collect();
        let (replies, items): (Vec<_>, Vec<_>) = groups.into_iter().unzip();
        let items: Vec<_> = items.into_iter().flatten().collect();
        // `gather` merges only calls of sessions not in the batch yet.
        debug_assert!(unique(&items));
        let (actions, ahead) = self.act(items);
        let mut actions = actions.into_iter();
        for (reply, n) in replies.into_iter().zip(sizes) {
            let _ = reply.send(Ok(actions.by_ref().take(n).collect()));
        }
        self.prepare_ahead(ahead);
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
            let s = self.sessions.get(id).ok_or_else(|| unknown(*id))?;
            if s.awaiting_observe {
                return Err(Error::precondition(format!(
                    "session {id}: Act again before Observe reported the last action's outcome"
                )));
            }
            check_obs(&acting.spec.obs, obs).map_err(|e| with_session(*id, e))?;
        }
        Ok(())
    }

    /// An episode at `replay.max_episode_steps` is stored now as a truncated chunk,
    /// ending in the observation this Act brings; the session goes on, its model state
    /// too, and its next chunk starts at that observation.
    fn split_long_episodes(&mut self, items: &[(u64, RawObs)]) {
        let (max, spec) = (self.cfg.replay.max_episode_steps, &self.acting.as_ref().expect("checked").spec);
        let mut chunks = Vec::new();
        for (id, raw) in items {
            let Some(ep) = self.sessions.get_mut(id).and_then(|s| s.episode.as_mut()) else { continue };
            if ep.len() >= max {
                let full = std::mem::replace(ep, EpisodeBuilder::new(&spec.obs));
                chunks.push(full.finish(raw.to_frames(), false, true));
            }
        }
        for chunk in chunks {
            self.store(chunk);
        }
    }

    /// One forward pass for calls that each passed [`Engine::check_act`].
    fn act(&mut self, items: Vec<(u64, RawObs)>) -> (Vec<ActionOut>, Ahead) {
        self.split_long_episodes(&items);
        let acting = self.acting.as_ref().expect("checked");
        let (spec, model, device) = (&acting.spec, &acting.model, self.device);
        let obs: Vec<Tensor> = items.iter().map(|(_, o)| obs_tensor(&spec.obs, o, device)).collect();
        let a = spec.action.dim();
        // Rows whose step was prepared ahead with these weights reuse that; the others
        // (episode starts, or new weights since) prepare now, in one batch.
        let mut prepared: Vec<Option<Prepared>> = Vec::with_capacity(items.len());
        let mut prev_actions = Vec::with_capacity(items.len());
        let (mut missing, mut states, mut inputs, mut prev_obs) = (vec![], vec![], vec![], vec![]);
        for (i, ((id, _), o)) in items.iter().zip(&obs).enumerate() {
            match &self.sessions[id].carry {
                Some(c) => {
                    prev_actions.push(c.prev_action.shallow_clone());
                    match &c.ahead {
                        Some((version, p)) if *version == acting.version => {
                            prepared.push(Some(p.shallow()));
                            continue;
                        }
                        _ => {
                            states.push(c.state.shallow());
                            inputs.push(c.prev_input.shallow_clone());
                            prev_obs.push(c.prev_obs.shallow_clone());
                        }
                    }
                }
                None => {
                    // Episode start: zero state, a_{-1} = 0, u_{-1} = 0 and o_{-1} = o_0.
                    prev_actions.push(Tensor::zeros([1, a], (Kind::Float, device)));
                    states.push(model.rssm.initial(1, device));
                    inputs.push(Tensor::zeros([1, model.input_dim], (Kind::Float, device)));
                    prev_obs.push(o.shallow_clone());
                }
            }
            prepared.push(None);
            missing.push(i);
        }
        if !missing.is_empty() {
            let now = tch::no_grad(|| {
                model.prepare(&State::cat(&states), &Tensor::cat(&inputs, 0), &Tensor::cat(&prev_obs, 0))
            });
            for (k, i) in missing.into_iter().enumerate() {
                prepared[i] = Some(now.row(k as i64));
            }
        }
        let prepared: Vec<Prepared> = prepared.into_iter().map(|p| p.expect("every row prepared")).collect();
        self.stats.act_forward_passes.fetch_add(1, Ordering::Relaxed);
        self.stats.act_items.fetch_add(items.len() as u64, Ordering::Relaxed);
        let det: Vec<bool> = items.iter().map(|(id, _)| self.sessions[id].eval).collect();
        let obs_b = Tensor::cat(&obs, 0);
        let out = tch::no_grad(|| {
            model.act_prepared(
                &obs_b,
                &Prepared::cat(&prepared),
                &Tensor::cat(&prev_actions, 0),
                &Tensor::from_slice(&det).to_device(device),
            )
        });
        let action_rows: Vec<f32> = to_vec(&out.action);
        let residual_rows: Vec<f32> = to_vec(&out.residual);
        let input_rows: Vec<f32> = to_vec(&out.input);
        let u = model.input_dim as usize;
        let version = acting.version;
        let mut replies = Vec::with_capacity(items.len());
        let mut ids = Vec::with_capacity(items.len());
        for (i, ((id, raw), o)) in items.into_iter().zip(obs).enumerate() {
            let row = |v: &[f32]| v[i * a as usize..(i + 1) * a as usize].to_vec();
            let (action, resid) = (row(&action_rows), row(&residual_rows));
            let (env_action, discrete) = match &spec.action {
                ActionSpace::Box { low, high } => (residual::to_box(&action, low, high), 0),
                ActionSpace::Discrete { .. } => {
                    let k = action.iter().position(|&x| x > 0.5).unwrap_or(0);
                    (vec![], k as u32)
                }
            };
            let i = i as i64;
            let session = self.sessions.get_mut(&id).expect("checked");
            session.carry = Some(Carry {
                state: out.state.row(i),
                prev_input: out.input.narrow(0, i, 1),
                prev_action: out.action.narrow(0, i, 1),
                prev_obs: o,
                ahead: None,
            });
            session.awaiting_observe = true;
            session.last_call = Instant::now();
            if let Some(ep) = &mut session.episode {
                ep.push_step(&raw.into_frames(), &action, &input_rows[i as usize * u..(i as usize + 1) * u]);
            }
            replies.push(ActionOut { session: id, action, residual: resid, env_action, discrete, version });
            ids.push(id);
        }
        let ahead = Ahead { ids, state: out.state, input: out.input, obs: obs_b, version };
        (replies, ahead)
    }

    /// Prepares these sessions' next step (see [`Prepared`]) once their replies are out,
    /// while their clients step their envs.
    fn prepare_ahead(&mut self, ahead: Ahead) {
        let Some(acting) = &self.acting else { return };
        let next = tch::no_grad(|| acting.model.prepare(&ahead.state, &ahead.input, &ahead.obs));
        for (i, id) in ahead.ids.iter().enumerate() {
            if let Some(carry) = self.sessions.get_mut(id).and_then(|s| s.carry.as_mut()) {
                carry.ahead = Some((ahead.version, next.row(i as i64)));
            }
        }
    }

    fn observe(&mut self, items: Vec<TransitionIn>) -> Result<u64, Error> {
        let spec = &self.acting.as_ref().ok_or_else(|| Error::precondition("no session is open"))?.spec;
        if items.is_empty() {
            return Err(Error::invalid("Observe needs at least one transition"));
        }
        let ids: Vec<u64> = items.iter().map(|t| t.session).collect();
        if ids.iter().collect::<HashSet<_>>().len() != ids.len() {
            return Err(Error::invalid("a session appears twice in one Observe"));
        }
        for t in &items {
            let id = t.session;
            let s = self.sessions.get(&id).ok_or_else(|| unknown(id))?;
            if !s.awaiting_observe {
                return Err(Error::precondition(format!(
                    "session {id}: Observe without an Act before it (each Act is followed by one Observe)"
                )));
            }
            if !t.reward.is_finite() {
                return Err(Error::invalid(format!("session {id}: reward must be finite, got {}", t.reward)));
            }
            match (&t.final_obs, t.terminated || t.truncated) {
                (Some(o), true) => check_obs(&spec.obs, o).map_err(|e| with_session(id, e))?,
                (None, true) => {
                    return Err(Error::invalid(format!(
                        "session {id}: the transition that ends an episode must carry final_observation"
                    )))
                }
                (Some(_), false) => {
                    return Err(Error::invalid(format!(
                        "session {id}: final_observation is only sent when terminated or truncated"
                    )))
                }
                (None, false) => {}
            }
        }
        let mut finished = Vec::new();
        for t in items {
            let s = self.sessions.get_mut(&t.session).expect("checked");
            s.awaiting_observe = false;
            s.last_call = Instant::now();
            if !s.eval {
                self.stats.steps_ingested.fetch_add(1, Ordering::SeqCst);
            }
            if let Some(ep) = &mut s.episode {
                ep.push_reward(t.reward);
            }
            if t.terminated || t.truncated {
                s.carry = None;
                if let Some(ep) = s.episode.as_mut() {
                    let ep = std::mem::replace(ep, EpisodeBuilder::new(&spec.obs));
                    let final_obs = t.final_obs.expect("checked").into_frames();
                    finished.push(ep.finish(final_obs, t.terminated, t.truncated));
                }
            }
        }
        for episode in finished {
            self.store(episode);
        }
        Ok(Stats::get(&self.stats.steps_ingested))
    }
}

impl RawObs {
    fn to_frames(&self) -> Frames {
        if self.float.is_empty() {
            Frames::U8(self.uint8.clone())
        } else {
            Frames::F32(self.float.clone())
        }
    }

    fn into_frames(self) -> Frames {
        if self.float.is_empty() {
            Frames::U8(self.uint8)
        } else {
            Frames::F32(self.float)
        }
    }
}

fn unique(items: &[(u64, RawObs)]) -> bool {
    items.iter().map(|(s, _)| s).collect::<HashSet<_>>().len() == items.len()
}

fn unknown(session: u64) -> Error {
    Error::NotFound(format!("no open session {session}"))
}

fn with_session(id: u64, e: Error) -> Error {
    match e {
        Error::InvalidArgument(m) => Error::InvalidArgument(format!("session {id}: {m}")),
        other => other,
    }
}

/// Checks an observation's shape, dtype, length and values against the spec.
pub fn check_obs(spec: &ObsSpec, obs: &RawObs) -> Result<(), Error> {
    let want = spec.shape();
    if obs.shape != want {
        return Err(Error::invalid(format!("observation shape must be {want:?}, got {:?}", obs.shape)));
    }
    let n = spec.numel();
    match spec {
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
        }
    }
    Ok(())
}

/// A checked observation as a [1, ...] tensor on `device`.
fn obs_tensor(spec: &ObsSpec, obs: &RawObs, device: Device) -> Tensor {
    let mut shape = vec![1i64];
    shape.extend(spec.shape().iter().map(|&d| d as i64));
    let t = match spec {
        ObsSpec::Pixels { .. } => Tensor::from_slice(&obs.uint8),
        ObsSpec::Vector { .. } => Tensor::from_slice(&obs.float),
    };
    t.view(shape.as_slice()).to_device(device)
}

fn to_vec(t: &Tensor) -> Vec<f32> {
    t.to_device(Device::Cpu).to_kind(Kind::Float).contiguous().view([-1]).try_into().expect("float tensor")
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::ActInput;
    use crate::spec::ObsSpec;

    /// Polling waits for a command that comes soon, and not at all while the trainer
    /// is inside a gradient step.
    #[test]
    fn polling_catches_a_prompt_command_and_yields_to_a_busy_trainer() {
        let mut cfg = Config::preset("tiny").unwrap();
        cfg.act.poll_us = 2_000_000;
        let (trainer, _requests) = TrainerHandle::detached();
        let engine = Engine {
            cfg,
            device: Device::Cpu,
            acting: None,
            sessions: HashMap::new(),
            next_id: 1,
            replay: Arc::new(Mutex::new(Replay::new(1000))),
            stats: Arc::new(Stats::default()),
            mailbox: Arc::new(Mutex::new(None)),
            trainer,
            last_reap: Instant::now(),
        };
        let (tx, rx) = mpsc::channel();
        let sender = std::thread::spawn(move || {
            std::thread::sleep(Duration::from_millis(20));
            let (reply, _) = oneshot::channel();
            tx.send(Command::Close { session: 9, reply }).unwrap();
            tx
        });
        let start = Instant::now();
        assert!(matches!(engine.poll(&rx), Some(Command::Close { session: 9, .. })));
        assert!(start.elapsed() < Duration::from_millis(1000), "{:?}", start.elapsed());
        let _tx = sender.join().unwrap();
        engine.stats.trainer_busy.store(true, Ordering::Relaxed);
        let start = Instant::now();
        assert!(engine.poll(&rx).is_none());
        assert!(start.elapsed() < Duration::from_millis(100), "polled {:?} beside a busy trainer", start.elapsed());
    }

    /// Acting with steps prepared ahead computes what the model's whole acting pass
    /// computes, step after step, and a prepared step is redone when new weights
    /// arrive between two Acts (else step 3 would mix old and new weights).
    #[test]
    fn prepared_steps_match_the_full_acting_pass_across_new_weights() {
        let _rng = crate::torch_rng_lock();
        let cfg = Config::preset("tiny").unwrap();
        let spec = EnvSpec {
            obs: ObsSpec::Pixels { height: 16, width: 16, channels: 3 },
            action: ActionSpace::Box { low: vec![-1.0; 2], high: vec![1.0; 2] },
        };
        let replay = Arc::new(Mutex::new(Replay::new(10_000)));
        let mailbox: Mailbox = Arc::new(Mutex::new(None));
        let (trainer, requests) = TrainerHandle::detached();
        let (engine, thread) =
            Engine::spawn(cfg.clone(), replay, Arc::new(Stats::default()), mailbox.clone(), trainer, None);
        let rt = tokio::runtime::Builder::new_current_thread().build().unwrap();
        let (id, _) = rt.block_on(engine.call(|reply| Command::Open { spec: spec.clone(), eval: true, reply })).unwrap();
        let Ok(Request::Start { weights, .. }) = requests.recv() else { panic!("no Start") };
        let (vs, reference) = model::build(&cfg.model, &spec, Device::Cpu);
        weights.load_into(&vs);

        let mut rng = crate::learn::replay::Rng::new(5);
        let frames: Vec<Vec<u8>> = (0..6).map(|_| (0..16 * 16 * 3).map(|_| rng.below(256) as u8).collect()).collect();
        let as_tensor = |f: &[u8]| Tensor::from_slice(f).view([1, 16, 16, 3]);
        let mut state = reference.rssm.initial(1, Device::Cpu);
        let zeros = || Tensor::zeros([1, 2], (Kind::Float, Device::Cpu));
        let (mut prev_input, mut prev_action) = (zeros(), zeros());
        let mut prev_obs = as_tensor(&frames[0]);
        for (t, frame) in frames.iter().enumerate() {
            if t == 3 {
                tch::no_grad(|| {
                    for mut w in vs.trainable_variables() {
                        let _ = w.g_add_(&(w.randn_like() * 0.1));
                    }
                });
                *mailbox.lock().unwrap() = Some(Snapshot::of(&vs, 7));
            }
            let obs = RawObs { shape: vec![16, 16, 3], uint8: frame.clone(), float: vec![] };
            let got = rt.block_on(engine.call(|reply| Command::Act { items: vec![(id, obs)], reply })).unwrap();
            let o = as_tensor(frame);
            let want = tch::no_grad(|| {
                reference.act(&ActInput {
                    obs: &o,
                    prev_obs: &prev_obs,
                    prev_state: &state,
                    prev_input: &prev_input,
                    prev_action: &prev_action,
                    deterministic: &Tensor::from_slice(&[true]),
                })
            });
            let want_action: Vec<f32> = to_vec(&want.action);
            for (g, w) in got[0].action.iter().zip(&want_action) {
                assert!((g - w).abs() < 1e-5, "step {t}: engine {:?}, model {want_action:?}", got[0].action);
            }
            assert_eq!(got[0].version, if t < 3 { 0 } else { 7 });
            (state, prev_input, prev_action, prev_obs) = (want.state, want.input, want.action, o);
            let step = TransitionIn { session: id, reward: 0.0, terminated: false, truncated: false, final_obs: None };
            rt.block_on(engine.call(|reply| Command::Observe { items: vec![step], reply })).unwrap();
        }
        drop(engine);
        thread.join().unwrap();
    }
}
