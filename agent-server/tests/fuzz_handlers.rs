//! Property test of the request handlers: thousands of random, mostly malformed
//! requests (seeded, so a failure replays) go over gRPC through the real server, the one
//! `agent-server` runs, in-process. Every answer must be a success or a client-error code (never
//! INTERNAL, UNKNOWN or UNAVAILABLE, which a panic or a dead thread would give), and
//! a well-behaved session beside them must keep working and lose no step.
mod common;

use agent_server::config::Config;
use agent_server::pb;
use agent_server::rng::Rng;
use agent_server::server::Options;
use tonic::{Code, Request};

const CLIENT_ERRORS: &[Code] =
    &[Code::InvalidArgument, Code::NotFound, Code::FailedPrecondition, Code::OutOfRange, Code::ResourceExhausted];

fn home_spec() -> pb::EnvSpec {
    pb::EnvSpec {
        observation: Some(pb::ObservationSpec { shape: vec![3], dtype: pb::DType::Float32 as i32 }),
        action_space: Some(pb::env_spec::ActionSpace::Box(pb::BoxSpace { low: vec![-1.0], high: vec![1.0] })),
    }
}

fn pick<T: Clone>(rng: &mut Rng, xs: &[T]) -> T {
    xs[rng.below(xs.len() as u64) as usize].clone()
}

fn float(rng: &mut Rng) -> f32 {
    pick(rng, &[0.0, 1.0, -1.0, 0.5, 1e30, -1e30, f32::NAN, f32::INFINITY, f32::NEG_INFINITY, f32::MIN_POSITIVE])
}

fn random_spec(rng: &mut Rng) -> pb::EnvSpec {
    if rng.below(2) == 0 {
        return home_spec();
    }
    let shape: Vec<u32> = (0..rng.below(5)).map(|_| pick(rng, &[0, 1, 3, 16, 17, 64, 100_000, u32::MAX])).collect();
    let dtype = rng.below(4) as i32; // includes unknown enum values
    let action_space = match rng.below(3) {
        0 => None,
        1 => Some(pb::env_spec::ActionSpace::Discrete(pb::DiscreteSpace { n: pick(rng, &[0, 1, 4, u32::MAX]) })),
        _ => Some(pb::env_spec::ActionSpace::Box(pb::BoxSpace {
            low: (0..rng.below(4)).map(|_| float(rng)).collect(),
            high: (0..rng.below(4)).map(|_| float(rng)).collect(),
        })),
    };
    let observation = (rng.below(5) > 0).then_some(pb::ObservationSpec { shape, dtype });
    pb::EnvSpec { observation, action_space }
}

fn random_obs(rng: &mut Rng) -> Option<pb::Observation> {
    match rng.below(6) {
        0 => None,
        1 => Some(pb::Observation { shape: vec![3], uint8_data: vec![1, 2, 3], float_data: vec![] }),
        2 => Some(pb::Observation {
            shape: (0..rng.below(4)).map(|_| pick(rng, &[0, 3, 4, u32::MAX])).collect(),
            uint8_data: vec![0; rng.below(20) as usize],
            float_data: (0..rng.below(6)).map(|_| float(rng)).collect(),
        }),
        _ => Some(pb::Observation {
            shape: vec![3],
            uint8_data: vec![],
            float_data: (0..3).map(|_| float(rng)).collect(),
        }),
    }
}

fn check<T>(what: &str, r: Result<tonic::Response<T>, tonic::Status>) -> Option<T> {
    match r {
        Ok(reply) => Some(reply.into_inner()),
        Err(s) => {
            assert!(CLIENT_ERRORS.contains(&s.code()), "{what}: {:?} {}", s.code(), s.message());
            assert!(!s.message().is_empty(), "{what}: an error without a message");
            None
        }
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn random_requests_get_client_errors_and_a_good_session_keeps_working() {
    let cfg = Config::load("tiny", None, &["train.prefill_steps=32".into()]).unwrap();
    let server = common::start(Options::new(cfg)).await;
    let mut svc = server.client().await;

    // The good session opens first, so the server's model is for its spec.
    let open = |spec, eval| Request::new(pb::OpenSessionRequest { spec: Some(spec), eval });
    let good = svc.open_session(open(home_spec(), false)).await.unwrap().into_inner().session_id;
    let obs = |x: f32| pb::Observation { shape: vec![3], uint8_data: vec![], float_data: vec![x, -x, 0.5] };
    let mut good_steps = 0u64;
    let mut ids = vec![good, 0, u64::MAX];
    let mut rng = Rng::new(7);
    let mut ok = [0usize; 4]; // open, close, act, observe that succeeded
    let mut acted: Vec<u64> = vec![]; // random sessions whose Act succeeded: likely Observe targets

    for i in 0..3000 {
        match rng.below(6) {
            0 => {
                let eval = rng.below(2) == 0;
                if let Some(r) = check("open", svc.open_session(open(random_spec(&mut rng), eval)).await) {
                    ids.push(r.session_id);
                    ok[0] += 1;
                }
            }
            1 => {
                let session_id = pick(&mut rng, &ids[1..]); // never the good session
                ok[1] += check("close", svc.close_session(Request::new(pb::CloseSessionRequest { session_id })).await)
                    .is_some() as usize;
            }
            2 | 3 => {
                let items = (0..rng.below(4))
                    .map(|_| pb::ActItem { session_id: pick(&mut rng, &ids[1..]), observation: random_obs(&mut rng) })
                    .collect();
                if let Some(r) = check("act", svc.act(Request::new(pb::ActRequest { items })).await) {
                    acted.extend(r.actions.iter().map(|a| a.session_id));
                    ok[2] += 1;
                }
            }
            _ => {
                let targets = if acted.is_empty() || rng.below(3) == 0 { ids[1..].to_vec() } else { acted.clone() };
                let transitions = (0..rng.below(3))
                    .map(|_| pb::Transition {
                        session_id: pick(&mut rng, &targets),
                        reward: if rng.below(3) == 0 { float(&mut rng) } else { 0.5 },
                        terminated: rng.below(4) == 0,
                        truncated: rng.below(4) == 0,
                        final_observation: if rng.below(2) == 0 { random_obs(&mut rng) } else { None },
                    })
                    .collect();
                if check("observe", svc.observe(Request::new(pb::ObserveRequest { transitions })).await).is_some() {
                    acted.clear();
                    ok[3] += 1;
                }
            }
        }
        // The good session, between the noise: one whole step every few requests.
        if i % 5 == 0 {
            let act = pb::ActRequest {
                items: vec![pb::ActItem { session_id: good, observation: Some(obs(i as f32 / 3000.0)) }],
            };
            let reply = svc.act(Request::new(act)).await.expect("the good session acts").into_inner();
            assert!(reply.actions[0].action.iter().all(|a| a.is_finite()));
            let end = good_steps % 40 == 39;
            let t = pb::Transition {
                session_id: good,
                reward: 1.0,
                terminated: false,
                truncated: end,
                final_observation: end.then(|| obs(0.0)),
            };
            svc.observe(Request::new(pb::ObserveRequest { transitions: vec![t] }))
                .await
                .expect("the good session observes");
            good_steps += 1;
        }
    }
    // The noise went deep too: some random calls of each kind were valid and served.
    println!("successful random open/close/act/observe: {ok:?}");
    assert!(ok.iter().all(|&n| n > 0), "{ok:?}");
    // Nothing of the good session was lost: its 15 whole episodes are in replay.
    let status = svc.status(Request::new(pb::StatusRequest {})).await.unwrap().into_inner();
    assert!(status.steps_ingested >= good_steps);
    assert!(status.episodes_stored >= good_steps / 40);
    assert_ne!(status.trainer_state, pb::TrainerState::Failed as i32, "{}", status.trainer_message);
    drop(svc);
    server.stop().await.expect("the server stops cleanly: the acting thread never panicked");
}
