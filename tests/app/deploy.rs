//! The deployment files against the binary they deploy: the Kubernetes
//! manifests in `deploy/k8s/` (parsed, and held to the server's own flags,
//! routes and shutdown timing), the Dockerfile and its health check, and
//! `eapshape probe`, which that health check runs.

use std::path::Path;
use std::process::Command;

use serde::Deserialize;
use serde_json::Value;

use crate::support::{Scratch, Server};
use eapshape::config::ServeConfig;

fn root() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR"))
}

/// Every document of every manifest, as JSON values.
fn manifests() -> Vec<Value> {
    let dir = root().join("deploy/k8s");
    let mut docs = Vec::new();
    let mut files: Vec<_> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "yaml"))
        .collect();
    files.sort();
    for path in files {
        let text = std::fs::read_to_string(&path).unwrap();
        for doc in serde_yaml::Deserializer::from_str(&text) {
            let yaml = serde_yaml::Value::deserialize(doc)
                .unwrap_or_else(|e| panic!("{}: {e}", path.display()));
            docs.push(serde_json::to_value(yaml).unwrap());
        }
    }
    docs
}

fn of_kind<'a>(docs: &'a [Value], kind: &str) -> Vec<&'a Value> {
    docs.iter().filter(|d| d["kind"] == kind).collect()
}

fn port_of(addr: &str) -> u64 {
    addr.rsplit_once(':').unwrap().1.parse().unwrap()
}

#[test]
fn the_kubernetes_manifests_match_the_binary() {
    let docs = manifests();
    let [deployment] = of_kind(&docs, "Deployment")[..] else {
        panic!("one Deployment expected")
    };
    let spec = &deployment["spec"];
    assert!(
        spec["replicas"].as_u64().unwrap() >= 2,
        "at least two replicas"
    );
    let pod = &spec["template"];
    let labels = &pod["metadata"]["labels"];
    assert_eq!(&spec["selector"]["matchLabels"], labels);
    let [container] = &pod["spec"]["containers"].as_array().unwrap()[..] else {
        panic!("one container expected")
    };
    assert_eq!(container["args"][0], "serve");

    // Every variable set is one the server reads (or the log filter).
    let known = ServeConfig::env_names();
    let env: Vec<&Value> = container["env"].as_array().unwrap().iter().collect();
    let value = |name: &str| {
        env.iter()
            .find(|e| e["name"] == name)
            .and_then(|e| e["value"].as_str())
            .unwrap_or_else(|| panic!("{name} is not set"))
    };
    for e in &env {
        let name = e["name"].as_str().unwrap();
        assert!(
            known.iter().any(|k| k == name) || name == "RUST_LOG",
            "{name} is not read by eapshape serve (it reads {known:?})"
        );
    }
    // The flags those values feed parse as the server would parse them.
    let flags: Vec<String> = env
        .iter()
        .filter_map(|e| Some((e["name"].as_str()?, e["value"].as_str()?)))
        .filter_map(|(name, v)| {
            let flag = match name {
                "EAPSHAPE_HTTP_ADDR" => "--http-addr",
                "EAPSHAPE_GRPC_ADDR" => "--grpc-addr",
                "EAPSHAPE_GRACE_S" => "--grace-s",
                "EAPSHAPE_LEASE_S" => "--lease-s",
                "EAPSHAPE_QUEUE_LIMIT" => "--queue-limit",
                _ => return None,
            };
            Some([flag.to_string(), v.to_string()])
        })
        .flatten()
        .collect();
    let config = ServeConfig::from_flags(&flags).expect("the manifest's values parse");

    // Ports: the container's named ports are the addresses the server binds.
    let port = |name: &str| {
        container["ports"]
            .as_array()
            .unwrap()
            .iter()
            .find(|p| p["name"] == name)
            .and_then(|p| p["containerPort"].as_u64())
            .unwrap_or_else(|| panic!("no container port {name}"))
    };
    assert_eq!(port("http"), u64::from(config.http_addr.port()));
    assert_eq!(port("grpc"), u64::from(config.grpc_addr.port()));
    assert_eq!(port("http"), port_of(value("EAPSHAPE_HTTP_ADDR")));
    assert!(
        config.http_addr.ip().is_unspecified(),
        "bind beyond loopback in a pod"
    );

    // Probes: the server's own routes, on its HTTP port.
    for (probe, path) in [("livenessProbe", "/healthz"), ("readinessProbe", "/readyz")] {
        let get = &container[probe]["httpGet"];
        assert_eq!(get["path"], path, "{probe}");
        assert_eq!(get["port"], "http", "{probe}");
        assert!(
            eapshape::http::ROUTES
                .iter()
                .any(|(r, m)| *r == path && m.contains(&"get")),
            "{path} is not a route"
        );
    }

    // Shutdown: the kubelet waits longer than the jobs' grace and the
    // front ends' drain together.
    let termination = pod["spec"]["terminationGracePeriodSeconds"]
        .as_f64()
        .unwrap();
    let needed = (config.grace() + eapshape::server::FRONT_END_DRAIN).as_secs_f64();
    assert!(termination > needed, "{termination} s ≤ {needed} s");

    // Resources, and a locked-down container.
    for kind in ["requests", "limits"] {
        for what in ["cpu", "memory"] {
            assert!(
                container["resources"][kind][what].is_string(),
                "resources.{kind}.{what}"
            );
        }
    }
    assert_eq!(pod["spec"]["securityContext"]["runAsNonRoot"], true);
    assert_eq!(container["securityContext"]["readOnlyRootFilesystem"], true);
    assert_eq!(
        container["securityContext"]["allowPrivilegeEscalation"],
        false
    );

    // One Secret, holding the database URL and nothing else, which is what
    // the container takes from it.
    let [secret] = of_kind(&docs, "Secret")[..] else {
        panic!("one Secret expected")
    };
    let keys: Vec<&String> = secret["stringData"].as_object().unwrap().keys().collect();
    assert_eq!(keys, ["DATABASE_URL"]);
    let from_secrets: Vec<&Value> = env
        .iter()
        .filter(|e| !e["valueFrom"]["secretKeyRef"].is_null())
        .copied()
        .collect();
    assert_eq!(from_secrets.len(), 1);
    assert_eq!(from_secrets[0]["name"], "DATABASE_URL");
    let reference = &from_secrets[0]["valueFrom"]["secretKeyRef"];
    assert_eq!(reference["name"], secret["metadata"]["name"]);
    assert_eq!(reference["key"], "DATABASE_URL");

    // A Service per protocol, onto the container's named ports.
    let services = of_kind(&docs, "Service");
    for name in ["http", "grpc"] {
        let service = services
            .iter()
            .find(|s| s["spec"]["ports"][0]["targetPort"] == name)
            .unwrap_or_else(|| panic!("no Service for {name}"));
        assert_eq!(&service["spec"]["selector"], labels);
        assert_eq!(
            service["spec"]["ports"][0]["port"].as_u64(),
            Some(port(name))
        );
    }
    assert_eq!(services.len(), 2);

    // A disruption budget that keeps a replica up and lets a drain proceed.
    let [pdb] = of_kind(&docs, "PodDisruptionBudget")[..] else {
        panic!("one PodDisruptionBudget expected")
    };
    assert_eq!(&pdb["spec"]["selector"]["matchLabels"], labels);
    let min = pdb["spec"]["minAvailable"].as_u64().unwrap();
    assert!(min >= 1 && min < spec["replicas"].as_u64().unwrap());

    // Keys: the server is not told to run open, so the first key comes
    // from the one Job, which runs the CLI on the same database Secret.
    assert!(
        env.iter()
            .all(|e| e["name"] != "EAPSHAPE_ALLOW_UNAUTHENTICATED"),
        "the pods must not run open"
    );
    let [job] = of_kind(&docs, "Job")[..] else {
        panic!("one Job (the first API key) expected")
    };
    let keys_container = &job["spec"]["template"]["spec"]["containers"][0];
    assert_eq!(keys_container["image"], container["image"]);
    let args: Vec<&str> = keys_container["args"]
        .as_array()
        .unwrap()
        .iter()
        .map(|a| a.as_str().unwrap())
        .collect();
    assert_eq!(args[..2], ["keys", "create"]);
    <eapshape::cli::Cli as clap::Parser>::try_parse_from(
        std::iter::once("eapshape").chain(args.iter().copied()),
    )
    .expect("the Job's arguments parse as the CLI's");
    assert_eq!(
        keys_container["env"][0]["valueFrom"]["secretKeyRef"],
        *reference
    );
    assert_eq!(
        job["spec"]["template"]["spec"]["securityContext"]["runAsNonRoot"],
        true
    );
}

#[test]
fn the_dockerfile_pins_its_bases_and_checks_health_with_the_binary() {
    let text = std::fs::read_to_string(root().join("Dockerfile")).unwrap();
    for from in text.lines().filter(|l| l.starts_with("FROM ")) {
        let image = from.split_whitespace().nth(1).unwrap();
        let tag = image.split_once(':').map(|(_, t)| t).unwrap_or("");
        assert!(
            tag.chars().next().is_some_and(|c| c.is_ascii_digit()) && tag != "latest",
            "{from}: pin the base image to a version"
        );
    }
    let health = text
        .lines()
        .skip_while(|l| !l.starts_with("HEALTHCHECK"))
        .take(2)
        .collect::<String>();
    assert!(
        health.contains(r#"["eapshape", "probe", "http://127.0.0.1:8080/healthz"]"#),
        "{health}"
    );
    assert!(text.contains("EAPSHAPE_HTTP_ADDR=0.0.0.0:8080"));
    let ignore = std::fs::read_to_string(root().join(".dockerignore")).unwrap();
    assert!(ignore.lines().any(|l| l.trim() == "target/"));
}

#[test]
fn probe_exits_0_on_a_healthy_server_and_1_otherwise() {
    let scratch = Scratch::new("probe");
    let server = Server::start(&scratch, &[]);
    let probe = |url: &str| {
        Command::new(env!("CARGO_BIN_EXE_eapshape"))
            .args(["probe", url, "--timeout-s", "5"])
            .output()
            .unwrap()
    };
    for path in ["/healthz", "/readyz"] {
        let out = probe(&format!("{}{path}", server.http));
        assert!(out.status.success(), "{path}: {out:?}");
    }
    // A route that answers 404, a port nobody listens on, a bad URL.
    assert_eq!(
        probe(&format!("{}/nope", server.http)).status.code(),
        Some(1)
    );
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    let refused = probe(&format!("http://127.0.0.1:{port}/healthz"));
    assert_eq!(refused.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&refused.stderr).contains("refused"));
    let bad = probe("localhost:8080/healthz");
    assert_eq!(bad.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&bad.stderr).contains("url"));
}
