//! Learning: the replay store, the losses, the optimiser and the trainer thread.
pub mod losses;
pub mod optim;
pub mod replay;
pub mod trainer;
