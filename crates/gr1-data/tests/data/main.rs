//! gr1-data's integration tests, one binary: the CALVIN reader on the committed fixture, the
//! CALVIN writer, scripts/calvin_collect.py's writer, MCAP logs and Ego4D-style clips.

mod calvin;
mod calvin_collect;
mod calvin_writer;
mod hostile;
mod lerobot;
mod logs_and_clips;
