//! The server `agent-server` runs, started in-process on a loopback port.
use agent_server::pb::agent_client::AgentClient;
use agent_server::server::{self, Options};
use tokio::sync::oneshot;
use tokio::task::JoinHandle;
use tonic::transport::Channel;

pub struct Running {
    pub addr: String,
    stop: oneshot::Sender<()>,
    served: JoinHandle<anyhow::Result<()>>,
}

pub async fn start(options: Options) -> Running {
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = format!("http://{}", listener.local_addr().unwrap());
    let (stop, stopped) = oneshot::channel::<()>();
    let served = tokio::spawn(server::run(listener, options, async {
        stopped.await.ok();
    }));
    Running { addr, stop, served }
}

impl Running {
    pub async fn client(&self) -> AgentClient<Channel> {
        AgentClient::connect(self.addr.clone()).await.unwrap()
    }

    /// Sends the shutdown signal; what `server::run` returned once it stopped.
    pub async fn stop(self) -> anyhow::Result<()> {
        self.stop.send(()).ok();
        self.served.await.expect("the server task")
    }
}
