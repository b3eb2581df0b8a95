//! docker/Dockerfile and docker/compose.yaml against the binary they run: there is no Docker
//! engine here, so check that every command, flag and `POSECAST_*` variable they use is one
//! `posecast` really accepts, and that ports and paths agree.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};
use std::process::Command;

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn read(rel: &str) -> String {
    std::fs::read_to_string(repo().join(rel)).unwrap_or_else(|e| panic!("{rel}: {e}"))
}

fn posecast(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_posecast")).args(args).output().unwrap()
}

fn help(subcommand: &str) -> String {
    let out = posecast(&[subcommand, "--help"]);
    assert!(out.status.success(), "posecast {subcommand} --help: {}", String::from_utf8_lossy(&out.stderr));
    String::from_utf8(out.stdout).unwrap()
}

/// Environment variables a help text lists (`[env: NAME=...]`).
fn help_env(help: &str) -> BTreeSet<String> {
    help.split("[env: ").skip(1).map(|s| s.split(['=', ']']).next().unwrap().to_string()).collect()
}

fn posecast_vars(text: &str) -> BTreeSet<String> {
    let mut out = BTreeSet::new();
    for (i, _) in text.match_indices("POSECAST_") {
        let name: String = text[i..].chars().take_while(|c| c.is_ascii_uppercase() || c.is_ascii_digit() || *c == '_').collect();
        out.insert(name);
    }
    out
}

/// Dockerfile instructions, continuation lines joined, comments dropped: (INSTRUCTION, rest).
fn instructions(dockerfile: &str) -> Vec<(String, String)> {
    let mut out = Vec::new();
    let mut current = String::new();
    for line in dockerfile.lines() {
        let t = line.trim();
        if t.starts_with('#') || (t.is_empty() && current.is_empty()) {
            continue;
        }
        if let Some(head) = t.strip_suffix('\\') {
            current.push_str(head);
            current.push(' ');
            continue;
        }
        current.push_str(t);
        let (inst, rest) = current.split_once(char::is_whitespace).unwrap_or((&current, ""));
        out.push((inst.to_uppercase(), rest.trim().to_string()));
        current.clear();
    }
    out
}

/// A JSON-array (exec form) argument list.
fn exec_form(rest: &str) -> Vec<String> {
    serde_json::from_str(rest).unwrap_or_else(|_| panic!("not exec form (a JSON array): {rest}"))
}

/// `KEY=value KEY2=value2` of an ENV instruction.
fn env_pairs(rest: &str) -> Vec<(String, String)> {
    rest.split_whitespace()
        .map(|kv| {
            let (k, v) = kv.split_once('=').unwrap_or_else(|| panic!("ENV without `=`: {kv}"));
            (k.to_string(), v.trim_matches('"').to_string())
        })
        .collect()
}

fn port_of(addr: &str) -> u16 {
    addr.rsplit(':').next().unwrap().trim_end_matches(|c: char| !c.is_ascii_digit()).parse().unwrap()
}

struct Compose {
    environment: BTreeMap<String, String>,
    ports: Vec<String>,
    context: String,
    dockerfile: String,
    text: String,
}

/// Just enough YAML for docker/compose.yaml: the one service's build, environment and ports.
fn compose() -> Compose {
    let text = read("docker/compose.yaml");
    let (mut environment, mut ports) = (BTreeMap::new(), Vec::new());
    let (mut context, mut dockerfile) = (String::new(), String::new());
    let mut section = "";
    let mut section_indent = 0;
    for line in text.lines() {
        let t = line.trim();
        if t.is_empty() || t.starts_with('#') {
            continue;
        }
        let indent = line.len() - line.trim_start().len();
        if !section.is_empty() && indent <= section_indent {
            section = "";
        }
        match t {
            "environment:" => (section, section_indent) = ("env", indent),
            "ports:" => (section, section_indent) = ("ports", indent),
            _ if section == "env" => {
                let (k, v) = t.split_once(':').unwrap();
                environment.insert(k.trim().to_string(), v.trim().trim_matches('"').to_string());
            }
            _ if section == "ports" => ports.push(t.trim_start_matches('-').trim().trim_matches('"').to_string()),
            _ => {
                if let Some(v) = t.strip_prefix("context:") {
                    context = v.trim().to_string();
                }
                if let Some(v) = t.strip_prefix("dockerfile:") {
                    dockerfile = v.trim().to_string();
                }
            }
        }
    }
    Compose { environment, ports, context, dockerfile, text }
}

#[test]
fn dockerfile_runs_the_server_with_flags_and_variables_it_accepts() {
    let df = read("docker/Dockerfile");
    let inst = instructions(&df);
    let all = |name: &str| inst.iter().filter(|(i, _)| i == name).map(|(_, r)| r.clone()).collect::<Vec<_>>();
    let serve_help = help("serve");
    let accepted = help_env(&serve_help);

    // The bases are arguments defaulting to the Rust builder and the slim runtime; one
    // runtime stage, and two ways to fill it: the binary built outside (what docker/test.sh
    // builds and tests), and the builder stage (the default, last target).
    let args: BTreeMap<String, String> =
        all("ARG").iter().filter_map(|a| a.split_once('=')).map(|(k, v)| (k.to_string(), v.to_string())).collect();
    assert_eq!(args.get("BUILDER_IMAGE").map(String::as_str), Some("rust:1-bookworm"), "{args:?}");
    assert_eq!(args.get("RUNTIME_IMAGE").map(String::as_str), Some("debian:bookworm-slim"), "{args:?}");
    let stages: Vec<(String, String)> = all("FROM")
        .iter()
        .map(|f| {
            let (base, name) = f.split_once(" AS ").unwrap_or_else(|| panic!("unnamed stage: FROM {f}"));
            (base.trim().to_string(), name.trim().to_string())
        })
        .collect();
    let stage = |name: &str| stages.iter().position(|(_, n)| n == name).unwrap_or_else(|| panic!("no stage {name}: {stages:?}"));
    assert_eq!(stages[stage("runtime-base")].0, "${RUNTIME_IMAGE}");
    assert_eq!(stages[stage("builder")].0, "${BUILDER_IMAGE}");
    assert_eq!(stages[stage("runtime-prebuilt")].0, "runtime-base");
    assert_eq!(stages.last().unwrap(), &("runtime-base".to_string(), "runtime".to_string()), "the default target");
    // A build of the prebuilt target (the legacy builder runs every stage before it) never
    // needs the builder's base.
    assert!(stage("runtime-prebuilt") < stage("builder"), "{stages:?}");
    let test_sh = read("docker/lib.sh");
    assert!(test_sh.contains("--target runtime-prebuilt") && test_sh.contains("RUNTIME_IMAGE="), "docker/lib.sh builds another target");
    let runs = all("RUN").join("\n");
    assert!(runs.contains("cargo build --release") && runs.contains("--no-default-features --features cli") && runs.contains("--locked"));
    assert!(runs.contains("libvulkan1") && runs.contains("mesa-vulkan-drivers"));

    // Every POSECAST_ variable is one `serve` reads.
    for var in posecast_vars(&df) {
        assert!(accepted.contains(&var), "Dockerfile sets {var}, which `posecast serve` does not read ({accepted:?})");
    }
    let env: BTreeMap<String, String> = all("ENV").iter().flat_map(|r| env_pairs(r)).collect();
    assert_eq!(env.get("NVIDIA_VISIBLE_DEVICES").map(String::as_str), Some("all"));
    let caps: BTreeSet<&str> = env["NVIDIA_DRIVER_CAPABILITIES"].split(',').collect();
    assert!(["compute", "utility", "graphics"].iter().all(|c| caps.contains(c)), "{caps:?}");

    // The command: `posecast serve`, every flag known.
    let mut cmd = exec_form(&all("ENTRYPOINT")[0]);
    cmd.extend(exec_form(&all("CMD")[0]));
    assert_eq!(&cmd[..2], ["posecast", "serve"], "{cmd:?}");
    for flag in cmd.iter().filter(|a| a.starts_with("--")) {
        let name = flag.split('=').next().unwrap();
        assert!(serve_help.contains(&format!("{name} ")), "serve has no flag {name}");
    }

    // Ports agree: EXPOSE, POSECAST_ADDR, the health check's URL.
    let expose: u16 = all("EXPOSE")[0].trim_end_matches("/tcp").parse().unwrap();
    assert_eq!(port_of(&env["POSECAST_ADDR"]), expose);
    let hc = all("HEALTHCHECK")[0].clone();
    let hc_cmd = exec_form(hc.split_once("CMD").unwrap().1.trim());
    assert_eq!(&hc_cmd[..2], ["posecast", "healthcheck"], "{hc_cmd:?}");
    let hc_help = help("healthcheck");
    for flag in hc_cmd.iter().filter(|a| a.starts_with("--")) {
        assert!(hc_help.contains(&format!("{flag} ")), "healthcheck has no flag {flag}");
    }
    match hc_cmd.iter().position(|a| a == "--url") {
        Some(i) => {
            let url = &hc_cmd[i + 1];
            assert!(url.ends_with("/healthz"), "{url}");
            assert_eq!(port_of(url.trim_end_matches("/healthz")), expose);
        }
        // No --url: the check probes the port of POSECAST_ADDR (the image's, or one given to
        // `docker run -e`), which a check against a port where nothing listens shows.
        None => {
            let out = Command::new(env!("CARGO_BIN_EXE_posecast"))
                .args(&hc_cmd[1..])
                .args(["--timeout-s", "1"])
                .env("POSECAST_ADDR", "0.0.0.0:9")
                .output()
                .unwrap();
            let err = String::from_utf8_lossy(&out.stderr);
            assert!(!out.status.success() && err.contains("127.0.0.1:9"), "{err}");
        }
    }

    // Weights: the repository's weights/ copied into the image. Unless the image names its
    // own (POSECAST_WEIGHTS, which must then be a file the copy holds), the binary's defaults,
    // relative to the working directory, must all land in the copy: every shipped model.
    let copies = all("COPY");
    let weights_copy = copies.iter().find(|c| c.contains("weights/")).expect("a COPY of weights/");
    let parts: Vec<&str> = weights_copy.split_whitespace().filter(|p| !p.starts_with("--")).collect();
    let (src, dst) = (parts[0], parts[1]);
    assert!(repo().join(src).is_dir(), "{src} is not a directory of the repository");
    let in_copy = |path: &Path| -> PathBuf {
        let under = path.strip_prefix(dst).unwrap_or_else(|_| panic!("{} is not under {dst}", path.display()));
        repo().join(src).join(under)
    };
    match env.get("POSECAST_WEIGHTS") {
        Some(wpath) => assert!(in_copy(Path::new(wpath)).exists(), "POSECAST_WEIGHTS {wpath} is not in the copy of {src}"),
        None => {
            // The runtime stages' working directory: runtime-base's.
            let mut stage_name = String::new();
            let mut workdir = None;
            for (i, rest) in &inst {
                if i == "FROM" {
                    stage_name = rest.split_once(" AS ").map(|(_, n)| n.trim().to_string()).unwrap_or_default();
                } else if i == "WORKDIR" && stage_name == "runtime-base" {
                    workdir = Some(rest.clone());
                }
            }
            let workdir = workdir.expect("a WORKDIR in runtime-base");
            let weights_help = serve_help.split("--weights").nth(1).unwrap();
            let defaults = weights_help.split("[default: ").nth(1).unwrap().split(']').next().unwrap();
            let defaults: Vec<&str> = defaults.split_whitespace().collect();
            assert_eq!(defaults.len(), 2, "{defaults:?}");
            for d in defaults {
                let file = in_copy(&Path::new(&workdir).join(d));
                assert!(file.is_file(), "the default weights {d} (from {workdir}) are not in the repository: {}", file.display());
            }
        }
    }

    // A non-root user runs it.
    let user = all("USER");
    assert!(user.last().is_some_and(|u| u != "root" && u != "0"), "{user:?}");

    // The binary accepts every variable's value: with the image's environment it gets as far
    // as looking for the weights (an invalid value would stop clap or the option checks first).
    let out = Command::new(env!("CARGO_BIN_EXE_posecast"))
        .arg("serve")
        .envs(env.iter().filter(|(k, _)| k.starts_with("POSECAST_")))
        .env("POSECAST_WEIGHTS", "/nonexistent/w.safetensors")
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains("/nonexistent/w.safetensors") && err.contains("not found"), "{err}");
}

#[test]
fn compose_builds_the_dockerfile_and_sets_only_known_variables() {
    let c = compose();
    let accepted = help_env(&help("serve"));
    for var in posecast_vars(&c.text) {
        assert!(accepted.contains(&var), "compose sets {var}, which `posecast serve` does not read");
    }
    let dir = repo().join("docker");
    assert!(dir.join(&c.context).join(&c.dockerfile).is_file(), "build {} / {}", c.context, c.dockerfile);
    let expose: u16 =
        instructions(&read("docker/Dockerfile")).iter().find(|(i, _)| i == "EXPOSE").map(|(_, r)| r.parse().unwrap()).unwrap();
    assert!(!c.ports.is_empty());
    for p in &c.ports {
        assert_eq!(port_of(p), expose, "ports entry {p}: the container side must be the exposed port");
    }
    if let Some(addr) = c.environment.get("POSECAST_ADDR") {
        assert_eq!(port_of(addr), expose);
    }
    // The server's own drain limit ends before compose's SIGKILL.
    let grace: f64 = c
        .text
        .lines()
        .find_map(|l| l.trim().strip_prefix("stop_grace_period:"))
        .expect("stop_grace_period")
        .trim()
        .trim_end_matches('s')
        .parse()
        .unwrap();
    let drain: f64 = c.environment["POSECAST_SHUTDOWN_TIMEOUT_S"].parse().unwrap();
    assert!(drain < grace, "drain limit {drain} s must end before the {grace} s grace period");
    // GPU reservation for NVIDIA's container toolkit.
    assert!(c.text.contains("driver: nvidia") && c.text.contains("capabilities: [gpu]"));
    // Its values pass the binary's checks too.
    let out = Command::new(env!("CARGO_BIN_EXE_posecast"))
        .arg("serve")
        .envs(c.environment.iter().filter(|(k, _)| k.starts_with("POSECAST_")))
        .env("POSECAST_WEIGHTS", "/nonexistent/w.safetensors")
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("not found"), "{err}");
}

#[test]
fn healthcheck_fails_without_a_server() {
    // Port 9 on loopback: nothing listens there in a test environment.
    let out = posecast(&["healthcheck", "--url", "http://127.0.0.1:9/healthz", "--timeout-s", "1"]);
    assert!(!out.status.success());
}
