//! GPU memory is bounded and explained: fine size classes for large buffers, a budget that
//! evicts free buffers, and an out-of-memory error that says what was asked and what fits.

use lanegcn::backend::gpu::{parse_bytes, size_class, GpuBackend};
use lanegcn::backend::Backend;

const MIB: u64 = 1 << 20;

fn gpu() -> GpuBackend {
    GpuBackend::new().expect("a GPU adapter (lavapipe on CI)")
}

#[test]
fn size_classes_waste_at_most_an_eighth_above_a_mebibyte() {
    let max = 1 << 40;
    for bytes in [1, 255, 257, 4096, 1000, MIB - 1, MIB] {
        assert_eq!(size_class(bytes, max), bytes.max(256).next_power_of_two());
    }
    let mut prev = 0;
    for bytes in (1..4000).map(|i| MIB + i * 123_457) {
        let c = size_class(bytes, max);
        assert!(c >= bytes && c >= prev, "class {c} of {bytes}");
        assert!(
            (c - bytes) * 8 <= bytes,
            "class {c} wastes more than 1/8 of {bytes}"
        );
        prev = c;
    }
    // A 300 MB LaneConv product: 288 MiB, not 512 MiB.
    assert_eq!(size_class(300_000_000, max), 288 * MIB);
    // Past the adapter's largest buffer: the exact size rounded to 256 B.
    assert_eq!(size_class(290_000_000, 295_000_000), 290_000_128);
}

#[test]
fn sizes_parse_with_binary_suffixes() {
    assert_eq!(parse_bytes("6G"), Some(6 << 30));
    assert_eq!(parse_bytes("6000m"), Some(6000 << 20));
    assert_eq!(parse_bytes("512KiB"), Some(512 << 10));
    assert_eq!(parse_bytes("1.5g"), Some(3 << 29));
    assert_eq!(parse_bytes("1234"), Some(1234));
    for bad in ["", "G", "lots", "-1G", "0"] {
        assert_eq!(parse_bytes(bad), None, "{bad}");
    }
}

#[test]
fn the_budget_evicts_free_buffers_instead_of_growing() {
    let mut be = gpu();
    be.set_memory_budget(Some(16 * MIB));
    // Batches of different sizes: each size class's free buffers would otherwise stay.
    for n in [1usize, 2, 3, 2, 1, 3] {
        let t = be.zeros(&[n * 1024 * 1024]); // n × 4 MiB
        let t2 = be.upload(&vec![1.0; 1024], &[1024]);
        be.sync();
        drop((t, t2));
    }
    let st = be.pool_stats();
    assert!(st.peak_held_bytes <= 16 * MIB, "{st:?}");
    assert!(st.evicted_bytes > 0, "nothing evicted: {st:?}");
    assert!(st.peak_live_bytes >= 12 * MIB + 4096, "{st:?}");
    // Data stays right across evictions.
    let t = be.upload(&[1.0, 2.0, 3.0], &[3]);
    assert_eq!(be.download(&t), vec![1.0, 2.0, 3.0]);
}

#[test]
fn running_out_of_memory_says_what_was_asked_and_what_fits() {
    let mut be = gpu();
    be.set_memory_budget(Some(8 * MIB));
    let keep = be.zeros(&[1024 * 1024]); // 4 MiB live
    let err = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
        drop(be.zeros(&[2 * 1024 * 1024])) // 8 MiB more: over the budget
    }))
    .expect_err("over the budget must fail");
    let msg = err
        .downcast_ref::<String>()
        .cloned()
        .unwrap_or_else(|| err.downcast_ref::<&str>().unwrap_or(&"").to_string());
    eprintln!("{msg}");
    for part in [
        "out of GPU memory",
        "8388608 bytes",
        "4.0 MiB in use",
        "budget 8.0 MiB",
        "--batch-size",
        "LANEGCN_GPU_MEMORY",
        be.context().info.name.as_str(),
    ] {
        assert!(msg.contains(part), "message lacks `{part}`: {msg}");
    }
    // The 8 MiB budget holds two thirds of the 12 MiB this step needs.
    assert!(msg.contains("about 66%"), "{msg}");
    drop(keep);
    // The pending clear of `keep` holds its buffer until submitted.
    be.sync();
    // Under the budget it works again.
    let t = be.zeros(&[1024 * 1024]);
    assert_eq!(be.download(&t).len(), 1024 * 1024);
}

#[test]
fn zero_or_backward_timestamps_are_detected() {
    use lanegcn::backend::gpu::timestamps_plausible;
    assert!(timestamps_plausible(&[10, 20, 20, 35]));
    assert!(!timestamps_plausible(&[0, 0, 0, 0]));
    assert!(!timestamps_plausible(&[30, 20]));
}
