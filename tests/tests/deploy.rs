//! deploy/k8s/ as a Kubernetes server would read it, without one (none can run here): every
//! manifest parses; every container runs the image `make image` builds, a command of the
//! release's bin/ and arguments the orchestrator's own parser accepts; every path the
//! arguments name lies on a volume that holds it (the Secret's keys, an emptyDir); /dev/shm is an
//! in-memory emptyDir with a size limit; the Service reaches the learner's listening port. The
//! commands themselves run for real in the release, image and Slurm tests.

use std::collections::BTreeMap;
use std::path::Path;

use clap::Parser;
use integration_tests::repo_root;
use serde::Deserialize;
use serde_yaml::Value;

/// Every document of every deploy/k8s/*.yaml, with its file's name.
fn manifests() -> Vec<(String, Value)> {
    let dir = repo_root().join("deploy/k8s");
    let mut files: Vec<_> = std::fs::read_dir(&dir)
        .expect("deploy/k8s")
        .flatten()
        .map(|e| e.path())
        .filter(|p| p.extension().is_some_and(|e| e == "yaml"))
        .collect();
    files.sort();
    let mut docs = Vec::new();
    for file in files {
        let text = std::fs::read_to_string(&file).expect("read manifest");
        let name = file
            .file_name()
            .expect("name")
            .to_string_lossy()
            .into_owned();
        for doc in serde_yaml::Deserializer::from_str(&text) {
            let value = Value::deserialize(doc)
                .unwrap_or_else(|e| panic!("{name} does not parse as YAML: {e}"));
            docs.push((name.clone(), value));
        }
    }
    docs
}

fn str_of<'a>(v: &'a Value, path: &[&str]) -> Option<&'a str> {
    path.iter().try_fold(v, |v, k| v.get(*k))?.as_str()
}

fn strings(v: Option<&Value>) -> Vec<String> {
    v.and_then(Value::as_sequence)
        .map(|s| {
            s.iter()
                .map(|x| match x {
                    Value::String(s) => s.clone(),
                    other => panic!("an argument that is not a string: {other:?}"),
                })
                .collect()
        })
        .unwrap_or_default()
}

/// The orchestrator parses `args` as its command line (the image's entrypoint).
fn assert_parses(what: &str, args: &[String]) {
    let argv = std::iter::once("orchestrator".to_string()).chain(args.iter().cloned());
    if let Err(e) = orchestrator::cli::Cli::try_parse_from(argv) {
        panic!("{what}: the orchestrator refuses {args:?}:\n{e}");
    }
}

/// A container's command: the image's entrypoint (orchestrator), or a binary of the release.
fn assert_command(what: &str, command: &[String]) {
    let Some((program, rest)) = command.split_first() else {
        return;
    };
    let bin = program
        .strip_prefix("/opt/ppo-iox/bin/")
        .unwrap_or_else(|| panic!("{what}: {program} is not a binary of the release's bin/"));
    assert!(
        ["orchestrator", "actor", "learner"].contains(&bin),
        "{what}: no binary {bin} in the release"
    );
    if bin == "orchestrator" {
        assert_parses(what, rest);
    }
}

/// The files a pod's volumes put at each mount path (None: a writable emptyDir, any file).
fn mounted(pod: &Value, container: &Value) -> BTreeMap<String, Option<Vec<String>>> {
    let volumes: BTreeMap<&str, &Value> = pod["volumes"]
        .as_sequence()
        .map(|vs| {
            vs.iter()
                .map(|v| (v["name"].as_str().expect("volume name"), v))
                .collect()
        })
        .unwrap_or_default();
    let mut out = BTreeMap::new();
    for m in container["volumeMounts"]
        .as_sequence()
        .into_iter()
        .flatten()
    {
        let name = m["name"].as_str().expect("mount name");
        let path = m["mountPath"].as_str().expect("mountPath").to_string();
        let files = volumes.get(name).and_then(|v| {
            v.get("secret").map(|s| {
                s["items"]
                    .as_sequence()
                    .expect("a Secret volume lists its items")
                    .iter()
                    .map(|i| i["path"].as_str().expect("item path").to_string())
                    .collect()
            })
        });
        out.insert(path, files);
    }
    out
}

#[test]
fn the_kubernetes_manifests_run_the_release_with_arguments_it_accepts() {
    let version = env!("CARGO_PKG_VERSION");
    let image = format!("localhost/ppo-iox:{version}");
    let docs = manifests();
    let kinds: Vec<&str> = docs
        .iter()
        .filter_map(|(_, d)| str_of(d, &["kind"]))
        .collect();
    for kind in ["StatefulSet", "Deployment", "Service"] {
        assert!(kinds.contains(&kind), "no {kind} in deploy/k8s: {kinds:?}");
    }
    let mut listen_port = None;
    let mut learner_labels = None;
    for (file, doc) in &docs {
        let kind = str_of(doc, &["kind"]).unwrap_or_default();
        if !matches!(kind, "StatefulSet" | "Deployment") {
            continue;
        }
        let pod = &doc["spec"]["template"]["spec"];
        let labels = &doc["spec"]["template"]["metadata"]["labels"];
        assert_eq!(
            &doc["spec"]["selector"]["matchLabels"], labels,
            "{file}: the selector picks the pods"
        );
        for c in pod["containers"].as_sequence().expect("containers") {
            let what = format!("{file} {kind} {}", c["name"].as_str().unwrap_or("?"));
            assert_eq!(c["image"].as_str(), Some(image.as_str()), "{what}");
            assert!(
                c["resources"]["requests"]["cpu"].as_str().is_some(),
                "{what}: resources"
            );
            let args = strings(c.get("args"));
            assert_command(&what, &strings(c.get("command")));
            assert_parses(&what, &args);
            let probe = &c["readinessProbe"];
            assert!(!probe.is_null(), "{what}: a readiness check");
            assert_command(&what, &strings(probe["exec"].get("command")));
            // Every absolute path the arguments name is on a volume that holds it.
            let mounts = mounted(pod, c);
            for path in args.iter().chain(&strings(probe["exec"].get("command"))) {
                if !path.starts_with('/') || path.starts_with("/opt/ppo-iox/") {
                    continue;
                }
                let (mount, files) = mounts
                    .iter()
                    .filter(|(m, _)| Path::new(path).starts_with(m.as_str()))
                    .max_by_key(|(m, _)| m.len())
                    .unwrap_or_else(|| panic!("{what}: {path} is on no volume"));
                if let Some(files) = files {
                    let rest = Path::new(path).strip_prefix(mount).expect("under mount");
                    let names = rest.to_string_lossy();
                    if !names.is_empty() {
                        assert!(
                            files.contains(&names.to_string()),
                            "{what}: {path}: {files:?}"
                        );
                    }
                }
            }
            let shm_volume = c["volumeMounts"]
                .as_sequence()
                .into_iter()
                .flatten()
                .find(|m| m["mountPath"] == "/dev/shm")
                .and_then(|m| m["name"].as_str());
            let shm = pod["volumes"]
                .as_sequence()
                .into_iter()
                .flatten()
                .find(|v| v["name"].as_str() == shm_volume && v["emptyDir"]["medium"] == "Memory");
            let shm = shm.unwrap_or_else(|| panic!("{what}: /dev/shm is an in-memory emptyDir"));
            assert!(
                shm["emptyDir"]["sizeLimit"].as_str().is_some(),
                "{what}: shm size limit"
            );
            if args.first().map(String::as_str) == Some("up") {
                let listen = args
                    .iter()
                    .skip_while(|a| *a != "--listen")
                    .nth(1)
                    .expect("the learner listens");
                let port: u64 = listen
                    .rsplit(':')
                    .next()
                    .and_then(|p| p.parse().ok())
                    .expect("port");
                let declared = c["ports"]
                    .as_sequence()
                    .into_iter()
                    .flatten()
                    .any(|p| p["containerPort"].as_u64() == Some(port));
                assert!(declared, "{what}: containerPort {port}");
                listen_port = Some((port, c["ports"].clone()));
                learner_labels = Some(labels.clone());
            }
        }
    }
    let (port, ports) = listen_port.expect("a container runs `up --listen`");
    let service = docs
        .iter()
        .find(|(_, d)| str_of(d, &["kind"]) == Some("Service"))
        .map(|(_, d)| d)
        .expect("Service");
    assert_eq!(
        Some(&service["spec"]["selector"]),
        learner_labels.as_ref(),
        "the Service selects the learner's pod"
    );
    let target = &service["spec"]["ports"][0]["targetPort"];
    let reaches = target.as_u64() == Some(port)
        || ports
            .as_sequence()
            .into_iter()
            .flatten()
            .any(|p| p["name"] == *target && p["containerPort"].as_u64() == Some(port));
    assert!(
        reaches,
        "the Service's targetPort {target:?} is the listener's {port}"
    );
    // The actors connect to the Service by its name and port.
    let name = str_of(service, &["metadata", "name"]).expect("service name");
    let connect = format!(
        "tls/{name}:{}",
        service["spec"]["ports"][0]["port"].as_u64().unwrap_or(0)
    );
    let joins = docs.iter().any(|(_, d)| {
        d["spec"]["template"]["spec"]["containers"]
            .as_sequence()
            .into_iter()
            .flatten()
            .any(|c| {
                strings(c.get("args"))
                    .windows(2)
                    .any(|w| w[0] == "--connect" && w[1] == connect)
            })
    });
    assert!(joins, "a join connects to {connect}");
}
