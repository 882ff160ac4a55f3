//! When the server's next message is due, for `--wait hybrid`: each client's next request
//! (its last request plus the gap before it: robots ask on their control ticks) and the end
//! of the step being computed (its start plus the shortest recent step).

use std::collections::HashMap;
use std::hash::Hash;
use std::time::{Duration, Instant};

use lmoe_client::wait::Recent;

/// Clients remembered at most; the ones heard from longest ago are forgotten first.
const MAX_CLIENTS: usize = 64;

#[derive(Debug)]
pub(crate) struct Due<K> {
    /// Per client: its last request and the gap before it.
    clients: HashMap<K, (Instant, Option<Duration>)>,
    steps: Recent,
    step_started: Option<Instant>,
}

impl<K: Hash + Eq + Clone> Default for Due<K> {
    fn default() -> Self {
        Self { clients: HashMap::new(), steps: Recent::default(), step_started: None }
    }
}

impl<K: Hash + Eq + Clone> Due<K> {
    pub(crate) fn request(&mut self, who: &K, now: Instant) {
        let gap = self.clients.get(who).map(|&(last, _)| now.saturating_duration_since(last));
        self.clients.insert(who.clone(), (now, gap));
        if self.clients.len() > MAX_CLIENTS {
            if let Some(oldest) = self.clients.iter().min_by_key(|(_, (t, _))| *t).map(|(k, _)| k.clone()) {
                self.clients.remove(&oldest);
            }
        }
    }

    pub(crate) fn step_started(&mut self, now: Instant) {
        self.step_started = Some(now);
    }

    pub(crate) fn step_done(&mut self, now: Instant) {
        if let Some(t) = self.step_started.take() {
            self.steps.record(now.saturating_duration_since(t));
        }
    }

    /// The earliest predicted arrival whose window (`budget` either side) has not passed.
    pub(crate) fn next(&self, now: Instant, budget: Duration) -> Option<Instant> {
        let step = self.step_started.zip(self.steps.low()).map(|(t, d)| t + d);
        let requests = self.clients.values().filter_map(|&(last, gap)| gap.map(|g| last + g));
        step.into_iter().chain(requests).filter(|&t| t + budget >= now).min()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn predicts_the_next_request_from_the_last_gap_and_the_step_end_from_the_shortest() {
        let t0 = Instant::now();
        let ms = Duration::from_millis;
        let b = Duration::from_micros(500);
        let mut d = Due::<u32>::default();
        d.request(&1, t0);
        assert_eq!(d.next(t0, b), None, "one request says nothing of the next");
        d.request(&1, t0 + ms(160));
        assert_eq!(d.next(t0 + ms(160), b), Some(t0 + ms(320)));
        // A step that took 4 ms, then one under way: it ends before the request is due.
        d.step_started(t0 + ms(160));
        d.step_done(t0 + ms(164));
        d.step_started(t0 + ms(200));
        assert_eq!(d.next(t0 + ms(200), b), Some(t0 + ms(204)));
        d.step_done(t0 + ms(205));
        assert_eq!(d.next(t0 + ms(205), b), Some(t0 + ms(320)));
        // Once a window has passed it is no longer due.
        assert_eq!(d.next(t0 + ms(321), b), None);
    }

    #[test]
    fn remembers_a_bounded_number_of_clients() {
        let t0 = Instant::now();
        let mut d = Due::<usize>::default();
        for k in 0..(MAX_CLIENTS + 10) {
            d.request(&k, t0 + Duration::from_millis(k as u64));
        }
        assert_eq!(d.clients.len(), MAX_CLIENTS);
        assert!(!d.clients.contains_key(&0), "the oldest went first");
    }
}
