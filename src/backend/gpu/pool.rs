//! Buffers pooled by size class: a buffer goes back to its class's free list when the last
//! tensor handle drops, so steady-state training reuses the same buffers batch after batch.

use std::collections::HashMap;
use std::sync::{Arc, Mutex};

#[derive(Default)]
pub(crate) struct PoolInner {
    free: HashMap<(u64, bool), Vec<wgpu::Buffer>>,
    created: u64,
    created_bytes: u64,
}

/// Counters of the buffer pool (the steady-state test reads these).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct PoolStats {
    /// Buffers ever created by the pool.
    pub buffers_created: u64,
    /// Their total size in bytes.
    pub bytes_created: u64,
}

/// One pooled buffer; returns itself to the pool on drop.
pub struct PoolBuf {
    buf: Option<wgpu::Buffer>,
    class: u64,
    readback: bool,
    pool: Arc<Mutex<PoolInner>>,
}

impl PoolBuf {
    pub fn raw(&self) -> &wgpu::Buffer {
        self.buf.as_ref().expect("live pooled buffer")
    }
}

impl Drop for PoolBuf {
    fn drop(&mut self) {
        if let (Some(b), Ok(mut p)) = (self.buf.take(), self.pool.lock()) {
            p.free
                .entry((self.class, self.readback))
                .or_default()
                .push(b);
        }
    }
}

#[derive(Clone, Default)]
pub(crate) struct Pool {
    inner: Arc<Mutex<PoolInner>>,
}

/// Size classes: powers of two from 256 B (at most 2× waste, few classes), or the exact size
/// (rounded to 256 B) where the power of two would pass the adapter's largest buffer.
fn size_class(bytes: u64, max: u64) -> u64 {
    let b = bytes.max(256);
    let p = b.next_power_of_two();
    if p <= max {
        p
    } else {
        b.div_ceil(256) * 256
    }
}

impl Pool {
    pub fn get(&self, device: &wgpu::Device, bytes: u64, readback: bool, max: u64) -> Arc<PoolBuf> {
        let class = size_class(bytes, max);
        let mut p = self.inner.lock().expect("pool lock");
        let buf = match p.free.get_mut(&(class, readback)).and_then(Vec::pop) {
            Some(b) => b,
            None => {
                p.created += 1;
                p.created_bytes += class;
                let usage = if readback {
                    wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST
                } else {
                    wgpu::BufferUsages::STORAGE
                        | wgpu::BufferUsages::COPY_SRC
                        | wgpu::BufferUsages::COPY_DST
                };
                device.create_buffer(&wgpu::BufferDescriptor {
                    label: Some(if readback {
                        "lanegcn readback"
                    } else {
                        "lanegcn tensor"
                    }),
                    size: class,
                    usage,
                    mapped_at_creation: false,
                })
            }
        };
        Arc::new(PoolBuf {
            buf: Some(buf),
            class,
            readback,
            pool: self.inner.clone(),
        })
    }

    pub fn stats(&self) -> PoolStats {
        let p = self.inner.lock().expect("pool lock");
        PoolStats {
            buffers_created: p.created,
            bytes_created: p.created_bytes,
        }
    }
}
