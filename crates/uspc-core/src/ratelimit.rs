//! [`RateLimiter`]: keeps data collection and learning in step, in the spirit of Reverb's
//! `SampleToInsertRatio`. The learner may do `utd_ratio` updates per training transition once
//! `update_after` transitions are in; inserters are held back (the service stops reading their
//! streams) while the learner owes more than `max_ahead` transitions' worth of updates. Nothing
//! is dropped and memory does not grow: producers simply wait.
//!
//! The arithmetic matches the in-process [`crate::trainer::Trainer`] with `update_every = 1`:
//! after `n >= update_after` transitions, `floor((n - update_after + 1) * utd_ratio)` updates.

use crate::config::TrainConfig;

/// Pure bookkeeping: callers supply the counters and do the waiting.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RateLimiter {
    update_after: u64,
    utd_ratio: f64,
    max_ahead: u64,
}

impl RateLimiter {
    /// From a run's train settings.
    pub fn new(t: &TrainConfig) -> Self {
        Self {
            update_after: t.update_after,
            utd_ratio: t.utd_ratio,
            max_ahead: t.max_ahead,
        }
    }

    /// Updates the learner may have done after `inserted` training transitions.
    pub fn updates_allowed(&self, inserted: u64) -> u64 {
        if inserted < self.update_after.max(1) {
            return 0;
        }
        let n = inserted - self.update_after.max(1) + 1;
        (n as f64 * self.utd_ratio).floor() as u64
    }

    /// Updates owed now.
    pub fn updates_owed(&self, inserted: u64, updates: u64) -> u64 {
        self.updates_allowed(inserted).saturating_sub(updates)
    }

    /// Whether more transitions may be inserted: the learner owes at most `max_ahead`
    /// transitions' worth of updates (at least one update's slack, so a UTD below 1 cannot
    /// stall inserts on rounding).
    pub fn insert_allowed(&self, inserted: u64, updates: u64) -> bool {
        let slack = ((self.max_ahead as f64 * self.utd_ratio).ceil() as u64).max(1);
        self.updates_owed(inserted, updates) <= slack
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn limiter(update_after: u64, utd: f64, ahead: u64) -> RateLimiter {
        let t = TrainConfig {
            update_after,
            utd_ratio: utd,
            max_ahead: ahead,
            ..TrainConfig::default()
        };
        RateLimiter::new(&t)
    }

    #[test]
    fn matches_the_trainer_count() {
        // The CLI's toy-1d run: 700 steps, warm-up 500, UTD 1 -> 201 updates.
        assert_eq!(limiter(500, 1.0, 10).updates_allowed(700), 201);
        assert_eq!(limiter(500, 1.0, 10).updates_allowed(499), 0);
        assert_eq!(limiter(0, 0.5, 10).updates_allowed(10), 5);
    }

    #[test]
    fn inserts_wait_for_the_learner_and_resume_when_it_catches_up() {
        let l = limiter(100, 2.0, 10);
        assert!(l.insert_allowed(100, 0), "2 owed <= 20 slack");
        assert!(l.insert_allowed(109, 0));
        assert!(!l.insert_allowed(110, 0), "22 owed > 20");
        assert!(l.insert_allowed(110, 2));
    }

    proptest! {
        #[test]
        fn owed_is_monotone_and_bounded_by_the_ratio(
            after in 0u64..1000, utd in 0.01f64..8.0, n in 0u64..100_000, extra in 0u64..1000,
        ) {
            let l = limiter(after, utd, 100);
            let a = l.updates_allowed(n);
            prop_assert!(l.updates_allowed(n + extra) >= a);
            prop_assert!(a as f64 <= n as f64 * utd + 1e-9);
            // A learner that is never behind never blocks inserts.
            prop_assert!(l.insert_allowed(n, a));
        }
    }
}
