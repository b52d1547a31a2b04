//! libtorch's intra-op thread count, set for the calling thread.
//!
//! `at::set_num_threads` sets the calling thread's OpenMP team size and also a process-wide
//! default, and each thread's first parallel op sets its team size once more, to that
//! default (libtorch's lazy per-thread init). The trainer set `train.threads`, the acting
//! thread then set `act.threads` before the trainer's first gradient step, and the trainer
//! trained on `act.threads`. Running the lazy init first makes the count stick.

/// Sets this thread's libtorch threads to `n`, whatever other threads set later.
pub fn set_for_this_thread(n: i32) {
    let _ = tch::get_num_threads(); // the lazy init, now, so that it cannot undo `n` later
    tch::set_num_threads(n);
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::mpsc;

    #[test]
    fn a_threads_count_holds_when_another_thread_sets_its_own_later() {
        let (set, was_set) = mpsc::channel();
        let (go_on, gone_on) = mpsc::channel::<()>();
        let trainer = std::thread::spawn(move || {
            set_for_this_thread(2);
            set.send(()).unwrap();
            gone_on.recv().unwrap();
            tch::get_num_threads()
        });
        was_set.recv().unwrap();
        std::thread::spawn(|| set_for_this_thread(1)).join().unwrap(); // the acting thread
        go_on.send(()).unwrap();
        assert_eq!(trainer.join().unwrap(), 2);
    }
}
