//! gr1-policy's integration tests, one binary: the policy's history rules and the openpi
//! server, and calvin_eval.py's merge of split evaluations.

mod calvin_eval;
mod common;
mod hostile;
mod policy;
mod server;
