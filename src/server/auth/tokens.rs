//! Parsing and checking configured tokens: the `role:token` lines of a tokens file and the
//! comma-separated `SWARMLOC_TOKENS` list. Errors say where (file and line, or entry), never what.

use std::fmt;
use std::path::{Path, PathBuf};

use super::{AuthError, Role};

/// Shortest token accepted (characters).
pub const MIN_TOKEN_LEN: usize = 16;
/// Longest token accepted (characters); tokens are padded to this size for the comparison.
pub const MAX_TOKEN_LEN: usize = 256;

/// Where a token was configured, for messages (never the token itself).
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum TokenSource {
    /// Line `line` (from 1) of the tokens file `path`.
    File { path: PathBuf, line: usize },
    /// Entry `entry` (from 1) of the `SWARMLOC_TOKENS` list.
    Env { entry: usize },
    /// Index `index` (from 0) of the list given to `Auth::from_tokens`.
    List { index: usize },
}

impl fmt::Display for TokenSource {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            TokenSource::File { path, line } => write!(f, "tokens file {} line {line}", path.display()),
            TokenSource::Env { entry } => write!(f, "SWARMLOC_TOKENS entry {entry}"),
            TokenSource::List { index } => write!(f, "token list entry {}", index + 1),
        }
    }
}

/// Whether `b` may appear in a token: the RFC 6750 `b64token` alphabet.
pub(super) fn allowed_byte(b: u8) -> bool {
    b.is_ascii_alphanumeric() || matches!(b, b'-' | b'.' | b'_' | b'~' | b'+' | b'/' | b'=')
}

/// Length and alphabet of one token.
pub(super) fn check_token(at: &TokenSource, token: &str) -> Result<(), AuthError> {
    if let Some(i) = token.bytes().position(|b| !allowed_byte(b)) {
        let position = token[..i].chars().count() + 1;
        return Err(AuthError::BadCharacter { at: at.clone(), position });
    }
    if token.len() < MIN_TOKEN_LEN {
        return Err(AuthError::TooShort { at: at.clone(), len: token.len(), min: MIN_TOKEN_LEN });
    }
    if token.len() > MAX_TOKEN_LEN {
        return Err(AuthError::TooLong { at: at.clone(), max: MAX_TOKEN_LEN });
    }
    Ok(())
}

/// One `role:token` entry (already trimmed).
fn parse_entry(at: TokenSource, entry: &str) -> Result<(Role, String, TokenSource), AuthError> {
    let Some((role, token)) = entry.split_once(':') else {
        return Err(AuthError::Malformed { at });
    };
    let (role, token) = (role.trim(), token.trim());
    let Some(role) = Role::parse(role) else {
        // A string shorter than any valid token cannot be a token, so it is safe to echo.
        let shown = if role.len() < MIN_TOKEN_LEN { format!("{role:?}") } else { "(not shown)".to_string() };
        return Err(AuthError::UnknownRole { at, role: shown });
    };
    check_token(&at, token)?;
    Ok((role, token.to_string(), at))
}

/// The tokens of a tokens file's text; `#` comment lines and blank lines are skipped.
pub(super) fn parse_file(path: &Path, text: &str) -> Result<Vec<(Role, String, TokenSource)>, AuthError> {
    text.lines()
        .enumerate()
        .map(|(i, line)| (i + 1, line.trim()))
        .filter(|(_, line)| !line.is_empty() && !line.starts_with('#'))
        .map(|(line_no, line)| parse_entry(TokenSource::File { path: path.to_path_buf(), line: line_no }, line))
        .collect()
}

/// The tokens of a comma-separated list; empty entries (e.g. a trailing comma) are skipped.
pub(super) fn parse_env(list: &str) -> Result<Vec<(Role, String, TokenSource)>, AuthError> {
    list.split(',')
        .enumerate()
        .map(|(i, e)| (i + 1, e.trim()))
        .filter(|(_, e)| !e.is_empty())
        .map(|(entry, e)| parse_entry(TokenSource::Env { entry }, e))
        .collect()
}

/// `bytes` zero-padded to [`MAX_TOKEN_LEN`], with its length; callers check the length first.
pub(super) fn pad(bytes: &[u8]) -> (Box<[u8; MAX_TOKEN_LEN]>, u64) {
    let mut buf = Box::new([0u8; MAX_TOKEN_LEN]);
    let n = bytes.len().min(MAX_TOKEN_LEN);
    buf[..n].copy_from_slice(&bytes[..n]);
    (buf, n as u64)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn file_err(text: &str) -> String {
        parse_file(Path::new("/etc/swarmloc/tokens"), text).unwrap_err().to_string()
    }

    #[test]
    fn file_lines_comments_and_blank_lines() {
        let text = "# admin of the field team\n\nadmin:aaaaaaaaaaaaaaaa\n\t read : bbbbbbbbbbbbbbbb-_.~+/= \n";
        let got = parse_file(Path::new("t"), text).unwrap();
        assert_eq!(got.len(), 2);
        assert_eq!((got[0].0, got[0].1.as_str()), (Role::Admin, "aaaaaaaaaaaaaaaa"));
        assert_eq!(got[0].2, TokenSource::File { path: "t".into(), line: 3 });
        assert_eq!((got[1].0, got[1].1.as_str()), (Role::Read, "bbbbbbbbbbbbbbbb-_.~+/="));
        assert_eq!(got[1].2, TokenSource::File { path: "t".into(), line: 4 });
    }

    #[test]
    fn file_errors_name_file_and_line_but_not_the_token() {
        let msg = file_err("admin:aaaaaaaaaaaaaaaa\n\nread:short1\n");
        assert_eq!(
            msg,
            "tokens file /etc/swarmloc/tokens line 3: the token is 6 characters long; tokens need at least 16"
        );

        let msg = file_err("# c\nwriter:aaaaaaaaaaaaaaaa\n");
        assert!(msg.starts_with("tokens file /etc/swarmloc/tokens line 2: unknown role \"writer\""), "{msg}");

        // token and role swapped: the "role" is token-like and must not be echoed
        let msg = file_err("aaaaaaaaaaaaaaaaaaaa:admin\n");
        assert!(msg.contains("line 1: unknown role (not shown)") && !msg.contains("aaaa"), "{msg}");

        let msg = file_err("aaaaaaaaaaaaaaaaaaaa\n");
        assert!(msg.contains("line 1: expected `role:token`") && !msg.contains("aaaa"), "{msg}");

        let msg = file_err("read:aaaaaaaa aaaaaaaaaaaa\n");
        assert!(msg.contains("line 1: character 9 of the token is not allowed"), "{msg}");

        let long = "a".repeat(MAX_TOKEN_LEN + 1);
        let msg = file_err(&format!("read:{long}\n"));
        assert!(msg.contains("line 1: the token is longer than 256"), "{msg}");
    }

    #[test]
    fn env_list_entries() {
        let got = parse_env(" ingest:aaaaaaaaaaaaaaaa , read:bbbbbbbbbbbbbbbb,").unwrap();
        assert_eq!(got.len(), 2);
        assert_eq!(got[1].2, TokenSource::Env { entry: 2 });
        let msg = parse_env("read:bbbbbbbbbbbbbbbb,,admin:tiny").unwrap_err().to_string();
        assert_eq!(msg, "SWARMLOC_TOKENS entry 3: the token is 4 characters long; tokens need at least 16");
    }

    #[test]
    fn padding_keeps_length() {
        let (a, la) = pad(b"abc");
        let (b, lb) = pad(b"abc\0");
        assert_eq!(a, b, "padding alone would not tell these apart");
        assert_ne!(la, lb, "the length does");
    }
}
