//! Connecting to the service: the bearer-token interceptor, the client type and the wire spec
//! of a built-in environment.

use std::time::Duration;

use tonic::metadata::MetadataValue;
use tonic::service::interceptor::InterceptedService;
use tonic::service::Interceptor;
use tonic::transport::{Channel, Endpoint};
use tonic::{Request, Status};
use uspc_core::env::Env;

use super::WorkerError;
use crate::proto;
use crate::proto::uspc_client::UspcClient;

/// Adds `authorization: Bearer <token>` to every call when a token is set.
#[derive(Clone)]
pub struct Bearer(Option<MetadataValue<tonic::metadata::Ascii>>);

impl Bearer {
    /// From an optional token; an unusable token is an error.
    pub fn new(token: Option<&str>) -> Result<Self, WorkerError> {
        token
            .map(|t| {
                format!("Bearer {t}")
                    .parse()
                    .map_err(|_| WorkerError::Connect("token is not valid header text".into()))
            })
            .transpose()
            .map(Bearer)
    }
}

impl Interceptor for Bearer {
    fn call(&mut self, mut req: Request<()>) -> Result<Request<()>, Status> {
        if let Some(v) = &self.0 {
            req.metadata_mut().insert("authorization", v.clone());
        }
        Ok(req)
    }
}

/// A client of the service with the optional token attached.
pub type Client = UspcClient<InterceptedService<Channel, Bearer>>;

/// Connects to `url` (e.g. `http://127.0.0.1:50051`; a bare `host:port` means `http://`).
pub async fn connect(url: &str, token: Option<&str>) -> Result<Client, WorkerError> {
    // Without a scheme every connect would fail as a transport error, retried forever.
    let url = if url.contains("://") {
        url.to_string()
    } else {
        format!("http://{url}")
    };
    let channel = Endpoint::from_shared(url.clone())
        .map_err(|e| WorkerError::Connect(format!("{url}: {e}")))?
        .connect_timeout(Duration::from_secs(5))
        .tcp_nodelay(true)
        .initial_stream_window_size(Some(8 << 20))
        .initial_connection_window_size(Some(32 << 20))
        .connect()
        .await
        .map_err(|e| WorkerError::Connect(format!("{url}: {e}")))?;
    Ok(UspcClient::with_interceptor(channel, Bearer::new(token)?)
        .max_decoding_message_size(64 << 20)
        .max_encoding_message_size(64 << 20))
}

/// The wire spec of a built-in environment.
pub fn env_spec(env: &dyn Env) -> proto::EnvSpec {
    let s = env.spec();
    proto::EnvSpec {
        name: s.name.clone(),
        obs_dim: s.obs_dim as u32,
        act_low: s.act_low.clone(),
        act_high: s.act_high.clone(),
        num_costs: s.num_costs as u32,
        cost_limits: s.cost_limits.clone(),
        episode_len: s.max_episode_steps as u32,
    }
}
