//! The OpenAPI document (`GET /openapi.json`), generated from the code
//! rather than written beside it: every schema from the Rust type that is
//! parsed or serialised (their `ToSchema` derives, whose constraints are
//! the ones the validation enforces), every operation from its handler's
//! `#[utoipa::path]`.
//!
//! The answers that every route shares are added here by rule, so that no
//! route can forget one: 406 everywhere; 400, 401, 429, 500 and 503 on the
//! `/v1` routes, which also carry the bearer-key requirement; 404 where the
//! path names a resource; 413 and 415 where a body is read. Tests hold the
//! document to the router (every route, every method: `tests/app/http.rs`)
//! and probe a server at each documented bound (`tests/app/contract.rs`);
//! schemathesis holds the server to the document.

use std::collections::BTreeSet;
use std::sync::LazyLock;

use serde_json::{Map, Value};

use utoipa::openapi::path::Operation;
use utoipa::openapi::response::{Response, ResponseBuilder};
use utoipa::openapi::security::{HttpAuthScheme, HttpBuilder, SecurityRequirement, SecurityScheme};
use utoipa::openapi::{ContentBuilder, HeaderBuilder, Ref, RefOr};
use utoipa::{Modify, OpenApi, PartialSchema, ToSchema};

use super::error::ErrorBody;
use super::{actuators, jobs, ops};

/// The document as served, built once.
pub fn document() -> &'static str {
    static DOCUMENT: LazyLock<String> = LazyLock::new(|| {
        let mut doc = serde_json::to_value(ApiDoc::openapi()).expect("the document serialises");
        merge_flattened(&mut doc);
        prune_unreferenced(&mut doc);
        name_link_fields(&mut doc);
        doc.to_string()
    });
    &DOCUMENT
}

/// Writes each schema the derive made of a `#[serde(flatten)]` (an `allOf`
/// of object schemas) as the one object it is on the wire. The `allOf`
/// form cannot describe a closed type: under `additionalProperties: false`
/// (a `deny_unknown_fields` type) each part refuses the other parts'
/// fields, so no request would be valid; merged, the object is closed
/// over all of its fields.
fn merge_flattened(doc: &mut Value) {
    let components = doc["components"]["schemas"].clone();
    let Some(schemas) = doc["components"]["schemas"].as_object_mut() else {
        return;
    };
    for schema in schemas.values_mut() {
        let Some(parts) = schema.get("allOf").and_then(Value::as_array) else {
            continue;
        };
        let resolved: Option<Vec<&Value>> = parts
            .iter()
            .map(|part| object_part(part, &components))
            .collect();
        let Some(resolved) = resolved else { continue };
        let mut properties = Map::new();
        let mut required: Vec<Value> = Vec::new();
        let mut closed = false;
        for part in resolved {
            if let Some(p) = part.get("properties").and_then(Value::as_object) {
                properties.extend(p.clone());
            }
            if let Some(r) = part.get("required").and_then(Value::as_array) {
                required.extend(r.iter().cloned());
            }
            closed |= part.get("additionalProperties") == Some(&Value::Bool(false));
        }
        let mut merged = Map::new();
        merged.insert("type".into(), "object".into());
        if let Some(d) = schema.get("description") {
            merged.insert("description".into(), d.clone());
        }
        merged.insert("properties".into(), Value::Object(properties));
        if !required.is_empty() {
            merged.insert("required".into(), Value::Array(required));
        }
        if closed {
            merged.insert("additionalProperties".into(), Value::Bool(false));
        }
        *schema = Value::Object(merged);
    }
}

/// The object schema a part of an `allOf` stands for: itself, or the
/// component it refers to (directly, or as the derive writes a described
/// reference, a one-element `oneOf`); `None` if it is not an object.
fn object_part<'a>(part: &'a Value, components: &'a Value) -> Option<&'a Value> {
    let part = match part.get("oneOf").and_then(Value::as_array) {
        Some(one) if one.len() == 1 => &one[0],
        _ => part,
    };
    let part = match part.get("$ref").and_then(Value::as_str) {
        Some(r) => components.get(r.strip_prefix("#/components/schemas/")?)?,
        None => part,
    };
    (part.get("type").and_then(Value::as_str) == Some("object")).then_some(part)
}

/// Writes the fields of every response's links as OpenAPI names them:
/// utoipa 5.5 serialises its `Link` with the Rust names (`operation_id`,
/// `operation_ref`, `request_body`), which clients following links (the
/// stateful phase of schemathesis) do not read.
fn name_link_fields(doc: &mut Value) {
    let Some(paths) = doc["paths"].as_object_mut() else {
        return;
    };
    let operations = paths
        .values_mut()
        .filter_map(Value::as_object_mut)
        .flat_map(|item| item.values_mut());
    for operation in operations {
        let Some(responses) = operation["responses"].as_object_mut() else {
            continue;
        };
        for response in responses.values_mut() {
            let Some(links) = response.get_mut("links").and_then(Value::as_object_mut) else {
                continue;
            };
            for link in links.values_mut().filter_map(Value::as_object_mut) {
                for (rust, openapi) in [
                    ("operation_id", "operationId"),
                    ("operation_ref", "operationRef"),
                    ("request_body", "requestBody"),
                ] {
                    if let Some(v) = link.remove(rust) {
                        link.insert(openapi.to_string(), v);
                    }
                }
            }
        }
    }
}

/// Removes the schemas nothing refers to any more (the parts merged by
/// [`merge_flattened`]).
fn prune_unreferenced(doc: &mut Value) {
    fn refs(v: &Value, out: &mut BTreeSet<String>) {
        match v {
            Value::Object(m) => {
                if let Some(Value::String(r)) = m.get("$ref") {
                    if let Some(name) = r.strip_prefix("#/components/schemas/") {
                        out.insert(name.to_string());
                    }
                }
                m.values().for_each(|v| refs(v, out));
            }
            Value::Array(a) => a.iter().for_each(|v| refs(v, out)),
            _ => {}
        }
    }
    loop {
        let mut used = BTreeSet::new();
        refs(doc, &mut used);
        let Some(schemas) = doc["components"]["schemas"].as_object_mut() else {
            return;
        };
        let before = schemas.len();
        schemas.retain(|name, _| used.contains(name));
        if schemas.len() == before {
            return;
        }
    }
}

/// The name of the bearer-key security scheme.
const BEARER: &str = "bearer";

/// The document's parts: the handlers' operations, the schemas they reach,
/// and the answers added by [`SharedAnswers`].
#[derive(OpenApi)]
#[openapi(
    info(
        title = "eapshape",
        version = "1",
        description = "Whole shapes of bending soft (EAP) actuators from their tip tracks. \
            Units: mm, s, rad, V. Angles are absolute from +x; the neutral actuator lies \
            along +y. Every `/v1` request names its tenant with `Authorization: Bearer KEY` \
            (keys are made with `eapshape keys create`); a server on loopback with no keys \
            runs open. Every request body and listing is bounded: see the README's API \
            section for the rules the server enforces beyond this schema (equal track \
            lengths, strictly increasing times, tips within 10 lengths of the base, options \
            that fit the chain).",
        license(name = "MIT OR Apache-2.0"),
    ),
    paths(
        actuators::list,
        actuators::create,
        actuators::get,
        actuators::calibrate,
        actuators::model,
        jobs::list,
        jobs::submit,
        jobs::get,
        jobs::cancel,
        jobs::result,
        jobs::solve,
        jobs::plot,
        actuators::model_plot,
        ops::healthz,
        ops::readyz,
        ops::metrics,
        ops::openapi,
    ),
    // The schemas no body refers to, which the derive would not collect.
    components(schemas(ErrorBody, jobs::JobPlotFile)),
    modifiers(&SharedAnswers),
)]
struct ApiDoc;

/// Adds the answers and the security every route of a kind shares.
struct SharedAnswers;

/// A shared answer: its status, its name under `components/responses`,
/// and what it means.
struct Shared {
    status: &'static str,
    name: &'static str,
    description: &'static str,
    retry_after: bool,
}

const BAD_REQUEST: Shared = Shared {
    status: "400",
    name: "BadRequest",
    description: "malformed or out of range: the error names the field, line or frame",
    retry_after: false,
};
const UNAUTHENTICATED: Shared = Shared {
    status: "401",
    name: "Unauthenticated",
    description: "no API key, or an unknown or revoked one (WWW-Authenticate: Bearer)",
    retry_after: false,
};
const NOT_FOUND: Shared = Shared {
    status: "404",
    name: "NotFound",
    description: "no such resource (another tenant's is not found either)",
    retry_after: false,
};
const NOT_ACCEPTABLE: Shared = Shared {
    status: "406",
    name: "NotAcceptable",
    description: "the Accept header allows none of the formats this route answers in",
    retry_after: false,
};
const TOO_LARGE: Shared = Shared {
    status: "413",
    name: "TooLarge",
    description: "larger than the server takes (the message states the limit)",
    retry_after: false,
};
const UNSUPPORTED: Shared = Shared {
    status: "415",
    name: "UnsupportedMediaType",
    description: "a Content-Type or Content-Encoding this route does not read",
    retry_after: false,
};
const EXHAUSTED: Shared = Shared {
    status: "429",
    name: "ResourceExhausted",
    description: "the tenant's request rate, or the job queue (all of it or the tenant's \
                  share), is at its limit; retry after Retry-After seconds",
    retry_after: true,
};
const INTERNAL: Shared = Shared {
    status: "500",
    name: "Internal",
    description: "a failure on the server's side (its log has the detail under the request id)",
    retry_after: false,
};
const UNAVAILABLE: Shared = Shared {
    status: "503",
    name: "Unavailable",
    description: "shutting down or the database is unavailable; retry after Retry-After seconds",
    retry_after: true,
};

impl Shared {
    fn response(&self) -> Response {
        let mut answer = ResponseBuilder::new()
            .description(self.description)
            .content(
                "application/json",
                ContentBuilder::new()
                    .schema(Some(RefOr::Ref(Ref::from_schema_name(ErrorBody::name()))))
                    .build(),
            );
        if self.retry_after {
            answer = answer.header(
                "Retry-After",
                HeaderBuilder::new()
                    .schema(u32::schema())
                    .description(Some("seconds"))
                    .build(),
            );
        }
        answer.build()
    }

    /// Adds this answer to `operation` unless the route documents its own.
    fn add_to(&self, operation: &mut Operation) {
        operation
            .responses
            .responses
            .entry(self.status.to_string())
            .or_insert_with(|| RefOr::Ref(Ref::from_response_name(self.name)));
    }
}

impl Modify for SharedAnswers {
    fn modify(&self, doc: &mut utoipa::openapi::OpenApi) {
        let components = doc.components.get_or_insert_with(Default::default);
        for shared in [
            &BAD_REQUEST,
            &UNAUTHENTICATED,
            &NOT_FOUND,
            &NOT_ACCEPTABLE,
            &TOO_LARGE,
            &UNSUPPORTED,
            &EXHAUSTED,
            &INTERNAL,
            &UNAVAILABLE,
        ] {
            components
                .responses
                .insert(shared.name.to_string(), RefOr::T(shared.response()));
        }
        components.add_security_scheme(
            BEARER,
            SecurityScheme::Http(
                HttpBuilder::new()
                    .scheme(HttpAuthScheme::Bearer)
                    .description(Some("an API key made with `eapshape keys create`"))
                    .build(),
            ),
        );
        for (path, item) in doc.paths.paths.iter_mut() {
            let keyed = path.starts_with("/v1/");
            let names_resource = path.contains('{');
            for operation in [
                &mut item.get,
                &mut item.post,
                &mut item.put,
                &mut item.delete,
                &mut item.patch,
            ]
            .into_iter()
            .flatten()
            {
                NOT_ACCEPTABLE.add_to(operation);
                if keyed {
                    for shared in [
                        &BAD_REQUEST,
                        &UNAUTHENTICATED,
                        &EXHAUSTED,
                        &INTERNAL,
                        &UNAVAILABLE,
                    ] {
                        shared.add_to(operation);
                    }
                    operation.security =
                        Some(vec![SecurityRequirement::new(BEARER, Vec::<String>::new())]);
                }
                if names_resource {
                    NOT_FOUND.add_to(operation);
                }
                if operation.request_body.is_some() {
                    TOO_LARGE.add_to(operation);
                    UNSUPPORTED.add_to(operation);
                }
            }
        }
    }
}
