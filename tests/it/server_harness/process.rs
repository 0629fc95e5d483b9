//! The real `msg-server serve` binary as a child process, for tests that measure the
//! server itself (RSS from /proc, descriptor limits, signals): in-process servers share
//! one address space with every other test running in parallel.

use std::io::{BufRead, BufReader};
use std::process::{Child, Command, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};

use super::tiny_weights;
use crate::common::tiny_weights::TinyWeights;

pub struct ServerProcess {
    pub child: Child,
    pub base: String,
    /// Every stderr line so far (the log), collected by a reader thread.
    log: std::sync::Arc<std::sync::Mutex<Vec<String>>>,
}

/// The log line of the bound address, with colour codes removed.
fn listening_addr(line: &str) -> Option<String> {
    let plain: String = strip_ansi(line);
    let rest = plain.split("addr=").nth(1)?;
    plain.contains("listening").then(|| rest.split_whitespace().next().unwrap_or("").to_string())
}

fn strip_ansi(s: &str) -> String {
    let mut out = String::with_capacity(s.len());
    let mut chars = s.chars();
    while let Some(c) = chars.next() {
        if c == '\u{1b}' {
            for c in chars.by_ref() {
                if c.is_ascii_alphabetic() {
                    break;
                }
            }
        } else {
            out.push(c);
        }
    }
    out
}

/// The server binary: this build's, or `MSG_SERVER_BIN` (to measure another build, e.g.
/// the previous commit's, with the same test).
pub fn binary() -> Command {
    Command::new(std::env::var_os("MSG_SERVER_BIN").unwrap_or_else(|| env!("CARGO_BIN_EXE_msg-server").into()))
}

impl ServerProcess {
    /// `serve` on 127.0.0.1 (a free port) with the tiny weights and `extra` flags, waiting
    /// until `/ready` answers 200.
    pub fn start(extra: &[&str]) -> ServerProcess {
        Self::start_with(binary(), tiny_weights(), extra)
    }

    /// [`ServerProcess::start`] from a prepared command (e.g. a shell that lowers a limit
    /// and `exec`s the binary given as its last arguments) and other weights.
    pub fn start_with(mut cmd: Command, w: &TinyWeights, extra: &[&str]) -> ServerProcess {
        cmd.args(["serve", "--host", "127.0.0.1", "--port", "0", "--detector", "off", "--dinov2"])
            .arg(&w.dinov2_dir)
            .arg("--aomsg")
            .arg(&w.aomsg_file)
            .args(extra)
            .env("HF_HUB_OFFLINE", "1")
            .env("NO_COLOR", "1")
            .env("RUST_LOG", "info")
            .stdout(Stdio::null())
            .stderr(Stdio::piped());
        let mut child = cmd.spawn().expect("spawn msg-server serve");
        let stderr = child.stderr.take().expect("stderr");
        let log = std::sync::Arc::new(std::sync::Mutex::new(Vec::new()));
        let (addr_tx, addr_rx) = mpsc::channel();
        let sink = log.clone();
        std::thread::spawn(move || {
            for line in BufReader::new(stderr).lines().map_while(Result::ok) {
                if let Some(addr) = listening_addr(&line) {
                    let _ = addr_tx.send(addr);
                }
                sink.lock().unwrap().push(line);
            }
        });
        let addr = match addr_rx.recv_timeout(Duration::from_secs(60)) {
            Ok(addr) => addr,
            Err(_) => {
                let _ = child.kill();
                panic!("the server did not log its address:\n{}", log.lock().unwrap().join("\n"));
            }
        };
        let server = ServerProcess { child, base: format!("http://{addr}"), log };
        // Restoring a big stored session takes a while in the test profile.
        server.wait_ready(Duration::from_secs(120));
        server
    }

    fn wait_ready(&self, within: Duration) {
        let deadline = Instant::now() + within;
        while Instant::now() < deadline {
            if self.get_status("/ready") == Some(200) {
                return;
            }
            std::thread::sleep(Duration::from_millis(50));
        }
        panic!("the server did not become ready:\n{}", self.log());
    }

    /// A plain blocking GET (usable inside or outside a tokio runtime): its status code.
    pub fn get_status(&self, path: &str) -> Option<u16> {
        use std::io::{Read, Write};
        let addr = self.base.trim_start_matches("http://");
        let mut s = std::net::TcpStream::connect(addr).ok()?;
        s.set_read_timeout(Some(Duration::from_secs(10))).ok()?;
        write!(s, "GET {path} HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\n\r\n").ok()?;
        let mut head = [0u8; 12];
        s.read_exact(&mut head).ok()?;
        std::str::from_utf8(&head[9..12]).ok()?.parse().ok()
    }

    pub fn url(&self, path: &str) -> String {
        format!("{}{path}", self.base)
    }

    pub fn log(&self) -> String {
        self.log.lock().unwrap().join("\n")
    }

    /// A field of /proc/PID/status in KiB (`VmRSS`, `VmHWM`).
    pub fn status_kib(&self, field: &str) -> u64 {
        let status = std::fs::read_to_string(format!("/proc/{}/status", self.child.id())).expect("proc status");
        status
            .lines()
            .find_map(|l| l.strip_prefix(field)?.strip_prefix(':'))
            .and_then(|v| v.split_whitespace().next()?.parse().ok())
            .unwrap_or_else(|| panic!("{field} not in /proc status"))
    }

    pub fn rss_mib(&self) -> f64 {
        self.status_kib("VmRSS") as f64 / 1024.0
    }

    /// Peak RSS (VmHWM) since the last [`ServerProcess::reset_peak`], in MiB.
    pub fn peak_mib(&self) -> f64 {
        self.status_kib("VmHWM") as f64 / 1024.0
    }

    /// Resets VmHWM to the current RSS (Linux: writing 5 to clear_refs), so a burst's peak
    /// is measured on its own.
    pub fn reset_peak(&self) {
        std::fs::write(format!("/proc/{}/clear_refs", self.child.id()), "5").expect("reset VmHWM");
    }
}

impl Drop for ServerProcess {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

#[test]
fn the_address_is_read_from_the_log_line() {
    let line = "\u{1b}[2m2026-12-15T17:00:00Z\u{1b}[0m \u{1b}[32m INFO\u{1b}[0m msg_server::server: listening; loading the model addr=127.0.0.1:41234 mode=aomsg";
    assert_eq!(listening_addr(line).as_deref(), Some("127.0.0.1:41234"));
    assert_eq!(listening_addr("session store open path=x"), None);
}
