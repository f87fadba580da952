//! Bounded pools of prepared-batch buffers: `pipeline::prepare` builds each batch and its
//! tables into buffers taken from a pool, and dropping them (on whichever thread) hands the
//! buffers back, so that a warm epoch allocates (almost) nothing per batch and the memory of
//! the prepared batches is the pool's, whatever the run's length.

use std::fmt;
use std::sync::Mutex;

/// Values kept for reuse, at most `cap` of them (one beyond is freed).
pub struct Pool<T> {
    free: Mutex<Vec<T>>,
    cap: usize,
}

impl<T> Pool<T> {
    pub const fn new(cap: usize) -> Self {
        Pool {
            free: Mutex::new(Vec::new()),
            cap,
        }
    }

    /// A kept value (the last one given back), if any.
    pub fn take(&self) -> Option<T> {
        self.free.lock().unwrap_or_else(|e| e.into_inner()).pop()
    }

    /// Keeps `t` for reuse, or drops it when the pool is full.
    pub fn give(&self, t: T) {
        let mut g = self.free.lock().unwrap_or_else(|e| e.into_inner());
        if g.len() < self.cap {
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
const TRIM_MIN_BYTES: usize = 256 << 10;

/// Shrinks `v` when its capacity is more than twice what it holds and above 256 KiB: a
/// batch far larger than the typical one grew it, and a pool keeping it would keep the
/// largest batch's memory for good. Slack up to 2× is kept so that batches of ordinary
/// spread reuse the buffer without reallocating.
pub fn trim<T>(v: &mut Vec<T>) {
    let el = std::mem::size_of::<T>().max(1);
    if v.capacity() * el > TRIM_MIN_BYTES && v.capacity() > 2 * v.len() {
        v.shrink_to(v.len() + v.len() / 4);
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
