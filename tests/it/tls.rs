//! TLS over real loopback sockets: a CA and a localhost certificate made per test (rcgen), the
//! real server with `--tls-cert`/`--tls-key` settings, and clients that do or do not trust it,
//! on the gRPC port and on the dashboard's HTTPS port; the binary's flags and start-up errors.

use std::net::IpAddr;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::Arc;
use std::time::Duration;

use rcgen::{BasicConstraints, CertificateParams, CertifiedIssuer, IsCa, KeyPair, KeyUsagePurpose};
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::TcpStream;
use tokio_rustls::rustls::pki_types::pem::PemObject;
use tokio_rustls::rustls::pki_types::{CertificateDer, ServerName};
use tokio_rustls::rustls::{ClientConfig, RootCertStore};
use uspc::worker::{self, WorkerError};
use uspc_server::proto;
use uspc_server::server::{RunningServer, ServeOptions, ServerError};
use uspc_server::tls::TlsFiles;

use crate::common::{create_req, get_run, options, SMALL};

/// A CA, and a server certificate it signed for `localhost` and `127.0.0.1`, as PEM files.
struct Pki {
    dir: tempfile::TempDir,
}

impl Pki {
    fn new() -> Self {
        let dir = tempfile::tempdir().unwrap();
        let ca = make_ca();
        std::fs::write(dir.path().join("ca.pem"), ca.pem()).unwrap();
        let key = KeyPair::generate().unwrap();
        let params = CertificateParams::new(vec!["localhost".into(), "127.0.0.1".into()]).unwrap();
        let cert = params.signed_by(&key, &*ca).unwrap();
        std::fs::write(dir.path().join("cert.pem"), cert.pem()).unwrap();
        std::fs::write(dir.path().join("key.pem"), key.serialize_pem()).unwrap();
        // A CA that signed nothing here: trusting it must not be enough.
        std::fs::write(dir.path().join("other-ca.pem"), make_ca().pem()).unwrap();
        Pki { dir }
    }

    fn path(&self, name: &str) -> PathBuf {
        self.dir.path().join(name)
    }

    fn files(&self) -> TlsFiles {
        TlsFiles {
            cert: self.path("cert.pem"),
            key: self.path("key.pem"),
        }
    }
}

fn make_ca() -> CertifiedIssuer<'static, KeyPair> {
    let mut params = CertificateParams::new(Vec::<String>::new()).unwrap();
    params.is_ca = IsCa::Ca(BasicConstraints::Unconstrained);
    params.key_usages = vec![KeyUsagePurpose::KeyCertSign, KeyUsagePurpose::CrlSign];
    CertifiedIssuer::self_signed(params, KeyPair::generate().unwrap()).unwrap()
}

/// The real server on loopback with TLS on both ports (and a token, if given).
async fn start_tls(dir: &Path, pki: &Pki, token: Option<&str>) -> RunningServer {
    let mut o = tls_options(dir, pki);
    o.token = token.map(str::to_string);
    uspc_server::server::start(o)
        .await
        .expect("TLS server starts")
}

fn tls_options(dir: &Path, pki: &Pki) -> ServeOptions {
    let mut o = options(dir);
    o.http = Some(([127, 0, 0, 1], 0).into());
    o.tls = Some(pki.files());
    o
}

/// Connects and makes one authenticated call (ListRuns).
async fn list_runs(
    url: &str,
    token: Option<&str>,
    ca: Option<&Path>,
) -> Result<usize, WorkerError> {
    let mut c = worker::connect_with_ca(url, token, ca).await?;
    let runs = c.list_runs(proto::ListRunsRequest::default()).await?;
    Ok(runs.into_inner().runs.len())
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn grpc_over_tls_answers_only_clients_that_trust_its_ca() {
    let pki = Pki::new();
    let dir = tempfile::tempdir().unwrap();
    let server = start_tls(dir.path(), &pki, None).await;
    let port = server.grpc_addr.port();
    let https = format!("https://127.0.0.1:{port}");
    let by_name = format!("https://localhost:{port}");
    let ca = pki.path("ca.pem");
    let other = pki.path("other-ca.pem");
    // Some(untrusted): refused, and whether as an untrusted certificate (not retried).
    let cases: [(&str, &str, Option<&Path>, Option<bool>); 6] = [
        ("trusts the CA", &https, Some(&ca), None),
        ("trusts the CA, by host name", &by_name, Some(&ca), None),
        (
            "bare host:port with the CA means https",
            &https[8..],
            Some(&ca),
            None,
        ),
        ("system roots only", &https, None, Some(true)),
        ("trusts another CA", &https, Some(&other), Some(true)),
        (
            "plaintext h2c to the TLS port",
            &format!("http://127.0.0.1:{port}"),
            None,
            Some(false),
        ),
    ];
    for (name, url, ca, refused) in cases {
        let got = list_runs(url, None, ca).await;
        let untrusted = matches!(got, Err(WorkerError::Certificate(_)));
        assert_eq!(got.is_err(), refused.is_some(), "{name}: {got:?}");
        assert_eq!(untrusted, refused == Some(true), "{name}: {got:?}");
    }
    server.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_bearer_token_is_still_checked_over_tls() {
    let pki = Pki::new();
    let dir = tempfile::tempdir().unwrap();
    let server = start_tls(dir.path(), &pki, Some("s3cret-over-tls-token")).await;
    let url = format!("https://127.0.0.1:{}", server.grpc_addr.port());
    let ca = pki.path("ca.pem");
    let cases = [
        ("right token", Some("s3cret-over-tls-token"), None),
        (
            "wrong token",
            Some("guess"),
            Some(tonic::Code::Unauthenticated),
        ),
        ("no token", None, Some(tonic::Code::Unauthenticated)),
    ];
    for (name, token, refused) in cases {
        let got = list_runs(&url, token, Some(&ca)).await;
        match (got, refused) {
            (Ok(_), None) => {}
            (Err(WorkerError::Rpc(s)), Some(code)) => assert_eq!(s.code(), code, "{name}"),
            (got, _) => panic!("{name}: {got:?}"),
        }
    }
    server.shutdown().await.unwrap();
}

/// One call (ListRuns) over TLS trusting `ca`, from the local address `from`: the status.
async fn list_runs_from(url: &str, ca: &Path, from: IpAddr, token: &str) -> tonic::Code {
    let tls = uspc_server::tls::ClientTls::load(Some(ca))
        .expect("CA")
        .config();
    let channel = tonic::transport::Endpoint::from_shared(url.to_string())
        .expect("url")
        .tls_config(tls)
        .expect("tls config")
        .local_address(Some(from))
        .connect()
        .await
        .expect("connects");
    let bearer = worker::Bearer::new(Some(token)).expect("token");
    let mut c = proto::uspc_client::UspcClient::with_interceptor(channel, bearer);
    match c.list_runs(proto::ListRunsRequest::default()).await {
        Ok(_) => tonic::Code::Ok,
        Err(s) => s.code(),
    }
}

/// Over TLS both ports still see each client's address: after 127.0.0.1 uses up its budget
/// of wrong tokens on gRPC, it is refused on both ports (one budget) while 127.0.0.2 is not
/// (Linux routes all of 127/8 to loopback, so a test can connect from two addresses).
#[cfg(target_os = "linux")]
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn over_tls_wrong_tokens_are_limited_per_client_address() {
    const TOKEN: &str = "s3cret-over-tls-token";
    let pki = Pki::new();
    let dir = tempfile::tempdir().unwrap();
    let mut o = tls_options(dir.path(), &pki);
    o.token = Some(TOKEN.into());
    // Ten minutes: the back-off cannot end mid-test.
    o.auth_limits = uspc_web::access_limit::FailureLimits {
        free_failures: 2,
        first_backoff: Duration::from_secs(600),
        max_backoff: Duration::from_secs(600),
        ..Default::default()
    };
    let server = uspc_server::server::start(o)
        .await
        .expect("TLS server starts");
    let url = format!("https://127.0.0.1:{}", server.grpc_addr.port());
    let ca = pki.path("ca.pem");
    let (one, two): (IpAddr, IpAddr) = ([127, 0, 0, 1].into(), [127, 0, 0, 2].into());
    use tonic::Code as C;
    let cases = [
        ("first wrong token", one, "wrong-guess", C::Unauthenticated),
        (
            "second uses up the budget",
            one,
            "wrong-guess",
            C::Unauthenticated,
        ),
        (
            "then even the right one waits",
            one,
            TOKEN,
            C::ResourceExhausted,
        ),
        ("another address is free", two, TOKEN, C::Ok),
    ];
    let mut failures = Vec::new();
    for (name, from, token, want) in cases {
        let got = list_runs_from(&url, &ca, from, token).await;
        if got != want {
            failures.push(format!("{name}: {got:?}, expected {want:?}"));
        }
    }
    let port = server.http_addr.expect("dashboard bound").port();
    let head = format!(
        "GET /api/runs HTTP/1.1\r\nHost: localhost\r\nAuthorization: Bearer {TOKEN}\r\n\
         Connection: close\r\n\r\n"
    );
    for (name, from, want) in [
        ("dashboard shares the budget", one, "HTTP/1.1 429"),
        ("dashboard from another address", two, "HTTP/1.1 200"),
    ] {
        let got = https_request(port, roots_of(&ca), from, &head)
            .await
            .expect("https answers");
        if !got.starts_with(want) {
            failures.push(format!("{name}: {got}"));
        } else if want.ends_with("429") && !got.to_ascii_lowercase().contains("retry-after: ") {
            failures.push(format!("{name}: no Retry-After in {got}"));
        }
    }
    assert!(failures.is_empty(), "{failures:#?}");
    server.shutdown().await.unwrap();
}

/// One HTTP/1.1 GET of `/healthz` over TLS trusting `roots`: the response text.
async fn https_healthz(port: u16, roots: RootCertStore) -> std::io::Result<String> {
    let head = "GET /healthz HTTP/1.1\r\nHost: localhost\r\nConnection: close\r\n\r\n";
    https_request(port, roots, [127, 0, 0, 1].into(), head).await
}

/// One HTTP/1.1 request (`head`, with its blank line) over TLS trusting `roots`, from the
/// local address `from`: the response text.
async fn https_request(
    port: u16,
    roots: RootCertStore,
    from: IpAddr,
    head: &str,
) -> std::io::Result<String> {
    // ring, as in the server (rustls deprecates it for lacking post-quantum key exchange).
    #[allow(deprecated)]
    let ring = Arc::new(tokio_rustls::rustls::crypto::ring::default_provider());
    let config = ClientConfig::builder_with_provider(ring)
        .with_safe_default_protocol_versions()
        .map_err(std::io::Error::other)?
        .with_root_certificates(roots)
        .with_no_client_auth();
    let socket = tokio::net::TcpSocket::new_v4()?;
    socket.bind((from, 0).into())?;
    let tcp = socket.connect(([127, 0, 0, 1], port).into()).await?;
    let name = ServerName::try_from("localhost").map_err(std::io::Error::other)?;
    let mut tls = tokio_rustls::TlsConnector::from(Arc::new(config))
        .connect(name, tcp)
        .await?;
    tls.write_all(head.as_bytes()).await?;
    let mut out = String::new();
    tls.read_to_string(&mut out).await?;
    Ok(out)
}

fn roots_of(pem_file: &Path) -> RootCertStore {
    let mut roots = RootCertStore::empty();
    for c in CertificateDer::pem_file_iter(pem_file).unwrap() {
        roots.add(c.unwrap()).unwrap();
    }
    roots
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_dashboard_answers_over_https_with_the_same_certificate() {
    let pki = Pki::new();
    let dir = tempfile::tempdir().unwrap();
    let server = start_tls(dir.path(), &pki, None).await;
    let port = server.http_addr.unwrap().port();

    let ok = https_healthz(port, roots_of(&pki.path("ca.pem")))
        .await
        .unwrap();
    assert!(ok.starts_with("HTTP/1.1 200"), "{ok}");
    assert!(ok.trim_end().ends_with("\r\n\r\nok"), "{ok}");

    let refused = https_healthz(port, roots_of(&pki.path("other-ca.pem"))).await;
    assert!(refused.is_err(), "another CA's client: {refused:?}");

    // Plain HTTP to the HTTPS port gets no page.
    let mut tcp = TcpStream::connect(("127.0.0.1", port)).await.unwrap();
    tcp.write_all(b"GET /healthz HTTP/1.1\r\nHost: localhost\r\nConnection: close\r\n\r\n")
        .await
        .unwrap();
    let mut raw = Vec::new();
    let _ = tcp.read_to_end(&mut raw).await;
    assert!(!String::from_utf8_lossy(&raw).contains("200 OK"), "{raw:?}");
    server.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn unusable_pem_files_stop_the_server_at_start_up_naming_the_file() {
    let pki = Pki::new();
    let dir = tempfile::tempdir().unwrap();
    let stranger = tempfile::tempdir().unwrap();
    let other = Pki::new();
    let cases = [
        (
            "missing certificate",
            pki.path("nope.pem"),
            pki.path("key.pem"),
            "nope.pem",
        ),
        (
            "key passed as certificate",
            pki.path("key.pem"),
            pki.path("key.pem"),
            "key.pem",
        ),
        (
            "certificate passed as key",
            pki.path("cert.pem"),
            pki.path("cert.pem"),
            "cert.pem",
        ),
        (
            "another certificate's key",
            pki.path("cert.pem"),
            other.path("key.pem"),
            "key.pem",
        ),
    ];
    for (name, cert, key, named) in cases {
        let mut o = tls_options(dir.path(), &pki);
        o.db = stranger.path().join(format!("{name}.db"));
        o.tls = Some(TlsFiles { cert, key });
        match uspc_server::server::start(o).await {
            Err(e @ ServerError::Tls(_)) => {
                assert!(e.to_string().contains(named), "{name}: {e}")
            }
            Err(e) => panic!("{name}: not a TLS error: {e}"),
            Ok(s) => {
                s.shutdown().await.unwrap();
                panic!("{name}: the server started");
            }
        }
        // Refused before the store was opened: nothing was created.
        assert!(
            !stranger.path().join(format!("{name}.db")).exists(),
            "{name}"
        );
    }
}

fn uspc() -> Command {
    Command::new(env!("CARGO_BIN_EXE_uspc"))
}

#[test]
fn serve_refuses_half_a_tls_configuration_and_bad_files() {
    let pki = Pki::new();
    let cert = pki.path("cert.pem");
    let cases: [(&str, Vec<&std::ffi::OsStr>, &str); 3] = [
        (
            "cert without key",
            vec!["--tls-cert".as_ref(), cert.as_os_str()],
            "--tls-key",
        ),
        (
            "key without cert",
            vec!["--tls-key".as_ref(), cert.as_os_str()],
            "--tls-cert",
        ),
        (
            "certificate as key",
            vec![
                "--tls-cert".as_ref(),
                cert.as_os_str(),
                "--tls-key".as_ref(),
                cert.as_os_str(),
            ],
            "cert.pem",
        ),
    ];
    for (name, args, says) in cases {
        let out = uspc()
            .arg("serve")
            .args(["--grpc", "127.0.0.1:0", "--http", "127.0.0.1:0"])
            .arg("--db")
            .arg(pki.path("uspc.db"))
            .arg("--data-dir")
            .arg(pki.path("data"))
            .args(args)
            .env_remove("USPC_TLS_CERT")
            .env_remove("USPC_TLS_KEY")
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "{name}: it started");
        assert!(err.contains(says), "{name}: {err}");
    }
}

/// `uspc worker --tls-ca` against a TLS server with a token: it feeds the run and exits.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_worker_binary_trains_through_tls_with_its_ca_flag() {
    let pki = Pki::new();
    let dir = tempfile::tempdir().unwrap();
    let server = start_tls(dir.path(), &pki, Some("tls-worker-test-token")).await;
    let url = format!("https://localhost:{}", server.grpc_addr.port());
    let ca = pki.path("ca.pem");
    let mut c = worker::connect_with_ca(&url, Some("tls-worker-test-token"), Some(&ca))
        .await
        .unwrap();
    c.create_run(create_req("tls-run", "uspc-td3lag", SMALL))
        .await
        .unwrap();
    let run_worker = |ca: PathBuf| {
        let mut cmd = uspc();
        cmd.args(["worker", "--server", &url, "--run", "tls-run"])
            .args(["--num-envs", "2", "--steps", "40", "--no-eval"])
            .args(["--token", "tls-worker-test-token", "--tls-ca"])
            .arg(ca);
        tokio::task::spawn_blocking(move || cmd.output().unwrap())
    };
    let out = run_worker(ca.clone()).await.unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{err}");
    assert!(get_run(&mut c, "tls-run").await.env_steps >= 40);

    // An unreadable CA file is an error at once, not a reconnect loop.
    let out = run_worker(pki.path("missing-ca.pem")).await.unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(err.contains("missing-ca.pem"), "{err}");
    server.shutdown().await.unwrap();
}

/// `uspc experiment --server https://... --tls-ca`: the runner's client and its loopback
/// workers all reach a TLS server, and the cell trains to its budget.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_experiment_trains_through_a_tls_server_with_the_ca() {
    use uspc::experiment::{run, CellOutcome, ExperimentSpec, RunnerOptions};

    let pki = Pki::new();
    let dir = tempfile::tempdir().unwrap();
    let server = start_tls(dir.path(), &pki, None).await;
    let spec = ExperimentSpec::parse(
        "name = \"tls\"\nenvs = [\"toy-1d\"]\nalgorithms = [\"td3\"]\nseeds = [0]\nsteps = 120\n\
         [config]\ntrain = { start_steps = 50, update_after = 50, batch_size = 16, eval_every = 60, eval_episodes = 2 }\n\
         td3 = { hidden = [16, 16] }\n",
    )
    .unwrap();
    let opts = RunnerOptions {
        url: format!("https://localhost:{}", server.grpc_addr.port()),
        tls_ca: Some(pki.path("ca.pem")),
        token: None,
        parallel: 1,
        log_dir: dir.path().join("logs"),
        ray: None,
    };
    let store = server.registry().store().clone();
    let (_keep, cancel) = tokio::sync::watch::channel(false);
    let out = run(&spec, &store, &opts, |_| {}, cancel).await.unwrap();
    for (name, o) in &out.cells {
        assert_eq!(o, &CellOutcome::Finished, "{name}");
    }
    let runs = store.list_runs().await.unwrap();
    assert_eq!(runs.len(), 1);
    assert_eq!(runs[0].env_steps, 120);
    server.shutdown().await.unwrap();
}

/// A worker given the wrong CA says so and stops, rather than retrying as if the server
/// were down (the returned error is the proof; the timeout only keeps a regression from
/// hanging the suite).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_worker_that_does_not_trust_the_certificate_stops_saying_why() {
    let pki = Pki::new();
    let dir = tempfile::tempdir().unwrap();
    let server = start_tls(dir.path(), &pki, None).await;
    let opts = worker::WorkerOptions {
        server: format!("https://localhost:{}", server.grpc_addr.port()),
        run: "untrusted".into(),
        env: "toy-1d".into(),
        algorithm: "td3lag".into(),
        config_toml: String::new(),
        preset: String::new(),
        seed: 0,
        num_envs: 1,
        steps: Some(10),
        worker_id: "w-untrusted".into(),
        worker_index: 0,
        evaluate: false,
        token: None,
        tls_ca: Some(pki.path("other-ca.pem")),
        shield: Default::default(),
    };
    let (_keep, cancel) = tokio::sync::watch::channel(false);
    let run = worker::run_worker(opts, cancel);
    let got = tokio::time::timeout(std::time::Duration::from_secs(120), run)
        .await
        .expect("the worker returns instead of reconnecting forever");
    match got {
        Err(WorkerError::Certificate(why)) => {
            assert!(why.contains("invalid peer certificate"), "{why}")
        }
        other => panic!("want an untrusted-certificate error, got {other:?}"),
    }
    server.shutdown().await.unwrap();
}
