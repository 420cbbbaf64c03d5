use super::*;

const A: &str = "192.0.2.1";
const B: &str = "192.0.2.2";

/// One event at `ms` milliseconds after the start, from an address.
#[derive(Debug, Clone, Copy)]
enum Step {
    /// A wrong token.
    Fail(&'static str, u64),
    /// This many wrong tokens at once.
    Fails(&'static str, u64, usize),
    /// The right token (the caller checked first, as the servers do).
    Succeed(&'static str),
    /// `check` must let it through.
    Allowed(&'static str, u64),
    /// `check` must refuse it, with this many milliseconds left.
    Barred(&'static str, u64, u64),
}
use Step::*;

fn key(addr: &str) -> ClientKey {
    ClientKey::ip(addr.parse().expect("test address"))
}

fn limits(free: u32, window_s: u64, first_ms: u64, max_ms: u64) -> FailureLimits {
    FailureLimits {
        free_failures: free,
        window: Duration::from_secs(window_s),
        first_backoff: Duration::from_millis(first_ms),
        max_backoff: Duration::from_millis(max_ms),
        max_addresses: 100,
    }
}

/// Each case drives a fresh limiter through its steps; every wrong step is reported.
#[test]
fn the_budget_back_off_and_reset_follow_the_rules() {
    let d = limits(5, 600, 1000, 300_000);
    // (name, limits, steps), the steps in time order.
    #[rustfmt::skip]
    let cases: Vec<(&str, FailureLimits, Vec<Step>)> = vec![
        ("four failures leave the address free", d,
            vec![Fail(A, 0), Fail(A, 1), Fail(A, 2), Fail(A, 3), Allowed(A, 4)]),
        ("the fifth failure bars the address for the first back-off", d,
            vec![Fails(A, 0, 4), Fail(A, 100),
                Barred(A, 100, 1000), Barred(A, 600, 500), Allowed(A, 1100)]),
        ("each further failure doubles the back-off", d,
            vec![Fails(A, 0, 5), Fail(A, 1000), Barred(A, 1000, 2000),
                Fail(A, 3000), Barred(A, 3000, 4000), Allowed(A, 7000)]),
        ("the back-off stops at its cap", limits(1, 600, 1000, 3000),
            vec![Fail(A, 0), Fail(A, 1000), Fail(A, 3000), Barred(A, 3000, 3000),
                Fail(A, 6000), Barred(A, 6000, 3000)]),
        ("refused attempts do not lengthen the back-off", limits(1, 600, 1000, 300_000),
            vec![Fail(A, 0), Barred(A, 200, 800), Barred(A, 900, 100), Allowed(A, 1000)]),
        ("a success forgets the failures", d,
            vec![Fails(A, 0, 4), Succeed(A),
                Fails(A, 10, 4), Allowed(A, 10), Fail(A, 10), Barred(A, 10, 1000)]),
        ("a quiet window forgets the failures", limits(2, 60, 1000, 300_000),
            vec![Fail(A, 0), Fail(A, 59_999), Barred(A, 59_999, 1000),
                // Forgotten a window after the back-off ended (at 60.999 s).
                Fail(A, 121_000), Allowed(A, 121_000),
                Fail(A, 121_001), Barred(A, 121_001, 1000)]),
        ("the count lasts through a back-off longer than the window", limits(1, 1, 10_000, 300_000),
            vec![Fail(A, 0), Barred(A, 9000, 1000), Fail(A, 10_500), Barred(A, 10_500, 20_000)]),
        ("other addresses keep their own budget", limits(1, 600, 1000, 300_000),
            vec![Fail(A, 0), Barred(A, 0, 1000), Allowed(B, 0), Fail(B, 0)]),
        ("an IPv6 /64 shares one budget", limits(2, 600, 1000, 300_000),
            vec![Fail("2001:db8:1:2::1", 0), Fail("2001:db8:1:2:ffff::9", 0),
                Barred("2001:db8:1:2::77", 0, 1000), Allowed("2001:db8:1:3::1", 0)]),
        ("an IPv4-mapped IPv6 address is its IPv4 address", limits(2, 600, 1000, 300_000),
            vec![Fail("::ffff:192.0.2.1", 0), Fail(A, 0),
                Barred("::ffff:192.0.2.1", 0, 1000), Barred(A, 0, 1000)]),
    ];
    let start = Instant::now();
    let at = |ms: u64| start + Duration::from_millis(ms);
    let mut failures = Vec::new();
    for (name, limits, steps) in cases {
        let l = FailureLimiter::new(limits);
        for (i, step) in steps.iter().enumerate() {
            let wrong = match *step {
                Fail(a, ms) => {
                    l.failure(key(a), at(ms));
                    None
                }
                Fails(a, ms, times) => {
                    for _ in 0..times {
                        l.failure(key(a), at(ms));
                    }
                    None
                }
                Succeed(a) => {
                    l.success(key(a));
                    None
                }
                Allowed(a, ms) => l.check(key(a), at(ms)).err().map(|r| format!("{r:?}")),
                Barred(a, ms, left) => {
                    let want = Err(Refused {
                        retry_after: Duration::from_millis(left),
                    });
                    let got = l.check(key(a), at(ms));
                    (got != want).then(|| format!("{got:?}, expected {want:?}"))
                }
            };
            if let Some(w) = wrong {
                failures.push(format!("{name}: step {i} {step:?}: {w}"));
            }
        }
    }
    assert!(failures.is_empty(), "{failures:#?}");
}

#[test]
fn the_failure_that_starts_a_back_off_reports_it() {
    let l = FailureLimiter::new(limits(2, 600, 1000, 300_000));
    let now = Instant::now();
    assert_eq!(l.failure(key(A), now), None);
    let r = l.failure(key(A), now).expect("barred");
    assert_eq!(r.retry_after, Duration::from_secs(1));
}

#[test]
fn retry_after_rounds_up_to_whole_seconds() {
    let ms = Duration::from_millis;
    for (name, retry_after, want) in [
        ("under a second is one", ms(1), 1),
        ("exactly one second", ms(1000), 1),
        ("a little over rounds up", ms(1001), 2),
        ("zero is still one", ms(0), 1),
        ("five minutes", ms(300_000), 300),
    ] {
        let r = Refused { retry_after };
        assert_eq!(r.retry_after_secs(), want, "{name}");
    }
}

#[test]
fn the_table_is_bounded_and_evicts_what_expires_first() {
    let mut lim = limits(2, 60, 1000, 300_000);
    lim.max_addresses = 3;
    let l = FailureLimiter::new(lim);
    let start = Instant::now();
    let at = |ms: u64| start + Duration::from_millis(ms);
    // A is barred (expires last); the others each fail once.
    l.failure(key(A), at(0));
    l.failure(key(A), at(0));
    for (i, n) in (10..20).enumerate() {
        l.failure(key(&format!("198.51.100.{n}")), at(i as u64));
        assert!(l.len() <= 3, "{} entries", l.len());
    }
    assert_eq!(l.len(), 3);
    assert!(l.check(key(A), at(20)).is_err(), "the barred address stays");
    // Expired entries go before anything is evicted.
    l.failure(key(B), at(200_000));
    assert_eq!(l.len(), 1, "everything else had expired");
    assert!(l.check(key(A), at(200_000)).is_ok());
}

#[test]
fn settings_are_clamped_to_usable_values() {
    let l = FailureLimiter::new(FailureLimits {
        free_failures: 0,
        window: Duration::MAX,
        first_backoff: Duration::MAX,
        max_backoff: Duration::MAX,
        max_addresses: 0,
    });
    let got = l.limits();
    assert_eq!(got.free_failures, 1);
    assert_eq!(got.max_addresses, 1);
    assert_eq!(got.window, MAX_SPAN);
    assert_eq!(got.max_backoff, MAX_SPAN);
    // Huge spans must not overflow `Instant`.
    let now = Instant::now();
    for _ in 0..40 {
        l.failure(key(A), now);
    }
    assert_eq!(
        l.check(key(A), now),
        Err(Refused {
            retry_after: MAX_SPAN
        })
    );
}

#[test]
fn with_no_failures_nothing_is_stored() {
    let l = FailureLimiter::default();
    l.success(key(A));
    assert!(l.check(key(A), Instant::now()).is_ok());
    assert!(l.is_empty());
    assert_eq!(ClientKey::of(None), ClientKey::Unknown);
}
