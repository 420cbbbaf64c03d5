//! Who the dashboard answers, over real loopback sockets: the real server (`TestApp`, gRPC and
//! dashboard on port 0, a real SQLite file) and a real HTTP/1.1 client (hyper's connection
//! API, which sends exactly the headers given, so a missing or hostile `Host` can be tested).
//! Table-driven: every failing case is named, all reported at once. Also the per-address
//! budget of wrong tokens, which the dashboard shares with gRPC.

use std::net::{IpAddr, SocketAddr};
use std::time::Duration;

use http_body_util::{BodyExt, Full};
use hyper::body::Bytes;
use hyper::header::{self, HeaderMap};
use hyper::{Method, Request, StatusCode};
use hyper_util::rt::TokioIo;
use tokio::net::TcpStream;

use crate::common::{create_req, TestApp, SMALL};
use uspc_web::access_limit::FailureLimits;
use uspc_web::dashboard::access::HostPattern;

const TOKEN: &str = "correct-horse-battery-staple";
const RUN: &str = "secret-run";

/// One HTTP request: `host` is the `Host` header (`None`: send none).
#[derive(Clone)]
struct Req<'a> {
    method: Method,
    path: &'a str,
    host: Option<String>,
    headers: Vec<(&'static str, String)>,
    body: Option<String>,
}

impl<'a> Req<'a> {
    fn get(addr: SocketAddr, path: &'a str) -> Self {
        Req {
            method: Method::GET,
            path,
            host: Some(addr.to_string()),
            headers: Vec::new(),
            body: None,
        }
    }

    fn post(addr: SocketAddr, path: &'a str, body: &str) -> Self {
        let mut r = Self::get(addr, path).with("content-type", "application/x-www-form-urlencoded");
        r.method = Method::POST;
        r.body = Some(body.to_string());
        r
    }

    fn with(mut self, name: &'static str, value: &str) -> Self {
        self.headers.push((name, value.to_string()));
        self
    }

    fn host(mut self, host: Option<&str>) -> Self {
        self.host = host.map(String::from);
        self
    }
}

struct Resp {
    status: StatusCode,
    headers: HeaderMap,
    body: String,
}

impl Resp {
    fn header(&self, name: header::HeaderName) -> String {
        self.headers
            .get(name)
            .and_then(|v| v.to_str().ok())
            .unwrap_or("")
            .to_string()
    }
}

/// Sends `req` on a fresh connection to `addr`.
async fn send(addr: SocketAddr, req: Req<'_>) -> Resp {
    send_from([127, 0, 0, 1].into(), addr, req).await
}

/// Sends `req` on a fresh connection to `addr` from the local address `from`.
async fn send_from(from: IpAddr, addr: SocketAddr, req: Req<'_>) -> Resp {
    let socket = tokio::net::TcpSocket::new_v4().expect("socket");
    socket
        .bind((from, 0).into())
        .expect("binds the source address");
    let stream: TcpStream = socket.connect(addr).await.expect("connects");
    let (mut sender, conn) = hyper::client::conn::http1::handshake(TokioIo::new(stream))
        .await
        .expect("handshake");
    tokio::spawn(conn);
    let mut b = Request::builder().method(req.method).uri(req.path);
    if let Some(h) = &req.host {
        b = b.header(header::HOST, h);
    }
    for (k, v) in &req.headers {
        b = b.header(*k, v);
    }
    let body = Full::new(Bytes::from(req.body.unwrap_or_default()));
    let resp = sender
        .send_request(b.body(body).unwrap())
        .await
        .expect("response");
    let (status, headers) = (resp.status(), resp.headers().clone());
    let bytes = resp.into_body().collect().await.unwrap().to_bytes();
    Resp {
        status,
        headers,
        body: String::from_utf8_lossy(&bytes).into_owned(),
    }
}

/// A server with the dashboard on a loopback port, `token` and `hosts`, holding one run.
async fn spawn(token: Option<&str>, hosts: &[&str]) -> (TestApp, SocketAddr) {
    spawn_limited(token, hosts, FailureLimits::default()).await
}

/// [`spawn`] with these wrong-token limits.
async fn spawn_limited(
    token: Option<&str>,
    hosts: &[&str],
    limits: FailureLimits,
) -> (TestApp, SocketAddr) {
    let hosts: Vec<HostPattern> = hosts.iter().map(|h| h.parse().unwrap()).collect();
    let owned = token.map(String::from);
    let app = TestApp::spawn_with(|o| {
        o.http = Some(SocketAddr::from(([127, 0, 0, 1], 0)));
        o.http_allowed_hosts = hosts;
        o.token = owned;
        o.auth_limits = limits;
    })
    .await;
    // The harness's client has no token; this one carries it when the server wants one.
    let url = format!("http://{}", app.server.grpc_addr);
    let mut client = uspc::worker::connect(&url, token).await.expect("connects");
    client
        .create_run(create_req(RUN, "td3lag", SMALL))
        .await
        .expect("run created");
    let addr = app.server.http_addr.expect("dashboard bound");
    (app, addr)
}

/// A request that must get `status`, and the `Location` it must start with, if any.
struct Case<'a> {
    name: &'static str,
    req: Req<'a>,
    status: StatusCode,
    location: Option<&'static str>,
}

/// Runs every case and fails with all the ones that went wrong; a 401 must name `Bearer`.
async fn check(addr: SocketAddr, cases: Vec<Case<'_>>) {
    let mut failures = Vec::new();
    for c in cases {
        let path = c.req.path.to_string();
        let r = send(addr, c.req).await;
        let location = r.header(header::LOCATION);
        if r.status != c.status {
            failures.push(format!(
                "{}: {path} gave {} ({}), expected {}",
                c.name, r.status, r.body, c.status
            ));
        } else if c.location.is_some_and(|l| !location.starts_with(l)) {
            failures.push(format!("{}: {path} went to {location:?}", c.name));
        } else if r.status == StatusCode::UNAUTHORIZED
            && !r.header(header::WWW_AUTHENTICATE).starts_with("Bearer")
        {
            failures.push(format!("{}: 401 without WWW-Authenticate: Bearer", c.name));
        }
        if !r.status.is_success() && r.body.contains(RUN) {
            failures.push(format!("{}: refusal leaks the run's data", c.name));
        }
    }
    assert!(failures.is_empty(), "{failures:#?}");
}

fn case<'a>(name: &'static str, req: Req<'a>, status: StatusCode) -> Case<'a> {
    Case {
        name,
        req,
        status,
        location: None,
    }
}

#[tokio::test]
async fn with_a_token_every_route_but_healthz_needs_credentials() {
    let (app, a) = spawn(Some(TOKEN), &[]).await;
    let bearer = format!("Bearer {TOKEN}");
    use StatusCode as S;
    let cases = vec![
        case("healthz is open", Req::get(a, "/healthz"), S::OK),
        Case {
            name: "page redirects to the login",
            req: Req::get(a, "/runs/1?x=1"),
            status: S::SEE_OTHER,
            location: Some("/login?next=%2Fruns%2F1%3Fx%3D1"),
        },
        Case {
            name: "compare page redirects to the login",
            req: Req::get(a, "/compare?runs=1"),
            status: S::SEE_OTHER,
            location: Some("/login?next="),
        },
        case(
            "api run is 401",
            Req::get(a, "/api/runs/1"),
            S::UNAUTHORIZED,
        ),
        case("api list is 401", Req::get(a, "/api/runs"), S::UNAUTHORIZED),
        case(
            "episodes csv is 401",
            Req::get(a, "/runs/1/episodes.csv"),
            S::UNAUTHORIZED,
        ),
        case(
            "metrics csv is 401",
            Req::get(a, "/runs/1/metrics.csv"),
            S::UNAUTHORIZED,
        ),
        case(
            "prometheus is 401",
            Req::get(a, "/metrics"),
            S::UNAUTHORIZED,
        ),
        case(
            "json by Accept is 401",
            Req::get(a, "/runs/1").with("accept", "application/json"),
            S::UNAUTHORIZED,
        ),
        case(
            "wrong bearer is 401 even on a page",
            Req::get(a, "/runs").with("authorization", "Bearer nope"),
            S::UNAUTHORIZED,
        ),
        case(
            "token as a cookie is no session",
            Req::get(a, "/api/runs").with("cookie", &format!("uspc_session={TOKEN}")),
            S::UNAUTHORIZED,
        ),
        case(
            "basic auth is not bearer",
            Req::get(a, "/api/runs").with("authorization", &format!("Basic {TOKEN}")),
            S::UNAUTHORIZED,
        ),
        case(
            "bearer reads the api",
            Req::get(a, "/api/runs/1").with("authorization", &bearer),
            S::OK,
        ),
        case(
            "bearer reads a csv",
            Req::get(a, "/runs/1/episodes.csv").with("authorization", &bearer),
            S::OK,
        ),
        case(
            "bearer reads metrics",
            Req::get(a, "/metrics").with("authorization", &bearer),
            S::OK,
        ),
        case(
            "bearer scheme is case-insensitive",
            Req::get(a, "/runs").with("authorization", &format!("bearer {TOKEN}")),
            S::OK,
        ),
        case("login form is open", Req::get(a, "/login"), S::OK),
    ];
    check(a, cases).await;
    app.shutdown().await;
}

#[tokio::test]
async fn a_browser_logs_in_with_a_cookie_that_is_not_the_token_and_logs_out() {
    let (app, a) = spawn(Some(TOKEN), &[]).await;
    let origin = format!("http://{a}");
    let wrong = send(
        a,
        Req::post(a, "/login", "token=nope&next=%2Fruns%2F1").with("origin", &origin),
    )
    .await;
    assert_eq!(wrong.status, StatusCode::UNAUTHORIZED);
    assert!(wrong.header(header::SET_COOKIE).is_empty());

    let form = format!("token={TOKEN}&next=%2Fruns%2F1");
    let ok = send(a, Req::post(a, "/login", &form).with("origin", &origin)).await;
    assert_eq!(ok.status, StatusCode::SEE_OTHER, "{}", ok.body);
    assert_eq!(ok.header(header::LOCATION), "/runs/1");
    let set = ok.header(header::SET_COOKIE);
    for attr in ["HttpOnly", "SameSite=Strict", "Path=/"] {
        assert!(set.contains(attr), "{attr} in {set}");
    }
    assert!(!set.contains(TOKEN), "the cookie is not the token: {set}");
    let cookie = set.split(';').next().unwrap().to_string();

    let page = send(a, Req::get(a, "/runs/1").with("cookie", &cookie)).await;
    assert_eq!(page.status, StatusCode::OK);
    assert!(page.body.contains(RUN));
    let api = send(a, Req::get(a, "/api/runs/1").with("cookie", &cookie)).await;
    assert_eq!(api.status, StatusCode::OK);
    assert!(
        api.body.contains("\"config\""),
        "the full detail: {}",
        api.body
    );

    // Another site's page cannot log a browser in or out; an off-site `next` is ignored.
    use StatusCode as S;
    check(
        a,
        vec![
            case(
                "cross-site login",
                Req::post(a, "/login", &form).with("origin", "http://evil.example"),
                S::FORBIDDEN,
            ),
            case(
                "cross-site logout",
                Req::post(a, "/logout", "").with("origin", "http://evil.example"),
                S::FORBIDDEN,
            ),
            case(
                "null origin",
                Req::post(a, "/login", &form).with("origin", "null"),
                S::FORBIDDEN,
            ),
            case(
                "cross-site fetch metadata",
                Req::post(a, "/login", &form).with("sec-fetch-site", "cross-site"),
                S::FORBIDDEN,
            ),
            Case {
                name: "off-site next",
                req: Req::post(
                    a,
                    "/login",
                    &format!("token={TOKEN}&next=%2F%2Fevil.example"),
                )
                .with("origin", &origin),
                status: S::SEE_OTHER,
                location: Some("/runs"),
            },
        ],
    )
    .await;
    let off_site = send(
        a,
        Req::post(
            a,
            "/login",
            &format!("token={TOKEN}&next=%2F%2Fevil.example"),
        )
        .with("origin", &origin),
    )
    .await;
    assert_eq!(off_site.header(header::LOCATION), "/runs");

    let out = send(a, Req::post(a, "/logout", "").with("origin", &origin)).await;
    assert_eq!(out.status, StatusCode::SEE_OTHER);
    assert!(out.header(header::SET_COOKIE).contains("Max-Age=0"));
    app.shutdown().await;
}

#[tokio::test]
async fn without_a_token_the_dashboard_is_open_on_loopback() {
    let (app, a) = spawn(None, &[]).await;
    use StatusCode as S;
    check(
        a,
        vec![
            case("api", Req::get(a, "/api/runs/1"), S::OK),
            case("page", Req::get(a, "/runs"), S::OK),
            case("csv", Req::get(a, "/runs/1/episodes.csv"), S::OK),
            case("no login route", Req::get(a, "/login"), S::NOT_FOUND),
        ],
    )
    .await;
    app.shutdown().await;
}

#[tokio::test]
async fn only_allowed_host_names_are_answered() {
    let (app, a) = spawn(None, &["dash.example"]).await;
    let port = a.port();
    let host = |h: &str| Req::get(a, "/api/runs/1").host(Some(h));
    let (localhost, v6) = (format!("localhost:{port}"), format!("[::1]:{port}"));
    use StatusCode as S;
    let cases = vec![
        case("127.0.0.1", host(&a.to_string()), S::OK),
        case("localhost", host(&localhost), S::OK),
        case("LOCALHOST", host("LOCALHOST"), S::OK),
        case("[::1]", host(&v6), S::OK),
        case("allowed name", host("dash.example:8443"), S::OK),
        case(
            "rebinding name",
            host("evil.example"),
            S::MISDIRECTED_REQUEST,
        ),
        case(
            "rebinding with port",
            host(&format!("evil.example:{port}")),
            S::MISDIRECTED_REQUEST,
        ),
        case(
            "loopback as a subdomain",
            host("localhost.evil.example"),
            S::MISDIRECTED_REQUEST,
        ),
        case(
            "allowed as a subdomain",
            host("dash.example.evil.example"),
            S::MISDIRECTED_REQUEST,
        ),
        case(
            "other loopback ip",
            host("127.0.0.2"),
            S::MISDIRECTED_REQUEST,
        ),
        case(
            "no host",
            Req::get(a, "/api/runs/1").host(None),
            S::MISDIRECTED_REQUEST,
        ),
        case(
            "page for another host",
            Req::get(a, "/runs").host(Some("evil.example")),
            S::MISDIRECTED_REQUEST,
        ),
        case(
            "login for another host",
            Req::get(a, "/login").host(Some("evil.example")),
            S::MISDIRECTED_REQUEST,
        ),
        case(
            "healthz answers probes by ip",
            Req::get(a, "/healthz").host(Some("10.0.0.7:8080")),
            S::OK,
        ),
    ];
    check(a, cases).await;
    app.shutdown().await;

    let (app, a) = spawn(None, &["*"]).await;
    let r = send(a, Req::get(a, "/api/runs/1").host(Some("evil.example"))).await;
    assert_eq!(r.status, StatusCode::OK, "`*` answers any host");
    app.shutdown().await;
}

#[tokio::test]
async fn with_a_token_other_hosts_are_refused_before_credentials() {
    let (app, a) = spawn(Some(TOKEN), &[]).await;
    let r = send(
        a,
        Req::get(a, "/api/runs/1")
            .host(Some("evil.example"))
            .with("authorization", &format!("Bearer {TOKEN}")),
    )
    .await;
    assert_eq!(r.status, StatusCode::MISDIRECTED_REQUEST);
    assert!(!r.body.contains(RUN));
    app.shutdown().await;
}

/// Limits whose back-off cannot end mid-test (ten minutes from the first one); expiry is
/// tested with synthetic time in `access_limit::tests`.
fn long_back_off() -> FailureLimits {
    FailureLimits {
        first_backoff: Duration::from_secs(600),
        max_backoff: Duration::from_secs(600),
        ..Default::default()
    }
}

/// A 429 with a `Retry-After` of whole seconds within the back-off; the failure or `None`.
fn backed_off(name: &str, r: &Resp) -> Option<String> {
    let secs = r.header(header::RETRY_AFTER).parse::<u64>();
    if r.status != StatusCode::TOO_MANY_REQUESTS {
        Some(format!("{name}: {} ({}), expected 429", r.status, r.body))
    } else if !secs.as_ref().is_ok_and(|s| (1..=600).contains(s)) {
        Some(format!("{name}: Retry-After {secs:?}"))
    } else if !r.header(header::SET_COOKIE).is_empty() {
        Some(format!("{name}: a refused login set a cookie"))
    } else {
        None
    }
}

/// `free_failures` wrong logins are answered 401; the next login is 429 with `Retry-After`,
/// the right token included, and so is the bearer header on the API and the token on gRPC
/// (one budget). A browser already logged in keeps its session, `/healthz` stays open, and
/// another address is not affected.
#[tokio::test]
async fn wrong_logins_from_one_address_get_429_and_then_even_the_right_token_waits() {
    let limits = long_back_off();
    let (app, a) = spawn_limited(Some(TOKEN), &[], limits).await;
    let origin = format!("http://{a}");
    let login = |token: &str| {
        Req::post(a, "/login", &format!("token={token}&next=%2Fruns")).with("origin", &origin)
    };
    let ok = send(a, login(TOKEN)).await;
    assert_eq!(ok.status, StatusCode::SEE_OTHER, "{}", ok.body);
    let cookie = ok.header(header::SET_COOKIE);
    let cookie = cookie.split(';').next().unwrap().to_string();

    let mut failures = Vec::new();
    for i in 1..=limits.free_failures {
        let r = send(a, login("a-wrong-guess")).await;
        if r.status != StatusCode::UNAUTHORIZED {
            failures.push(format!("wrong login {i}: {} ({})", r.status, r.body));
        }
    }
    let r = send(a, login("a-wrong-guess")).await;
    failures.extend(backed_off("the login after the budget", &r));
    if !r.body.contains("try again in") {
        failures.push(format!("the login page says why: {}", r.body));
    }
    let r = send(a, login(TOKEN)).await;
    failures.extend(backed_off("the right token while backed off", &r));
    let bearer = format!("Bearer {TOKEN}");
    let r = send(a, Req::get(a, "/api/runs").with("authorization", &bearer)).await;
    failures.extend(backed_off("the right bearer while backed off", &r));
    assert!(failures.is_empty(), "{failures:#?}");

    let url = format!("http://{}", app.server.grpc_addr);
    let mut grpc = uspc::worker::connect(&url, Some(TOKEN)).await.unwrap();
    let e = grpc
        .list_runs(uspc_server::proto::ListRunsRequest::default())
        .await
        .expect_err("gRPC shares the budget");
    assert_eq!(e.code(), tonic::Code::ResourceExhausted, "{}", e.message());

    use StatusCode as S;
    check(
        a,
        vec![
            case(
                "a session cookie is not a token attempt",
                Req::get(a, "/api/runs").with("cookie", &cookie),
                S::OK,
            ),
            case("healthz is open", Req::get(a, "/healthz"), S::OK),
            case("the login form shows", Req::get(a, "/login"), S::OK),
        ],
    )
    .await;
    // Another loopback address keeps its own budget (Linux routes all of 127/8 to lo).
    #[cfg(target_os = "linux")]
    {
        let r = send_from([127, 0, 0, 2].into(), a, login(TOKEN)).await;
        assert_eq!(
            r.status,
            StatusCode::SEE_OTHER,
            "from 127.0.0.2: {}",
            r.body
        );
    }
    app.shutdown().await;
}

/// Wrong bearer tokens on the dashboard and on gRPC count against one budget; the attempt
/// after it is 429 with `Retry-After` on the API. Requests without credentials are not
/// attempts: they still get 401 or the login redirect.
#[tokio::test]
async fn wrong_bearer_tokens_on_either_port_share_one_budget() {
    let limits = long_back_off();
    let (app, a) = spawn_limited(Some(TOKEN), &[], limits).await;
    let wrong = Req::get(a, "/api/runs").with("authorization", "Bearer a-wrong-guess");
    let url = format!("http://{}", app.server.grpc_addr);
    let mut grpc = uspc::worker::connect(&url, Some("a-wrong-guess"))
        .await
        .unwrap();
    let mut failures = Vec::new();
    for i in 0..limits.free_failures {
        // Alternate the ports: every wrong token counts wherever it arrives.
        if i % 2 == 0 {
            let r = send(a, wrong.clone()).await;
            if r.status != StatusCode::UNAUTHORIZED {
                failures.push(format!("wrong bearer {i}: {} ({})", r.status, r.body));
            }
        } else {
            let e = grpc
                .list_runs(uspc_server::proto::ListRunsRequest::default())
                .await
                .expect_err("wrong token");
            if e.code() != tonic::Code::Unauthenticated {
                failures.push(format!("wrong grpc token {i}: {e:?}"));
            }
        }
    }
    let r = send(a, wrong.clone()).await;
    failures.extend(backed_off("the bearer after the budget", &r));
    let bearer = format!("Bearer {TOKEN}");
    let r = send(a, Req::get(a, "/metrics").with("authorization", &bearer)).await;
    failures.extend(backed_off("the right bearer", &r));
    assert!(failures.is_empty(), "{failures:#?}");
    use StatusCode as S;
    check(
        a,
        vec![
            case(
                "no credentials is still 401",
                Req::get(a, "/api/runs"),
                S::UNAUTHORIZED,
            ),
            Case {
                name: "a page still redirects to the login",
                req: Req::get(a, "/runs"),
                status: S::SEE_OTHER,
                location: Some("/login?next="),
            },
        ],
    )
    .await;
    app.shutdown().await;
}
