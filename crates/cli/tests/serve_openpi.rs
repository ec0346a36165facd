//! `pidrive serve` driven by the real, unmodified PyPI `openpi-client`:
//! metadata, 100 inferences, error frames followed by good requests, an oversized message,
//! concurrent clients and a refused API key (scripts/openpi_client_check.py). The Python is
//! `$PIDRIVE_OPENPI_PYTHON` (.ci/run points it at a venv holding openpi-client and its numpy<2
//! pin), else `python3`. Outside CI the test skips, saying so, when that Python cannot import
//! openpi_client; in CI (`CI` set) it must run.

use std::io::{BufRead, BufReader, Read, Write};
use std::net::TcpStream;
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

fn pidrive() -> Command {
    Command::new(env!("CARGO_BIN_EXE_pidrive"))
}

/// Kills the server when the test ends, pass or fail.
struct Server(Child);

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn python() -> String {
    std::env::var("PIDRIVE_OPENPI_PYTHON").unwrap_or_else(|_| "python3".into())
}

fn openpi_client_importable() -> bool {
    Command::new(python())
        .args(["-c", "import openpi_client.websocket_client_policy, numpy"])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .is_ok_and(|s| s.success())
}

fn http_get(addr: &str, path: &str) -> std::io::Result<String> {
    let mut s = TcpStream::connect(addr)?;
    s.set_read_timeout(Some(Duration::from_secs(5)))?;
    write!(s, "GET {path} HTTP/1.1\r\nHost: {addr}\r\n\r\n")?;
    let mut out = String::new();
    s.read_to_string(&mut out)?;
    Ok(out)
}

/// Starts `pidrive serve` on a free loopback port; returns it and its address.
fn start_server(checkpoint: &Path, api_key: &str) -> (Server, String) {
    let mut child = pidrive()
        .args(["serve", "--checkpoint", checkpoint.to_str().unwrap(), "--host", "127.0.0.1", "--port", "0"])
        .args(["--api-key", api_key])
        .stdout(Stdio::piped())
        .spawn()
        .unwrap();
    let mut line = String::new();
    BufReader::new(child.stdout.take().unwrap()).read_line(&mut line).unwrap();
    let server = Server(child);
    let addr = line
        .split("ws://")
        .nth(1)
        .and_then(|rest| rest.split_whitespace().next())
        .unwrap_or_else(|| panic!("no address in the server's first line: {line:?}"))
        .to_string();
    let deadline = Instant::now() + Duration::from_secs(60);
    loop {
        match http_get(&addr, "/healthz") {
            Ok(r) if r.starts_with("HTTP/1.1 200") => break,
            _ if Instant::now() < deadline => std::thread::sleep(Duration::from_millis(100)),
            other => panic!("/healthz never answered 200: {other:?}"),
        }
    }
    (server, addr)
}

#[test]
fn unmodified_openpi_client_drives_the_server() {
    if !openpi_client_importable() {
        assert!(
            std::env::var_os("CI").is_none(),
            "CI must run this test: {} cannot import openpi_client (.ci/run installs it in a venv)",
            python()
        );
        // Written to the stream itself, not through `eprintln!`, which the test harness captures.
        let _ = writeln!(
            std::io::stderr(),
            "skipped: the openpi-client test: {} cannot import openpi_client (install it: python3 -m venv V && \
             V/bin/pip install openpi-client typing_extensions, then PIDRIVE_OPENPI_PYTHON=V/bin/python; or run \
             .ci/run)",
            python()
        );
        return;
    }
    let tmp = tempfile::tempdir().unwrap();
    let ckpt = tmp.path().join("tiny");
    let init = pidrive().args(["model", "init", "--preset", "tiny", "--out", ckpt.to_str().unwrap()]).status().unwrap();
    assert!(init.success());
    let (_server, addr) = start_server(&ckpt, "test-key");
    assert!(http_get(&addr, "/").unwrap().starts_with("HTTP/1.1 426"), "plain GET / should ask for a websocket");

    let (host, port) = addr.rsplit_once(':').unwrap();
    let script = Path::new(&manifest_dir()).join("../../scripts/openpi_client_check.py");
    let out = Command::new(python()).arg(&script).args([host, port, "test-key", "100"]).output().unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    println!("{stdout}");
    assert!(out.status.success(), "openpi-client check failed:\n{stdout}\n{}", String::from_utf8_lossy(&out.stderr));
    assert!(stdout.lines().last().is_some_and(|l| l.ends_with("passed, 0 failed")), "{stdout}");
    // Still up after all of it.
    assert!(http_get(&addr, "/healthz").unwrap().starts_with("HTTP/1.1 200"));
}

/// This crate's directory, read when the test runs (cargo sets it for `cargo test`), not baked
/// in at compile time: a build cache shared between checkouts at other paths keeps test
/// binaries whose compile-time path points into another checkout.
fn manifest_dir() -> String {
    std::env::var("CARGO_MANIFEST_DIR").unwrap_or_else(|_| env!("CARGO_MANIFEST_DIR").to_string())
}
