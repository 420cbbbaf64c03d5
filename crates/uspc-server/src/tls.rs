//! TLS for both servers and for the clients: the server's certificate and key (read and
//! checked once at start-up, then shared by gRPC and the dashboard), the dashboard's HTTPS
//! loop, and a client's trust (a CA file, or the system's roots for `https://`).
//!
//! rustls with ring throughout: tonic's `tls-ring` is the same provider, and ring builds
//! without cmake (aws-lc-rs does not).

use std::fmt;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use axum_server::tls_rustls::RustlsConfig;
use rustls::pki_types::pem::PemObject;
use rustls::pki_types::{CertificateDer, PrivateKeyDer};
use tonic::transport::{Certificate, ClientTlsConfig, Identity, ServerTlsConfig};

/// Why TLS could not be set up; every variant names the file it is about.
#[derive(Debug, thiserror::Error)]
pub enum TlsError {
    /// The file could not be read.
    #[error("reading {}: {source}", path.display())]
    Read {
        /// The file.
        path: PathBuf,
        /// What the OS said.
        source: std::io::Error,
    },
    /// The file is not the PEM it should be.
    #[error("{}: {reason}", path.display())]
    Pem {
        /// The file.
        path: PathBuf,
        /// What is wrong with it.
        reason: String,
    },
    /// The certificate and key parse but rustls refuses them together (e.g. the key is not
    /// the certificate's).
    #[error("{} with {}: {source}", cert.display(), key.display())]
    Identity {
        /// The certificate file.
        cert: PathBuf,
        /// The key file.
        key: PathBuf,
        /// What rustls said.
        source: rustls::Error,
    },
}

/// The PEM files of a server's identity (`--tls-cert`, `--tls-key`).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TlsFiles {
    /// Certificate chain, leaf first.
    pub cert: PathBuf,
    /// Private key of the leaf (PKCS#8, PKCS#1 or SEC1).
    pub key: PathBuf,
}

/// A server's checked identity: the PEM bytes tonic wants, and the rustls config the
/// dashboard serves with.
#[derive(Clone)]
pub struct ServerTls {
    cert_pem: Vec<u8>,
    key_pem: Vec<u8>,
    http: Arc<rustls::ServerConfig>,
}

impl fmt::Debug for ServerTls {
    // The key stays out of logs.
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("ServerTls").finish_non_exhaustive()
    }
}

impl ServerTls {
    /// Reads both files and checks that they form a usable identity, so a bad file stops the
    /// server at start-up instead of failing every handshake.
    pub fn load(files: &TlsFiles) -> Result<Self, TlsError> {
        let cert_pem = read(&files.cert)?;
        let key_pem = read(&files.key)?;
        let chain = certificates(&files.cert, &cert_pem)?;
        let key = PrivateKeyDer::from_pem_slice(&key_pem).map_err(|e| TlsError::Pem {
            path: files.key.clone(),
            reason: format!("no usable private key: {e}"),
        })?;
        let identity = |source| TlsError::Identity {
            cert: files.cert.clone(),
            key: files.key.clone(),
            source,
        };
        let mut http = rustls::ServerConfig::builder_with_provider(provider())
            .with_safe_default_protocol_versions()
            .map_err(identity)?
            .with_no_client_auth()
            .with_single_cert(chain, key)
            .map_err(identity)?;
        // Browsers and curl negotiate; h2 first as on the plain port.
        http.alpn_protocols = vec![b"h2".to_vec(), b"http/1.1".to_vec()];
        Ok(Self {
            cert_pem,
            key_pem,
            http: Arc::new(http),
        })
    }

    /// The gRPC side (tonic parses the same PEM; it adds the `h2` ALPN itself).
    pub fn grpc(&self) -> ServerTlsConfig {
        ServerTlsConfig::new().identity(Identity::from_pem(&self.cert_pem, &self.key_pem))
    }

    /// The dashboard side.
    pub fn http(&self) -> RustlsConfig {
        RustlsConfig::from_config(self.http.clone())
    }
}

/// Whom a client trusts: the CA in `--tls-ca`, else (for `https://`) the system's roots.
#[derive(Clone, Default)]
pub struct ClientTls {
    ca_pem: Option<Vec<u8>>,
}

impl fmt::Debug for ClientTls {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("ClientTls")
            .field("own_ca", &self.ca_pem.is_some())
            .finish()
    }
}

impl ClientTls {
    /// Reads and checks the CA file, if one is given.
    pub fn load(ca: Option<&Path>) -> Result<Self, TlsError> {
        let ca_pem = ca
            .map(|path| {
                let pem = read(path)?;
                certificates(path, &pem)?;
                Ok::<_, TlsError>(pem)
            })
            .transpose()?;
        Ok(Self { ca_pem })
    }

    /// Whether a CA was given, which makes a bare `host:port` mean `https://`.
    pub fn has_ca(&self) -> bool {
        self.ca_pem.is_some()
    }

    /// tonic's client config; the server's certificate is checked against the URL's host.
    pub fn config(&self) -> ClientTlsConfig {
        let c = ClientTlsConfig::new();
        match &self.ca_pem {
            Some(pem) => c.ca_certificate(Certificate::from_pem(pem)),
            None => c.with_native_roots(),
        }
    }
}

/// ring, named rather than left to rustls' process default (which panics when it cannot
/// tell one provider from two). rustls deprecates ring's provider for lacking post-quantum
/// key exchange; tonic's `tls-ring` uses the same one, and aws-lc-rs would need cmake.
#[allow(deprecated)]
fn provider() -> Arc<rustls::crypto::CryptoProvider> {
    Arc::new(rustls::crypto::ring::default_provider())
}

fn read(path: &Path) -> Result<Vec<u8>, TlsError> {
    std::fs::read(path).map_err(|source| TlsError::Read {
        path: path.to_path_buf(),
        source,
    })
}

/// Every certificate of a PEM file; none at all is an error (a key file passed as the
/// certificate, say).
fn certificates(path: &Path, pem: &[u8]) -> Result<Vec<CertificateDer<'static>>, TlsError> {
    let bad = |reason: String| TlsError::Pem {
        path: path.to_path_buf(),
        reason,
    };
    let certs = CertificateDer::pem_slice_iter(pem)
        .collect::<Result<Vec<_>, _>>()
        .map_err(|e| bad(format!("not a PEM certificate file: {e}")))?;
    if certs.is_empty() {
        return Err(bad("no `BEGIN CERTIFICATE` block".into()));
    }
    Ok(certs)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn files(dir: &Path, cert: &[u8], key: &[u8]) -> TlsFiles {
        let (c, k) = (dir.join("cert.pem"), dir.join("key.pem"));
        std::fs::write(&c, cert).unwrap();
        std::fs::write(&k, key).unwrap();
        TlsFiles { cert: c, key: k }
    }

    fn self_signed() -> (String, String) {
        let c = rcgen::generate_simple_self_signed(vec!["localhost".into()]).unwrap();
        (c.cert.pem(), c.signing_key.serialize_pem())
    }

    /// Each way a server's PEM files can be wrong is refused with the file's name.
    #[test]
    fn bad_server_files_are_refused_naming_the_file() {
        let dir = tempfile::tempdir().unwrap();
        let (cert, key) = self_signed();
        let (_, other_key) = self_signed();
        let cases: [(&str, &[u8], &[u8], &str); 5] = [
            ("key as cert", key.as_bytes(), key.as_bytes(), "cert.pem"),
            ("garbage cert", b"not pem", key.as_bytes(), "cert.pem"),
            ("cert as key", cert.as_bytes(), cert.as_bytes(), "key.pem"),
            ("empty key", cert.as_bytes(), b"", "key.pem"),
            (
                "key of another cert",
                cert.as_bytes(),
                other_key.as_bytes(),
                "key.pem",
            ),
        ];
        for (name, c, k, named) in cases {
            let err = ServerTls::load(&files(dir.path(), c, k)).unwrap_err();
            assert!(err.to_string().contains(named), "{name}: {err}");
        }
        let missing = TlsFiles {
            cert: dir.path().join("nope.pem"),
            key: dir.path().join("key.pem"),
        };
        let err = ServerTls::load(&missing).unwrap_err();
        assert!(err.to_string().contains("nope.pem"), "missing: {err}");
    }

    #[test]
    fn a_matching_pair_loads() {
        let dir = tempfile::tempdir().unwrap();
        let (cert, key) = self_signed();
        ServerTls::load(&files(dir.path(), cert.as_bytes(), key.as_bytes())).unwrap();
    }

    #[test]
    fn a_ca_file_without_a_certificate_is_refused() {
        let dir = tempfile::tempdir().unwrap();
        let (_, key) = self_signed();
        let p = dir.path().join("ca.pem");
        std::fs::write(&p, key).unwrap();
        let err = ClientTls::load(Some(&p)).unwrap_err();
        assert!(err.to_string().contains("ca.pem"), "{err}");
        assert!(!ClientTls::load(None).unwrap().has_ca());
    }
}
