//! `lanegcn`: parse the command line, run the command (see `cli`), print its error.

mod cli;

/// mimalloc keeps freed large blocks for reuse: the CPU backend allocates tens of MB per op, and
/// the system allocator's mmap/munmap of each one cost ~15% of a training step in page faults
/// and TLB shootdowns (measured with perf on the fixture batch).
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

/// `mi_option_purge_delay` of the bundled mimalloc (`mi_option_e` in `mimalloc.h`: 15 in both
/// v2 and v3); `libmimalloc-sys` does not export this one.
const MI_OPTION_PURGE_DELAY: libmimalloc_sys::mi_option_t = 15;

/// `mi_option_allow_thp` of the bundled mimalloc v3 (`mi_option_e` in `mimalloc.h`).
const MI_OPTION_ALLOW_THP: libmimalloc_sys::mi_option_t = 43;

/// Turns transparent huge pages off for this process (`PR_SET_THP_DISABLE`, Linux 3.15+),
/// as mimalloc itself does for `MIMALLOC_ALLOW_THP=0`; the allocator's arena is reserved (and
/// asked for huge pages) before `main`, so the option alone would come too late for it.
#[cfg(target_os = "linux")]
fn disable_thp() {
    extern "C" {
        fn prctl(option: std::ffi::c_int, ...) -> std::ffi::c_int;
    }
    const PR_SET_THP_DISABLE: std::ffi::c_int = 41;
    // SAFETY: sets a flag of this process; no memory is involved. A kernel without the
    // option returns an error, and the process keeps huge pages (nothing else changes).
    unsafe {
        libmimalloc_sys::mi_option_set(MI_OPTION_ALLOW_THP, 0);
        let _ = prctl(
            PR_SET_THP_DISABLE,
            1 as std::ffi::c_ulong,
            0 as std::ffi::c_ulong,
            0 as std::ffi::c_ulong,
            0 as std::ffi::c_ulong,
        );
    }
}

#[cfg(not(target_os = "linux"))]
fn disable_thp() {}

fn main() {
    cli::device::quiet_headless_probe();
    // mimalloc hands freed memory back to the OS 10 ms after it is freed (its purge delay), and
    // the next training step faults it back in, a transparent huge page of 2 MiB cleared per
    // fault: perf put `clear_page_erms` at 16% of a CPU training step on the fixture batch.
    // A trainer allocates the same sizes every step, so the freed memory is kept for reuse
    // (a few % faster per step, ~3% more peak memory). MIMALLOC_PURGE_DELAY=N overrides it.
    // A bounded delay was measured for the data pipeline's sake and not taken: at 1,000 ms a
    // CPU training step cost ~7% more CPU time (most of it in the kernel), while 1,000
    // batches of a large cache peaked 3 MiB lower, inside the runs' spread; at 10,000 ms
    // the peak did not move (docs/results.md, "Recycled batch pools sized by the pipeline").
    if std::env::var_os("MIMALLOC_PURGE_DELAY").is_none() {
        // SAFETY: sets a plain integer option of the allocator; no memory is involved.
        unsafe { libmimalloc_sys::mi_option_set(MI_OPTION_PURGE_DELAY, -1) };
    }
    // mimalloc asks for transparent huge pages on its arena; with purging off, every 2 MiB
    // region ever touched then stays resident whatever is alive in it, and the resident set
    // of a long data pipeline climbs with the run's length (docs/design.md, "Memory of the
    // prepared batches"). Small pages keep it at what is in use. MIMALLOC_ALLOW_THP=1
    // keeps huge pages.
    if std::env::var_os("MIMALLOC_ALLOW_THP").is_none() {
        disable_thp();
    }
    if let Err(e) = cli::run() {
        // A run stopped by SIGINT/SIGTERM: where it stopped and how to resume, 130 or 143.
        if let Some(s) = e.downcast_ref::<lanegcn::run::stop::Stopped>() {
            if !s.message.is_empty() {
                print_whole(&format!("{s}\n"));
            }
            std::process::exit(s.exit_code());
        }
        print_whole(&format!("error: {e:#}\n"));
        std::process::exit(1);
    }
}

/// One write of the whole message to stderr (`eprintln!` writes each formatted piece
/// separately, so under `mpirun`, whose output merges every rank's, another process's lines
/// could land inside it).
fn print_whole(msg: &str) {
    use std::io::Write;
    let _ = std::io::stderr().lock().write_all(msg.as_bytes());
}
