//! Time of the gradient exchange per step: the rank-order sum of one flat f32 buffer of the
//! default model's size (3.7 M parameters, 15 MB) over the ranks, as the training loop does it.
//!
//! cargo build --release --features mpi --example dist_exchange
//! mpirun -np 2 target/release/examples/dist_exchange [parameters] [repetitions]

use lanegcn::dist;
use std::time::Instant;

fn main() -> anyhow::Result<()> {
    let mut args = std::env::args().skip(1);
    let len: usize = args.next().map_or(Ok(3_700_000), |a| a.parse())?;
    let reps: usize = args.next().map_or(Ok(20), |a| a.parse())?;
    let c = dist::init()?;
    let mut buf: Vec<f32> = (0..len).map(|i| (i % 1000) as f32 * 1e-3).collect();
    c.sum_f32(&mut buf); // warm-up: connections, buffers
    c.barrier();
    let mut times = Vec::with_capacity(reps);
    for _ in 0..reps {
        c.barrier();
        let t = Instant::now();
        c.sum_f32(&mut buf);
        times.push(t.elapsed().as_secs_f64());
        // Keep the values bounded without changing the traffic.
        buf.iter_mut().for_each(|x| *x *= 0.5);
    }
    times.sort_by(f64::total_cmp);
    if c.rank() == 0 {
        println!(
            "ranks {} | {len} f32 ({:.1} MB) | rank-order sum: median {:.2} ms, min {:.2} ms over {reps}",
            c.size(),
            len as f64 * 4.0 / 1e6,
            times[reps / 2] * 1e3,
            times[0] * 1e3
        );
    }
    Ok(())
}
