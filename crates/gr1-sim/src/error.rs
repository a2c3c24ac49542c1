//! The errors of the world: a bad scene name, or a policy that failed during a rollout.

/// The error a [`crate::rollout::Controller`] returns: its own error, boxed.
pub type ControllerError = Box<dyn std::error::Error + Send + Sync>;

/// What can go wrong in the world.
#[derive(Debug, thiserror::Error)]
pub enum SimError {
    /// A set of scenes that is not made of the letters A, B, C, D.
    #[error("`{0}` is not a set of scenes (letters A, B, C, D)")]
    SceneSet(String),
    /// The policy failed to reset or to act.
    #[error("the policy failed at step {step} of subtask {subtask} (`{task}`): {source}")]
    Policy {
        /// The subtask of the chain (0-based).
        subtask: usize,
        /// Its task name.
        task: String,
        /// The step within the subtask (0 at the reset).
        step: usize,
        /// The policy's own error.
        source: ControllerError,
    },
}
