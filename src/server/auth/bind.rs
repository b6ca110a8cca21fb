//! The bind policy: without tokens the server listens on loopback only, unless `--insecure`.

use std::net::SocketAddr;

use super::{Auth, AuthError};

/// Refuses a non-loopback `addr` when `auth` has no token, unless `insecure`.
///
/// Loopback is `127.0.0.0/8`, `::1` and the IPv4-mapped `::ffff:127.x.y.z`; the wildcard
/// addresses `0.0.0.0` and `::` are not loopback (they listen on every interface). The error says
/// how to fix it. With `insecure` the caller should log a warning.
pub fn check_bind(addr: SocketAddr, auth: &Auth, insecure: bool) -> Result<(), AuthError> {
    if addr.ip().to_canonical().is_loopback() || auth.enabled() || insecure {
        Ok(())
    } else {
        Err(AuthError::InsecureBind { addr, port: addr.port() })
    }
}

#[cfg(test)]
mod tests {
    use super::super::{RateLimit, Role};
    use super::*;

    fn with_tokens() -> Auth {
        Auth::from_tokens(vec![(Role::Read, "read-token-0123456789".into())], RateLimit::default()).unwrap()
    }

    #[test]
    fn loopback_is_always_allowed() {
        for a in ["127.0.0.1:8080", "127.1.2.3:1", "[::1]:8080", "[::ffff:127.0.0.1]:8080"] {
            let addr: SocketAddr = a.parse().unwrap();
            assert!(check_bind(addr, &Auth::disabled(), false).is_ok(), "{a}");
        }
    }

    #[test]
    fn non_loopback_without_tokens_is_refused_with_a_fix() {
        for a in ["0.0.0.0:8080", "[::]:8080", "192.168.1.10:8080", "[2001:db8::1]:8080", "[::ffff:10.0.0.1]:80"] {
            let addr: SocketAddr = a.parse().unwrap();
            let err = check_bind(addr, &Auth::disabled(), false).unwrap_err();
            let msg = err.to_string();
            assert!(msg.contains(&addr.to_string()), "{msg}");
            assert!(msg.contains("--tokens-file") && msg.contains("SWARMLOC_TOKENS"), "{msg}");
            assert!(msg.contains(&format!("127.0.0.1:{}", addr.port())) && msg.contains("--insecure"), "{msg}");
        }
    }

    #[test]
    fn non_loopback_is_allowed_with_tokens_or_insecure() {
        for a in ["0.0.0.0:8080", "[::]:8080", "10.1.1.1:9"] {
            let addr: SocketAddr = a.parse().unwrap();
            assert!(check_bind(addr, &with_tokens(), false).is_ok(), "{a}");
            assert!(check_bind(addr, &Auth::disabled(), true).is_ok(), "{a}");
        }
    }
}
