//! Bounded pools of prepared-batch buffers: `pipeline::prepare` builds each batch and its
//! tables into buffers taken from a pool, and dropping them (on whichever thread) hands the
//! buffers back, so that a warm epoch allocates (almost) nothing per batch and the memory of
//! the prepared batches is the pool's, whatever the run's length.

use std::fmt;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Mutex;

/// Values kept for reuse, at most `cap` of them (one beyond is freed). The cap is a base
/// plus what the running pipelines hold ([`Pool::hold`]): a pipeline keeps as many shells as
/// it can have batches alive, so that no shell beyond those keeps the largest batch it met.
pub struct Pool<T> {
    free: Mutex<Vec<T>>,
    base: usize,
    held: AtomicUsize,
    misses: AtomicUsize,
}

impl<T> Pool<T> {
    pub const fn new(base: usize) -> Self {
        Pool {
            free: Mutex::new(Vec::new()),
            base,
            held: AtomicUsize::new(0),
            misses: AtomicUsize::new(0),
        }
    }

    /// How many values the pool keeps at most now.
    pub fn cap(&self) -> usize {
        self.base + self.held.load(Ordering::Acquire)
    }

    /// Raises the cap by `n` until the guard is dropped (then the values beyond the cap are
    /// freed).
    pub fn hold(&self, n: usize) -> Held<'_, T> {
        self.held.fetch_add(n, Ordering::AcqRel);
        Held { pool: self, n }
    }

    /// A kept value (the last one given back), if any.
    pub fn take(&self) -> Option<T> {
        let t = self.free.lock().unwrap_or_else(|e| e.into_inner()).pop();
        if t.is_none() {
            self.misses.fetch_add(1, Ordering::Relaxed);
        }
        t
    }

    /// Keeps `t` for reuse, or drops it when the pool is full.
    pub fn give(&self, t: T) {
        let mut g = self.free.lock().unwrap_or_else(|e| e.into_inner());
        if g.len() < self.cap() {
            g.push(t);
        } else {
            drop(g);
            drop(t);
        }
    }

    /// How many values are kept now.
    pub fn len(&self) -> usize {
        self.free.lock().unwrap_or_else(|e| e.into_inner()).len()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// How many `take`s found the pool empty (each then built a value from nothing).
    pub fn misses(&self) -> usize {
        self.misses.load(Ordering::Relaxed)
    }
}

/// A raise of a pool's cap ([`Pool::hold`]), undone when dropped.
pub struct Held<'a, T> {
    pool: &'a Pool<T>,
    n: usize,
}

impl<T> Drop for Held<'_, T> {
    fn drop(&mut self) {
        self.pool.held.fetch_sub(self.n, Ordering::AcqRel);
        let extra: Vec<T> = {
            let mut g = self.pool.free.lock().unwrap_or_else(|e| e.into_inner());
            let keep = g.len().min(self.pool.cap());
            g.split_off(keep)
        };
        // Freed outside the lock.
        drop(extra);
    }
}

/// The pool a value's buffers go back to when it is dropped (none: they are freed). A clone
/// has none, so only the value built from the pool returns there; it prints and compares as
/// nothing, so that a pooled value equals a fresh one.
pub struct Recycle<T: 'static>(Option<&'static Pool<T>>);

impl<T> Recycle<T> {
    pub fn to(pool: &'static Pool<T>) -> Self {
        Recycle(Some(pool))
    }
    /// The pool, now cleared from the value (its drop then frees the value's remains).
    pub fn take(&mut self) -> Option<&'static Pool<T>> {
        self.0.take()
    }
}

impl<T> Default for Recycle<T> {
    fn default() -> Self {
        Recycle(None)
    }
}

impl<T> Clone for Recycle<T> {
    fn clone(&self) -> Self {
        Recycle(None)
    }
}

impl<T> fmt::Debug for Recycle<T> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str("_")
    }
}

impl<T> PartialEq for Recycle<T> {
    fn eq(&self, _: &Self) -> bool {
        true
    }
}

impl<T> Eq for Recycle<T> {}

/// Below this many bytes a buffer is never trimmed (the small lists of a batch).
const TRIM_MIN_BYTES: usize = 64 << 10;

/// Readies `v`, about to go back to a pool, for the next batch: when its capacity is more
/// than twice `fit`'s for what it holds now (and above 64 KiB), an outsized batch grew it,
/// and it is replaced by one of `fit`'s size, so that the pool does not keep that batch's
/// memory for good. The contents are not kept (the next `fit` empties it anyway), so nothing
/// is copied; `shrink_to` would copy, and mimalloc leaves a block shrunk by less than half
/// where it is, whole. The bound is not tighter because each replacement frees and
/// allocates, often on another thread than the one that allocated, and with purging off
/// that churn raised the resident set more than the trimmed slack lowered it (at 1.25×,
/// 95 against 84 MiB over 1,000 batches, and more CPU time: docs/results.md).
pub fn trim<T>(v: &mut Vec<T>) {
    let el = std::mem::size_of::<T>().max(1);
    let need = v.len() + v.len() / 8;
    if v.capacity() * el > TRIM_MIN_BYTES && v.capacity() > 2 * need {
        *v = Vec::with_capacity(need);
    }
}

/// Empties `v` for `n` elements: a buffer too small grows to n plus an eighth (not the
/// doubling of `reserve`), so that a recycled buffer follows the batches it meets (a kept
/// buffer twice the size it needs would stay so for the pool's life).
pub fn fit<T>(v: &mut Vec<T>, n: usize) {
    v.clear();
    if v.capacity() < n {
        v.reserve_exact(n + n / 8);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A buffer over twice its fit is replaced by one of the fit's size; one within the
    /// bound, or below the size floor, is kept as it is.
    #[test]
    fn a_buffer_over_the_bound_is_trimmed() {
        let n = 100_000usize; // 400 KB of u32
        let mut v: Vec<u32> = Vec::with_capacity(3 * n);
        v.extend(0..n as u32);
        trim(&mut v);
        assert!(v.is_empty());
        assert_eq!(v.capacity(), n + n / 8);
        // Within the bound: kept, contents and all.
        let mut w: Vec<u32> = Vec::with_capacity(2 * (n + n / 8));
        w.extend(0..n as u32);
        let p = w.as_ptr();
        trim(&mut w);
        assert_eq!((w.len(), w.as_ptr()), (n, p));
        // Below the floor: kept.
        let mut s: Vec<u32> = Vec::with_capacity(10_000);
        s.push(1);
        trim(&mut s);
        assert_eq!((s.len(), s.capacity()), (1, 10_000));
    }

    /// The cap is the base plus what is held; dropping the hold frees the values beyond.
    #[test]
    fn a_hold_raises_the_cap_until_dropped() {
        let pool: Pool<Vec<u8>> = Pool::new(1);
        let h = pool.hold(3);
        assert_eq!(pool.cap(), 4);
        assert!(pool.take().is_none());
        assert_eq!(pool.misses(), 1);
        for _ in 0..6 {
            pool.give(Vec::new());
        }
        assert_eq!(pool.len(), 4);
        drop(h);
        assert_eq!((pool.cap(), pool.len()), (1, 1));
    }
}
