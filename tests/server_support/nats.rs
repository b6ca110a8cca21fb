//! Real NATS servers with JetStream for the tests: Debian's `nats-server` package (`.ci/run`
//! installs it), one server or a cluster of three with their stores in a temporary folder, on
//! ephemeral ports of 127.0.0.1, killed when dropped. Without the binary, [`Nats::start`] says
//! what is skipped and gives `None` — unless `SWARMLOC_REQUIRE_NATS` is set (CI), then it panics.

use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

pub struct Nats {
    dir: tempfile::TempDir,
    bin: PathBuf,
    /// Client and cluster (route) port of each server.
    ports: Vec<(u16, u16)>,
    procs: Vec<Option<Child>>,
}

/// `nats-server`: `SWARMLOC_NATS_SERVER`, else `/usr/sbin/nats-server` (Debian), else the `PATH`.
fn nats_bin() -> Option<PathBuf> {
    if let Some(b) = std::env::var_os("SWARMLOC_NATS_SERVER") {
        return Some(PathBuf::from(b));
    }
    let debian = PathBuf::from("/usr/sbin/nats-server");
    if debian.exists() {
        return Some(debian);
    }
    let path = std::env::var_os("PATH")?;
    std::env::split_paths(&path).map(|d| d.join("nats-server")).find(|p| p.exists())
}

impl Nats {
    /// `n` NATS servers with JetStream (clustered when `n > 1`), or `None` (saying that `test`
    /// is skipped) without the binary.
    pub fn start(test: &str, n: usize) -> Option<Self> {
        let Some(bin) = nats_bin() else {
            let missing = "no nats-server binary (apt-get install nats-server, or run .ci/run)";
            super::skip(test, "SWARMLOC_REQUIRE_NATS", missing);
            return None;
        };
        let dir = tempfile::tempdir().unwrap();
        let ports = (0..n).map(|_| (super::free_port(), super::free_port())).collect();
        let mut nats = Self { dir, bin, ports, procs: (0..n).map(|_| None).collect() };
        for i in 0..n {
            nats.spawn(i);
        }
        for i in 0..n {
            nats.wait_listening(i);
        }
        Some(nats)
    }

    fn spawn(&mut self, i: usize) {
        let (port, route) = self.ports[i];
        let store = self.dir.path().join(format!("n{i}"));
        let mut c = Command::new(&self.bin);
        c.args(["-a", "127.0.0.1", "-p", &port.to_string(), "-js", "-sd"])
            .arg(&store)
            .args(["--server_name", &format!("n{i}")]);
        if self.ports.len() > 1 {
            let routes: Vec<String> = self
                .ports
                .iter()
                .enumerate()
                .filter(|(j, _)| *j != i)
                .map(|(_, (_, r))| format!("nats://127.0.0.1:{r}"))
                .collect();
            c.args(["--cluster_name", "swarmloc-test", "--cluster", &format!("nats://127.0.0.1:{route}")])
                .args(["--routes", &routes.join(",")]);
        }
        let log = std::fs::File::create(self.dir.path().join(format!("n{i}.log"))).unwrap();
        c.stdout(Stdio::null()).stderr(log);
        self.procs[i] = Some(c.spawn().unwrap());
    }

    fn wait_listening(&self, i: usize) {
        let deadline = Instant::now() + Duration::from_secs(20);
        while std::net::TcpStream::connect(("127.0.0.1", self.ports[i].0)).is_err() {
            assert!(Instant::now() < deadline, "nats-server n{i} did not listen:\n{}", self.log(i));
            std::thread::sleep(Duration::from_millis(50));
        }
    }

    /// Every server's URL, comma-separated (as `--nats` takes them).
    pub fn urls(&self) -> String {
        self.ports.iter().map(|(p, _)| format!("nats://127.0.0.1:{p}")).collect::<Vec<_>>().join(",")
    }

    /// SIGKILL server `i`.
    pub fn kill(&mut self, i: usize) {
        if let Some(mut p) = self.procs[i].take() {
            let _ = p.kill();
            let _ = p.wait();
        }
    }

    /// Start server `i` again after [`Nats::kill`], on the same ports and store.
    pub fn start_again(&mut self, i: usize) {
        self.spawn(i);
        self.wait_listening(i);
    }

    pub fn log(&self, i: usize) -> String {
        std::fs::read_to_string(self.dir.path().join(format!("n{i}.log"))).unwrap_or_default()
    }
}

impl Drop for Nats {
    fn drop(&mut self) {
        for i in 0..self.procs.len() {
            self.kill(i);
        }
    }
}
