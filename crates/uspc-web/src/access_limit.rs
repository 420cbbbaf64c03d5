//! A per-address budget of failed authentications, shared by gRPC and the dashboard: wrong
//! bearer tokens on either port and wrong tokens in the dashboard's login form.
//!
//! An address may fail [`FailureLimits::free_failures`] times; the failure that uses up the
//! budget, and every further one, bars the address for a back-off that doubles per failure
//! (1 s, 2 s, 4 s, ... up to 5 min by default). While barred, every attempt from the address
//! that presents the token is refused *before the token is compared*, the right token
//! included: otherwise a guesser would learn that a guess was right even while barred. A
//! success (only possible while not barred) forgets the address; so does a quiet
//! [`FailureLimits::window`] after its last failure or the end of its back-off.
//!
//! Addresses are grouped: IPv4 by address (IPv4-mapped IPv6 too, so a dual-stack listener
//! counts a client once), IPv6 by /64, since one host usually holds a whole /64. The table is
//! bounded ([`FailureLimits::max_addresses`]): expired entries go first, then those closest to
//! expiry, so an attacker cycling addresses can neither grow memory nor cheaply flush out a
//! barred address (barred entries expire last). Clients behind one proxy or NAT share a budget;
//! forwarded-for headers are not trusted.
//!
//! Time is passed in (`now`), so tests drive the limiter with synthetic instants.

use std::collections::{BTreeSet, HashMap};
use std::net::{IpAddr, Ipv4Addr, SocketAddr};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{PoisonError, RwLock, RwLockReadGuard, RwLockWriteGuard};
use std::time::{Duration, Instant};

/// Longest window or back-off honoured: far beyond any sane setting, and it keeps
/// `Instant + Duration` from overflowing.
const MAX_SPAN: Duration = Duration::from_secs(24 * 3600);

/// The limiter's thresholds (not flags: the defaults suit a service; tests shorten them).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FailureLimits {
    /// Failures an address may make; the one that reaches this count starts the back-off
    /// (at least 1).
    pub free_failures: u32,
    /// An address is forgotten this long after its last failure or the end of its back-off.
    pub window: Duration,
    /// Back-off after the failure that used up the budget; it doubles per further failure.
    pub first_backoff: Duration,
    /// Longest back-off.
    pub max_backoff: Duration,
    /// Most addresses remembered at once (at least 1).
    pub max_addresses: usize,
}

impl Default for FailureLimits {
    fn default() -> Self {
        Self {
            free_failures: 5,
            window: Duration::from_secs(10 * 60),
            first_backoff: Duration::from_secs(1),
            max_backoff: Duration::from_secs(5 * 60),
            max_addresses: 10_000,
        }
    }
}

/// Whom a failure is counted against: an IPv4 address, an IPv6 /64, or (when the transport
/// gave no address) one shared bucket.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum ClientKey {
    /// One IPv4 address.
    V4(Ipv4Addr),
    /// The upper 64 bits of an IPv6 address.
    V6Prefix(u64),
    /// No address known (a router driven without a socket): all such requests share a budget.
    Unknown,
}

impl ClientKey {
    /// The key of a peer address, if the transport gave one.
    pub fn of(addr: Option<SocketAddr>) -> Self {
        addr.map_or(ClientKey::Unknown, |a| Self::ip(a.ip()))
    }

    /// The key of an IP address.
    pub fn ip(ip: IpAddr) -> Self {
        match ip {
            IpAddr::V4(v4) => ClientKey::V4(v4),
            IpAddr::V6(v6) => match v6.to_ipv4_mapped() {
                Some(v4) => ClientKey::V4(v4),
                None => ClientKey::V6Prefix((v6.to_bits() >> 64) as u64),
            },
        }
    }
}

/// An attempt refused because its address is backed off.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Refused {
    /// How long until the back-off ends.
    pub retry_after: Duration,
}

impl Refused {
    /// Whole seconds to wait, rounded up and at least 1 (HTTP's `Retry-After` takes seconds;
    /// 0 would invite a retry that is refused again).
    pub fn retry_after_secs(&self) -> u64 {
        let d = self.retry_after;
        (d.as_secs() + u64::from(d.subsec_nanos() > 0)).max(1)
    }
}

#[derive(Debug, Clone, Copy)]
struct Entry {
    failures: u32,
    blocked_until: Option<Instant>,
    expires: Instant,
}

#[derive(Default)]
struct Table {
    entries: HashMap<ClientKey, Entry>,
    /// The same entries by expiry, soonest first: purging and eviction pop from the front.
    by_expiry: BTreeSet<(Instant, ClientKey)>,
}

impl Table {
    fn remove(&mut self, key: ClientKey) {
        if let Some(e) = self.entries.remove(&key) {
            self.by_expiry.remove(&(e.expires, key));
        }
    }

    /// Drops every entry expired at `now`.
    fn purge(&mut self, now: Instant) {
        while let Some(&(expires, key)) = self.by_expiry.first() {
            if expires > now {
                break;
            }
            self.by_expiry.pop_first();
            self.entries.remove(&key);
        }
    }

    /// Drops the entry closest to expiry.
    fn evict_one(&mut self) {
        if let Some((_, key)) = self.by_expiry.pop_first() {
            self.entries.remove(&key);
        }
    }
}

/// The per-address failure budget (see the module docs). Cheap on the hot path: with no entry,
/// checks and successes take no lock, and otherwise only a shared one unless the client has
/// failures to forget.
pub struct FailureLimiter {
    limits: FailureLimits,
    table: RwLock<Table>,
    /// Entries in the table, kept under the lock and read without it for the fast path.
    len: AtomicUsize,
}

impl std::fmt::Debug for FailureLimiter {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("FailureLimiter")
            .field("limits", &self.limits)
            .field("addresses", &self.len.load(Ordering::Relaxed))
            .finish()
    }
}

impl Default for FailureLimiter {
    fn default() -> Self {
        Self::new(FailureLimits::default())
    }
}

impl FailureLimiter {
    /// A limiter with these thresholds (clamped to at least one failure and one address, and
    /// spans of at most a day).
    pub fn new(limits: FailureLimits) -> Self {
        let max_backoff = limits.max_backoff.min(MAX_SPAN);
        let limits = FailureLimits {
            free_failures: limits.free_failures.max(1),
            window: limits.window.min(MAX_SPAN),
            first_backoff: limits.first_backoff.min(max_backoff),
            max_backoff,
            max_addresses: limits.max_addresses.max(1),
        };
        Self {
            limits,
            table: RwLock::new(Table::default()),
            len: AtomicUsize::new(0),
        }
    }

    /// The thresholds in force.
    pub fn limits(&self) -> FailureLimits {
        self.limits
    }

    /// Addresses remembered now.
    pub fn len(&self) -> usize {
        self.len.load(Ordering::Relaxed)
    }

    /// Whether no address is remembered.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// A poisoned lock only means a panic elsewhere mid-update; every update leaves the table
    /// consistent enough to go on, and a request must not panic on it.
    fn read(&self) -> RwLockReadGuard<'_, Table> {
        self.table.read().unwrap_or_else(PoisonError::into_inner)
    }

    fn write(&self) -> RwLockWriteGuard<'_, Table> {
        self.table.write().unwrap_or_else(PoisonError::into_inner)
    }

    /// Whether `key` may attempt now; call it before comparing the token.
    pub fn check(&self, key: ClientKey, now: Instant) -> Result<(), Refused> {
        if self.is_empty() {
            return Ok(());
        }
        let table = self.read();
        match table.entries.get(&key).and_then(|e| e.blocked_until) {
            Some(until) if until > now => Err(Refused {
                retry_after: until - now,
            }),
            _ => Ok(()),
        }
    }

    /// Counts a wrong token from `key`; the back-off it starts, if it starts one.
    pub fn failure(&self, key: ClientKey, now: Instant) -> Option<Refused> {
        let l = self.limits;
        let mut table = self.write();
        table.purge(now);
        let old = table.entries.get(&key).copied();
        if old.is_none() && table.entries.len() >= l.max_addresses {
            table.evict_one();
        }
        let failures = old.map_or(0, |e| e.failures).saturating_add(1);
        let backoff = (failures >= l.free_failures).then(|| {
            // Doubling from the failure that used up the budget; 2^31 is far past any cap.
            let doublings = (failures - l.free_failures).min(31);
            l.first_backoff
                .saturating_mul(1u32 << doublings)
                .min(l.max_backoff)
        });
        // A failure that raced past `check` while barred must not shorten the back-off.
        let blocked_until = match (
            backoff.map(|b| later(now, b)),
            old.and_then(|e| e.blocked_until),
        ) {
            (Some(new), Some(old)) => Some(new.max(old)),
            (new, old) => new.or(old),
        };
        let expires = later(blocked_until.map_or(now, |b| b.max(now)), l.window);
        if let Some(e) = old {
            table.by_expiry.remove(&(e.expires, key));
        }
        table.entries.insert(
            key,
            Entry {
                failures,
                blocked_until,
                expires,
            },
        );
        table.by_expiry.insert((expires, key));
        self.len.store(table.entries.len(), Ordering::Relaxed);
        drop(table);
        let refused = blocked_until
            .filter(|&until| until > now)
            .map(|until| Refused {
                retry_after: until - now,
            });
        if let (Some(_), Some(r)) = (backoff, refused) {
            tracing::warn!(
                client = ?key,
                failures,
                backoff_secs = r.retry_after_secs(),
                "too many failed authentications; backing off"
            );
        }
        refused
    }

    /// Forgets `key` after it presented the right token.
    pub fn success(&self, key: ClientKey) {
        if self.is_empty() || !self.read().entries.contains_key(&key) {
            return;
        }
        let mut table = self.write();
        table.remove(key);
        self.len.store(table.entries.len(), Ordering::Relaxed);
    }
}

/// `t + d`; the spans are clamped to [`MAX_SPAN`], so the fallback is never taken in practice.
fn later(t: Instant, d: Duration) -> Instant {
    t.checked_add(d).unwrap_or(t)
}

#[cfg(test)]
mod tests;
