//! [`ServiceError`]: everything the service layer can refuse or fail with, and its one mapping
//! to a gRPC status. Client mistakes carry their message to the client; internal failures are
//! logged here with their detail and reach the client only as "internal error".

use tonic::Status;

use uspc_store::StoreError;

/// An error of the service layer.
#[derive(Debug, thiserror::Error)]
pub enum ServiceError {
    /// The request is malformed or out of range (INVALID_ARGUMENT).
    #[error("{0}")]
    InvalidArgument(String),
    /// The named thing does not exist (NOT_FOUND).
    #[error("{0}")]
    NotFound(String),
    /// Creating something that exists (ALREADY_EXISTS).
    #[error("{0}")]
    AlreadyExists(String),
    /// The run is in a state that does not allow the request (FAILED_PRECONDITION).
    #[error("{0}")]
    FailedPrecondition(String),
    /// The request asks for more than a limit allows (RESOURCE_EXHAUSTED).
    #[error("{0}")]
    ResourceExhausted(String),
    /// The server cannot take the request now, e.g. while shutting down (UNAVAILABLE).
    #[error("{0}")]
    Unavailable(String),
    /// A learner did not answer a command in time (DEADLINE_EXCEEDED).
    #[error("{0}")]
    DeadlineExceeded(String),
    /// A file or record acknowledged data depends on is missing or damaged (DATA_LOSS): the
    /// run is refused rather than served as if whole.
    #[error("{0}")]
    DataLost(String),
    /// A failure of this server, not of the request (INTERNAL; detail only in the log).
    #[error("{0}")]
    Internal(String),
    /// The store refused or failed.
    #[error(transparent)]
    Store(#[from] StoreError),
    /// The learning core refused or failed.
    #[error(transparent)]
    Core(#[from] uspc_core::Error),
    /// The run's transition log failed (INTERNAL): its run takes nothing more.
    #[error(transparent)]
    Wal(#[from] uspc_wal::WalError),
    /// A status the transport produced about the client's own messages (e.g. one too large),
    /// passed through as it is.
    #[error("{}", .0.message())]
    Wire(Status),
}

/// Results of the service layer.
pub type ServiceResult<T> = Result<T, ServiceError>;

impl ServiceError {
    /// An internal failure while doing `what`.
    pub fn internal(what: &str, err: impl std::fmt::Display) -> Self {
        Self::Internal(format!("{what}: {err}"))
    }
}

/// What a client is told of an internal failure.
const INTERNAL_MESSAGE: &str = "internal error (the server log has the details)";

fn internal(detail: &dyn std::fmt::Display) -> Status {
    tracing::error!(error = %detail, "internal error");
    Status::internal(INTERNAL_MESSAGE)
}

impl From<ServiceError> for Status {
    fn from(e: ServiceError) -> Self {
        use ServiceError as E;
        match e {
            E::InvalidArgument(m) => Status::invalid_argument(m),
            E::NotFound(m) => Status::not_found(m),
            E::AlreadyExists(m) => Status::already_exists(m),
            E::FailedPrecondition(m) => Status::failed_precondition(m),
            E::ResourceExhausted(m) => Status::resource_exhausted(m),
            E::Unavailable(m) => Status::unavailable(m),
            E::DeadlineExceeded(m) => Status::deadline_exceeded(m),
            E::DataLost(m) => {
                tracing::error!(error = %m, "stored data missing or damaged");
                Status::data_loss("the run's stored data is missing or damaged (the server log and `uspc fsck` say which)")
            }
            E::Internal(m) => internal(&m),
            E::Store(StoreError::NotFound(m)) => Status::not_found(m),
            E::Store(StoreError::AlreadyExists(m)) => Status::already_exists(m),
            E::Store(StoreError::Invalid(m)) => Status::invalid_argument(m),
            E::Store(other) => internal(&other),
            E::Core(uspc_core::Error::Input(m) | uspc_core::Error::Config(m)) => {
                Status::invalid_argument(m)
            }
            E::Core(e @ (uspc_core::Error::Unknown { .. } | uspc_core::Error::ConfigParse(_))) => {
                Status::invalid_argument(e.to_string())
            }
            E::Core(other) => internal(&other),
            E::Wal(e) => internal(&e),
            E::Wire(s) => s,
        }
    }
}

#[cfg(test)]
mod tests {
    use tonic::Code;

    use super::*;

    #[test]
    fn each_error_maps_to_its_status() {
        let cases: Vec<(&str, ServiceError, Code, Option<&str>)> = vec![
            (
                "invalid",
                ServiceError::InvalidArgument("bad".into()),
                Code::InvalidArgument,
                Some("bad"),
            ),
            (
                "not found",
                ServiceError::NotFound("nf".into()),
                Code::NotFound,
                Some("nf"),
            ),
            (
                "exists",
                ServiceError::AlreadyExists("ex".into()),
                Code::AlreadyExists,
                Some("ex"),
            ),
            (
                "precondition",
                ServiceError::FailedPrecondition("fp".into()),
                Code::FailedPrecondition,
                Some("fp"),
            ),
            (
                "exhausted",
                ServiceError::ResourceExhausted("re".into()),
                Code::ResourceExhausted,
                Some("re"),
            ),
            (
                "unavailable",
                ServiceError::Unavailable("un".into()),
                Code::Unavailable,
                Some("un"),
            ),
            (
                "deadline",
                ServiceError::DeadlineExceeded("de".into()),
                Code::DeadlineExceeded,
                Some("de"),
            ),
            (
                "store not found",
                StoreError::NotFound("run x".into()).into(),
                Code::NotFound,
                Some("run x"),
            ),
            (
                "store invalid",
                StoreError::Invalid("name".into()).into(),
                Code::InvalidArgument,
                Some("name"),
            ),
            (
                "core input",
                uspc_core::Error::Input("sizes".into()).into(),
                Code::InvalidArgument,
                Some("sizes"),
            ),
            (
                "core config",
                uspc_core::Error::Config("lr".into()).into(),
                Code::InvalidArgument,
                Some("lr"),
            ),
            (
                "wire",
                ServiceError::Wire(Status::resource_exhausted("big")),
                Code::ResourceExhausted,
                Some("big"),
            ),
        ];
        for (name, err, code, msg) in cases {
            let s = Status::from(err);
            assert_eq!(s.code(), code, "case {name}: code");
            if let Some(m) = msg {
                assert_eq!(s.message(), m, "case {name}: message");
            }
        }
    }

    #[test]
    fn internal_failures_do_not_reach_the_client() {
        let secret = "/var/lib/uspc/run-3/replay.tmp: disk full";
        let cases: Vec<(&str, ServiceError)> = vec![
            ("internal", ServiceError::internal("writing", secret)),
            ("core", uspc_core::Error::Checkpoint(secret.into()).into()),
        ];
        for (name, err) in cases {
            let s = Status::from(err);
            assert_eq!(s.code(), Code::Internal, "case {name}");
            assert!(
                !s.message().contains(secret),
                "case {name} leaked {:?}",
                s.message()
            );
        }
    }
}
