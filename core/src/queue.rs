//! Fixed-capacity history queues with the reference's start-up semantics.
//!
//! The reference fills its frame queue (28) and flow queue (5) with copies of the first item
//! it sees, so the flow estimator sees a "no motion" pair at start-up instead of garbage.
//! [`PrimedRing::reset`] brings back that state: the next push refills the whole queue (a new
//! flight, a teleport in the simulator).

/// A ring of `N` items; index 0 is the oldest. The first push after construction or
/// [`reset`](PrimedRing::reset) fills every slot with the pushed item.
#[derive(Clone, Debug)]
pub struct PrimedRing<T: Copy, const N: usize> {
    items: [T; N],
    /// Index of the oldest item.
    head: usize,
    primed: bool,
}

impl<T: Copy, const N: usize> PrimedRing<T, N> {
    const NONEMPTY: () = assert!(N > 0, "a queue needs room for one item");

    /// An unprimed queue; `fill` is only a placeholder until the first push.
    pub const fn new(fill: T) -> Self {
        let () = Self::NONEMPTY;
        PrimedRing { items: [fill; N], head: 0, primed: false }
    }

    /// Capacity (always full once primed).
    pub const fn len(&self) -> usize {
        N
    }

    /// Never empty by construction; provided for API symmetry.
    pub const fn is_empty(&self) -> bool {
        false
    }

    /// Whether an item was pushed since construction or the last reset.
    pub const fn is_primed(&self) -> bool {
        self.primed
    }

    /// Forgets the history: the next push fills every slot.
    pub fn reset(&mut self) {
        self.primed = false;
    }

    /// Pushes the newest item, dropping the oldest.
    pub fn push(&mut self, item: T) {
        if !self.primed {
            self.items = [item; N];
            self.head = 0;
            self.primed = true;
        } else {
            self.items[self.head] = item;
            self.head = if self.head + 1 == N { 0 } else { self.head + 1 };
        }
    }

    /// The item `i` steps after the oldest (`0` = oldest, `N - 1` = newest); `i` wraps.
    pub fn get(&self, i: usize) -> &T {
        &self.items[(self.head + i % N) % N]
    }

    /// The newest item.
    pub fn newest(&self) -> &T {
        self.get(N - 1)
    }

    /// Items from oldest to newest.
    pub fn iter(&self) -> impl Iterator<Item = &T> + '_ {
        (0..N).map(move |i| self.get(i))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn first_push_fills_then_rolls() {
        let mut q: PrimedRing<u32, 4> = PrimedRing::new(0);
        q.push(7);
        assert!(q.iter().all(|v| *v == 7));
        q.push(8);
        q.push(9);
        assert_eq!(q.iter().copied().collect::<std::vec::Vec<_>>(), [7, 7, 8, 9]);
        for v in 10..20 {
            q.push(v);
        }
        assert_eq!(q.iter().copied().collect::<std::vec::Vec<_>>(), [16, 17, 18, 19]);
        assert_eq!(*q.newest(), 19);
        q.reset();
        q.push(1);
        assert!(q.iter().all(|v| *v == 1));
    }
}
