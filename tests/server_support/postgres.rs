//! A real PostgreSQL server for the tests: Debian's `postgresql` package (`.ci/run` installs it),
//! a fresh cluster (`initdb`) in a temporary folder, `pg_ctl` on an ephemeral port of 127.0.0.1,
//! stopped when dropped. As root, the server runs as user `postgres` (or `nobody`): PostgreSQL
//! refuses to run as root. Without the binaries, [`Postgres::start`] says what is skipped and
//! gives `None` — unless `SWARMLOC_REQUIRE_POSTGRES` is set (CI), then it panics.

use std::path::PathBuf;
use std::process::Command;

pub struct Postgres {
    dir: tempfile::TempDir,
    bin: PathBuf,
    port: u16,
    /// (uid, gid) the server runs as when the tests run as root.
    user: Option<(u32, u32)>,
}

/// The folder of `initdb` and `pg_ctl`: `SWARMLOC_PG_BIN`, else the newest
/// `/usr/lib/postgresql/*/bin` (Debian), else `initdb` on the `PATH`.
fn pg_bin() -> Option<PathBuf> {
    if let Some(b) = std::env::var_os("SWARMLOC_PG_BIN") {
        return Some(PathBuf::from(b));
    }
    let mut versions: Vec<(u32, PathBuf)> = std::fs::read_dir("/usr/lib/postgresql")
        .into_iter()
        .flatten()
        .flatten()
        .filter_map(|e| Some((e.file_name().to_str()?.parse().ok()?, e.path().join("bin"))))
        .filter(|(_, b): &(u32, PathBuf)| b.join("initdb").exists())
        .collect();
    versions.sort();
    if let Some((_, b)) = versions.pop() {
        return Some(b);
    }
    let path = std::env::var_os("PATH")?;
    std::env::split_paths(&path).find(|d| d.join("initdb").exists() && d.join("pg_ctl").exists())
}

fn euid() -> u32 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| s.lines().find(|l| l.starts_with("Uid:"))?.split_whitespace().nth(2)?.parse().ok())
        .unwrap_or(u32::MAX)
}

/// (uid, gid) of `postgres`, else of `nobody`.
fn server_user() -> (u32, u32) {
    let passwd = std::fs::read_to_string("/etc/passwd").unwrap_or_default();
    for name in ["postgres", "nobody"] {
        if let Some(l) = passwd.lines().find(|l| l.split(':').next() == Some(name)) {
            let f: Vec<&str> = l.split(':').collect();
            if let (Some(u), Some(g)) = (f.get(2).and_then(|u| u.parse().ok()), f.get(3).and_then(|g| g.parse().ok())) {
                return (u, g);
            }
        }
    }
    (65534, 65534)
}

impl Postgres {
    /// A fresh PostgreSQL server, or `None` (saying that `test` is skipped) without its binaries.
    pub fn start(test: &str) -> Option<Self> {
        let Some(bin) = pg_bin() else {
            let missing = "no PostgreSQL server binaries (apt-get install postgresql, or run .ci/run)";
            super::skip(test, "SWARMLOC_REQUIRE_POSTGRES", missing);
            return None;
        };
        let dir = tempfile::tempdir().unwrap();
        let user = (euid() == 0).then(server_user);
        if let Some((u, g)) = user {
            std::os::unix::fs::chown(dir.path(), Some(u), Some(g)).unwrap();
        }
        let pg = Self { dir, bin, port: super::free_port(), user };
        let data = pg.data();
        let out = pg
            .command("initdb")
            .arg("-D")
            .arg(&data)
            .args(["-U", "postgres", "--auth=trust", "-E", "UTF8", "--no-sync", "--no-instructions"])
            .output()
            .unwrap();
        assert!(out.status.success(), "initdb failed: {}", String::from_utf8_lossy(&out.stderr));
        pg.start_server();
        Some(pg)
    }

    fn data(&self) -> PathBuf {
        self.dir.path().join("data")
    }

    fn command(&self, program: &str) -> Command {
        let exe = self.bin.join(program);
        match self.user {
            Some((u, g)) => {
                let mut c = Command::new("setpriv");
                c.args([format!("--reuid={u}"), format!("--regid={g}"), "--clear-groups".into()]).arg(exe);
                c
            }
            None => Command::new(exe),
        }
    }

    fn start_server(&self) {
        let opts = format!(
            "-p {} -k {} -c listen_addresses=127.0.0.1 -c fsync=off -c max_connections=50",
            self.port,
            self.dir.path().display()
        );
        let out = self
            .command("pg_ctl")
            .arg("-D")
            .arg(self.data())
            .arg("-l")
            .arg(self.dir.path().join("server.log"))
            .args(["-o", &opts, "-w", "-t", "30", "start"])
            .output()
            .unwrap();
        assert!(out.status.success(), "pg_ctl start failed: {}\n{}", String::from_utf8_lossy(&out.stderr), self.log());
    }

    /// Stop the server (`fast` or `immediate`).
    pub fn stop(&self, mode: &str) {
        let out = self.command("pg_ctl").arg("-D").arg(self.data()).args(["-m", mode, "-w", "stop"]).output().unwrap();
        assert!(out.status.success(), "pg_ctl stop failed: {}", String::from_utf8_lossy(&out.stderr));
    }

    /// Start the server again after [`Postgres::stop`].
    pub fn start_again(&self) {
        self.start_server();
    }

    /// The URL of database `name` on this server.
    pub fn url(&self, name: &str) -> String {
        format!("postgres://postgres@127.0.0.1:{}/{name}", self.port)
    }

    /// Create database `name`; its URL.
    pub async fn create_db(&self, name: &str) -> String {
        use sqlx::{ConnectOptions, Executor};
        let opts: sqlx::postgres::PgConnectOptions = self.url("postgres").parse().unwrap();
        let mut c = opts.connect().await.unwrap();
        c.execute(sqlx::AssertSqlSafe(format!("CREATE DATABASE {name}"))).await.unwrap();
        self.url(name)
    }

    pub fn log(&self) -> String {
        std::fs::read_to_string(self.dir.path().join("server.log")).unwrap_or_default()
    }
}

impl Drop for Postgres {
    fn drop(&mut self) {
        let _ = self.command("pg_ctl").arg("-D").arg(self.data()).args(["-m", "immediate", "-w", "stop"]).output();
    }
}

/// A scalar query on a PostgreSQL database.
pub async fn pg_scalar(url: &str, sql: &str) -> i64 {
    use sqlx::ConnectOptions;
    let opts: sqlx::postgres::PgConnectOptions = url.parse().unwrap();
    let mut c = opts.connect().await.unwrap();
    sqlx::query_scalar::<_, i64>(sqlx::AssertSqlSafe(sql.to_owned())).fetch_one(&mut c).await.unwrap()
}
