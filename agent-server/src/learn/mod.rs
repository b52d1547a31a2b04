//! Learning: the replay store, the losses, the optimiser, the train-ratio limiter and
//! the trainer thread.
pub mod action_values;
pub mod actor_gradients;
pub mod augment;
pub mod imagine;
pub mod learner;
pub mod limiter;
pub mod losses;
pub mod optim;
pub mod replay;
pub mod sac;
pub mod trainer;
