//! gr1-policy's integration tests, one binary: the policy's history rules and the openpi
//! server.

mod common;
mod hostile;
mod policy;
mod server;
