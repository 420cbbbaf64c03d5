//! The dashboard over HTTPS: axum serves only plain TCP, so axum-server does the handshakes
//! with the rustls configuration `uspc-server`'s `tls` module built from the PEM files.

use std::future::Future;

use axum_server::tls_rustls::RustlsConfig;

/// Serves `router` over TLS on `listener` until `shutdown` completes, then lets open
/// requests finish (as `axum::serve`'s graceful shutdown does on the plain port). axum
/// serves only plain TCP; axum-server does the handshakes.
pub async fn serve_https(
    listener: tokio::net::TcpListener,
    router: axum::Router,
    tls: RustlsConfig,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> std::io::Result<()> {
    let handle = axum_server::Handle::new();
    let stop = handle.clone();
    tokio::spawn(async move {
        shutdown.await;
        // No deadline here: the server's own drain timeout bounds the wait.
        stop.graceful_shutdown(None);
    });
    axum_server::from_tcp_rustls(listener.into_std()?, tls)?
        .handle(handle)
        // The peer address reaches the handlers for the wrong-token budget.
        .serve(router.into_make_service_with_connect_info::<std::net::SocketAddr>())
        .await
}
