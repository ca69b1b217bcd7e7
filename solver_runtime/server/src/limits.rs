//! Connection slots: how many connections are served at once, in all and per peer address, so one
//! client cannot hold every slot.

use std::collections::HashMap;
use std::net::IpAddr;
use std::sync::{Mutex, MutexGuard, PoisonError};

#[derive(Default)]
struct Counts {
    total: usize,
    per_peer: HashMap<IpAddr, usize>,
}

/// The open connections, counted against `--max-connections` and `--max-connections-per-peer`.
pub(crate) struct Slots {
    counts: Mutex<Counts>,
    max_total: usize,
    max_per_peer: usize,
}

impl Slots {
    pub(crate) fn new(max_total: usize, max_per_peer: usize) -> Self {
        Slots {
            counts: Mutex::new(Counts::default()),
            max_total,
            max_per_peer,
        }
    }

    fn counts(&self) -> MutexGuard<'_, Counts> {
        // The counts stay consistent even if a holder panicked: every update is one statement.
        self.counts.lock().unwrap_or_else(PoisonError::into_inner)
    }

    /// Counts a new connection from `peer`, or says why it is refused ("server busy: ...").
    pub(crate) fn try_take(&self, peer: IpAddr) -> Result<(), String> {
        let mut counts = self.counts();
        if counts.total >= self.max_total {
            return Err(format!(
                "server busy: {} connections open, the limit is {}",
                counts.total, self.max_total
            ));
        }
        let mine = counts.per_peer.get(&peer).copied().unwrap_or(0);
        if mine >= self.max_per_peer {
            return Err(format!(
                "server busy: {mine} connections open from {peer}, the limit per peer is {}",
                self.max_per_peer
            ));
        }
        counts.total += 1;
        *counts.per_peer.entry(peer).or_insert(0) += 1;
        Ok(())
    }

    /// Gives back a connection counted by [`Slots::try_take`].
    pub(crate) fn give_back(&self, peer: IpAddr) {
        let mut counts = self.counts();
        counts.total = counts.total.saturating_sub(1);
        if let Some(mine) = counts.per_peer.get_mut(&peer) {
            *mine -= 1;
            if *mine == 0 {
                counts.per_peer.remove(&peer);
            }
        }
    }
}

/// One connection's claim on its slot, given back exactly once: explicitly by [`Slot::release`]
/// just before the socket closes, or on drop (a panic, an early return).
pub(crate) struct Slot<'a> {
    slots: &'a Slots,
    peer: IpAddr,
    held: bool,
}

impl<'a> Slot<'a> {
    /// The slot of a connection already counted by [`Slots::try_take`].
    pub(crate) fn taken(slots: &'a Slots, peer: IpAddr) -> Self {
        Slot {
            slots,
            peer,
            held: true,
        }
    }

    /// Gives the slot back; later calls do nothing.
    pub(crate) fn release(&mut self) {
        if std::mem::replace(&mut self.held, false) {
            self.slots.give_back(self.peer);
        }
    }
}

impl Drop for Slot<'_> {
    fn drop(&mut self) {
        self.release();
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::net::Ipv4Addr;

    #[test]
    fn slots_are_limited_in_all_and_per_peer_and_given_back_once() {
        let a = IpAddr::V4(Ipv4Addr::new(10, 0, 0, 1));
        let b = IpAddr::V4(Ipv4Addr::new(10, 0, 0, 2));
        let slots = Slots::new(3, 2);
        assert!(slots.try_take(a).is_ok() && slots.try_take(a).is_ok());
        assert_eq!(
            slots.try_take(a),
            Err(
                "server busy: 2 connections open from 10.0.0.1, the limit per peer is 2"
                    .to_string()
            )
        );
        assert!(slots.try_take(b).is_ok());
        assert_eq!(
            slots.try_take(b),
            Err("server busy: 3 connections open, the limit is 3".to_string())
        );
        let mut slot = Slot::taken(&slots, a);
        slot.release();
        slot.release();
        drop(slot);
        assert!(slots.try_take(b).is_ok());
        assert!(slots.try_take(a).is_err()); // the total is full again
    }
}
