//! Throwaway PostgreSQL servers and nginx proxies for the replica tests: started by the
//! test on loopback (free ports, a temp dir), stopped by their Drop guards. Both come from
//! the Debian packages (`postgresql`, `nginx`); a test without them skips, unless
//! `MSG_REQUIRE_POSTGRES=1` (set by `.ci/run`) makes that a failure.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

/// The folder of PostgreSQL's server binaries (`initdb`, `pg_ctl`): `MSG_PG_BIN`, else the
/// newest `/usr/lib/postgresql/<version>/bin` (the Debian layout).
fn pg_bin() -> Option<PathBuf> {
    if let Some(dir) = std::env::var_os("MSG_PG_BIN") {
        return Some(PathBuf::from(dir));
    }
    let mut versions: Vec<(u32, PathBuf)> = std::fs::read_dir("/usr/lib/postgresql")
        .ok()?
        .filter_map(|e| {
            let e = e.ok()?;
            let v: u32 = e.file_name().to_str()?.parse().ok()?;
            let bin = e.path().join("bin");
            bin.join("initdb").is_file().then_some((v, bin))
        })
        .collect();
    versions.sort();
    versions.pop().map(|(_, bin)| bin)
}

fn nginx_bin() -> Option<PathBuf> {
    ["/usr/sbin/nginx", "/usr/bin/nginx"].iter().map(PathBuf::from).find(|p| p.is_file())
}

/// Both binaries, or None (after saying why) when a test should skip.
pub fn tools() -> Option<(PathBuf, PathBuf)> {
    match (pg_bin(), nginx_bin()) {
        (Some(pg), Some(nginx)) => Some((pg, nginx)),
        (pg, nginx) => {
            let why = format!(
                "needs PostgreSQL (initdb {}) and nginx ({}): apt-get install postgresql nginx",
                if pg.is_some() { "found" } else { "missing" },
                if nginx.is_some() { "found" } else { "missing" }
            );
            if std::env::var_os("MSG_REQUIRE_POSTGRES").is_some() {
                panic!("MSG_REQUIRE_POSTGRES is set but the test {why}");
            }
            eprintln!("skipping: {why}");
            None
        }
    }
}

/// Returns early from a test when PostgreSQL or nginx is not installed.
#[macro_export]
macro_rules! require_postgres {
    () => {
        match common::pg::tools() {
            Some(t) => t,
            None => return,
        }
    };
}

/// A free TCP port on 127.0.0.1 (bound and released; good enough for a test).
pub fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port()
}

fn is_root() -> bool {
    // SAFETY: geteuid has no preconditions.
    unsafe { libc::geteuid() == 0 }
}

/// PostgreSQL refuses to run as root: there, its commands run as the `postgres` user.
fn as_pg_user(bin: &Path, program: &str) -> Command {
    if is_root() {
        let mut cmd = Command::new("runuser");
        cmd.args(["-u", "postgres", "--"]).arg(bin.join(program));
        cmd
    } else {
        Command::new(bin.join(program))
    }
}

fn run(mut cmd: Command, what: &str) {
    let out = cmd.stdin(Stdio::null()).output().unwrap_or_else(|e| panic!("{what}: {e}"));
    assert!(
        out.status.success(),
        "{what} failed: {}\n{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
}

/// A PostgreSQL cluster in a temp dir on 127.0.0.1:`port`, trust auth for user `msg`.
pub struct Postgres {
    bin: PathBuf,
    dir: tempfile::TempDir,
    pub port: u16,
}

impl Postgres {
    pub fn start(bin: &Path) -> Postgres {
        let dir = tempfile::Builder::new().prefix("msg-pg-").tempdir().unwrap();
        if is_root() {
            run(
                {
                    let mut c = Command::new("chown");
                    c.arg("postgres:").arg(dir.path());
                    c
                },
                "chown the cluster dir",
            );
        }
        let data = dir.path().join("data");
        let mut initdb = as_pg_user(bin, "initdb");
        initdb.args(["-U", "msg", "--auth=trust", "--no-sync", "-E", "UTF8", "-D"]).arg(&data);
        run(initdb, "initdb");
        let port = free_port();
        let mut start = as_pg_user(bin, "pg_ctl");
        start
            .arg("-D")
            .arg(&data)
            .arg("-l")
            .arg(dir.path().join("server.log"))
            .arg("-o")
            .arg(format!("-p {port} -k {} -c listen_addresses=127.0.0.1", dir.path().display()))
            .args(["-w", "-t", "60", "start"]);
        run(start, "pg_ctl start");
        Postgres { bin: bin.to_path_buf(), dir, port }
    }

    /// A new, empty database; its URL.
    pub fn database(&self, name: &str) -> String {
        let mut create = Command::new(self.bin.join("createdb"));
        create.args(["-h", "127.0.0.1", "-p", &self.port.to_string(), "-U", "msg", name]);
        run(create, "createdb");
        self.url(name)
    }

    pub fn url(&self, db: &str) -> String {
        format!("postgres://msg@127.0.0.1:{}/{db}", self.port)
    }

    pub fn log(&self) -> String {
        std::fs::read_to_string(self.dir.path().join("server.log")).unwrap_or_default()
    }
}

impl Drop for Postgres {
    fn drop(&mut self) {
        let mut stop = as_pg_user(&self.bin, "pg_ctl");
        stop.arg("-D").arg(self.dir.path().join("data")).args(["-m", "immediate", "-w", "stop"]);
        let _ = stop.stdout(Stdio::null()).stderr(Stdio::null()).status();
    }
}

/// nginx on 127.0.0.1:`port` in front of `upstreams`, hashing on the session id of the
/// path (`hash $session_id consistent`, as `deploy/nginx/msg-server.conf`).
pub struct Nginx {
    dir: tempfile::TempDir,
    child: std::process::Child,
    pub port: u16,
}

/// The reference config's upstream routing with these servers and port.
pub fn nginx_config(upstreams: &[String], port: u16, prefix: &Path) -> String {
    // The template's upstream servers (docker-compose service names) become `upstreams`.
    let template = include_str!("../../../deploy/nginx/msg-server.conf");
    let mut site = String::new();
    for line in template.lines() {
        if line.trim_start().starts_with("server replica-") {
            continue;
        }
        let line = line.replace("listen 8080;", &format!("listen 127.0.0.1:{port};"));
        site.push_str(&line);
        site.push('\n');
        if line.trim_start().starts_with("hash $session_key consistent;") {
            for u in upstreams {
                site.push_str(&format!("    server {u} max_fails=1 fail_timeout=2s;\n"));
            }
        }
    }
    assert!(
        site.contains(&format!("127.0.0.1:{port}")) && site.contains("hash $session_key"),
        "deploy/nginx/msg-server.conf changed shape"
    );
    let p = prefix.display();
    format!(
        "daemon off;\nworker_processes 1;\npid {p}/nginx.pid;\nerror_log {p}/error.log info;\n\
         events {{ worker_connections 256; }}\n\
         http {{\n    access_log {p}/access.log;\n    client_body_temp_path {p}/body;\n    proxy_temp_path {p}/proxy;\n\
         fastcgi_temp_path {p}/fastcgi;\n    uwsgi_temp_path {p}/uwsgi;\n    scgi_temp_path {p}/scgi;\n{site}\n}}\n"
    )
}

impl Nginx {
    pub fn start(bin: &Path, upstreams: &[String]) -> Nginx {
        let dir = tempfile::Builder::new().prefix("msg-nginx-").tempdir().unwrap();
        let port = free_port();
        let conf = dir.path().join("nginx.conf");
        std::fs::write(&conf, nginx_config(upstreams, port, dir.path())).unwrap();
        let child = Command::new(bin)
            .arg("-p")
            .arg(dir.path())
            .arg("-c")
            .arg(&conf)
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .expect("start nginx");
        let nginx = Nginx { dir, child, port };
        let deadline = Instant::now() + Duration::from_secs(20);
        while std::net::TcpStream::connect(("127.0.0.1", port)).is_err() {
            assert!(Instant::now() < deadline, "nginx did not listen:\n{}", nginx.error_log());
            std::thread::sleep(Duration::from_millis(50));
        }
        nginx
    }

    pub fn base(&self) -> String {
        format!("http://127.0.0.1:{}", self.port)
    }

    pub fn error_log(&self) -> String {
        std::fs::read_to_string(self.dir.path().join("error.log")).unwrap_or_default()
    }
}

impl Drop for Nginx {
    fn drop(&mut self) {
        // SIGQUIT: graceful stop of master and workers.
        // SAFETY: signalling our own child by its pid.
        unsafe { libc::kill(self.child.id() as i32, libc::SIGQUIT) };
        let deadline = Instant::now() + Duration::from_secs(5);
        while Instant::now() < deadline {
            if let Ok(Some(_)) = self.child.try_wait() {
                return;
            }
            std::thread::sleep(Duration::from_millis(50));
        }
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}
