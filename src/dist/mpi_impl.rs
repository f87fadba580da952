//! The MPI form of `Collective` (cargo feature `mpi`), on the `mpi` crate (rsmpi).
//!
//! The floating-point sum is a reduce-scatter then an all-gather, both plain data movement:
//! rank j receives every rank's j-th chunk and adds them in rank order, then every rank
//! receives every summed chunk. Each element is thus summed exactly as `ordered_sum` does, on
//! one rank, and each rank sends and receives about 2·(N−1)/N of the buffer (an all-gather of
//! whole buffers would move N−1 times the buffer to every rank).

use super::{ordered_sum, piece, Collective};
use anyhow::{bail, Result};
use mpi::collective::SystemOperation;
use mpi::datatype::{Equivalence, Partition, PartitionMut};
use mpi::topology::{Communicator, SimpleCommunicator};
use mpi::traits::*;
use mpi::Count;

/// Elements per exchange round: MPI counts are 32-bit.
const MAX_SEGMENT: usize = 1 << 28;

/// MPI_COMM_WORLD; MPI is finalised when this is dropped.
pub struct MpiCollective {
    // Field order: the communicator goes before the universe that finalises MPI.
    world: SimpleCommunicator,
    _universe: mpi::environment::Universe,
}

impl MpiCollective {
    /// Initialise MPI (once per process). Only the calling thread uses MPI.
    pub fn init() -> Result<Self> {
        let Some(universe) = mpi::initialize() else {
            bail!("MPI was already initialised in this process");
        };
        let world = universe.world();
        Ok(MpiCollective {
            world,
            _universe: universe,
        })
    }

    fn ordered_allreduce<T>(&self, buf: &mut [T])
    where
        T: Equivalence + Copy + Default + std::ops::AddAssign,
    {
        let n = self.size();
        if n == 1 {
            return;
        }
        let me = self.rank();
        for seg in buf.chunks_mut(MAX_SEGMENT) {
            let len = seg.len();
            let chunks: Vec<std::ops::Range<usize>> = (0..n).map(|j| piece(len, n, j)).collect();
            let counts: Vec<Count> = chunks.iter().map(|r| r.len() as Count).collect();
            let displs: Vec<Count> = chunks.iter().map(|r| r.start as Count).collect();
            let mine = chunks[me].len();
            // Reduce-scatter: every rank's copy of my chunk, in rank order.
            let mut recv = vec![T::default(); mine * n];
            {
                let send = Partition::new(&seg[..], &counts[..], &displs[..]);
                let rc: Vec<Count> = vec![mine as Count; n];
                let rd: Vec<Count> = (0..n).map(|k| (k * mine) as Count).collect();
                let mut recvp = PartitionMut::new(&mut recv[..], &rc[..], &rd[..]);
                self.world.all_to_all_varcount_into(&send, &mut recvp);
            }
            let parts: Vec<&[T]> = recv.chunks_exact(mine.max(1)).take(n).collect();
            let mut summed = vec![T::default(); mine];
            if mine > 0 {
                ordered_sum(&mut summed, &parts);
            }
            // All-gather the summed chunks back into place.
            let mut out = PartitionMut::new(seg, &counts[..], &displs[..]);
            self.world.all_gather_varcount_into(&summed[..], &mut out);
        }
    }
}

impl Collective for MpiCollective {
    fn rank(&self) -> usize {
        self.world.rank() as usize
    }
    fn size(&self) -> usize {
        self.world.size() as usize
    }
    fn sum_f32(&self, buf: &mut [f32]) {
        self.ordered_allreduce(buf)
    }
    fn sum_f64(&self, buf: &mut [f64]) {
        self.ordered_allreduce(buf)
    }
    fn sum_counts(&self, buf: &mut [u64]) {
        let send = buf.to_vec();
        self.world
            .all_reduce_into(&send[..], buf, SystemOperation::sum());
    }
    fn broadcast_bytes(&self, root: usize, bytes: &mut Vec<u8>) {
        let root = self.world.process_at_rank(root as i32);
        let mut len = bytes.len() as u64;
        root.broadcast_into(&mut len);
        bytes.resize(len as usize, 0);
        for seg in bytes.chunks_mut(MAX_SEGMENT) {
            root.broadcast_into(seg);
        }
    }
    fn all_gather_bytes(&self, mine: &[u8]) -> Vec<Vec<u8>> {
        let n = self.size();
        let my_len = mine.len() as u64;
        let mut lens = vec![0u64; n];
        self.world.all_gather_into(&my_len, &mut lens[..]);
        let total: u64 = lens.iter().sum();
        assert!(
            total < Count::MAX as u64,
            "all_gather_bytes: {total} bytes in one exchange"
        );
        let counts: Vec<Count> = lens.iter().map(|&l| l as Count).collect();
        let displs: Vec<Count> = counts
            .iter()
            .scan(0, |at, &c| {
                let d = *at;
                *at += c;
                Some(d)
            })
            .collect();
        let mut all = vec![0u8; total as usize];
        {
            let mut recv = PartitionMut::new(&mut all[..], &counts[..], &displs[..]);
            self.world.all_gather_varcount_into(mine, &mut recv);
        }
        counts
            .iter()
            .zip(&displs)
            .map(|(&c, &d)| all[d as usize..(d + c) as usize].to_vec())
            .collect()
    }
    fn barrier(&self) {
        self.world.barrier();
    }
    fn abort(&self, msg: &str) -> ! {
        use std::io::Write;
        eprintln!("error: rank {} of {}: {msg}", self.rank(), self.size());
        let _ = std::io::stderr().flush();
        self.world.abort(1)
    }
}
