//! The queries are written once, in SQLite's dialect; [`pg`] translates one for PostgreSQL, and
//! [`Cols`] reads a row of either backend. What differs beyond that (bulk inserts, conflict
//! clauses, retention) is written per backend in the writer's [`super::writer::WriteTx`].

use sqlx::Row;

/// `sql` (SQLite's dialect) for PostgreSQL: `?` and `?N` placeholders become `$n` and `$N`,
/// `rowid` (commit order) becomes the explicit `seq` column, `unixepoch('subsec')` becomes
/// `extract(epoch from now())`. Text inside single quotes is left alone but for that function.
pub fn pg(sql: &str) -> String {
    let sql = sql.replace("unixepoch('subsec')", "extract(epoch from now())::float8");
    let mut out = String::with_capacity(sql.len() + 16);
    let mut n = 0;
    let mut quoted = false;
    let mut chars = sql.chars().peekable();
    while let Some(c) = chars.next() {
        match c {
            '\'' => {
                quoted = !quoted;
                out.push(c);
            }
            '?' if !quoted => {
                let mut digits = String::new();
                while let Some(d) = chars.next_if(char::is_ascii_digit) {
                    digits.push(d);
                }
                if digits.is_empty() {
                    n += 1;
                    digits = n.to_string();
                }
                out.push('$');
                out.push_str(&digits);
            }
            _ => out.push(c),
        }
    }
    replace_word(&out, "rowid", "seq")
}

/// `s` with every whole word `word` replaced by `by`.
fn replace_word(s: &str, word: &str, by: &str) -> String {
    let ident = |c: char| c.is_ascii_alphanumeric() || c == '_';
    let mut out = String::with_capacity(s.len());
    let mut rest = s;
    while let Some(i) = rest.find(word) {
        let before = rest[..i].chars().next_back();
        let after = rest[i + word.len()..].chars().next();
        out.push_str(&rest[..i]);
        if before.is_some_and(ident) || after.is_some_and(ident) {
            out.push_str(word);
        } else {
            out.push_str(by);
        }
        rest = &rest[i + word.len()..];
    }
    out.push_str(rest);
    out
}

/// A PostgreSQL URL with its password replaced by `***`.
pub fn redact_url(url: &str) -> String {
    let Some((scheme, rest)) = url.split_once("://") else { return url.to_owned() };
    let (auth, host) = match rest.rsplit_once('@') {
        Some((a, h)) => (a, h),
        None => return url.to_owned(),
    };
    match auth.split_once(':') {
        Some((user, _)) => format!("{scheme}://{user}:***@{host}"),
        None => url.to_owned(),
    }
}

/// The columns of a row of either backend, by index.
pub trait Cols {
    fn f64(&self, i: usize) -> Result<f64, sqlx::Error>;
    fn opt_f64(&self, i: usize) -> Result<Option<f64>, sqlx::Error>;
    fn i64(&self, i: usize) -> Result<i64, sqlx::Error>;
    fn string(&self, i: usize) -> Result<String, sqlx::Error>;
    fn bool(&self, i: usize) -> Result<bool, sqlx::Error>;
}

macro_rules! cols_for {
    ($row:ty) => {
        impl Cols for $row {
            fn f64(&self, i: usize) -> Result<f64, sqlx::Error> {
                self.try_get(i)
            }
            fn opt_f64(&self, i: usize) -> Result<Option<f64>, sqlx::Error> {
                self.try_get(i)
            }
            fn i64(&self, i: usize) -> Result<i64, sqlx::Error> {
                self.try_get(i)
            }
            fn string(&self, i: usize) -> Result<String, sqlx::Error> {
                self.try_get(i)
            }
            fn bool(&self, i: usize) -> Result<bool, sqlx::Error> {
                self.try_get(i)
            }
        }
    };
}
cols_for!(sqlx::sqlite::SqliteRow);
cols_for!(sqlx::postgres::PgRow);

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sqlite_queries_translate_to_postgres() {
        assert_eq!(
            pg("SELECT a FROM t WHERE x = ? AND y <= ? ORDER BY t, rowid"),
            "SELECT a FROM t WHERE x = $1 AND y <= $2 ORDER BY t, seq"
        );
        assert_eq!(
            pg("DELETE FROM f WHERE u = ?1 AND t < ?2 OFFSET ?3"),
            "DELETE FROM f WHERE u = $1 AND t < $2 OFFSET $3"
        );
        assert_eq!(pg("SELECT '?', ? FROM t"), "SELECT '?', $1 FROM t", "inside quotes stays");
        assert_eq!(pg("SELECT rowids, my_rowid, rowid FROM t"), "SELECT rowids, my_rowid, seq FROM t");
        assert_eq!(
            pg("WHERE created_at < unixepoch('subsec') - ?"),
            "WHERE created_at < extract(epoch from now())::float8 - $1"
        );
    }

    #[test]
    fn passwords_are_left_out_of_urls() {
        assert_eq!(redact_url("postgres://me:secret@db:5432/x"), "postgres://me:***@db:5432/x");
        assert_eq!(redact_url("postgres://me@db/x"), "postgres://me@db/x");
        assert_eq!(redact_url("postgresql://db/x?sslmode=require"), "postgresql://db/x?sslmode=require");
    }
}
