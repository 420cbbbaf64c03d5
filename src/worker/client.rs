//! Connecting to the service (plain or TLS): the bearer-token interceptor, the client type
//! and the wire spec of a built-in environment.

use std::path::Path;
use std::time::Duration;

use tonic::metadata::MetadataValue;
use tonic::service::interceptor::InterceptedService;
use tonic::service::Interceptor;
use tonic::transport::{Channel, Endpoint};
use tonic::{Request, Status};
use uspc_core::env::Env;

use super::WorkerError;
use uspc_server::proto;
use uspc_server::proto::uspc_client::UspcClient;
use uspc_server::tls::ClientTls;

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

/// Connects to `url` (e.g. `http://127.0.0.1:50051`; a bare `host:port` means `http://`);
/// `https://` is checked against the system's roots.
pub async fn connect(url: &str, token: Option<&str>) -> Result<Client, WorkerError> {
    connect_with_ca(url, token, None).await
}

/// Connects to `url` (e.g. `http://127.0.0.1:50051`, `https://host:50051`; a bare
/// `host:port` means `https://` with `tls_ca` and `http://` without), trusting the CA in
/// `tls_ca` for `https://` (the system's roots without one). Every command that talks to a
/// server connects here.
pub async fn connect_with_ca(
    url: &str,
    token: Option<&str>,
    tls_ca: Option<&Path>,
) -> Result<Client, WorkerError> {
    // Read on every connect: a bad file is an error the caller does not retry, and a
    // replaced CA file is picked up on the next reconnect.
    let tls = ClientTls::load(tls_ca)?;
    let url = with_scheme(url, &tls)?;
    let bad = |e: tonic::transport::Error| WorkerError::Connect(format!("{url}: {e}"));
    let mut endpoint = Endpoint::from_shared(url.clone())
        .map_err(bad)?
        .connect_timeout(Duration::from_secs(5))
        .tcp_nodelay(true)
        .initial_stream_window_size(Some(8 << 20))
        .initial_connection_window_size(Some(32 << 20));
    if url.starts_with("https://") {
        endpoint = endpoint.tls_config(tls.config()).map_err(bad)?;
    }
    let channel = endpoint
        .connect()
        .await
        .map_err(|e| match certificate_error(&e) {
            Some(why) => WorkerError::Certificate(format!("{url}: {why}")),
            None => bad(e),
        })?;
    Ok(UspcClient::with_interceptor(channel, Bearer::new(token)?)
        .max_decoding_message_size(64 << 20)
        .max_encoding_message_size(64 << 20))
}

/// The rustls certificate error somewhere in a failed connect's causes (tokio-rustls wraps it
/// in an `io::Error`), if that is why it failed.
fn certificate_error(e: &(dyn std::error::Error + 'static)) -> Option<String> {
    let mut cause = Some(e);
    while let Some(c) = cause {
        let tls = c.downcast_ref::<rustls::Error>().or_else(|| {
            let inner = c.downcast_ref::<std::io::Error>()?.get_ref()?;
            inner.downcast_ref::<rustls::Error>()
        });
        if let Some(err @ rustls::Error::InvalidCertificate(_)) = tls {
            return Some(err.to_string());
        }
        cause = c.source();
    }
    None
}

/// The URL with its scheme; a CA with `http://` is refused rather than silently ignored
/// (the token would travel in clear text).
fn with_scheme(url: &str, tls: &ClientTls) -> Result<String, WorkerError> {
    // Without a scheme every connect would fail as a transport error, retried forever.
    if !url.contains("://") {
        let scheme = if tls.has_ca() { "https" } else { "http" };
        return Ok(format!("{scheme}://{url}"));
    }
    if tls.has_ca() && !url.starts_with("https://") {
        return Err(WorkerError::Connect(format!(
            "{url}: --tls-ca is given, so the server URL must be https://"
        )));
    }
    Ok(url.to_string())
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

#[cfg(test)]
mod tests {
    use super::*;

    /// Which scheme a server URL gets, with and without a CA.
    #[test]
    fn urls_get_the_scheme_their_trust_implies() {
        let dir = tempfile::tempdir().unwrap();
        let ca = dir.path().join("ca.pem");
        let c = rcgen::generate_simple_self_signed(vec!["localhost".into()]).unwrap();
        std::fs::write(&ca, c.cert.pem()).unwrap();
        let with_ca = ClientTls::load(Some(&ca)).unwrap();
        let none = ClientTls::default();
        let cases = [
            ("bare, no CA", "h:1", &none, Some("http://h:1")),
            ("bare, CA", "h:1", &with_ca, Some("https://h:1")),
            ("https, no CA", "https://h:1", &none, Some("https://h:1")),
            ("https, CA", "https://h:1", &with_ca, Some("https://h:1")),
            ("http, no CA", "http://h:1", &none, Some("http://h:1")),
            ("http, CA", "http://h:1", &with_ca, None),
        ];
        for (name, url, tls, want) in cases {
            let got = with_scheme(url, tls).ok();
            assert_eq!(got.as_deref(), want, "{name}");
        }
    }
}
