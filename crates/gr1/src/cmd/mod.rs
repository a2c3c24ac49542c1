//! One module per subcommand.

pub mod bench;
pub mod compare;
pub mod config;
pub mod convert;
pub mod predict;
