//! The server as `agent-server` runs it (`server::run` on a listener), over gRPC: the
//! token check, the request limit, what Status reports, and a stop that checkpoints and a
//! start that resumes.
mod common;

use agent_server::config::Config;
use agent_server::pb;
use agent_server::server::Options;
use tonic::{Code, Request};

fn spec() -> pb::EnvSpec {
    pb::EnvSpec {
        observation: Some(pb::ObservationSpec { shape: vec![3], dtype: pb::DType::Float32 as i32 }),
        action_space: Some(pb::env_spec::ActionSpace::Box(pb::BoxSpace { low: vec![-1.0], high: vec![1.0] })),
    }
}

fn obs(x: f32) -> pb::Observation {
    pb::Observation { shape: vec![3], uint8_data: vec![], float_data: vec![x, -x, 0.5] }
}

fn tiny(sets: &[&str]) -> Options {
    let sets: Vec<String> = sets.iter().map(|s| s.to_string()).collect();
    Options::new(Config::load("tiny", None, &sets).unwrap())
}

/// `steps` whole steps of one training session; every 20th ends an episode.
async fn drive(c: &mut pb::agent_client::AgentClient<tonic::transport::Channel>, steps: usize) {
    let open = pb::OpenSessionRequest { spec: Some(spec()), eval: false };
    let id = c.open_session(open).await.unwrap().into_inner().session_id;
    for t in 0..steps {
        let act =
            pb::ActRequest { items: vec![pb::ActItem { session_id: id, observation: Some(obs(t as f32 / 100.0)) }] };
        c.act(act).await.unwrap();
        let end = t % 20 == 19;
        let tr = pb::Transition {
            session_id: id,
            reward: 1.0,
            terminated: false,
            truncated: end,
            final_observation: end.then(|| obs(0.0)),
        };
        c.observe(pb::ObserveRequest { transitions: vec![tr] }).await.unwrap();
    }
}

async fn status(c: &mut pb::agent_client::AgentClient<tonic::transport::Channel>) -> pb::StatusReply {
    c.status(pb::StatusRequest {}).await.unwrap().into_inner()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn with_a_token_every_agent_call_needs_it() {
    let token = "0123456789abcdef-token";
    let server = common::start(Options { token: Some(token.into()), ..tiny(&[]) }).await;
    let mut c = server.client().await;
    let err = c.status(pb::StatusRequest {}).await.unwrap_err();
    assert_eq!(err.code(), Code::Unauthenticated);
    let mut req = Request::new(pb::StatusRequest {});
    req.metadata_mut().insert("authorization", format!("Bearer {token}").parse().unwrap());
    assert_eq!(c.status(req).await.unwrap().into_inner().agent, "dreamer");
    server.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_request_over_the_limit_is_out_of_range_and_the_server_goes_on() {
    let server = common::start(Options { max_message_bytes: 4096, ..tiny(&[]) }).await;
    let mut c = server.client().await;
    let id = c
        .open_session(pb::OpenSessionRequest { spec: Some(spec()), eval: false })
        .await
        .unwrap()
        .into_inner()
        .session_id;
    let big = pb::Observation { shape: vec![3], uint8_data: vec![], float_data: vec![0.5; 2000] };
    let err = c
        .act(pb::ActRequest { items: vec![pb::ActItem { session_id: id, observation: Some(big) }] })
        .await
        .unwrap_err();
    assert_eq!(err.code(), Code::OutOfRange, "{}", err.message());
    let ok = c.act(pb::ActRequest { items: vec![pb::ActItem { session_id: id, observation: Some(obs(0.1)) }] }).await;
    assert_eq!(ok.unwrap().into_inner().actions.len(), 1);
    server.stop().await.unwrap();
}

/// Status reports the limiter's rule: the gradient steps the env steps so far ask for.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn status_reports_the_train_ratio_limiter() {
    let server = common::start(tiny(&["train.prefill_steps=40", "train.train_ratio=64"])).await;
    let mut c = server.client().await;
    drive(&mut c, 30).await;
    let s = status(&mut c).await;
    assert_eq!((s.steps_ingested, s.gradient_steps_due, s.trainer_behind), (30, 0, false));
    drive(&mut c, 30).await;
    let s = status(&mut c).await;
    let cfg: Config = toml::from_str(&s.config_toml).unwrap();
    let per_step = (cfg.train.batch_size * cfg.train.seq_len) as u64;
    // 20 env steps past prefill at ratio 64: 1280 replayed steps, one gradient step per
    // `per_step` of them, and one when prefill ended.
    assert_eq!(s.gradient_steps_due, 1280 / per_step + 1);
    server.stop().await.unwrap();
}

/// A stop writes the final checkpoint; a server started on the same folder resumes its
/// counters and its replay, and acts before any session opens.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_stopped_server_checkpoints_and_a_new_one_resumes() {
    let dir = std::env::temp_dir().join(format!("reswm-server-test-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let options = Options { checkpoint_dir: Some(dir.clone()), ..tiny(&["train.prefill_steps=32"]) };
    let server = common::start(options.clone()).await;
    let mut c = server.client().await;
    drive(&mut c, 80).await;
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(30);
    while status(&mut c).await.gradient_steps < 3 && std::time::Instant::now() < deadline {
        tokio::time::sleep(std::time::Duration::from_millis(50)).await;
    }
    drop(c);
    server.stop().await.unwrap();
    let latest = agent_server::checkpoint::latest(&dir).unwrap().expect("a final checkpoint");
    let saved = agent_server::checkpoint::Saved::open(&latest).unwrap();
    assert!(saved.meta.gradient_steps >= 3);

    let again = common::start(options).await;
    let mut c = again.client().await;
    let s = status(&mut c).await;
    assert_eq!(s.steps_ingested, 80);
    // Replay came back from its log: four whole 20-step episodes, so no prefill again.
    assert_eq!((s.replay_steps, s.episodes_stored), (80, 4));
    assert_eq!(s.gradient_steps, saved.meta.gradient_steps);
    assert!(s.spec.is_some());
    let open = pb::OpenSessionRequest { spec: Some(spec()), eval: true };
    let id = c.open_session(open).await.unwrap().into_inner().session_id;
    let act = pb::ActRequest { items: vec![pb::ActItem { session_id: id, observation: Some(obs(0.2)) }] };
    assert_eq!(c.act(act).await.unwrap().into_inner().actions[0].policy_version, s.model_version);
    drop(c);
    again.stop().await.unwrap();
    std::fs::remove_dir_all(&dir).unwrap();
}
