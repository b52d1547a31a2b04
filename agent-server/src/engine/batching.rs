//! Dynamic batching: an `Act` waits up to `act.batch_window_us` for other sessions'
//! `Act`s to share its forward pass, up to `act.max_batch` sessions, but only while some
//! other open session could still send one (it is neither in the batch nor owes an
//! `Observe`): a lone client never waits, and clients stepping their envs in lockstep
//! land in one pass. `Observe`, `Open` and `Close` that arrive meanwhile are served at
//! once, which lets their sessions' next `Act`s join. An `Act` that cannot join (one of
//! its sessions is in the batch already, or it would overfill it) is left for the next
//! round.
use std::collections::HashSet;
use std::sync::mpsc::Receiver;
use std::time::{Duration, Instant};

use super::{ActionOut, Command, Reply};
use crate::spec::RawObs;

/// One `Act` call: its reply and its items.
pub type Call = (Reply<Vec<ActionOut>>, Vec<(u64, RawObs)>);

/// What batching needs of the engine.
pub trait Host {
    /// Whether an open session outside `batch` could still send an Act now.
    fn others_may_act(&self, batch: &HashSet<u64>) -> bool;
    /// Serves a command other than an Act that joins the batch.
    fn serve(&mut self, cmd: Command);
}

pub struct Gathered {
    /// The calls of one forward pass, the first one first.
    pub calls: Vec<Call>,
    /// An Act that could not join, for the next round.
    pub left: Option<Command>,
}

/// Merges other sessions' Acts that are queued or arrive within `window` into `first`'s
/// batch, up to `max` sessions.
pub fn gather(host: &mut impl Host, first: Call, rx: &Receiver<Command>, window: Duration, max: usize) -> Gathered {
    let deadline = Instant::now() + window;
    let mut seen: HashSet<u64> = first.1.iter().map(|(s, _)| *s).collect();
    let mut calls = vec![first];
    let mut left = None;
    while seen.len() < max {
        let next = match rx.try_recv() {
            Ok(c) => c,
            Err(_) if !host.others_may_act(&seen) => break,
            Err(_) => match rx.recv_timeout(deadline.saturating_duration_since(Instant::now())) {
                Ok(c) => c,
                Err(_) => break,
            },
        };
        match next {
            Command::Act { items, reply }
                if seen.len() + items.len() <= max
                    && items.iter().all(|(s, _)| !seen.contains(s))
                    && unique(&items) =>
            {
                seen.extend(items.iter().map(|(s, _)| *s));
                calls.push((reply, items));
            }
            act @ Command::Act { .. } => {
                left = Some(act);
                break;
            }
            other => host.serve(other),
        }
    }
    Gathered { calls, left }
}

/// No session twice among `items`.
pub fn unique(items: &[(u64, RawObs)]) -> bool {
    items.iter().map(|(s, _)| s).collect::<HashSet<_>>().len() == items.len()
}

#[cfg(test)]
mod tests {
    use std::sync::mpsc;

    use tokio::sync::oneshot;

    use super::*;

    /// Open sessions and whether each owes an Observe; what it was asked to serve.
    struct FakeHost {
        awaiting_observe: Vec<(u64, bool)>,
        served: Vec<&'static str>,
    }

    impl Host for FakeHost {
        fn others_may_act(&self, batch: &HashSet<u64>) -> bool {
            self.awaiting_observe.iter().any(|(id, owes)| !owes && !batch.contains(id))
        }

        fn serve(&mut self, cmd: Command) {
            self.served.push(match cmd {
                Command::Open { .. } => "open",
                Command::Close { .. } => "close",
                Command::Act { .. } => "act",
                Command::Observe { .. } => "observe",
                Command::Predict { .. } => "predict",
            });
            // The observed session may act again.
            for s in &mut self.awaiting_observe {
                s.1 = false;
            }
        }
    }

    fn obs() -> RawObs {
        RawObs { shape: vec![1], uint8: vec![], float: vec![0.0] }
    }

    fn act(ids: &[u64]) -> Command {
        let (reply, _) = oneshot::channel();
        Command::Act { items: ids.iter().map(|&s| (s, obs())).collect(), reply }
    }

    fn call(ids: &[u64]) -> Call {
        let Command::Act { items, reply } = act(ids) else { unreachable!() };
        (reply, items)
    }

    fn ids(g: &Gathered) -> Vec<Vec<u64>> {
        g.calls.iter().map(|(_, items)| items.iter().map(|(s, _)| *s).collect()).collect()
    }

    fn host(sessions: &[(u64, bool)]) -> FakeHost {
        FakeHost { awaiting_observe: sessions.to_vec(), served: vec![] }
    }

    const LONG: Duration = Duration::from_secs(5);

    #[test]
    fn a_lone_session_never_waits_for_the_window() {
        let (_tx, rx) = mpsc::channel();
        let mut h = host(&[(1, false)]);
        let start = Instant::now();
        let g = gather(&mut h, call(&[1]), &rx, LONG, 64);
        assert!(start.elapsed() < Duration::from_millis(500), "{:?}", start.elapsed());
        assert_eq!(ids(&g), vec![vec![1]]);
        // Nor when every other session owes an Observe.
        let mut h = host(&[(1, false), (2, true), (3, true)]);
        let start = Instant::now();
        gather(&mut h, call(&[1]), &rx, LONG, 64);
        assert!(start.elapsed() < Duration::from_millis(500));
    }

    #[test]
    fn queued_and_prompt_acts_join_up_to_the_window() {
        let (tx, rx) = mpsc::channel();
        tx.send(act(&[2])).unwrap();
        let later = std::thread::spawn(move || {
            std::thread::sleep(Duration::from_millis(50));
            tx.send(act(&[3, 4])).unwrap();
            tx
        });
        // Session 5 could still act but never does: the window ends the batch.
        let mut h = host(&[(1, false), (2, false), (3, false), (4, false), (5, false)]);
        let start = Instant::now();
        let g = gather(&mut h, call(&[1]), &rx, Duration::from_millis(400), 64);
        let waited = start.elapsed();
        assert_eq!(ids(&g), vec![vec![1], vec![2], vec![3, 4]]);
        assert!(g.left.is_none());
        assert!(waited >= Duration::from_millis(380) && waited < Duration::from_secs(3), "{waited:?}");
        let _tx = later.join().unwrap();
    }

    #[test]
    fn other_commands_are_served_meanwhile_and_their_sessions_may_join() {
        let (tx, rx) = mpsc::channel();
        let (reply, _) = oneshot::channel();
        tx.send(Command::Observe { items: vec![], reply }).unwrap();
        tx.send(act(&[2])).unwrap();
        // Session 2 owes an Observe: until it is served, nobody else could act.
        let mut h = host(&[(1, false), (2, true)]);
        let g = gather(&mut h, call(&[1]), &rx, LONG, 64);
        assert_eq!(h.served, vec!["observe"]);
        assert_eq!(ids(&g), vec![vec![1], vec![2]]);
    }

    #[test]
    fn an_act_that_cannot_join_is_left_for_the_next_round() {
        // A session already in the batch.
        let (tx, rx) = mpsc::channel();
        tx.send(act(&[1])).unwrap();
        tx.send(act(&[3])).unwrap();
        let mut h = host(&[(1, false), (2, false), (3, false)]);
        let g = gather(&mut h, call(&[1, 2]), &rx, LONG, 64);
        assert_eq!(ids(&g), vec![vec![1, 2]]);
        assert!(matches!(g.left, Some(Command::Act { ref items, .. }) if items[0].0 == 1));
        // A call that would overfill the batch, and one naming a session twice.
        for (big, max) in [(vec![3u64, 4, 5], 4usize), (vec![3, 3], 64)] {
            let (tx, rx) = mpsc::channel();
            tx.send(act(&big)).unwrap();
            let mut h = host(&[(1, false), (2, false), (3, false), (4, false), (5, false)]);
            let g = gather(&mut h, call(&[1, 2]), &rx, LONG, max);
            assert_eq!(ids(&g), vec![vec![1, 2]]);
            assert!(g.left.is_some());
        }
    }

    #[test]
    fn a_full_batch_stops_gathering() {
        let (tx, rx) = mpsc::channel();
        tx.send(act(&[3])).unwrap();
        let mut h = host(&[(1, false), (2, false), (3, false)]);
        let g = gather(&mut h, call(&[1, 2]), &rx, LONG, 2);
        assert_eq!(ids(&g), vec![vec![1, 2]]);
        assert!(g.left.is_none());
        assert!(matches!(rx.try_recv(), Ok(Command::Act { .. })), "the queued Act stays queued");
    }
}
