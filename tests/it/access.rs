//! Who the dashboard answers, over real loopback sockets: the real server (`TestApp`, gRPC and
//! dashboard on port 0, a real SQLite file) and a real HTTP/1.1 client (hyper's connection
//! API, which sends exactly the headers given, so a missing or hostile `Host` can be tested).
//! Table-driven: every failing case is named, all reported at once.

use std::net::SocketAddr;

use http_body_util::{BodyExt, Full};
use hyper::body::Bytes;
use hyper::header::{self, HeaderMap};
use hyper::{Method, Request, StatusCode};
use hyper_util::rt::TokioIo;
use tokio::net::TcpStream;

use crate::common::{create_req, TestApp, SMALL};
use uspc::dashboard::access::HostPattern;

const TOKEN: &str = "correct-horse-battery-staple";
const RUN: &str = "secret-run";

/// One HTTP request: `host` is the `Host` header (`None`: send none).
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
    let stream = TcpStream::connect(addr).await.expect("connects");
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
    let hosts: Vec<HostPattern> = hosts.iter().map(|h| h.parse().unwrap()).collect();
    let owned = token.map(String::from);
    let app = TestApp::spawn_with(|o| {
        o.http = Some(SocketAddr::from(([127, 0, 0, 1], 0)));
        o.http_allowed_hosts = hosts;
        o.token = owned;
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
