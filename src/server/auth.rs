//! Tokens, roles, per-token rate limits and the bind policy (issue 4, "security by default";
//! no `docs/METHOD.md` equations here).
//!
//! - A token carries one [`Role`]; roles are ordered `Read < Ingest < Admin` and a higher role may
//!   do everything a lower one may (`Admin ⊇ Ingest ⊇ Read`).
//! - Tokens come from a file (one `role:token` per line) and/or the `SWARMLOC_TOKENS` environment
//!   variable (comma-separated `role:token`); see [`Auth::load`]. A token is never logged and
//!   never printed by `Debug`.
//! - The middlewares [`require_read`], [`require_ingest`] and [`require_admin`] check the token in
//!   constant time, enforce the role and the per-token rate limit, and put the [`Role`] and the
//!   [`Caller`] into the request extensions (`middleware.rs`); [`Auth::charge`] applies the same
//!   limit to each frame of a WebSocket.
//! - [`check_bind`] refuses a non-loopback bind without tokens unless `--insecure` (`bind.rs`).
//!
//! With no token configured ([`Auth::disabled`]) every request is allowed with [`Role::Admin`]; the
//! rate limit then applies per client IP when the server is served with
//! `into_make_service_with_connect_info::<SocketAddr>()`, and not at all otherwise.

mod bind;
mod middleware;
mod rate;
mod tokens;

use std::fmt;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

pub use bind::check_bind;
pub use middleware::{BearerSubprotocol, Caller, require_admin, require_ingest, require_read};
pub use rate::RateLimit;
pub use tokens::{MAX_TOKEN_LEN, MIN_TOKEN_LEN, TokenSource};

/// What a token may do. `Admin` may do everything, `Ingest` may also read.
///
/// The order is the privilege order: `Read < Ingest < Admin`, and a request that needs role `r`
/// is allowed for any token whose role is `>= r`. `read` = tracks, fixes, nodes and the live
/// stream; `ingest` = also write reports, IMU samples and node positions; `admin` = also declare
/// and change reference nodes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum Role {
    Read,
    Ingest,
    Admin,
}

impl Role {
    /// The name used in token files and messages: `read`, `ingest` or `admin`.
    pub fn as_str(self) -> &'static str {
        match self {
            Role::Read => "read",
            Role::Ingest => "ingest",
            Role::Admin => "admin",
        }
    }

    /// Parses `read`, `ingest` or `admin` (exactly, lower case).
    pub fn parse(name: &str) -> Option<Role> {
        match name {
            "read" => Some(Role::Read),
            "ingest" => Some(Role::Ingest),
            "admin" => Some(Role::Admin),
            _ => None,
        }
    }
}

impl fmt::Display for Role {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

/// Why tokens or the bind address were refused. No variant holds a token.
#[derive(Debug, thiserror::Error)]
pub enum AuthError {
    #[error("cannot read the tokens file {path}: {source}")]
    ReadFile { path: PathBuf, source: std::io::Error },
    #[error("the tokens file {path} holds no token (expected lines `role:token`)")]
    EmptyFile { path: PathBuf },
    #[error("{at}: expected `role:token` (roles: read, ingest, admin)")]
    Malformed { at: TokenSource },
    #[error("{at}: unknown role {role}; expected read, ingest or admin (the role comes before the colon)")]
    UnknownRole { at: TokenSource, role: String },
    #[error("{at}: the token is {len} characters long; tokens need at least {min}")]
    TooShort { at: TokenSource, len: usize, min: usize },
    #[error("{at}: the token is longer than {max} characters")]
    TooLong { at: TokenSource, max: usize },
    #[error(
        "{at}: character {position} of the token is not allowed; tokens use A-Z a-z 0-9 and - . _ ~ + / = (e.g. `openssl rand -hex 24`)"
    )]
    BadCharacter { at: TokenSource, position: usize },
    #[error("{at}: the same token is already configured at {first}; each token must be unique")]
    Duplicate { at: TokenSource, first: TokenSource },
    #[error("invalid rate limit: {0}")]
    RateLimit(String),
    #[error(
        "refusing to listen on {addr} without tokens: anyone who can reach it could read and write data. \
         Configure tokens (--tokens-file FILE with lines `role:token`, or SWARMLOC_TOKENS=role:token,...), \
         or bind a loopback address such as 127.0.0.1:{port}, or pass --insecure to accept the risk"
    )]
    InsecureBind { addr: std::net::SocketAddr, port: u16 },
}

/// One configured token, padded to a fixed size so every comparison touches the same bytes.
struct Entry {
    role: Role,
    source: TokenSource,
    secret: Box<[u8; MAX_TOKEN_LEN]>,
    len: u64,
    bucket: Mutex<rate::Bucket>,
}

#[derive(Default)]
struct Inner {
    entries: Vec<Entry>,
    rate: RateLimit,
    per_ip: rate::IpBuckets,
    auth_failures: rate::AuthFailures,
}

/// The configured tokens and rate limits, shared by every request (cheap to clone).
///
/// `Default` is [`Auth::disabled`]. `Debug` names each token's role and where it was configured,
/// never the token.
#[derive(Clone, Default)]
pub struct Auth {
    inner: Arc<Inner>,
}

impl Auth {
    /// No tokens configured: every request is allowed (the server then binds loopback only).
    pub fn disabled() -> Self {
        Self::default()
    }

    /// Whether any token is configured.
    pub fn enabled(&self) -> bool {
        !self.inner.entries.is_empty()
    }

    /// No tokens, with `rate` applied per client IP (see the module doc).
    pub fn disabled_with_rate(rate: RateLimit) -> Result<Auth, AuthError> {
        rate.validate()?;
        Ok(Auth { inner: Arc::new(Inner { rate, ..Inner::default() }) })
    }

    /// Auth with exactly these tokens (an empty list = disabled). Errors name the list index.
    pub fn from_tokens(tokens: Vec<(Role, String)>, rate: RateLimit) -> Result<Auth, AuthError> {
        let parsed = tokens
            .into_iter()
            .enumerate()
            .map(|(i, (role, token))| {
                let at = TokenSource::List { index: i };
                tokens::check_token(&at, &token)?;
                Ok((role, token, at))
            })
            .collect::<Result<Vec<_>, AuthError>>()?;
        Self::build(parsed, rate)
    }

    /// Tokens from a file and/or an environment list (`SWARMLOC_TOKENS`), merged.
    ///
    /// File: one `role:token` per line; blank lines and lines starting with `#` are skipped;
    /// surrounding whitespace is ignored; a file with no token is an error. Environment:
    /// comma-separated `role:token`; an empty or all-blank value counts as unset. With neither,
    /// auth is disabled. Tokens shorter than [`MIN_TOKEN_LEN`], unknown roles and duplicates
    /// (also across file and environment) are refused with the file and line or entry number.
    pub fn load(file: Option<&Path>, env_list: Option<&str>, rate: RateLimit) -> Result<Auth, AuthError> {
        let mut all = Vec::new();
        if let Some(path) = file {
            let text = std::fs::read_to_string(path)
                .map_err(|source| AuthError::ReadFile { path: path.to_path_buf(), source })?;
            warn_if_readable_by_others(path);
            let from_file = tokens::parse_file(path, &text)?;
            if from_file.is_empty() {
                return Err(AuthError::EmptyFile { path: path.to_path_buf() });
            }
            all.extend(from_file);
        }
        if let Some(list) = env_list {
            all.extend(tokens::parse_env(list)?);
        }
        Self::build(all, rate)
    }

    fn build(tokens: Vec<(Role, String, TokenSource)>, rate: RateLimit) -> Result<Auth, AuthError> {
        rate.validate()?;
        let mut entries: Vec<Entry> = Vec::with_capacity(tokens.len());
        for (role, token, source) in tokens {
            let (secret, len) = tokens::pad(token.as_bytes());
            if let Some(first) = entries.iter().find(|e| e.len == len && e.secret == secret) {
                return Err(AuthError::Duplicate { at: source, first: first.source.clone() });
            }
            entries.push(Entry { role, source, secret, len, bucket: Mutex::new(rate::Bucket::default()) });
        }
        Ok(Auth { inner: Arc::new(Inner { entries, rate, ..Inner::default() }) })
    }

    /// The rate limit applied per token (or per client IP when disabled).
    pub fn rate_limit(&self) -> RateLimit {
        self.inner.rate
    }

    /// How many tokens have each role: `(read, ingest, admin)`. Safe to log.
    pub fn token_counts(&self) -> (usize, usize, usize) {
        let count = |r| self.inner.entries.iter().filter(|e| e.role == r).count();
        (count(Role::Read), count(Role::Ingest), count(Role::Admin))
    }
}

/// Logs a warning when the tokens file may be read by other users (Unix permissions).
fn warn_if_readable_by_others(path: &Path) {
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        if let Ok(meta) = std::fs::metadata(path) {
            let mode = meta.permissions().mode() & 0o777;
            if mode & 0o077 != 0 {
                tracing::warn!(
                    path = %path.display(),
                    mode = format!("{mode:o}"),
                    "the tokens file is readable by other users; consider `chmod 600`"
                );
            }
        }
    }
    #[cfg(not(unix))]
    let _ = path;
}

impl fmt::Debug for Auth {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        struct Redacted<'a>(&'a Entry);
        impl fmt::Debug for Redacted<'_> {
            fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
                write!(f, "{} token from {} (redacted)", self.0.role, self.0.source)
            }
        }
        f.debug_struct("Auth")
            .field("enabled", &self.enabled())
            .field("tokens", &self.inner.entries.iter().map(Redacted).collect::<Vec<_>>())
            .field("rate", &self.inner.rate)
            .finish()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const A: &str = "admin-token-0123456789";
    const I: &str = "ingest-token-0123456789";
    const R: &str = "read-token-0123456789";

    #[test]
    fn roles_are_ordered_by_privilege_and_parse() {
        assert!(Role::Admin > Role::Ingest && Role::Ingest > Role::Read);
        for r in [Role::Read, Role::Ingest, Role::Admin] {
            assert_eq!(Role::parse(r.as_str()), Some(r));
        }
        assert_eq!(Role::parse("Admin"), None);
    }

    #[test]
    fn disabled_and_enabled() {
        assert!(!Auth::disabled().enabled());
        assert!(!Auth::default().enabled());
        assert!(!Auth::load(None, None, RateLimit::default()).unwrap().enabled());
        assert!(!Auth::load(None, Some("  "), RateLimit::default()).unwrap().enabled());
        let a = Auth::from_tokens(vec![(Role::Read, R.into())], RateLimit::default()).unwrap();
        assert!(a.enabled());
        assert_eq!(a.token_counts(), (1, 0, 0));
    }

    #[test]
    fn debug_never_prints_a_token() {
        let a = Auth::from_tokens(
            vec![(Role::Admin, A.into()), (Role::Ingest, I.into()), (Role::Read, R.into())],
            RateLimit::default(),
        )
        .unwrap();
        let dbg = format!("{a:?} {a:#?}");
        for t in [A, I, R] {
            assert!(!dbg.contains(t), "{dbg}");
            assert!(!dbg.contains(&t[..12]), "{dbg}");
        }
        assert!(dbg.contains("admin token from token list entry 1 (redacted)"), "{dbg}");
    }

    #[test]
    fn load_merges_file_and_env_and_refuses_duplicates_across_them() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("tokens.txt");
        std::fs::write(&path, format!("# operators\n\nadmin:{A}\n  ingest:{I}  \r\n")).unwrap();
        let a = Auth::load(Some(&path), Some(&format!("read:{R},")), RateLimit::default()).unwrap();
        assert_eq!(a.token_counts(), (1, 1, 1));

        let err = Auth::load(Some(&path), Some(&format!("read:{R}, admin:{A}")), RateLimit::default()).unwrap_err();
        let msg = err.to_string();
        assert!(matches!(err, AuthError::Duplicate { .. }));
        assert!(msg.contains("SWARMLOC_TOKENS entry 2") && msg.contains("tokens.txt line 3"), "{msg}");
        assert!(!msg.contains(A));
    }

    #[test]
    fn load_reports_missing_and_empty_files() {
        let dir = tempfile::tempdir().unwrap();
        let missing = dir.path().join("nope.txt");
        let err = Auth::load(Some(&missing), None, RateLimit::default()).unwrap_err();
        assert!(matches!(err, AuthError::ReadFile { .. }) && err.to_string().contains("nope.txt"), "{err}");
        let empty = dir.path().join("empty.txt");
        std::fs::write(&empty, "# nothing yet\n\n").unwrap();
        let err = Auth::load(Some(&empty), None, RateLimit::default()).unwrap_err();
        assert!(matches!(err, AuthError::EmptyFile { .. }), "{err}");
    }

    #[test]
    fn from_tokens_checks_each_token() {
        let err = Auth::from_tokens(vec![(Role::Read, R.into()), (Role::Admin, "short".into())], RateLimit::default())
            .unwrap_err();
        assert!(err.to_string().starts_with("token list entry 2:"), "{err}");
        let err =
            Auth::from_tokens(vec![(Role::Read, R.into()), (Role::Admin, R.into())], RateLimit::default()).unwrap_err();
        assert!(matches!(err, AuthError::Duplicate { .. }), "{err}");
    }

    #[test]
    fn invalid_rate_limits_are_refused() {
        for bad in [
            RateLimit { requests_per_s: 0.0, burst: 10, ..RateLimit::default() },
            RateLimit { requests_per_s: f64::NAN, burst: 10, ..RateLimit::default() },
            RateLimit { requests_per_s: -1.0, burst: 10, ..RateLimit::default() },
            RateLimit { requests_per_s: 10.0, burst: 0, ..RateLimit::default() },
        ] {
            let err = Auth::from_tokens(vec![(Role::Read, R.into())], bad).unwrap_err();
            assert!(matches!(err, AuthError::RateLimit(_)), "{bad:?}: {err}");
            assert!(Auth::disabled_with_rate(bad).is_err());
        }
        assert!(Auth::disabled_with_rate(RateLimit::UNLIMITED).is_ok());
    }
}
