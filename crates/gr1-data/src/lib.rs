//! # gr1-data
//!
//! Data for GR-1: CALVIN episodes, Ego4D-style video clips and MCAP robot logs turned into
//! typed batches. Filled by the data issue; nothing here yet.
