//! The README's service, command-line and export walkthroughs, run as
//! written: every ```sh block of those sections, in order, in one bash (so
//! variables carry from block to block, as in a reader's terminal), against
//! a server this test starts, and each `# ->` comment checked against what
//! the commands since the previous check printed.
//!
//! A `# ->` comment (with the `#` lines indented under it) is a pattern:
//! `…` stands for any text, white space is ignored, and it must occur in the
//! output. Only what a reader's machine would differ in is changed: the
//! server listens on a free port (the blocks' `localhost:8080`, and the
//! CLI's default server through `CBC_TRANSFER_SERVER`, point there);
//! `cargo run --release --` runs the binary cargo built for this test; a
//! line that starts a server is left out (this one is running); and the
//! blocks run in a scratch directory that holds the repository's examples.
//! A command that fails stops the walkthrough (`set -e -o pipefail`).

use std::io::{BufRead, BufReader, Write};
use std::net::TcpListener;
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};

const BIN: &str = env!("CARGO_BIN_EXE_cbc-transfer");
const SECTIONS: [&str; 3] = [
    "## The service, with curl",
    "## The command line",
    "## Export a controller",
];
/// What one step may take (the longest trains and certifies a case study).
const STEP_TIMEOUT: Duration = Duration::from_secs(180);
const END: &str = "\u{1e}end-of-step";

/// One ```sh block: the README line its first command is on, and its text.
struct Block {
    line: usize,
    text: String,
}

fn walkthrough_blocks(readme: &str) -> Vec<Block> {
    let mut blocks = Vec::new();
    let mut in_section = false;
    let mut current: Option<Block> = None;
    for (i, line) in readme.lines().enumerate() {
        if current.is_none() && line.starts_with("## ") {
            in_section = SECTIONS.contains(&line.trim_end());
        }
        match &mut current {
            Some(_) if line.trim_start().starts_with("```") => {
                blocks.push(current.take().unwrap());
            }
            Some(block) => {
                block.text.push_str(line);
                block.text.push('\n');
            }
            None if in_section && line.trim() == "```sh" => {
                current = Some(Block {
                    line: i + 2,
                    text: String::new(),
                })
            }
            None => {}
        }
    }
    blocks
}

/// Commands up to a `# ->` comment, and the pattern it gives.
struct Step {
    line: usize,
    script: String,
    expect: Option<String>,
}

fn steps(block: &Block) -> Vec<Step> {
    let mut steps = Vec::new();
    let mut script = String::new();
    let mut expect: Option<String> = None;
    let mut start = block.line;
    for (i, line) in block.text.lines().enumerate() {
        let trimmed = line.trim_start();
        if let Some(pattern) = trimmed.strip_prefix("# ->") {
            if let Some(previous) = expect.take() {
                steps.push(Step {
                    line: start,
                    script: std::mem::take(&mut script),
                    expect: Some(previous),
                });
                start = block.line + i;
            }
            expect = Some(pattern.to_string());
        } else if let (Some(pattern), Some(more)) = (&mut expect, trimmed.strip_prefix("#  ")) {
            pattern.push(' ');
            pattern.push_str(more.trim());
        } else {
            if let Some(previous) = expect.take() {
                steps.push(Step {
                    line: start,
                    script: std::mem::take(&mut script),
                    expect: Some(previous),
                });
                start = block.line + i;
            }
            script.push_str(line);
            script.push('\n');
        }
    }
    if !script.trim().is_empty() || expect.is_some() {
        steps.push(Step {
            line: start,
            script,
            expect,
        });
    }
    steps
}

/// True when `serve` is what the line runs: this test's server stands in.
fn starts_a_server(line: &str) -> bool {
    line.contains("cargo run --release -- serve")
}

/// Does `pattern` (`…` any text, white space ignored) occur in `output`?
fn matches(pattern: &str, output: &str) -> bool {
    fn squash(text: &str) -> String {
        text.chars().filter(|c| !c.is_whitespace()).collect()
    }
    /// Can `parts` be found in order in `output` from `start` on? Every
    /// part floats: the first because a pattern may be met anywhere, the
    /// others because a `…` comes before each.
    fn from(parts: &[String], output: &str, start: usize) -> bool {
        let Some((first, rest)) = parts.split_first() else {
            return true;
        };
        if first.is_empty() {
            return from(rest, output, start);
        }
        let mut at = start;
        while let Some(found) = output[at..].find(first.as_str()) {
            let position = at + found;
            if from(rest, output, position + first.len()) {
                return true;
            }
            at = position + first.chars().next().map_or(1, char::len_utf8);
        }
        false
    }
    let parts: Vec<String> = squash(pattern).split('…').map(str::to_string).collect();
    from(&parts, &squash(output), 0)
}

fn free_port() -> u16 {
    TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

struct Server(Child);

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn start_server(dir: &Path, port: u16) -> Server {
    let child = Command::new(BIN)
        .arg("serve")
        .env_remove("CBC_TRANSFER_API_TOKEN")
        .env_remove("CBC_TRANSFER_CONTROL_TOKEN")
        .env("CBC_TRANSFER_BIND", format!("127.0.0.1:{port}"))
        .env("CBC_TRANSFER_DB", dir.join("readme.db"))
        .env("RUST_LOG", "warn")
        .stdout(Stdio::null())
        .spawn()
        .expect("the binary starts");
    let started = Instant::now();
    while std::net::TcpStream::connect(("127.0.0.1", port)).is_err() {
        assert!(started.elapsed() < Duration::from_secs(30), "no server");
        std::thread::sleep(Duration::from_millis(50));
    }
    Server(child)
}

/// The shell every block runs in, as a reader's (bash) would, with the
/// two stand-ins the module comment names.
fn shell(dir: &Path, port: u16) -> (Child, mpsc::Receiver<String>) {
    let mut child = Command::new("bash")
        .args(["--noprofile", "--norc"])
        .current_dir(dir)
        .env_remove("CBC_TRANSFER_API_TOKEN")
        .env_remove("CBC_TRANSFER_CONTROL_TOKEN")
        .env("CBC_TRANSFER_SERVER", format!("http://127.0.0.1:{port}"))
        .env("CBC_TRANSFER_BIN", BIN)
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(std::fs::File::create(dir.join("stderr.log")).unwrap())
        .spawn()
        .expect("bash runs");
    let stdout = child.stdout.take().unwrap();
    let (lines, received) = mpsc::channel();
    std::thread::spawn(move || {
        for line in BufReader::new(stdout).lines() {
            if lines.send(line.unwrap_or_default()).is_err() {
                break;
            }
        }
    });
    let prelude = r#"set -e -o pipefail
cargo() {
  if [ "$1 $2 $3" = "run --release --" ]; then shift 3; "$CBC_TRANSFER_BIN" "$@"
  else echo "the walkthrough runs cargo $*, which this test does not stand in for" >&2; return 127; fi
}
"#;
    child
        .stdin
        .as_mut()
        .unwrap()
        .write_all(prelude.as_bytes())
        .unwrap();
    (child, received)
}

#[test]
fn the_readme_walkthroughs_run_as_written() {
    let repo = Path::new(env!("CARGO_MANIFEST_DIR"));
    let readme = std::fs::read_to_string(repo.join("README.md")).unwrap();
    let blocks = walkthrough_blocks(&readme);
    assert!(blocks.len() >= 10, "found only {} blocks", blocks.len());
    let dir = tempfile::tempdir().unwrap();
    std::os::unix::fs::symlink(repo.join("examples"), dir.path().join("examples")).unwrap();
    let port = free_port();
    let _server = start_server(dir.path(), port);
    let (mut bash, output) = shell(dir.path(), port);
    let stderr = || std::fs::read_to_string(dir.path().join("stderr.log")).unwrap_or_default();
    for step in blocks.iter().flat_map(steps) {
        let script: String = step
            .script
            .lines()
            .filter(|l| !starts_a_server(l))
            .map(|l| l.replace("localhost:8080", &format!("localhost:{port}")) + "\n")
            .collect();
        let stdin = bash.stdin.as_mut().unwrap();
        stdin.write_all(script.as_bytes()).unwrap();
        stdin
            .write_all(format!("printf '\\n{END}\\n'\n").as_bytes())
            .unwrap();
        stdin.flush().unwrap();
        let mut printed = String::new();
        let deadline = Instant::now() + STEP_TIMEOUT;
        loop {
            let left = deadline.saturating_duration_since(Instant::now());
            match output.recv_timeout(left) {
                Ok(line) if line == END => break,
                Ok(line) => {
                    printed.push_str(&line);
                    printed.push('\n');
                }
                Err(_) => panic!(
                    "README.md:{}: the commands failed or hung:\n{script}\nprinted:\n{printed}\n\
                     stderr:\n{}",
                    step.line,
                    stderr()
                ),
            }
        }
        if let Some(pattern) = &step.expect {
            assert!(
                matches(pattern, &printed),
                "README.md:{}: expected{pattern}\nbut the commands\n{script}printed:\n{printed}",
                step.line
            );
        }
    }
    drop(bash.stdin.take());
    let _ = bash.wait();
}

#[test]
fn patterns_match_as_documented() {
    assert!(matches(
        r#"{"u":[…],"certified":true}"#,
        r#"x{"u":[0.5],"certified":true}y"#
    ));
    assert!(!matches(
        r#"{"u":[…],"certified":true}"#,
        r#"{"u":[0.5],"certified":false}"#
    ));
    assert!(matches(
        "409 … {\"type\": \"a\"}",
        "HTTP/1.1 409 Conflict\ncontent-type: x\n\n{\"type\":\"a\"}"
    ));
    assert!(matches("a…c", "a b a c"));
    assert!(!matches("c…a", "a b c"));
    assert!(matches("…", "anything"));
    assert!(matches("[[…],[…]],x", "[[1],[2]],x"));
    assert!(!matches("[[…],[…]],x", "[[1]],x"));
    assert!(matches("etag: \"1\"", "etag: \"1\"\r\n"));
}

#[test]
fn steps_split_at_each_check() {
    let block = Block {
        line: 10,
        text: "a\n# -> one\n#    more\nb\nc\n# -> two\n".into(),
    };
    let steps = steps(&block);
    assert_eq!(steps.len(), 2);
    assert_eq!(steps[0].script, "a\n");
    assert_eq!(steps[0].expect.as_deref(), Some(" one more"));
    assert_eq!(steps[1].script, "b\nc\n");
    assert_eq!(steps[1].expect.as_deref(), Some(" two"));
}
