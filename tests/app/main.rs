//! The application as its users meet it: the HTTP and gRPC APIs over real
//! sockets (the application started in-process on port 0, or as a real
//! process where a test needs to SIGKILL or SIGTERM it), the storage
//! contract on a real SQLite file and a real PostgreSQL, clients written
//! in Python, the CLI run as a process, the deployment files against the
//! binary, and the layering of the source.
//!
//! One test binary rather than one per file: each binary links the whole
//! crate, and on two cores the links cost more than the tests.

#[path = "../common/mod.rs"]
mod common;
mod support;

mod cli;
mod cli_model;
mod contract;
mod deploy;
mod grpc;
mod http;
mod layers;
mod outage;
mod pictures;
mod postgres;
mod python_clients;
mod results;
mod storage;
mod tenants;
