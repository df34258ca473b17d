//! The Dockerfile, the compose files and .dockerignore against the binary
//! they package, and the binary started as compose would start each service
//! (`rendered`). The image itself is built and run by `.ci/docker-suite`,
//! where a Docker engine can be started; these run wherever the tests do,
//! so a wrong port, a misspelt variable, an empty token or a health check
//! the binary does not understand shows before anyone deploys.

mod dockerfile;
mod ignore;
mod rendered;

use std::collections::{BTreeMap, BTreeSet};
use std::net::{SocketAddr, TcpListener};
use std::path::Path;
use std::process::{Command, Output};
use std::sync::OnceLock;
use std::time::Duration;

use serde_yaml::Value;

use dockerfile::{
    Dockerfile, cargo_build, command_words, debian_release, dockerfile, exposed_ports,
    image_healthcheck, shell_words,
};
use ignore::{DockerIgnore, declared_target_files, files_below};

pub(crate) const BIN: &str = env!("CARGO_BIN_EXE_cbc-transfer");
const SERVICE: &str = "cbc-transfer";
/// Variables the process reads outside its command line (tracing's filter,
/// std's backtraces).
const OTHER_VARIABLES: [&str; 2] = ["RUST_LOG", "RUST_BACKTRACE"];

pub(crate) fn read(name: &str) -> String {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join(name);
    std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("reading {}: {e}", path.display()))
}

// ---------------------------------------------------------------- the binary

/// The binary with none of the caller's CBC_TRANSFER_* variables, so that
/// only what a test sets is seen.
fn binary() -> Command {
    let mut command = Command::new(BIN);
    for (name, _) in std::env::vars_os() {
        if name.to_string_lossy().starts_with("CBC_TRANSFER_") {
            command.env_remove(name);
        }
    }
    command
}

pub(crate) fn free_port() -> u16 {
    TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

fn run(command: &mut Command) -> Output {
    command.output().expect("the binary runs")
}

fn help(subcommand: &str) -> String {
    let out = run(binary().args([subcommand, "--help"]));
    assert!(
        out.status.success(),
        "`cbc-transfer {subcommand} --help` failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8(out.stdout).unwrap()
}

/// Every `[env: NAME]` in the help of the subcommands a container runs.
fn binary_variables() -> &'static BTreeSet<String> {
    static NAMES: OnceLock<BTreeSet<String>> = OnceLock::new();
    NAMES.get_or_init(|| {
        let mut names = BTreeSet::new();
        for subcommand in ["serve", "backup", "healthcheck"] {
            let text = help(subcommand);
            for (i, _) in text.match_indices("[env: ") {
                let rest = &text[i + "[env: ".len()..];
                let end = rest.find(['=', ']']).expect("[env: …] is closed");
                names.insert(rest[..end].to_string());
            }
        }
        assert!(
            names.contains("CBC_TRANSFER_BIND"),
            "no [env: …] found in the help; has its format changed? {names:?}"
        );
        names
    })
}

/// `[default: …]` of `--flag` in `cbc-transfer serve --help`.
fn serve_default(flag: &str) -> String {
    let text = help("serve");
    let mut entries: Vec<String> = Vec::new();
    for line in text.lines() {
        if line.trim_start().starts_with('-') {
            entries.push(line.to_string());
        } else if let Some(entry) = entries.last_mut() {
            entry.push_str(line);
        }
    }
    let entry = entries
        .iter()
        .find(|e| e.split_whitespace().any(|w| w == flag))
        .unwrap_or_else(|| panic!("`serve --help` has no {flag}"));
    let start = entry
        .find("[default: ")
        .unwrap_or_else(|| panic!("{flag} has no default in `serve --help`"))
        + "[default: ".len();
    entry[start..].split(']').next().unwrap().to_string()
}

// ---------------------------------------------------------------- compose.yaml

fn compose() -> &'static Value {
    static FILE: OnceLock<Value> = OnceLock::new();
    FILE.get_or_init(|| serde_yaml::from_str(&read("compose.yaml")).expect("compose.yaml parses"))
}

fn service() -> &'static Value {
    let service = &compose()["services"][SERVICE];
    assert!(
        service.is_mapping(),
        "compose.yaml has no service {SERVICE}"
    );
    service
}

pub(crate) fn string(value: &Value) -> String {
    match value {
        Value::String(s) => s.clone(),
        Value::Number(n) => n.to_string(),
        Value::Bool(b) => b.to_string(),
        Value::Null => String::new(),
        other => panic!("compose.yaml: expected a scalar, found {other:?}"),
    }
}

/// The service's `environment`, in either of its two forms, uninterpolated.
fn compose_environment() -> BTreeMap<String, String> {
    match &service()["environment"] {
        Value::Mapping(map) => map.iter().map(|(k, v)| (string(k), string(v))).collect(),
        Value::Sequence(list) => list
            .iter()
            .map(|item| {
                let item = string(item);
                match item.split_once('=') {
                    Some((k, v)) => (k.to_string(), v.to_string()),
                    None => (item, String::new()),
                }
            })
            .collect(),
        Value::Null => BTreeMap::new(),
        other => panic!("compose.yaml: environment is {other:?}"),
    }
}

/// The container's variables as compose renders them with the token set,
/// or `None` when no renderer runs here (`rendered::renderer`).
fn container_environment() -> Option<&'static BTreeMap<String, String>> {
    static RENDERED: OnceLock<Option<BTreeMap<String, String>>> = OnceLock::new();
    RENDERED
        .get_or_init(|| {
            let token = [("CBC_TRANSFER_API_TOKEN", "set-by-the-operator")];
            let file = rendered::rendered("compose.yaml", "", &token)?;
            Some(rendered::container_environment(&file["services"][SERVICE]))
        })
        .as_ref()
}

fn compose_container_ports() -> Vec<u16> {
    let ports = service()["ports"]
        .as_sequence()
        .expect("compose.yaml: the service publishes no ports");
    ports
        .iter()
        .map(|port| {
            let target = match port {
                Value::Mapping(_) => string(&port["target"]),
                short => {
                    let short = string(short);
                    let last = short.rsplit(':').next().unwrap().to_string();
                    last.split('/').next().unwrap().to_string()
                }
            };
            target
                .parse()
                .unwrap_or_else(|_| panic!("compose.yaml: cannot read port {port:?}"))
        })
        .collect()
}

/// (source, target) of each of the service's volumes.
fn compose_volumes() -> Vec<(String, String)> {
    service()["volumes"]
        .as_sequence()
        .map(|volumes| {
            volumes
                .iter()
                .map(|v| match v {
                    Value::Mapping(_) => (string(&v["source"]), string(&v["target"])),
                    short => {
                        let short = string(short);
                        let parts: Vec<&str> = short.split(':').collect();
                        match parts.as_slice() {
                            [target] => (String::new(), target.to_string()),
                            [source, target, ..] => (source.to_string(), target.to_string()),
                            [] => unreachable!(),
                        }
                    }
                })
                .collect()
        })
        .unwrap_or_default()
}

fn compose_healthcheck() -> Vec<String> {
    let test = &service()["healthcheck"]["test"];
    let words: Vec<String> = match test {
        Value::Sequence(list) => list.iter().map(string).collect(),
        Value::String(s) => vec!["CMD-SHELL".into(), s.clone()],
        _ => panic!("compose.yaml: the service has no healthcheck.test"),
    };
    match words.split_first() {
        Some((kind, rest)) if kind == "CMD" => rest.to_vec(),
        Some((kind, rest)) if kind == "CMD-SHELL" => shell_words(&rest.join(" ")),
        _ => panic!("compose.yaml: healthcheck.test {words:?} is neither CMD nor CMD-SHELL"),
    }
}

/// A compose duration: `1m30s`, `500ms`, `30s`.
fn compose_duration(text: &str) -> Duration {
    let mut total = Duration::ZERO;
    let mut rest = text.trim();
    assert!(!rest.is_empty(), "an empty duration in compose.yaml");
    while !rest.is_empty() {
        let digits = rest
            .find(|c: char| !(c.is_ascii_digit() || c == '.'))
            .unwrap_or(rest.len());
        let number: f64 = rest[..digits]
            .parse()
            .unwrap_or_else(|_| panic!("compose.yaml: cannot read duration {text:?}"));
        rest = &rest[digits..];
        let unit = rest
            .find(|c: char| c.is_ascii_digit())
            .unwrap_or(rest.len());
        let seconds = match &rest[..unit] {
            "h" => 3600.0,
            "m" => 60.0,
            "s" => 1.0,
            "ms" => 1e-3,
            "us" => 1e-6,
            other => panic!("compose.yaml: unit {other:?} in duration {text:?}"),
        };
        total += Duration::from_secs_f64(number * seconds);
        rest = &rest[unit..];
    }
    total
}

// ---------------------------------------------------------------- the tests

#[test]
fn the_ports_agree() {
    let exposed = exposed_ports();
    assert_eq!(
        exposed.len(),
        1,
        "the Dockerfile exposes {exposed:?}; the server listens on one port"
    );
    let port = *exposed.first().unwrap();

    let targets = compose_container_ports();
    assert!(
        targets.contains(&port),
        "compose.yaml publishes container ports {targets:?} but the Dockerfile exposes {port}"
    );
    assert!(
        targets.iter().all(|t| *t == port),
        "compose.yaml publishes container ports {targets:?}; the server listens only on {port}"
    );

    let image_bind = dockerfile()
        .runtime()
        .env()
        .get("CBC_TRANSFER_BIND")
        .cloned()
        .expect("the Dockerfile sets no CBC_TRANSFER_BIND; the default is loopback only");
    let Some(container) = container_environment() else {
        return;
    };
    let effective_bind = container["CBC_TRANSFER_BIND"].clone();
    for (whose, bind) in [
        ("the Dockerfile's", &image_bind),
        ("the container's (compose over image)", &effective_bind),
    ] {
        let address: SocketAddr = bind
            .parse()
            .unwrap_or_else(|_| panic!("{whose} CBC_TRANSFER_BIND {bind:?} is not host:port"));
        assert_eq!(
            address.port(),
            port,
            "{whose} CBC_TRANSFER_BIND is {bind} but the Dockerfile exposes {port}"
        );
        assert!(
            address.ip().is_unspecified(),
            "{whose} CBC_TRANSFER_BIND is {bind}: published ports reach only 0.0.0.0 or [::]"
        );
    }
}

#[test]
fn every_variable_is_one_the_binary_reads() {
    let known = binary_variables();
    for file in ["Dockerfile", "compose.yaml", "deploy/cluster/compose.yaml"] {
        let text = read(file);
        for (i, _) in text.match_indices("CBC_TRANSFER_") {
            let end = text[i..]
                .find(|c: char| !(c.is_ascii_alphanumeric() || c == '_'))
                .map_or(text.len(), |e| i + e);
            let name = &text[i..end];
            assert!(
                known.contains(name),
                "{file} names {name}, which the binary does not read; it reads {known:?}"
            );
        }
    }
    let set_in_image = dockerfile()
        .runtime()
        .env()
        .into_keys()
        .map(|k| ("Dockerfile ENV", k));
    let set_by_compose = compose_environment()
        .into_keys()
        .map(|k| ("compose.yaml environment", k));
    for (whose, name) in set_in_image.chain(set_by_compose) {
        assert!(
            known.contains(&name) || OTHER_VARIABLES.contains(&name.as_str()),
            "{whose} sets {name}, which the binary does not read; it reads {known:?} and {OTHER_VARIABLES:?}"
        );
    }
}

#[test]
fn the_health_check_is_the_binarys() {
    let image = image_healthcheck();
    let compose = compose_healthcheck();
    assert_eq!(
        image, compose,
        "the Dockerfile's HEALTHCHECK runs {image:?} but compose.yaml's runs {compose:?}"
    );
    let entrypoint = command_words(
        &dockerfile()
            .runtime()
            .last("ENTRYPOINT")
            .expect("the runtime stage has no ENTRYPOINT")
            .args,
    );
    assert_eq!(
        image.first(),
        entrypoint.first(),
        "the HEALTHCHECK runs {image:?} but the image's binary is {entrypoint:?}"
    );
    assert!(
        image.get(1).is_some_and(|s| s == "healthcheck"),
        "the HEALTHCHECK {image:?} does not run the healthcheck subcommand"
    );
    help("healthcheck");

    let url = image
        .windows(2)
        .find(|w| w[0] == "--url")
        .map(|w| w[1].clone())
        .or_else(|| {
            image
                .iter()
                .find_map(|a| a.strip_prefix("--url=").map(String::from))
        })
        .unwrap_or_else(serve_default_url);
    let rest = url
        .strip_prefix("http://")
        .unwrap_or_else(|| panic!("the health check URL {url} is not http://"));
    let (authority, path) = rest.split_at(rest.find('/').unwrap_or(rest.len()));
    let (host, port) = authority.rsplit_once(':').unwrap_or((authority, "80"));
    let exposed = exposed_ports();
    assert!(
        port.parse().is_ok_and(|p: u16| exposed.contains(&p)),
        "the health check asks port {port} but the Dockerfile exposes {exposed:?}"
    );
    assert!(
        ["127.0.0.1", "localhost", "[::1]"].contains(&host),
        "the health check asks {host}; it runs inside the container, so loopback"
    );
    let openapi: Value = serde_yaml::from_str(&read("openapi.yaml")).unwrap();
    assert!(
        openapi["paths"][path].is_mapping(),
        "the health check asks {path}, which openapi.yaml (kept equal to the routes) does not have"
    );

    // The same arguments at a port where nothing listens: a usage error
    // would exit 2, a refused connection exits 1.
    let closed = TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    let probe: Vec<String> = image[1..]
        .iter()
        .map(|a| a.replace(authority, &format!("127.0.0.1:{closed}")))
        .collect();
    let out = run(binary().args(&probe));
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        out.status.code() == Some(1) && stderr.contains("connecting"),
        "`cbc-transfer {}` is not a health check the binary understands: exit {:?}: {stderr}",
        probe.join(" "),
        out.status.code()
    );
}

fn serve_default_url() -> String {
    let text = help("healthcheck");
    let start = text
        .find("[default: ")
        .expect("healthcheck --url has a default")
        + "[default: ".len();
    text[start..].split(']').next().unwrap().to_string()
}

#[test]
fn the_image_runs_the_server_from_its_path() {
    let runtime = dockerfile().runtime();
    let entrypoint = command_words(&runtime.last("ENTRYPOINT").expect("no ENTRYPOINT").args);
    let cmd = command_words(runtime.last("CMD").map_or("[]", |i| &i.args));
    let program = entrypoint.first().expect("an empty ENTRYPOINT");
    assert!(
        cmd.first().is_some_and(|c| c == "serve"),
        "the image's CMD is {cmd:?}; without `serve` the container does not run the server"
    );
    let out = run(binary()
        .args(entrypoint[1..].iter().chain(&cmd))
        .arg("--help"));
    assert!(
        out.status.success(),
        "`cbc-transfer {} {}` is not a command the binary has: {}",
        entrypoint[1..].join(" "),
        cmd.join(" "),
        String::from_utf8_lossy(&out.stderr)
    );

    let builder = dockerfile().builder();
    let builder_name = builder
        .name
        .as_deref()
        .expect("the builder stage has no name");
    // The runtime copies from the builder, or from a stage that is the
    // builder unless a build argument names another image (`BINARY_FROM`).
    let from_builder = |stage: &str| {
        stage == builder_name
            || dockerfile().stage(stage).is_some_and(|s| {
                s.base == builder_name && s.instructions.iter().all(|i| i.keyword == "ARG")
            })
    };
    let copy = runtime
        .all("COPY")
        .map(|i| shell_words(&i.args))
        .find(|w| {
            w.iter()
                .any(|w| w.strip_prefix("--from=").is_some_and(from_builder))
        })
        .unwrap_or_else(|| panic!("the runtime stage copies nothing from {builder_name}"));
    let paths: Vec<&String> = copy.iter().filter(|w| !w.starts_with("--")).collect();
    let (source, destination) = (paths[0], paths[paths.len() - 1]);
    assert!(
        source.ends_with("/target/release/cbc-transfer"),
        "the runtime stage copies {source}, not the release binary `cargo build --release` makes"
    );
    let installed = match destination.strip_suffix('/') {
        Some(dir) => format!("{dir}/cbc-transfer"),
        None => destination.clone(),
    };
    let (dir, file) = installed.rsplit_once('/').unwrap();
    assert_eq!(
        file, program,
        "the binary is installed as {installed} but ENTRYPOINT runs {program}"
    );
    let path = runtime.env().get("PATH").cloned().unwrap_or_else(|| {
        "/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin".to_string()
    });
    assert!(
        path.split(':').any(|p| p == dir),
        "the binary is installed in {dir}, which is not on the image's PATH {path}"
    );
}

#[test]
fn the_volume_holds_the_database() {
    let Some(container) = container_environment() else {
        return;
    };
    let db = container
        .get("CBC_TRANSFER_DB")
        .cloned()
        .expect("neither the Dockerfile nor compose.yaml sets CBC_TRANSFER_DB");
    let dir = Path::new(&db)
        .parent()
        .unwrap_or_else(|| panic!("CBC_TRANSFER_DB {db} has no directory"))
        .to_string_lossy()
        .into_owned();
    assert!(
        dir.starts_with('/'),
        "CBC_TRANSFER_DB {db} is relative: it would depend on the WORKDIR"
    );

    let volumes = compose_volumes();
    let (source, _) = volumes
        .iter()
        .find(|(_, target)| target.trim_end_matches('/') == dir)
        .unwrap_or_else(|| {
            panic!("the database is in {dir} but compose.yaml mounts volumes {volumes:?}")
        });
    assert!(
        compose()["volumes"].get(source.as_str()).is_some(),
        "compose.yaml mounts {source:?} on {dir}, not a named volume it declares; \
         a bind mount would not take the image's ownership of {dir}"
    );

    let runtime = dockerfile().runtime();
    let declared: Vec<String> = runtime
        .all("VOLUME")
        .flat_map(|i| command_words(&i.args))
        .collect();
    assert!(
        declared.iter().any(|v| v.trim_end_matches('/') == dir),
        "the database is in {dir} but the Dockerfile declares VOLUME {declared:?}"
    );

    let uid = runtime_uid();
    let chowned = runtime.commands().iter().any(|c| {
        c.first().is_some_and(|p| p == "chown")
            && c.iter().any(|w| w.trim_end_matches('/') == dir)
            && c.iter().any(|w| w.split(':').next() == Some(uid.as_str()))
    });
    assert!(
        chowned,
        "the runtime stage does not chown {dir} to uid {uid}: the server, running as {uid}, \
         could not create its database in a new volume"
    );
}

fn runtime_uid() -> String {
    let user = &dockerfile()
        .runtime()
        .last("USER")
        .expect("the runtime stage sets no USER, so the server runs as root")
        .args;
    user.split(':').next().unwrap().trim().to_string()
}

#[test]
fn the_image_runs_as_a_fixed_non_root_user() {
    let uid = runtime_uid();
    assert!(
        uid != "root" && uid.parse::<u32>().is_ok_and(|n| n != 0),
        "USER is {uid}: the image must run as a numeric uid other than 0, so that \
         a runAsNonRoot check can verify it and a host directory can be chowned to it"
    );
}

#[test]
fn the_runtime_is_the_builders_debian_release() {
    let file = dockerfile();
    let builder = file.builder();
    let builder_image = file.external_base(builder);
    let runtime_image = file.external_base(file.runtime());
    let (built_on, runs_on) = (debian_release(builder_image), debian_release(runtime_image));
    assert_eq!(
        built_on, runs_on,
        "the binary is built on {builder_image} ({built_on}) but runs on {runtime_image} \
         ({runs_on}); it links the builder's glibc"
    );
}

#[test]
fn the_image_builds_as_ci_does() {
    let ci = read(".ci/run");
    let ci_build = ci
        .lines()
        .map(shell_words)
        .find(|w| w.starts_with(&cargo_build()))
        .expect(".ci/run runs no `cargo build`");
    let builder = dockerfile().builder();
    let commands = builder.commands();
    let image_build = commands
        .iter()
        .find(|c| c.starts_with(&cargo_build()))
        .unwrap();
    for flag in ["--release", "--locked"] {
        assert!(
            image_build.iter().any(|w| w == flag),
            "the Dockerfile's `{}` lacks {flag}",
            image_build.join(" ")
        );
    }
    assert_eq!(
        image_build,
        &ci_build,
        "the Dockerfile runs `{}` but .ci/run runs `{}`",
        image_build.join(" "),
        ci_build.join(" ")
    );
    let cook = commands
        .iter()
        .find(|c| c.starts_with(&["cargo".into(), "chef".into(), "cook".into()]))
        .unwrap_or_else(|| panic!("stage {} does not `cargo chef cook`", builder.label()));
    for flag in image_build.iter().filter(|w| w.starts_with("--")) {
        assert!(
            cook.contains(flag),
            "`{}` lacks {flag}, so `{}` compiles the dependencies again",
            cook.join(" "),
            image_build.join(" ")
        );
    }
}

#[test]
fn the_build_context_has_what_the_build_needs() {
    let ignore = DockerIgnore::parse(&read(".dockerignore"));
    for file in files_below("migrations") {
        assert!(
            !ignore.excludes(&file),
            ".dockerignore excludes {file}, which sqlx::migrate! embeds at compile time"
        );
    }
    let mut needed = vec!["Cargo.toml".to_string(), "Cargo.lock".to_string()];
    needed.extend(files_below("src"));
    needed.extend(declared_target_files());
    for file in needed {
        assert!(
            !ignore.excludes(&file),
            ".dockerignore excludes {file}, which `cargo build` needs"
        );
    }
    for instruction in dockerfile().stages.iter().flat_map(|s| s.all("COPY")) {
        let words = shell_words(&instruction.args);
        if words.iter().any(|w| w.starts_with("--from=")) {
            continue;
        }
        let paths: Vec<&String> = words.iter().filter(|w| !w.starts_with("--")).collect();
        for source in &paths[..paths.len() - 1] {
            let source = source.trim_end_matches('/');
            if source == "." {
                continue;
            }
            let files = files_below(source);
            assert!(
                !files.is_empty(),
                "COPY {}: {source} is empty",
                instruction.args
            );
            for file in files {
                assert!(
                    !ignore.excludes(&file),
                    ".dockerignore excludes {file}, which COPY {} copies",
                    instruction.args
                );
            }
        }
    }
    for local in [
        "target/release/cbc-transfer",
        "data/cbc-transfer.db",
        ".git/HEAD",
        "cbc-transfer.db",
        "cbc-transfer.db-wal",
        "examples/copy.db-shm",
        ".env",
    ] {
        assert!(
            ignore.excludes(local),
            ".dockerignore lets {local} into the build context"
        );
    }
}

#[test]
fn the_grace_period_outlasts_the_shutdown() {
    let Some(container) = container_environment() else {
        return;
    };
    let timeout_s = container
        .get("CBC_TRANSFER_SHUTDOWN_TIMEOUT_S")
        .cloned()
        .unwrap_or_else(|| serve_default("--shutdown-timeout-s"));
    let timeout = Duration::from_secs_f64(
        timeout_s
            .parse()
            .unwrap_or_else(|_| panic!("CBC_TRANSFER_SHUTDOWN_TIMEOUT_S {timeout_s:?}")),
    );
    // After the drain the server waits up to 2 s for the database to close
    // and 0.5 s for the runtime's threads.
    let needed = timeout + Duration::from_millis(2500);
    let grace = compose_duration(&string(&service()["stop_grace_period"]));
    assert!(
        grace > needed,
        "compose.yaml's stop_grace_period {grace:?} is not longer than the shutdown \
         ({timeout:?} drain + 2.5 s closing): Docker would SIGKILL a clean shutdown"
    );
    assert_eq!(
        string(&service()["restart"]),
        "unless-stopped",
        "compose.yaml's restart policy"
    );
}

#[test]
fn the_parsers_read_what_docker_reads() {
    assert_eq!(
        shell_words(r#"a "b c" 'd e' f\ g"#),
        ["a", "b c", "d e", "f g"]
    );
    assert_eq!(compose_duration("1m30s"), Duration::from_secs(90));
    assert_eq!(compose_duration("500ms"), Duration::from_millis(500));
    let ignore = DockerIgnore::parse("*\n!src/\n**/*.db\n");
    assert!(ignore.excludes("README.md"));
    assert!(!ignore.excludes("src/service/cli.rs"));
    assert!(ignore.excludes("src/a.db"));
    let file = Dockerfile::parse(
        "# syntax=docker/dockerfile:1\nFROM a:1-bookworm AS one\nRUN x && \\\n  # note\n  cargo build --release\n\
         FROM one\nENV A=1 B=\"two words\"\nenv C 3 4\nUSER 7:7\n",
    );
    assert_eq!(file.stages.len(), 2);
    assert_eq!(file.builder().label(), "one");
    assert_eq!(file.external_base(file.runtime()), "a:1-bookworm");
    let env = file.runtime().env();
    assert_eq!(
        (env["A"].as_str(), env["B"].as_str(), env["C"].as_str()),
        ("1", "two words", "3 4")
    );
}
