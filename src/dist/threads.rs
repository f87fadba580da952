//! Ranks as threads of one process, with the same collective semantics as MPI: for tests of
//! the data-parallel training without an MPI installation, and for several devices driven by
//! one process.

use super::{ordered_sum, Collective};
use std::sync::{Arc, Barrier, Mutex};

struct Shared {
    slots: Mutex<Vec<Vec<u8>>>,
    barrier: Barrier,
}

/// One rank of a `group`.
pub struct ThreadCollective {
    rank: usize,
    shared: Arc<Shared>,
}

/// `n` connected ranks; hand one to each thread (every rank must take part in every call).
pub fn group(n: usize) -> Vec<ThreadCollective> {
    assert!(n > 0);
    let shared = Arc::new(Shared {
        slots: Mutex::new(vec![Vec::new(); n]),
        barrier: Barrier::new(n),
    });
    (0..n)
        .map(|rank| ThreadCollective {
            rank,
            shared: shared.clone(),
        })
        .collect()
}

fn to_bytes<T: bytemuck::Pod>(xs: &[T]) -> Vec<u8> {
    bytemuck::cast_slice(xs).to_vec()
}

fn from_bytes<T: bytemuck::Pod>(b: &[u8]) -> Vec<T> {
    let mut v = vec![T::zeroed(); b.len() / std::mem::size_of::<T>()];
    bytemuck::cast_slice_mut(&mut v).copy_from_slice(b);
    v
}

impl ThreadCollective {
    fn sum_pod<T: bytemuck::Pod + std::ops::AddAssign>(&self, buf: &mut [T]) {
        let all: Vec<Vec<T>> = self
            .all_gather_bytes(&to_bytes(buf))
            .iter()
            .map(|b| from_bytes(b))
            .collect();
        let refs: Vec<&[T]> = all.iter().map(Vec::as_slice).collect();
        ordered_sum(buf, &refs);
    }
}

impl Collective for ThreadCollective {
    fn rank(&self) -> usize {
        self.rank
    }
    fn size(&self) -> usize {
        self.shared.slots.lock().unwrap().len()
    }
    fn sum_f32(&self, buf: &mut [f32]) {
        self.sum_pod(buf)
    }
    fn sum_f64(&self, buf: &mut [f64]) {
        self.sum_pod(buf)
    }
    fn sum_counts(&self, buf: &mut [u64]) {
        self.sum_pod(buf)
    }
    fn broadcast_bytes(&self, root: usize, bytes: &mut Vec<u8>) {
        let mine = if self.rank == root {
            std::mem::take(bytes)
        } else {
            Vec::new()
        };
        *bytes = self.all_gather_bytes(&mine).swap_remove(root);
    }
    fn all_gather_bytes(&self, mine: &[u8]) -> Vec<Vec<u8>> {
        self.shared.slots.lock().unwrap()[self.rank] = mine.to_vec();
        self.shared.barrier.wait();
        let all = self.shared.slots.lock().unwrap().clone();
        // Nobody overwrites a slot before everyone has read it.
        self.shared.barrier.wait();
        all
    }
    fn barrier(&self) {
        self.shared.barrier.wait();
    }
    fn abort(&self, msg: &str) -> ! {
        eprintln!("error: rank {} of {}: {msg}", self.rank, self.size());
        // The ranks share the process: ending it ends them all.
        std::process::exit(1)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn threads_sum_in_rank_order() {
        let n = 3;
        type Seen = (Vec<f32>, Vec<u64>, Vec<u8>, Vec<Vec<u8>>);
        let out: Vec<Seen> = std::thread::scope(|s| {
            let hs: Vec<_> = group(n)
                .into_iter()
                .map(|c| {
                    s.spawn(move || {
                        let r = c.rank();
                        let mut f = vec![[1e8f32, 1.0, -1e8][r], r as f32];
                        c.sum_f32(&mut f);
                        let mut k = vec![r as u64 + 1];
                        c.sum_counts(&mut k);
                        let mut b = if r == 2 { b"two".to_vec() } else { vec![] };
                        c.broadcast_bytes(2, &mut b);
                        let g = c.all_gather_bytes(&vec![r as u8; r]);
                        c.barrier();
                        (f, k, b, g)
                    })
                })
                .collect();
            hs.into_iter().map(|h| h.join().unwrap()).collect()
        });
        for (f, k, b, g) in out {
            assert_eq!(f, [(1e8f32 + 1.0) + -1e8, 3.0]);
            assert_eq!(k, [6]);
            assert_eq!(b, b"two");
            assert_eq!(g, vec![vec![], vec![1u8], vec![2, 2]]);
        }
    }
}
