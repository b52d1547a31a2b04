//! Weight publication, shared by the trainer and the acting engine: the trainer leaves
//! versioned snapshots in a mailbox, acting swaps the newest in between batches, and a
//! flag says when the trainer is inside a gradient step (the acting thread then does not
//! poll, so it never takes a core from training).
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Mutex;

use tch::{nn, Tensor};

/// A versioned copy of every weight of a `VarStore`.
pub struct Snapshot {
    pub version: u64,
    vars: Vec<(String, Tensor)>,
}

impl Snapshot {
    pub fn of(vs: &nn::VarStore, version: u64) -> Self {
        let vars = tch::no_grad(|| vs.variables().into_iter().map(|(name, t)| (name, t.detach().copy())).collect());
        Snapshot { version, vars }
    }

    /// Copies the weights into `vs`, which must hold the same variables.
    pub fn load_into(&self, vs: &nn::VarStore) {
        let mut dst = vs.variables();
        tch::no_grad(|| {
            for (name, src) in &self.vars {
                let t = dst.get_mut(name).expect("snapshot of a model with other variables");
                t.copy_(src);
            }
        });
    }
}

#[derive(Default)]
pub struct Publication {
    mailbox: Mutex<Option<Snapshot>>,
    /// The newest version handed out (acting may not have taken it yet).
    version: AtomicU64,
    trainer_busy: AtomicBool,
}

impl Publication {
    /// Publishes the weights `make` builds under the next version, replacing any snapshot
    /// acting has not taken yet; returns that version.
    pub fn publish(&self, make: impl FnOnce(u64) -> Snapshot) -> u64 {
        let version = self.version.fetch_add(1, Ordering::SeqCst) + 1;
        *self.mailbox.lock().expect("mailbox lock") = Some(make(version));
        version
    }

    /// The newest snapshot not taken yet; the lock is held only to move it out.
    pub fn take(&self) -> Option<Snapshot> {
        self.mailbox.lock().expect("mailbox lock").take()
    }

    pub fn version(&self) -> u64 {
        self.version.load(Ordering::SeqCst)
    }

    /// A resumed run goes on numbering from its checkpoint's version.
    pub fn resume_at(&self, version: u64) {
        self.version.store(version, Ordering::SeqCst);
    }

    pub fn set_trainer_busy(&self, busy: bool) {
        self.trainer_busy.store(busy, Ordering::Relaxed);
    }

    pub fn trainer_busy(&self) -> bool {
        self.trainer_busy.load(Ordering::Relaxed)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::{Device, Kind};

    #[test]
    fn versions_count_up_and_only_the_newest_snapshot_waits() {
        let p = Publication::default();
        p.resume_at(4);
        let vs = nn::VarStore::new(Device::Cpu);
        let _w = vs.root().zeros("w", &[2]);
        assert_eq!(p.publish(|v| Snapshot::of(&vs, v)), 5);
        assert_eq!(p.publish(|v| Snapshot::of(&vs, v)), 6);
        assert_eq!(p.take().map(|s| s.version), Some(6));
        assert!(p.take().is_none());
        assert_eq!(p.version(), 6);
    }

    #[test]
    fn snapshot_round_trips_weights() {
        let (a, b) = (nn::VarStore::new(Device::Cpu), nn::VarStore::new(Device::Cpu));
        let _wa = a.root().randn("w", &[3, 2], 0.0, 1.0);
        let _wb = b.root().zeros("w", &[3, 2]);
        Snapshot::of(&a, 1).load_into(&b);
        assert!(b.variables()["w"].equal(&a.variables()["w"]));
        assert_eq!(b.variables()["w"].kind(), Kind::Float);
    }
}
