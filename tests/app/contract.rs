//! The OpenAPI document and the server, held to each other at every bound
//! the document states. The document is generated from the Rust types; this
//! test reads the bounds from the document a real server serves (never
//! from a list of its own) and probes that server over HTTP with each
//! bounded field set at its bound (the server must take it: no 400) and
//! just beyond (the server must refuse it with 400, naming the field). A
//! bound the document states but the server does not enforce fails, and so
//! does a bound the server enforces more tightly than the document says.
//! schemathesis (`python_clients.rs`) fuzzes the rest of the contract.

use crate::support;

use serde_json::{json, Map, Value};
use support::{client, get_json, Scratch, Server};

/// Where a bounded value goes in a request.
#[derive(Debug, Clone)]
enum Slot {
    /// A property of the body, by its path of keys.
    Body(Vec<String>),
    /// A query parameter.
    Query(String),
}

/// One documented bound, and the values that probe it.
#[derive(Debug)]
struct Probe {
    /// The operation, e.g. `POST /v1/solve`.
    method: &'static str,
    path: &'static str,
    slot: Slot,
    /// The value at the bound (taken) and beyond it (refused).
    at: Value,
    beyond: Value,
    /// The bound, for messages.
    what: String,
}

/// The values at and beyond each numeric or length bound of `schema`.
fn bounds_of(schema: &Value) -> Vec<(Value, Value, String)> {
    let integer = schema["type"] == "integer"
        || schema["type"]
            .as_array()
            .is_some_and(|t| t.contains(&json!("integer")));
    let step = |bound: f64| {
        if integer {
            1.0
        } else {
            (bound.abs() * 1e-6).max(1e-6)
        }
    };
    let number = |v: f64| {
        if integer {
            json!(v as i64)
        } else {
            json!(v)
        }
    };
    let mut out = Vec::new();
    if let Some(m) = schema["minimum"].as_f64() {
        out.push((number(m), number(m - step(m)), format!("minimum {m}")));
    }
    if let Some(m) = schema["maximum"].as_f64() {
        out.push((number(m), number(m + step(m)), format!("maximum {m}")));
    }
    if let Some(m) = schema["exclusiveMinimum"].as_f64() {
        out.push((
            number(m + step(m)),
            number(m),
            format!("exclusiveMinimum {m}"),
        ));
    }
    if let Some(n) = schema["maxLength"].as_u64() {
        let s = |k: u64| json!("a".repeat(k as usize));
        out.push((s(n), s(n + 1), format!("maxLength {n}")));
    }
    if let Some(n) = schema["minLength"].as_u64().filter(|&n| n > 0) {
        let s = |k: u64| json!("a".repeat(k as usize));
        out.push((s(n), s(n - 1), format!("minLength {n}")));
    }
    out
}

/// Follows a `$ref`, a one-element `oneOf` (a described or nullable
/// reference), to the schema meant.
fn resolve<'a>(doc: &'a Value, schema: &'a Value) -> &'a Value {
    let schema = match schema["oneOf"].as_array() {
        Some(alts) => alts.iter().find(|a| a["type"] != "null").unwrap_or(schema),
        None => schema,
    };
    match schema["$ref"].as_str() {
        Some(r) => resolve(
            doc,
            &doc["components"]["schemas"][r.trim_start_matches("#/components/schemas/")],
        ),
        None => schema,
    }
}

/// Every bounded scalar property reachable from the body schema `name`
/// through nested objects: its key path and bounds.
fn body_bounds(doc: &Value, name: &str) -> Vec<(Vec<String>, Value, Value, String)> {
    fn walk(
        doc: &Value,
        schema: &Value,
        prefix: &[String],
        out: &mut Vec<(Vec<String>, Value, Value, String)>,
    ) {
        let schema = resolve(doc, schema);
        let Some(properties) = schema["properties"].as_object() else {
            return;
        };
        for (key, property) in properties {
            let mut path = prefix.to_vec();
            path.push(key.clone());
            let property = resolve(doc, property);
            if property["properties"].is_object() {
                // `track` and `schedule` are the inputs, probed by the
                // tracks' own tests; the option blocks are probed here.
                if !matches!(key.as_str(), "track" | "schedule") {
                    walk(doc, property, &path, out);
                }
                continue;
            }
            for (at, beyond, what) in bounds_of(property) {
                out.push((path.clone(), at, beyond, what));
            }
        }
    }
    let mut out = Vec::new();
    walk(doc, &doc["components"]["schemas"][name], &[], &mut out);
    out
}

/// A request body every rule beyond the schema is content with, whatever
/// the probed value: a two-link chain (so that the shortest documented
/// length has links of the smallest length), the tip on the neutral
/// straight line of the chain's length, and a cheap closed-form method.
fn job_body(set: &Map<String, Value>) -> Value {
    let length = set
        .get("length_mm")
        .and_then(Value::as_f64)
        .filter(|l| *l > 0.0 && *l <= 1e4)
        .unwrap_or(20.0);
    let links = set.get("links").cloned().unwrap_or(json!(2));
    json!({
        "track": {"t": [0, 0.5, 1], "x": [0, 0, 0], "y": [length, length, length]},
        "links": links,
        "length_mm": length,
        "method": "constant-curvature",
    })
}

fn actuator_body() -> Value {
    json!({"name": "probe", "length_mm": 20, "width_mm": 3, "thickness_mm": 0.17, "links": 2})
}

/// Sets `path` in `body` to `value`, making the objects on the way as the
/// document's defaults have them (an object with required fields, such as
/// `angleopt.adaptive`, cannot start empty).
fn set_path(doc: &Value, schema: &str, body: &mut Value, path: &[String], value: Value) {
    let mut at = body;
    let mut schema = resolve(doc, &doc["components"]["schemas"][schema]);
    for key in &path[..path.len() - 1] {
        let property = &schema["properties"][key.as_str()];
        let start = match &property["default"] {
            Value::Object(d) => Value::Object(d.clone()),
            _ => json!({}),
        };
        schema = resolve(doc, property);
        at = at
            .as_object_mut()
            .unwrap()
            .entry(key.clone())
            .or_insert(start);
    }
    at[path.last().unwrap().as_str()] = value;
}

/// The request for a probe with `value` in its slot: the body and the
/// query string.
fn request(doc: &Value, probe: &Probe, value: &Value) -> (Option<Value>, String) {
    let scalar = |v: &Value| match v {
        Value::String(s) => s.clone(),
        other => other.to_string(),
    };
    match (&probe.slot, probe.path) {
        (Slot::Body(path), "/v1/actuators") => {
            let mut body = actuator_body();
            set_path(doc, "ActuatorSpec", &mut body, path, value.clone());
            (Some(body), String::new())
        }
        (Slot::Body(path), _) => {
            let mut set = Map::new();
            set.insert(path.join("."), value.clone());
            let mut body = job_body(&set);
            set_path(doc, "JobSpec", &mut body, path, value.clone());
            (Some(body), String::new())
        }
        (Slot::Query(name), "/v1/solve") => {
            let mut set = Map::new();
            set.insert(name.clone(), value.clone());
            let mut body = job_body(&set);
            // The parameter is given once, in the query.
            body.as_object_mut().unwrap().remove(name);
            (Some(body), format!("?{name}={}", scalar(value)))
        }
        (Slot::Query(name), _) => (None, format!("?{name}={}", scalar(value))),
    }
}

#[tokio::test]
async fn every_documented_bound_is_the_servers_bound() {
    let scratch = Scratch::new("contract");
    let server = Server::start(&scratch, &[]);
    let http = client();
    let doc = get_json(&http, &server, "/openapi.json").await;

    // Every reference resolves (a client generator stops at the first
    // that does not).
    fn refs(v: &Value, out: &mut Vec<String>) {
        match v {
            Value::Object(m) => {
                if let Some(Value::String(r)) = m.get("$ref") {
                    out.push(r.clone());
                }
                m.values().for_each(|v| refs(v, out));
            }
            Value::Array(a) => a.iter().for_each(|v| refs(v, out)),
            _ => {}
        }
    }
    let mut all = Vec::new();
    refs(&doc, &mut all);
    for r in &all {
        let pointer = r.trim_start_matches('#');
        assert!(doc.pointer(pointer).is_some(), "dangling reference {r}");
    }
    assert!(all.len() > 50, "{} references", all.len());

    let mut probes = Vec::new();
    for (method, path, schema) in [
        ("POST", "/v1/solve", "JobSpec"),
        ("POST", "/v1/actuators", "ActuatorSpec"),
    ] {
        for (keys, at, beyond, what) in body_bounds(&doc, schema) {
            probes.push(Probe {
                method,
                path,
                slot: Slot::Body(keys),
                at,
                beyond,
                what,
            });
        }
    }
    // Every bounded query parameter of every operation (result ranges on a
    // job that does not exist: a bad parameter is 400 before the lookup,
    // a good one 404 after it).
    for (path, method, lookup) in [
        ("/v1/solve", "post", "/v1/solve"),
        ("/v1/jobs", "get", "/v1/jobs"),
        ("/v1/actuators", "get", "/v1/actuators"),
        (
            "/v1/jobs/{id}/result",
            "get",
            "/v1/jobs/00000000-0000-0000-0000-000000000000/result",
        ),
    ] {
        let operation = &doc["paths"][path][method];
        for parameter in operation["parameters"].as_array().unwrap() {
            if parameter["in"] != "query" {
                continue;
            }
            let name = parameter["name"].as_str().unwrap().to_string();
            for (at, beyond, what) in bounds_of(resolve(&doc, &parameter["schema"])) {
                probes.push(Probe {
                    method: if method == "post" { "POST" } else { "GET" },
                    path: Box::leak(lookup.to_string().into_boxed_str()),
                    slot: Slot::Query(name.clone()),
                    at,
                    beyond,
                    what,
                });
            }
        }
    }
    // The walk found the bounds the handwritten document used to list (a
    // walk that finds nothing would pass vacuously).
    let probed: Vec<String> = probes
        .iter()
        .map(|p| match &p.slot {
            Slot::Body(k) => k.join("."),
            Slot::Query(q) => format!("?{q}"),
        })
        .collect();
    for expected in [
        "links",
        "length_mm",
        "actuator_id",
        "angleopt.max_iterations",
        "angleopt.tip_tolerance_mm",
        "angleopt.adaptive.q0_rad_per_s",
        "baseline.dls_damping_mm",
        "track_options.profile_terms",
        "track_options.min_frames",
        "name",
        "width_mm",
        "?limit",
        "?from",
        "?noise_mm",
    ] {
        assert!(
            probed.iter().any(|p| p == expected),
            "no bound found for {expected}: {probed:?}"
        );
    }

    let mut failures = Vec::new();
    for probe in &probes {
        let leaf = match &probe.slot {
            Slot::Body(k) => k.last().unwrap().clone(),
            Slot::Query(q) => q.clone(),
        };
        for (value, taken) in [(&probe.at, true), (&probe.beyond, false)] {
            let (body, query) = request(&doc, probe, value);
            let url = server.url(&format!("{}{query}", probe.path));
            let builder = match probe.method {
                "POST" => http.post(url),
                _ => http.get(url),
            };
            let builder = match &body {
                Some(b) => builder.json(b),
                None => builder,
            };
            let response = builder.send().await.unwrap();
            let status = response.status().as_u16();
            let answer: Value = response.json().await.unwrap_or(Value::Null);
            let field = answer["error"]["field"].as_str().unwrap_or("");
            let ok = if taken {
                status != 400
            } else {
                status == 400 && field.ends_with(&leaf)
            };
            if !ok {
                failures.push(format!(
                    "{} {} {:?} = {value} ({}, {}): {status} {answer}",
                    probe.method,
                    probe.path,
                    probe.slot,
                    probe.what,
                    if taken {
                        "documented as valid"
                    } else {
                        "documented as invalid"
                    }
                ));
            }
        }
    }
    assert!(
        failures.is_empty(),
        "{} of {} probes disagree with the document:\n{}",
        failures.len(),
        probes.len() * 2,
        failures.join("\n")
    );
    println!("{} bounds probed both ways", probes.len());
}
