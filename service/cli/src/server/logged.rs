//! Rate-limited warnings for what peers cause.

use std::time::Duration;

/// Rate-limited warnings, so that a peer that causes errors cannot flood the log: at most
/// five lines per kind in any ten seconds, then a count of those left out.
#[derive(Default)]
pub(super) struct Logged(std::collections::HashMap<&'static str, (std::time::Instant, u32, u64)>);

impl Logged {
    pub(super) fn warn(&mut self, what: &'static str, detail: &dyn std::fmt::Display) {
        let now = std::time::Instant::now();
        let (since, shown, hidden) = self.0.entry(what).or_insert((now, 0, 0));
        if now.duration_since(*since) >= Duration::from_secs(10) {
            (*since, *shown) = (now, 0);
        }
        if *shown < 5 {
            *shown += 1;
            if *hidden > 0 {
                tracing::warn!("{what}: {detail} ({hidden} more like this not logged)");
                *hidden = 0;
            } else {
                tracing::warn!("{what}: {detail}");
            }
        } else {
            *hidden += 1;
        }
    }
}
