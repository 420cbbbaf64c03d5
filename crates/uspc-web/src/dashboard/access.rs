//! Who the dashboard answers: a `Host` allowlist (against DNS rebinding) and, when `uspc serve`
//! runs with `--token`, a login (the bearer token, or a session cookie a browser gets from
//! `POST /login`). Both are middleware in front of every route but `/healthz`.
//!
//! The cookie never holds the token: it holds a 256-bit random session secret drawn from the
//! OS when the server starts, so a leaked cookie is not the gRPC credential, and restarting the
//! server logs every browser out.
//!
//! Wrong tokens (bearer header or login form) count against the client address's failure
//! budget, shared with gRPC ([`crate::access_limit`]); while the address is backed off, every
//! request presenting the token gets 429 with `Retry-After` before the token is compared.
//! Session cookies are neither counted nor refused: a 256-bit secret is not worth guessing,
//! and a browser with a stale cookie (after a restart) must not be locked out by sending it.

use std::net::SocketAddr;
use std::str::FromStr;
use std::sync::Arc;
use std::time::Instant;

use axum::extract::{ConnectInfo, FromRequestParts, Request, State};
use axum::http::request::Parts;
use axum::http::{header, HeaderMap, HeaderValue, Method, StatusCode};
use axum::middleware::Next;
use axum::response::{IntoResponse, Redirect, Response};
use subtle::ConstantTimeEq;

use crate::access_limit::{ClientKey, FailureLimiter, Refused};

/// The session cookie's name.
pub const SESSION_COOKIE: &str = "uspc_session";
/// How long a browser keeps the session cookie (the secret itself lives as long as the server).
const SESSION_MAX_AGE_SECS: u64 = 12 * 3600;
/// Routes answered without credentials and whatever the `Host`: it says only `ok`, and
/// container probes address it by IP, which no allowlist knows in advance.
pub const HEALTH_PATH: &str = "/healthz";

/// Why an `--http-allowed-hosts` entry was refused.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum HostPatternError {
    /// An empty entry (`a,,b`).
    #[error("empty host name")]
    Empty,
    /// Not a bare name or IP address.
    #[error("{0:?} is not a host name or IP address (give it without scheme, port or path)")]
    Malformed(String),
}

/// One `--http-allowed-hosts` entry: a host name or IP address (any port), or `*` for any host.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum HostPattern {
    /// `*`: every `Host` is answered (no DNS-rebinding protection).
    Any,
    /// This name, lower-cased; IPv6 addresses in brackets.
    Name(String),
}

impl FromStr for HostPattern {
    type Err = HostPatternError;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let s = s.trim();
        if s.is_empty() {
            return Err(HostPatternError::Empty);
        }
        if s == "*" {
            return Ok(HostPattern::Any);
        }
        // An unbracketed IPv6 address is accepted as its bracketed `Host` form.
        let bracketed = match s.parse::<std::net::Ipv6Addr>() {
            Ok(addr) => format!("[{addr}]"),
            Err(_) => s.to_string(),
        };
        match parse_host(&bracketed) {
            Some((name, None)) => Ok(HostPattern::Name(name)),
            _ => Err(HostPatternError::Malformed(s.to_string())),
        }
    }
}

/// Splits a `Host` value into its lower-cased name (IPv6 addresses bracketed, in their
/// canonical form) and port; `None` when malformed.
fn parse_host(value: &str) -> Option<(String, Option<&str>)> {
    if let Some(rest) = value.strip_prefix('[') {
        let (addr, after) = rest.split_once(']')?;
        let addr: std::net::Ipv6Addr = addr.parse().ok()?;
        let port = match after {
            "" => None,
            p => Some(p.strip_prefix(':')?),
        };
        return port_ok(port).then(|| (format!("[{addr}]"), port));
    }
    let (name, port) = match value.split_once(':') {
        Some((n, p)) => (n, Some(p)),
        None => (value, None),
    };
    let name_ok = !name.is_empty()
        && name
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || matches!(c, '.' | '-' | '_'));
    (name_ok && port_ok(port)).then(|| (name.to_ascii_lowercase(), port))
}

fn port_ok(port: Option<&str>) -> bool {
    port.is_none_or(|p| p.chars().all(|c| c.is_ascii_digit()))
}

/// The `Host` names the dashboard answers: loopback always, plus the configured ones.
#[derive(Debug, Clone)]
pub struct AllowedHosts {
    any: bool,
    names: Vec<String>,
}

impl AllowedHosts {
    /// Loopback (`localhost`, `127.0.0.1`, `[::1]`) and `extra`.
    pub fn with(extra: &[HostPattern]) -> Self {
        let mut names: Vec<String> = ["localhost", "127.0.0.1", "[::1]"].map(String::from).into();
        let mut any = false;
        for p in extra {
            match p {
                HostPattern::Any => any = true,
                HostPattern::Name(n) => names.push(n.clone()),
            }
        }
        Self { any, names }
    }

    /// Whether a request with this `Host` value (port optional) is answered.
    pub fn allows(&self, host: &str) -> bool {
        self.any || parse_host(host).is_some_and(|(name, _)| self.names.contains(&name))
    }
}

/// The credentials a `--token` dashboard accepts, and the failure budget wrong tokens count
/// against.
pub struct Login {
    token: Arc<str>,
    session: String,
    limiter: Arc<FailureLimiter>,
}

impl Login {
    /// A login for `token`, with a fresh session secret from the OS's generator; wrong tokens
    /// count against `limiter`.
    pub fn new(token: &str, limiter: Arc<FailureLimiter>) -> std::io::Result<Self> {
        use rand::TryRngCore;
        let mut secret = [0u8; 32];
        rand::rngs::OsRng
            .try_fill_bytes(&mut secret)
            .map_err(std::io::Error::other)?;
        let session = secret.iter().map(|b| format!("{b:02x}")).collect();
        Ok(Self {
            token: Arc::from(token),
            session,
            limiter,
        })
    }

    /// Whether `given` is the token (constant time).
    pub fn token_matches(&self, given: &str) -> bool {
        bool::from(given.as_bytes().ct_eq(self.token.as_bytes()))
    }

    /// Compares `given` with the token for a client, under its failure budget: refused
    /// without comparing while the client is backed off; a wrong token is counted, the right
    /// one forgets the client's failures.
    pub fn attempt(&self, client: ClientKey, given: &str) -> Attempt {
        let now = Instant::now();
        if let Err(r) = self.limiter.check(client, now) {
            return Attempt::BackedOff(r);
        }
        if self.token_matches(given) {
            self.limiter.success(client);
            Attempt::Valid
        } else {
            self.limiter.failure(client, now);
            Attempt::Wrong
        }
    }

    /// The `Set-Cookie` value that logs a browser in.
    pub fn session_cookie(&self) -> String {
        format!(
            "{SESSION_COOKIE}={}; HttpOnly; SameSite=Strict; Path=/; Max-Age={SESSION_MAX_AGE_SECS}",
            self.session
        )
    }

    /// Whether the request carries the session cookie (constant time per cookie).
    pub fn has_session(&self, headers: &HeaderMap) -> bool {
        headers
            .get_all(header::COOKIE)
            .iter()
            .filter_map(|v| v.to_str().ok())
            .flat_map(|v| v.split(';'))
            .filter_map(|c| c.trim().split_once('='))
            .any(|(k, v)| {
                k == SESSION_COOKIE && bool::from(v.as_bytes().ct_eq(self.session.as_bytes()))
            })
    }
}

/// What the `Authorization` header says: nothing, a bearer token, or something else.
fn bearer(headers: &HeaderMap) -> Bearer<'_> {
    let Some(v) = headers.get(header::AUTHORIZATION) else {
        return Bearer::Absent;
    };
    let given = v.to_str().ok().and_then(|v| {
        let (scheme, rest) = v.split_once(' ')?;
        scheme.eq_ignore_ascii_case("bearer").then_some(rest.trim())
    });
    given.map_or(Bearer::Malformed, Bearer::Given)
}

/// The outcome of presenting the token.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Attempt {
    /// The right token.
    Valid,
    /// A wrong one (counted).
    Wrong,
    /// Not compared: the client is backed off for this long.
    BackedOff(Refused),
}

/// The client's address, when the server was started with connect info (a router driven
/// directly, as in unit tests, has none: those requests share one budget).
#[derive(Debug, Clone, Copy)]
pub struct ClientAddr(pub Option<SocketAddr>);

impl ClientAddr {
    /// The address of the request whose extensions these are.
    pub fn of(extensions: &axum::http::Extensions) -> Self {
        ClientAddr(
            extensions
                .get::<ConnectInfo<SocketAddr>>()
                .map(|ConnectInfo(a)| *a),
        )
    }

    /// Whom its failures count against.
    pub fn key(self) -> ClientKey {
        ClientKey::of(self.0)
    }
}

impl<S: Send + Sync> FromRequestParts<S> for ClientAddr {
    type Rejection = std::convert::Infallible;

    async fn from_request_parts(parts: &mut Parts, _: &S) -> Result<Self, Self::Rejection> {
        Ok(Self::of(&parts.extensions))
    }
}

/// 429 with `Retry-After` (whole seconds) for a backed-off client.
pub fn too_many_failures(r: Refused, body: impl IntoResponse) -> Response {
    (
        StatusCode::TOO_MANY_REQUESTS,
        [(header::RETRY_AFTER, HeaderValue::from(r.retry_after_secs()))],
        body,
    )
        .into_response()
}

/// What a backed-off client is told.
pub fn backed_off_message(r: Refused) -> String {
    format!(
        "Too many wrong tokens from this address; try again in {} s (until then every token \
         is refused).",
        r.retry_after_secs()
    )
}

/// The `Set-Cookie` value that logs a browser out.
pub fn cleared_cookie() -> &'static str {
    "uspc_session=; HttpOnly; SameSite=Strict; Path=/; Max-Age=0"
}

enum Bearer<'a> {
    Absent,
    /// `Bearer TOKEN` (any case of the scheme).
    Given(&'a str),
    /// Another scheme, or not text: never compared, so not counted as a guess.
    Malformed,
}

/// The dashboard's access rules.
pub struct Access {
    /// Answered `Host` names.
    pub hosts: AllowedHosts,
    /// Credentials, when the server has a token.
    pub login: Option<Login>,
}

impl Access {
    /// Loopback only, no login: the dashboard of a server without `--token`.
    pub fn local() -> Self {
        Self {
            hosts: AllowedHosts::with(&[]),
            login: None,
        }
    }

    /// `extra` hosts besides loopback; a login when `token` is set, its wrong tokens counted
    /// against `limiter`.
    pub fn new(
        extra: &[HostPattern],
        token: Option<&str>,
        limiter: Arc<FailureLimiter>,
    ) -> std::io::Result<Self> {
        Ok(Self {
            hosts: AllowedHosts::with(extra),
            login: token.map(|t| Login::new(t, limiter)).transpose()?,
        })
    }
}

/// The request's `Host` (HTTP/1.1 header, or the HTTP/2 authority).
pub fn request_host(req_headers: &HeaderMap, uri: &axum::http::Uri) -> Option<String> {
    match req_headers.get(header::HOST) {
        Some(h) => h.to_str().ok().map(str::to_string),
        None => uri.authority().map(|a| a.as_str().to_string()),
    }
}

/// Refuses requests for other hosts with 421 Misdirected Request and no data: a DNS-rebinding
/// page reaches us under its own name, which is not on the list.
pub async fn check_host(State(access): State<Arc<Access>>, req: Request, next: Next) -> Response {
    let allowed = req.uri().path() == HEALTH_PATH
        || request_host(req.headers(), req.uri()).is_some_and(|h| access.hosts.allows(&h));
    if allowed {
        return next.run(req).await;
    }
    (
        StatusCode::MISDIRECTED_REQUEST,
        "This dashboard does not answer for this host name; add it with \
         `uspc serve --http-allowed-hosts`.\n",
    )
        .into_response()
}

/// Lets a request through when no token is configured, for the open routes, or with a valid
/// bearer token or session cookie. Otherwise HTML pages redirect to `/login`; the API, CSV
/// and `/metrics` answer 401 with `WWW-Authenticate: Bearer`, and 429 while the client is
/// backed off for wrong tokens.
pub async fn require_login(
    State(access): State<Arc<Access>>,
    req: Request,
    next: Next,
) -> Response {
    let Some(login) = &access.login else {
        return next.run(req).await;
    };
    let path = req.uri().path();
    if matches!(path, HEALTH_PATH | "/login" | "/logout") {
        return next.run(req).await;
    }
    match bearer(req.headers()) {
        Bearer::Given(t) => {
            return match login.attempt(ClientAddr::of(req.extensions()).key(), t) {
                Attempt::Valid => next.run(req).await,
                Attempt::Wrong => unauthorized("invalid_token"),
                Attempt::BackedOff(r) => {
                    too_many_failures(r, format!("{}\n", backed_off_message(r)))
                }
            };
        }
        Bearer::Malformed => return unauthorized("invalid_token"),
        Bearer::Absent if login.has_session(req.headers()) => return next.run(req).await,
        Bearer::Absent => {}
    }
    if is_page(&req) {
        let target = req
            .uri()
            .path_and_query()
            .map_or("/runs", |p| p.as_str())
            .to_string();
        return Redirect::to(&format!(
            "/login?next={}",
            super::views::path_segment(&target)
        ))
        .into_response();
    }
    unauthorized("")
}

/// A 401 that names the scheme; `error` is RFC 6750's code when a token was wrong.
fn unauthorized(error: &str) -> Response {
    let challenge = if error.is_empty() {
        HeaderValue::from_static("Bearer realm=\"uspc\"")
    } else {
        HeaderValue::from_static("Bearer realm=\"uspc\", error=\"invalid_token\"")
    };
    (
        StatusCode::UNAUTHORIZED,
        [(header::WWW_AUTHENTICATE, challenge)],
        "This dashboard needs `Authorization: Bearer <token>` (the server's --token).\n",
    )
        .into_response()
}

/// Whether a browser is asking for an HTML page (not the API, an export, a video file, a
/// static file or the metrics).
fn is_page(req: &Request) -> bool {
    let path = req.uri().path();
    matches!(*req.method(), Method::GET | Method::HEAD)
        && !path.starts_with("/api/")
        && !path.starts_with("/static/")
        && !path.ends_with(".csv")
        && !path.ends_with(".json")
        && !path.ends_with(".mp4")
        && path != "/metrics"
        && !super::wants_json(req.headers())
}

/// Longest `next` a login follows.
const MAX_NEXT_BYTES: usize = 2048;

/// Where a login may send the browser: a local path only (no `//host` or `/\host`, which
/// browsers read as another site), printable ASCII (so it is always a valid `Location`),
/// else `/runs`.
pub fn safe_next(next: Option<&str>) -> &str {
    match next {
        Some(n)
            if n.starts_with('/')
                && !n.starts_with("//")
                && !n.contains('\\')
                && n.len() <= MAX_NEXT_BYTES
                && n.bytes().all(|b| b.is_ascii_graphic()) =>
        {
            n
        }
        _ => "/runs",
    }
}

/// Whether a POST comes from one of our own pages: its `Origin` (sent by browsers on every
/// form POST) must be this host; without one, `Sec-Fetch-Site` must not say cross-site.
/// Clients that send neither (curl) are not browsers and carry no ambient cookie to abuse.
pub fn same_origin(headers: &HeaderMap, host: Option<&str>) -> bool {
    if let Some(origin) = headers.get(header::ORIGIN) {
        let (Ok(origin), Some(host)) = (origin.to_str(), host) else {
            return false;
        };
        let origin = origin.to_ascii_lowercase();
        let host = host.to_ascii_lowercase();
        return origin == format!("http://{host}") || origin == format!("https://{host}");
    }
    headers
        .get("sec-fetch-site")
        .and_then(|v| v.to_str().ok())
        .is_none_or(|v| matches!(v, "same-origin" | "none"))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn host_values_are_parsed_with_or_without_port() {
        let cases = [
            ("localhost", Some("localhost")),
            ("LOCALHOST:8080", Some("localhost")),
            ("127.0.0.1:1", Some("127.0.0.1")),
            ("[::1]:8080", Some("[::1]")),
            ("[::1]", Some("[::1]")),
            ("evil.example:80", Some("evil.example")),
            ("", None),
            (":80", None),
            ("a b", None),
            ("host:80:90", None),
            ("host:8x", None),
            ("[::1]x", None),
            ("[]", None),
            ("user@host", None),
        ];
        let failures: Vec<String> = cases
            .iter()
            .filter(|(v, want)| parse_host(v).map(|(n, _)| n).as_deref() != *want)
            .map(|(v, want)| format!("{v:?}: expected {want:?}, got {:?}", parse_host(v)))
            .collect();
        assert!(failures.is_empty(), "{failures:#?}");
    }

    #[test]
    fn allowlist_is_loopback_plus_configured_names() {
        let extra = ["dash.example".parse().unwrap(), "::2".parse().unwrap()];
        let hosts = AllowedHosts::with(&extra);
        for ok in [
            "localhost:1",
            "127.0.0.1",
            "[::1]:9",
            "Dash.Example:8080",
            "[::2]",
        ] {
            assert!(hosts.allows(ok), "{ok}");
        }
        for bad in [
            "evil.example",
            "localhost.evil.example",
            "127.0.0.2",
            "",
            "dash.example.evil",
        ] {
            assert!(!hosts.allows(bad), "{bad}");
        }
        assert!(AllowedHosts::with(&[HostPattern::Any]).allows("anything.example"));
    }

    #[test]
    fn allowlist_entries_are_checked() {
        assert_eq!("".parse::<HostPattern>(), Err(HostPatternError::Empty));
        for bad in ["http://a", "a:80", "a/b", "a b"] {
            assert!(bad.parse::<HostPattern>().is_err(), "{bad}");
        }
        assert_eq!("*".parse::<HostPattern>(), Ok(HostPattern::Any));
    }

    #[test]
    fn login_redirects_stay_on_this_site() {
        assert_eq!(safe_next(Some("/runs/3?x=1")), "/runs/3?x=1");
        for bad in [
            "//evil.example",
            "/\\evil.example",
            "https://evil.example",
            "x",
            "/a\nb",
            "/é",
            "/a b",
        ] {
            assert_eq!(safe_next(Some(bad)), "/runs", "{bad}");
        }
        assert_eq!(safe_next(None), "/runs");
    }

    #[test]
    fn authorization_headers_are_read_as_bearer_tokens_or_not() {
        let cases = [
            ("bearer", Some("Bearer abc"), "given abc"),
            ("scheme in any case", Some("bEaReR abc"), "given abc"),
            ("padded", Some("Bearer  abc "), "given abc"),
            ("basic", Some("Basic abc"), "malformed"),
            ("no scheme", Some("abc"), "malformed"),
            ("absent", None, "absent"),
        ];
        for (name, value, want) in cases {
            let mut h = HeaderMap::new();
            if let Some(v) = value {
                h.insert(header::AUTHORIZATION, v.parse().unwrap());
            }
            let got = match bearer(&h) {
                Bearer::Absent => "absent".to_string(),
                Bearer::Given(t) => format!("given {t}"),
                Bearer::Malformed => "malformed".to_string(),
            };
            assert_eq!(got, want, "{name}");
        }
    }

    /// Wrong tokens use up the budget; then even the right one is refused uncompared.
    #[test]
    fn attempts_count_against_the_client_budget() {
        use crate::access_limit::FailureLimits;
        let limiter = Arc::new(FailureLimiter::new(FailureLimits {
            free_failures: 2,
            first_backoff: std::time::Duration::from_secs(600),
            max_backoff: std::time::Duration::from_secs(600),
            ..Default::default()
        }));
        let login = Login::new("right-token-0123456789", limiter).unwrap();
        let me = ClientKey::of(Some(([192, 0, 2, 1], 9).into()));
        let other = ClientKey::of(Some(([192, 0, 2, 2], 9).into()));
        assert_eq!(login.attempt(me, "wrong"), Attempt::Wrong);
        assert_eq!(login.attempt(me, "right-token-0123456789"), Attempt::Valid);
        assert_eq!(
            login.attempt(me, "wrong"),
            Attempt::Wrong,
            "the count was reset"
        );
        assert_eq!(login.attempt(me, "wrong"), Attempt::Wrong);
        assert!(matches!(
            login.attempt(me, "right-token-0123456789"),
            Attempt::BackedOff(_)
        ));
        assert_eq!(
            login.attempt(other, "right-token-0123456789"),
            Attempt::Valid
        );
    }

    #[test]
    fn session_cookie_is_not_the_token_and_is_recognised() {
        let login = Login::new("s3cret", Arc::default()).unwrap();
        let cookie = login.session_cookie();
        assert!(!cookie.contains("s3cret"));
        let value = cookie.split(';').next().unwrap();
        let mut h = HeaderMap::new();
        h.insert(header::COOKIE, format!("a=b; {value}").parse().unwrap());
        assert!(login.has_session(&h));
        h.insert(header::COOKIE, "uspc_session=s3cret".parse().unwrap());
        assert!(!login.has_session(&h));
        // Another server's secret is not this one's.
        assert_ne!(
            Login::new("s3cret", Arc::default()).unwrap().session,
            login.session
        );
    }
}
