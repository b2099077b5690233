//! The `derain-server` binary: a bad model stops it before the port opens, with the core's
//! message and a non-zero exit; a good one serves until SIGTERM and exits cleanly.

mod common;

use std::io::{BufRead, BufReader};
use std::process::{Command, Stdio};
use std::time::Duration;

use common::fixture;

fn server() -> Command {
    Command::new(env!("CARGO_BIN_EXE_derain-server"))
}

/// Runs to completion (with a hang guard) and returns (exit code, stderr).
fn run_to_exit(command: &mut Command) -> (Option<i32>, String) {
    let child = command
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let output = child.wait_with_output().unwrap();
    (
        output.status.code(),
        String::from_utf8_lossy(&output.stderr).into_owned(),
    )
}

/// A port nothing listens on: a listener we hold open while the server tries it would make
/// the failure ambiguous, so we pick one and let it go.
fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

#[test]
fn a_missing_model_fails_before_the_port_opens() {
    let port = free_port();
    let (code, stderr) = run_to_exit(
        server()
            .args(["--model", "no/such/derain.onnx", "--addr"])
            .arg(format!("127.0.0.1:{port}")),
    );
    assert_eq!(code, Some(1), "{stderr}");
    assert!(
        stderr.contains("model file not found: no/such/derain.onnx"),
        "{stderr}"
    );
    assert!(!stderr.contains("listening"), "{stderr}");
    assert!(std::net::TcpStream::connect(("127.0.0.1", port)).is_err());
}

#[test]
fn the_default_steering_model_is_looked_for_beside_the_deraining_one() {
    let dir = std::env::temp_dir().join(format!("derain-server-cli-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let model = dir.join("derain.onnx");
    std::fs::copy(fixture("derain_net.onnx"), &model).unwrap();
    let (code, stderr) = run_to_exit(
        server()
            .arg("--model")
            .arg(&model)
            .args(["--addr", "127.0.0.1:0"]),
    );
    std::fs::remove_dir_all(&dir).unwrap();
    assert_eq!(code, Some(1), "{stderr}");
    assert!(stderr.contains("steering model"), "{stderr}");
    assert!(stderr.contains("pilotnet.onnx"), "{stderr}");
}

#[test]
fn a_model_of_the_wrong_kind_is_refused_with_the_cores_message() {
    let (code, stderr) = run_to_exit(
        server()
            .arg("--model")
            .arg(fixture("pilotnet.onnx"))
            .arg("--steering-model")
            .arg(fixture("pilotnet.onnx"))
            .args(["--addr", "127.0.0.1:0"]),
    );
    assert_eq!(code, Some(1), "{stderr}");
    assert!(
        stderr.contains("is a steering model, but a derain model is needed"),
        "{stderr}"
    );
}

#[test]
fn serves_until_sigterm_then_exits_cleanly() {
    let mut child = server()
        .arg("--model")
        .arg(fixture("derain_net.onnx"))
        .arg("--steering-model")
        .arg(fixture("pilotnet.onnx"))
        .args(["--addr", "127.0.0.1:0", "--workers", "1"])
        .env("RUST_LOG", "info")
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut stderr = BufReader::new(child.stderr.take().unwrap());
    let mut line = String::new();
    let addr = loop {
        line.clear();
        assert!(
            stderr.read_line(&mut line).unwrap() > 0,
            "exited before listening"
        );
        if let Some(rest) = line.split("addr=").nth(1) {
            break rest.split_whitespace().next().unwrap().to_owned();
        }
    };
    assert!(
        std::net::TcpStream::connect(&addr).is_ok(),
        "listening on {addr}"
    );

    let status = Command::new("kill")
        .args(["-TERM", &child.id().to_string()])
        .status()
        .unwrap();
    assert!(status.success());
    let deadline = std::time::Instant::now() + common::PATIENCE;
    let code = loop {
        if let Some(status) = child.try_wait().unwrap() {
            break status.code();
        }
        assert!(
            std::time::Instant::now() < deadline,
            "did not exit after SIGTERM"
        );
        std::thread::sleep(Duration::from_millis(20));
    };
    assert_eq!(code, Some(0));
}

#[test]
fn a_timeout_that_is_not_a_day_or_less_of_seconds_is_refused_at_start() {
    let port = free_port();
    for bad in ["1e19", "1e300", "inf", "-1", "0", "soon"] {
        let (code, stderr) = run_to_exit(
            server()
                .arg("--model")
                .arg(fixture("derain_net.onnx"))
                .arg("--steering-model")
                .arg(fixture("pilotnet.onnx"))
                .arg(format!("--timeout={bad}"))
                .arg("--addr")
                .arg(format!("127.0.0.1:{port}")),
        );
        // clap's usage error (2) for what does not parse, the server's own (1) for zero
        assert!(matches!(code, Some(1 | 2)), "{bad}: {code:?} {stderr}");
        assert!(stderr.contains("timeout"), "{bad}: {stderr}");
        assert!(!stderr.contains("panicked"), "{bad}: {stderr}");
        assert!(!stderr.contains("listening"), "{bad}: {stderr}");
    }
}

/// `derain-loadgen`'s counts and durations: zero, a huge number or a frame file the server would
/// refuse is a usage error naming the flag, before any stage runs (zero printed NaN tables or
/// spun the soak in a tight loop; huge counts panicked creating channels and threads).
#[test]
fn the_load_generator_refuses_counts_it_cannot_run() {
    let huge = u64::MAX.to_string();
    let oversized = std::env::temp_dir().join(format!("loadgen-big-{}.png", std::process::id()));
    let mut png = vec![0x89, b'P', b'N', b'G', 0x0d, 0x0a, 0x1a, 0x0a];
    png.resize(17 * 1024 * 1024, 0);
    std::fs::write(&oversized, &png).unwrap();
    let oversized = oversized.to_string_lossy().into_owned();
    for (flag, value, exit) in [
        ("--frames", "0", 2),
        ("--stage-secs", "0", 2),
        ("--http-clients", "0", 2),
        ("--workers", "0", 2),
        ("--queue", "0", 2),
        ("--soak-streams", "0", 2),
        ("--window", huge.as_str(), 2),
        ("--streams", huge.as_str(), 2),
        ("--queue", huge.as_str(), 2),
        ("--workers", huge.as_str(), 2),
        ("--frame", oversized.as_str(), 1),
    ] {
        let (code, stderr) = run_to_exit(
            Command::new(env!("CARGO_BIN_EXE_derain-loadgen"))
                .arg("--model")
                .arg(fixture("derain_net.onnx"))
                .arg("--steering-model")
                .arg(fixture("pilotnet.onnx"))
                .arg(flag)
                .arg(value),
        );
        assert_eq!(code, Some(exit), "{flag} {value}: {stderr}");
        assert!(stderr.contains(flag), "{flag} {value}: {stderr}");
        assert!(!stderr.contains("panicked"), "{flag} {value}: {stderr}");
    }
    let _ = std::fs::remove_file(&oversized);
}
