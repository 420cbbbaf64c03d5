//! `/login` and `/logout`, routed only when the server has a token.
//!
//! CSRF: the only state-changing requests are these two POSTs. The session cookie is
//! `SameSite=Strict` (no cross-site request carries it), every request's `Host` is on the
//! allowlist, and a POST whose `Origin` (or `Sec-Fetch-Site`) shows another site is refused
//! with 403, so no other page can log a browser in or out.
//!
//! Brute force: a wrong token counts against the client address's failure budget
//! ([`crate::access_limit`]); once it is used up, `POST /login` answers 429 with `Retry-After`
//! without comparing the token, even the right one, until the back-off ends.

use std::sync::Arc;

use axum::extract::rejection::{FormRejection, QueryRejection};
use axum::extract::{Query, State};
use axum::http::{header, HeaderMap, StatusCode};
use axum::response::{IntoResponse, Redirect, Response};
use axum::{Form, Router};
use serde::Deserialize;

use super::access::{
    backed_off_message, cleared_cookie, request_host, safe_next, same_origin, too_many_failures,
    Access, Attempt, ClientAddr, Login,
};
use super::views;

/// The login form's fields (and `GET /login`'s `next`).
#[derive(Deserialize)]
struct LoginForm {
    #[serde(default)]
    token: String,
    next: Option<String>,
}

#[derive(Deserialize)]
struct NextQuery {
    next: Option<String>,
}

/// The login routes over `access`, or nothing when it has no login.
pub fn routes<S: Clone + Send + Sync + 'static>(access: &Arc<Access>) -> Router<S> {
    if access.login.is_none() {
        return Router::new();
    }
    Router::new()
        .route("/login", axum::routing::get(form).post(submit))
        .route("/logout", axum::routing::post(logout))
        .with_state(access.clone())
}

fn login_of(access: &Access) -> Result<&Login, Response> {
    access
        .login
        .as_ref()
        .ok_or_else(|| StatusCode::NOT_FOUND.into_response())
}

async fn form(
    State(access): State<Arc<Access>>,
    headers: HeaderMap,
    q: Result<Query<NextQuery>, QueryRejection>,
) -> Response {
    let login = match login_of(&access) {
        Ok(l) => l,
        Err(r) => return r,
    };
    let next = q.as_ref().ok().and_then(|Query(q)| q.next.as_deref());
    views::login_page(safe_next(next), None, login.has_session(&headers)).into_response()
}

/// Refuses a POST that another site's page sent (see the module docs).
fn check_origin(headers: &HeaderMap, uri: &axum::http::Uri) -> Result<(), Response> {
    let host = request_host(headers, uri);
    if same_origin(headers, host.as_deref()) {
        Ok(())
    } else {
        Err((
            StatusCode::FORBIDDEN,
            "Cross-site form posts to this dashboard are refused.\n",
        )
            .into_response())
    }
}

async fn submit(
    State(access): State<Arc<Access>>,
    client: ClientAddr,
    uri: axum::http::Uri,
    headers: HeaderMap,
    form: Result<Form<LoginForm>, FormRejection>,
) -> Response {
    let login = match login_of(&access) {
        Ok(l) => l,
        Err(r) => return r,
    };
    if let Err(r) = check_origin(&headers, &uri) {
        return r;
    }
    let (token, next) = match &form {
        Ok(Form(f)) => (f.token.as_str(), f.next.as_deref()),
        Err(_) => ("", None),
    };
    let next = safe_next(next);
    match login.attempt(client.key(), token) {
        Attempt::Valid => (
            [(header::SET_COOKIE, login.session_cookie())],
            Redirect::to(next),
        )
            .into_response(),
        Attempt::Wrong => {
            let page = views::login_page(next, Some("That is not this server's token."), false);
            (StatusCode::UNAUTHORIZED, page).into_response()
        }
        Attempt::BackedOff(r) => {
            let message = backed_off_message(r);
            too_many_failures(r, views::login_page(next, Some(&message), false))
        }
    }
}

async fn logout(uri: axum::http::Uri, headers: HeaderMap) -> Response {
    if let Err(r) = check_origin(&headers, &uri) {
        return r;
    }
    (
        [(header::SET_COOKIE, cleared_cookie())],
        Redirect::to("/login"),
    )
        .into_response()
}
