//! Connection slots: how many connections are served at once.

use std::sync::atomic::{AtomicUsize, Ordering};

/// One connection's claim on the count of open connections, given back exactly once: explicitly by
/// [`Slot::release`] just before the socket closes, or on drop (a panic, an early return).
pub(crate) struct Slot<'a> {
    open: &'a AtomicUsize,
    held: bool,
}

impl<'a> Slot<'a> {
    /// A slot already counted in `open` (by the accept loop, which checks the limit).
    pub(crate) fn taken(open: &'a AtomicUsize) -> Self {
        Slot { open, held: true }
    }

    /// Gives the slot back; later calls do nothing.
    pub(crate) fn release(&mut self) {
        if std::mem::replace(&mut self.held, false) {
            self.open.fetch_sub(1, Ordering::SeqCst);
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

    #[test]
    fn a_slot_is_given_back_once() {
        let open = AtomicUsize::new(3);
        let mut slot = Slot::taken(&open);
        slot.release();
        slot.release();
        assert_eq!(open.load(Ordering::SeqCst), 2);
        drop(slot);
        assert_eq!(open.load(Ordering::SeqCst), 2);
        drop(Slot::taken(&open));
        assert_eq!(open.load(Ordering::SeqCst), 1);
    }
}
