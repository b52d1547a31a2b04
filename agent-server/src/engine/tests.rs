use std::sync::Mutex;

use tch::{Device, Kind, Tensor};

use super::*;
use crate::agent::dreamer::Dreamer;
use crate::agent::Taken;
use crate::error::Error;
use crate::learn::replay::Replay;
use crate::learn::trainer::Request;
use crate::model::{self, ActInput};
use crate::rng::Rng;
use crate::spec::{ActionSpace, ObsSpec};
use crate::stats::Stats;

fn store() -> Store {
    Store { replay: Arc::new(Mutex::new(Replay::new(10_000))), stats: Arc::new(Stats::default()), log: None }
}

/// Observations of 3 floats, one action in [-1, 1].
fn vector_spec() -> EnvSpec {
    EnvSpec { obs: ObsSpec::Vector { dim: 3 }, action: ActionSpace::Box { low: vec![-1.0], high: vec![1.0] } }
}

/// An engine on its acting thread, and a runtime to call it from.
struct Running {
    rt: tokio::runtime::Runtime,
    engine: EngineHandle,
    thread: JoinHandle<()>,
}

impl Running {
    fn spawn<A: Agent>(cfg: &Config, store: Store, publication: &Arc<Publication>, trainer: TrainerHandle) -> Self {
        let (engine, thread) = Engine::<A>::spawn(cfg.clone(), store, publication.clone(), trainer, None);
        Running { rt: tokio::runtime::Builder::new_current_thread().build().unwrap(), engine, thread }
    }

    fn call<T>(&self, make: impl FnOnce(Reply<T>) -> Command) -> Result<T, Error> {
        self.rt.block_on(self.engine.call(make))
    }

    fn open(&self, spec: &EnvSpec, eval: bool) -> u64 {
        self.call(|reply| Command::Open { spec: spec.clone(), eval, peer: None, reply }).unwrap().0
    }

    fn act(&self, id: u64, obs: RawObs) -> Result<Vec<ActionOut>, Error> {
        self.call(|reply| Command::Act { items: vec![(id, obs)], reply })
    }

    /// A step of reward 1, the episode going on.
    fn observe(&self, id: u64) -> Result<u64, Error> {
        let step = TransitionIn { session: id, reward: 1.0, terminated: false, truncated: false, final_obs: None };
        self.call(|reply| Command::Observe { items: vec![step], reply })
    }

    /// Drops the only handle, which ends the thread's loop, and joins it.
    fn stop(self) {
        drop(self.engine);
        self.thread.join().unwrap();
    }
}

/// Polling waits for a command that comes soon, and not at all while the trainer is
/// inside a gradient step.
#[test]
fn polling_catches_a_prompt_command_and_yields_to_a_busy_trainer() {
    let mut cfg = Config::preset("tiny").unwrap();
    cfg.act.poll_us = 2_000_000;
    let (trainer, _requests) = TrainerHandle::detached();
    let publication = Arc::new(Publication::default());
    let engine = Engine::<Dreamer>::new(cfg, store(), publication.clone(), trainer);
    let (tx, rx) = mpsc::channel();
    let sender = std::thread::spawn(move || {
        std::thread::sleep(Duration::from_millis(20));
        let (reply, _) = oneshot::channel();
        tx.send(Command::Close { session: 9, peer: None, trusted: false, reply }).unwrap();
        tx
    });
    let start = Instant::now();
    assert!(matches!(engine.poll(&rx), Some(Command::Close { session: 9, .. })));
    assert!(start.elapsed() < Duration::from_millis(1000), "{:?}", start.elapsed());
    let _tx = sender.join().unwrap();
    publication.set_trainer_busy(true);
    let start = Instant::now();
    assert!(engine.poll(&rx).is_none());
    assert!(start.elapsed() < Duration::from_millis(100), "polled {:?} beside a busy trainer", start.elapsed());
}

/// Acting with steps prepared ahead computes what the model's whole acting pass
/// computes, step after step, and a prepared step is redone when new weights arrive
/// between two Acts (else step 3 would mix old and new weights).
#[test]
fn prepared_steps_match_the_full_acting_pass_across_new_weights() {
    let _rng = crate::torch_rng_lock();
    let cfg = Config::preset("tiny").unwrap();
    let spec = EnvSpec {
        obs: ObsSpec::Pixels { height: 16, width: 16, channels: 3 },
        action: ActionSpace::Box { low: vec![-1.0; 2], high: vec![1.0; 2] },
    };
    let publication = Arc::new(Publication::default());
    let (trainer, requests) = TrainerHandle::detached();
    let engine = Running::spawn::<Dreamer>(&cfg, store(), &publication, trainer);
    let id = engine.open(&spec, true);
    let Ok(Request::Start { weights, .. }) = requests.recv() else { panic!("no Start") };
    let (vs, reference) = model::build(&cfg.model, &spec, Device::Cpu);
    weights.load_into(&vs);

    let mut rng = Rng::new(5);
    let frames: Vec<Vec<u8>> = (0..6).map(|_| (0..16 * 16 * 3).map(|_| rng.below(256) as u8).collect()).collect();
    let as_tensor = |f: &[u8]| Tensor::from_slice(f).view([1, 16, 16, 3]);
    let mut state = reference.rssm.initial(1, Device::Cpu);
    let zeros = || Tensor::zeros([1, 2], (Kind::Float, Device::Cpu));
    let (mut prev_input, mut prev_action) = (zeros(), zeros());
    let mut prev_obs = as_tensor(&frames[0]);
    publication.resume_at(6);
    for (t, frame) in frames.iter().enumerate() {
        if t == 3 {
            tch::no_grad(|| {
                for mut w in vs.trainable_variables() {
                    let _ = w.g_add_(&(w.randn_like() * 0.1));
                }
            });
            assert_eq!(publication.publish(|v| Snapshot::of(&vs, v)), 7);
        }
        let obs = RawObs { shape: vec![16, 16, 3], uint8: frame.clone(), float: vec![] };
        let got = engine.act(id, obs).unwrap();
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
        let want_action: Vec<f32> = want.action.view([-1]).try_into().unwrap();
        for (g, w) in got[0].action.iter().zip(&want_action) {
            assert!((g - w).abs() < 1e-5, "step {t}: engine {:?}, model {want_action:?}", got[0].action);
        }
        assert_eq!(got[0].version, if t < 3 { 0 } else { 7 });
        (state, prev_input, prev_action, prev_obs) = (want.state, want.input, want.action, o);
        engine.observe(id).unwrap();
    }
    engine.stop();
}

/// A model that produces a non-finite action fails the call with INTERNAL, naming the
/// session, and nothing of the step is stored or changes the session's state.
#[test]
fn a_non_finite_action_fails_its_call_and_stores_nothing() {
    let _rng = crate::torch_rng_lock();
    let (cfg, spec) = (Config::preset("tiny").unwrap(), vector_spec());
    let (publication, store) = (Arc::new(Publication::default()), store());
    let (trainer, requests) = TrainerHandle::detached();
    let engine = Running::spawn::<Dreamer>(&cfg, store.clone(), &publication, trainer);
    let (id, other) = (engine.open(&spec, false), engine.open(&spec, false));
    let act = |id| engine.act(id, RawObs { shape: vec![3], uint8: vec![], float: vec![0.1, 0.2, 0.3] });
    act(id).unwrap();
    engine.observe(id).unwrap();
    // Weights of NaN, as a blown-up trainer would publish them.
    let Ok(Request::Start { weights, .. }) = requests.recv() else { panic!("no Start") };
    let (vs, _) = model::build(&cfg.model, &spec, Device::Cpu);
    weights.load_into(&vs);
    tch::no_grad(|| {
        for mut w in vs.trainable_variables() {
            let _ = w.fill_(f64::NAN);
        }
    });
    publication.publish(|v| Snapshot::of(&vs, v));
    for session in [id, other] {
        let err = act(session).unwrap_err();
        assert!(
            matches!(&err, Error::Internal(m) if m.contains(&format!("session {session}")) && m.contains("non-finite")),
            "{err:?}"
        );
    }
    // Nothing moved: each session may still act (not "Act again before Observe"), and
    // the one step taken before is the only one counted.
    assert!(matches!(act(id).unwrap_err(), Error::Internal(_)));
    assert_eq!(Stats::get(&store.stats.steps_ingested), 1);
    assert!(matches!(engine.observe(id).unwrap_err(), Error::FailedPrecondition(_)));
    engine.stop();
}

/// Predict on its thread answers with the weights acting has (a new version is handed
/// over, an unchanged one is not copied again), and building that thread's model leaves
/// libtorch's process-wide RNG going on, not reseeded from the start under the trainer.
#[test]
fn predict_uses_the_acting_weights_and_does_not_reseed_the_rng() {
    let _rng = crate::torch_rng_lock();
    let (cfg, spec) = (Config::preset("tiny").unwrap(), vector_spec());
    let publication = Arc::new(Publication::default());
    let (trainer, requests) = TrainerHandle::detached();
    let engine = Running::spawn::<Dreamer>(&cfg, store(), &publication, trainer);
    engine.open(&spec, true);
    let Ok(Request::Start { weights, .. }) = requests.recv() else { panic!("no Start") };
    let obs = |x: f32| RawObs { shape: vec![3], uint8: vec![], float: vec![x, 0.2, -0.3] };
    let request = || PredictIn {
        obs: (0..6).map(|t| obs(t as f32 / 6.0)).collect(),
        taken: (0..5).map(|_| Taken { action: vec![0.3], residual: vec![0.1] }).collect(),
        context: 2,
    };
    let predict = || engine.call(|reply| Command::Predict { request: request(), reply }).unwrap();

    // What a reseeded RNG would draw after a build of this policy.
    let reseeded = {
        let _ = <<Dreamer as Agent>::Policy as Policy>::build(&cfg, &spec);
        Tensor::randn([8], (Kind::Float, Device::Cpu))
    };
    tch::manual_seed(1234);
    let first = predict();
    let after = Tensor::randn([8], (Kind::Float, Device::Cpu));
    assert!(!after.allclose(&reseeded, 0.0, 0.0, false), "the predict thread reseeded libtorch's RNG");
    assert_eq!(first.version, 0);

    // New weights reach the predictions once acting has taken them.
    let (vs, _) = model::build(&cfg.model, &spec, Device::Cpu);
    weights.load_into(&vs);
    tch::no_grad(|| {
        for mut w in vs.trainable_variables() {
            let _ = w.g_add_(&(w.randn_like() * 0.5));
        }
    });
    publication.publish(|v| Snapshot::of(&vs, v));
    let (again, newer) = (predict(), predict());
    assert_eq!((again.version, newer.version), (1, 1));
    assert_ne!(first.errors, again.errors);
    assert_eq!(again.errors, newer.errors);
    engine.stop();
}

/// The world model's policy, failing as libtorch fails (a panic in tch) where a test asks:
/// in the forward pass or prediction of observations that start with [`FAIL_ON`], in
/// `prepare` while [`PREPARE_FAILS`] is set, and in loading weights of version [`BAD_VERSION`].
struct Fragile(<Dreamer as Agent>::Policy);
struct FragileAgent;
const FAIL_ON: f64 = 13.0;
const BAD_VERSION: u64 = 666;
static PREPARE_FAILS: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(false);

impl Agent for FragileAgent {
    type Policy = Fragile;
    type Learner = <Dreamer as Agent>::Learner;
}

impl Policy for Fragile {
    type Memory = <<Dreamer as Agent>::Policy as Policy>::Memory;
    fn with_random_weights(cfg: &Config, spec: &EnvSpec) -> Self {
        Fragile(Policy::with_random_weights(cfg, spec))
    }
    fn weights(&self) -> Snapshot {
        self.0.weights()
    }
    fn load(&mut self, weights: &Snapshot) {
        assert_ne!(weights.version, BAD_VERSION, "a test's failing load");
        self.0.load(weights)
    }
    fn version(&self) -> u64 {
        self.0.version()
    }
    fn parameters(&self) -> usize {
        self.0.parameters()
    }
    fn act(&self, steps: &[crate::agent::Step<'_, Self::Memory>]) -> Vec<crate::agent::Choice<Self::Memory>> {
        if steps.iter().any(|s| s.obs.double_value(&[0, 0]) == FAIL_ON) {
            panic!("a test's failing forward pass");
        }
        self.0.act(steps)
    }
    fn prepare(&self, memories: Vec<&mut Self::Memory>) {
        if PREPARE_FAILS.load(std::sync::atomic::Ordering::SeqCst) {
            panic!("a test's failing prepare");
        }
        self.0.prepare(memories)
    }
    fn predict(
        &self,
        obs: &Tensor,
        taken: &[Taken],
        context: usize,
    ) -> std::result::Result<crate::agent::Prediction, String> {
        if obs.double_value(&[0, 0]) == FAIL_ON {
            panic!("a test's failing prediction");
        }
        self.0.predict(obs, taken, context)
    }
}

/// A panic while acting (libtorch out of memory, a shape bug) fails the calls it was
/// serving with INTERNAL and nothing else: the session that hit it and the others act on,
/// nothing of the failed step is stored, and the acting thread is still there.
#[test]
fn a_panic_while_acting_fails_those_calls_and_acting_goes_on() {
    let _rng = crate::torch_rng_lock();
    let (cfg, spec) = (Config::preset("tiny").unwrap(), vector_spec());
    let (publication, store) = (Arc::new(Publication::default()), store());
    let (trainer, requests) = TrainerHandle::detached();
    let engine = Running::spawn::<FragileAgent>(&cfg, store.clone(), &publication, trainer);
    let (id, other) = (engine.open(&spec, false), engine.open(&spec, false));
    let obs = |x: f32| RawObs { shape: vec![3], uint8: vec![], float: vec![x, 0.2, 0.3] };
    let act = |id, x| engine.act(id, obs(x));

    let err = act(id, FAIL_ON as f32).unwrap_err();
    assert!(matches!(&err, Error::Internal(m) if m.contains("a test's failing forward pass")), "{err:?}");
    // Nothing moved: the session may act again (not "Observe first"), the other acts.
    act(id, 0.1).unwrap();
    engine.observe(id).unwrap();
    act(other, 0.1).unwrap();
    engine.observe(other).unwrap();
    assert_eq!(Stats::get(&store.stats.steps_ingested), 2);

    // A failed prepare costs only its head start: the next step is computed whole.
    PREPARE_FAILS.store(true, std::sync::atomic::Ordering::SeqCst);
    act(id, 0.2).unwrap();
    PREPARE_FAILS.store(false, std::sync::atomic::Ordering::SeqCst);
    engine.observe(id).unwrap();
    act(id, 0.3).unwrap();
    engine.observe(id).unwrap();

    // A panic outside the forward pass (here taking new weights) fails the command it
    // came with; the thread serves the next with the weights it had.
    let Ok(Request::Start { weights, .. }) = requests.recv() else { panic!("no Start") };
    let (vs, _) = model::build(&cfg.model, &spec, Device::Cpu);
    weights.load_into(&vs);
    publication.resume_at(BAD_VERSION - 1);
    assert_eq!(publication.publish(|v| Snapshot::of(&vs, v)), BAD_VERSION);
    let err = act(other, 0.4).unwrap_err();
    assert!(matches!(&err, Error::Internal(m) if m.contains("acting thread failed")), "{err:?}");
    let got = act(other, 0.4).unwrap();
    assert_eq!(got[0].version, 0);
    engine.observe(other).unwrap();
    assert_eq!(Stats::get(&store.stats.steps_ingested), 5);

    // The predict thread, likewise: that request fails, the next is answered.
    let predict = |x: f32| {
        let request = PredictIn {
            obs: (0..4).map(|t| obs(if t == 0 { x } else { 0.1 })).collect(),
            taken: (0..3).map(|_| Taken { action: vec![0.3], residual: vec![0.1] }).collect(),
            context: 2,
        };
        engine.call(|reply| Command::Predict { request, reply })
    };
    let err = predict(FAIL_ON as f32).unwrap_err();
    assert!(matches!(&err, Error::Internal(m) if m.contains("a test's failing prediction")), "{err:?}");
    assert_eq!(predict(0.1).unwrap().errors.len(), 4);
    engine.stop();
}
