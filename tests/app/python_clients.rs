//! Clients no one here wrote, against a real server over real sockets:
//! the README's Python examples (`requests` over HTTP; `grpcio` with stubs
//! generated from `proto/`), a gRPC client that knows only the address and
//! learns the API by server reflection (Python's `grpcio-reflection`, which
//! speaks `grpc.reflection.v1alpha`), and schemathesis driven by
//! `GET /openapi.json`.
//!
//! The Python packages (pinned in `tests/python/requirements.txt`) are
//! installed from PyPI into a virtual environment under `target/` on the
//! first run; set `EAPSHAPE_PYTHON` to use an interpreter that has them.

use crate::support;

use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::sync::OnceLock;

use support::{Scratch, Server};

fn root() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR"))
}

/// A Python interpreter with the test clients' packages, made once.
pub fn python() -> &'static Path {
    static PYTHON: OnceLock<PathBuf> = OnceLock::new();
    PYTHON.get_or_init(|| {
        if let Some(python) = std::env::var_os("EAPSHAPE_PYTHON") {
            return PathBuf::from(python);
        }
        let requirements = root().join("tests/python/requirements.txt");
        let wanted = std::fs::read_to_string(&requirements).unwrap();
        let venv = Path::new(env!("CARGO_TARGET_TMPDIR")).join("python-clients");
        let python = venv.join("bin/python");
        let stamp = venv.join("installed-requirements.txt");
        if std::fs::read_to_string(&stamp).ok().as_deref() == Some(wanted.as_str()) {
            return python;
        }
        let run = |command: &mut Command, what: &str| {
            let out = command.output().unwrap_or_else(|e| panic!("{what}: {e}"));
            assert!(
                out.status.success(),
                "{what} failed (the Python client tests need python3 and PyPI, or \
                 EAPSHAPE_PYTHON naming an interpreter with tests/python/requirements.txt):\n{}",
                String::from_utf8_lossy(&out.stderr)
            );
        };
        run(
            Command::new("python3").args(["-m", "venv"]).arg(&venv),
            "python3 -m venv",
        );
        run(
            Command::new(&python)
                .args([
                    "-m",
                    "pip",
                    "install",
                    "--quiet",
                    "--disable-pip-version-check",
                    "-r",
                ])
                .arg(&requirements),
            "pip install -r tests/python/requirements.txt",
        );
        std::fs::write(&stamp, wanted).unwrap();
        python
    })
}

fn run_python(args: &[&str]) -> Output {
    let out = Command::new(python())
        .args(args)
        .current_dir(root())
        .output()
        .unwrap();
    let text = format!(
        "{}\n{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(out.status.success(), "python {args:?} failed:\n{text}");
    out
}

fn stdout(out: &Output) -> String {
    String::from_utf8_lossy(&out.stdout).into_owned()
}

fn grpc_target(server: &Server) -> String {
    server.grpc.trim_start_matches("http://").to_string()
}

const NOISY: &str = "tests/data/example_taper040/track_noisy.csv";

#[test]
fn the_readme_python_http_client_solves_a_csv_track() {
    let scratch = Scratch::new("py-http");
    let server = Server::start(&scratch, &[]);
    let out = stdout(&run_python(&[
        "tests/python/http_client.py",
        &server.http,
        NOISY,
    ]));
    assert!(out.contains("method track"), "{out}");
    assert!(out.contains("frames 81"), "{out}");
    assert!(out.contains("joints 17"), "{out}");
}

#[test]
fn the_readme_python_grpc_client_submits_watches_and_streams() {
    let scratch = Scratch::new("py-grpc");
    let server = Server::start(&scratch, &[]);
    let out = stdout(&run_python(&[
        "tests/python/grpc_client.py",
        &grpc_target(&server),
        NOISY,
    ]));
    assert!(out.contains("method track frames 81 streamed 81"), "{out}");
}

#[test]
fn a_client_with_only_reflection_lists_and_calls_the_service() {
    let scratch = Scratch::new("py-reflection");
    let server = Server::start(&scratch, &[]);
    let out = stdout(&run_python(&[
        "tests/python/reflection_client.py",
        &grpc_target(&server),
    ]));
    assert!(out.contains("'eapshape.v1.ShapeService'"), "{out}");
    assert!(out.contains("'StreamShapes'"), "{out}");
    assert!(out.contains("solved angleopt 5 frames"), "{out}");
}

/// schemathesis, every check but one (below) and every phase (examples,
/// coverage, fuzzing, stateful), for a bounded time with a fixed seed; any
/// failure fails the test with schemathesis' own report. The expectations
/// it is given are in `tests/python/schemathesis.toml`, with their reasons.
#[test]
fn schemathesis_finds_nothing_wrong_with_the_api() {
    let scratch = Scratch::new("py-schemathesis");
    // Keyed, as in production: every /v1 request carries the key, and the
    // `ignored_auth` check sends requests without it, which must be 401.
    // The tenant's request rate is set past what one client sends, so a
    // 429 cannot stand in for an answer.
    let key = support::new_key(&scratch.database_url(), "schemathesis");
    // A synchronous solve answers within 5 s (413 past it: submit a job),
    // well inside schemathesis' request timeout even on a debug build.
    let server = Server::start(
        &scratch,
        &["--sync-timeout-s", "5", "--tenant-rate", "100000"],
    );
    let schema = format!("{}/openapi.json", server.http);
    let out = Command::new(python())
        .args(["-m", "schemathesis.cli", "--config-file"])
        .arg(root().join("tests/python/schemathesis.toml"))
        .args(["run", &schema])
        .args(["--header", &format!("Authorization: Bearer {key}")])
        .args([
            "--checks",
            "all",
            "--phases",
            "examples,coverage,fuzzing,stateful",
        ])
        // DELETE /v1/jobs/{id} cancels a job; it does not erase it: the job
        // stays readable with status `cancelled` (its history, and an
        // idempotent retry of the cancel, depend on that). The check that a
        // deleted resource is gone does not apply, and is the one left out.
        .args(["--exclude-checks", "use_after_free"])
        .args(["--max-examples", "25", "--max-time", "180", "--seed", "7"])
        // One worker: with two, hypothesis (which moves the recursion
        // limit while it draws) and CPython 3.11.7's AST constructor race,
        // and schemathesis stops an operation with "AST constructor
        // recursion depth mismatch" (CPython gh-106905, fixed in 3.11.8) —
        // a tool crash that says nothing about the API.
        .args(["--workers", "1", "--request-timeout", "20", "--no-color"])
        .current_dir(root())
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "schemathesis failed:\n{text}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    // What it covered, for the log (the README lists a run's figures).
    for line in text
        .lines()
        .filter(|l| l.contains("generated") || l.contains("Tested:") || l.contains("Selected:"))
    {
        println!("schemathesis: {}", line.trim());
    }
    assert!(!server.log().contains("panicked"));
}
