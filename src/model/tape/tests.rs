//! The tape's fused ops against the unfused ops they replace, on the CPU: the same values and
//! parameter gradients bit for bit, including the cases the model does not reach (a fused
//! ReLU read by two ops, a block of `linear_blocks` that receives no gradient).

use super::*;
use crate::backend::cpu::CpuBackend;

type Cpu = CpuBackend<f32>;

fn vals(seed: u32, n: usize) -> Vec<f32> {
    let mut s = seed.wrapping_mul(2_654_435_761).wrapping_add(1);
    (0..n)
        .map(|_| {
            s = s.wrapping_mul(1_103_515_245).wrapping_add(12_345);
            ((s >> 8) as f32 / (1u32 << 24) as f32) * 2.0 - 1.0
        })
        .collect()
}

fn param(t: &mut Tape<Cpu>, be: &mut Cpu, i: usize, shape: &[usize]) -> Var {
    let n = shape.iter().product();
    t.param(i, be.upload(&vals(i as u32 + 7, n), shape))
}

fn bits(be: &mut Cpu, g: &[Option<<Cpu as TensorOps>::T>]) -> Vec<Vec<u32>> {
    g.iter()
        .map(|g| {
            let v = g.as_ref().map(|t| be.download(t)).unwrap_or_default();
            v.iter().map(|x| x.to_bits()).collect()
        })
        .collect()
}

/// x → linear+ReLU → one or two linears, fused or as linear then relu.
fn relu_grads(fused: bool, two_uses: bool) -> Vec<Vec<u32>> {
    let be = &mut Cpu::new();
    let mut t = Tape::new();
    let x = t.input(be.upload(&vals(1, 15), &[5, 3]));
    let (w1, b1) = (param(&mut t, be, 0, &[4, 3]), param(&mut t, be, 1, &[4]));
    let h = if fused {
        t.linear_relu(be, x, w1, Some(b1))
    } else {
        let h = t.linear(be, x, w1, Some(b1));
        t.relu(be, h)
    };
    let w2 = param(&mut t, be, 2, &[2, 4]);
    let y1 = t.linear(be, h, w2, None);
    let mut seeds = vec![(y1, be.upload(&vals(2, 10), &[5, 2]))];
    if two_uses {
        let w3 = param(&mut t, be, 3, &[3, 4]);
        let y2 = t.linear(be, h, w3, None);
        seeds.push((y2, be.upload(&vals(3, 15), &[5, 3])));
    }
    let g = t.backward(be, seeds, 4);
    bits(be, &g)
}

#[test]
fn fused_relu_gives_the_unfused_gradients() {
    for two_uses in [false, true] {
        assert_eq!(
            relu_grads(true, two_uses),
            relu_grads(false, two_uses),
            "two uses: {two_uses}"
        );
    }
}

/// Three blocks on one w[2, 9]; only blocks 0 and 2 get a gradient.
fn block_grads(fused: bool) -> Vec<Vec<u32>> {
    let be = &mut Cpu::new();
    let mut t = Tape::new();
    let w = param(&mut t, be, 0, &[2, 9]);
    let xs: Vec<Var> = (0..3)
        .map(|j| param(&mut t, be, 1 + j, &[4 + j, 3]))
        .collect();
    let ys = if fused {
        t.linear_blocks(be, &xs, w)
    } else {
        let ws = t.split(be, w, &[3, 3, 3]);
        (0..3).map(|j| t.linear(be, xs[j], ws[j], None)).collect()
    };
    let seeds = vec![
        (ys[0], be.upload(&vals(4, 8), &[4, 2])),
        (ys[2], be.upload(&vals(5, 12), &[6, 2])),
    ];
    let g = t.backward(be, seeds, 4);
    bits(be, &g)
}

#[test]
fn linear_blocks_give_the_split_gradients() {
    let (f, u) = (block_grads(true), block_grads(false));
    assert_eq!(f, u);
    // Block 1's columns of dw are zero (its output had no gradient).
    let dw: Vec<f32> = f[0].iter().map(|&b| f32::from_bits(b)).collect();
    assert!(dw.chunks(9).all(|row| row[3..6].iter().all(|&v| v == 0.0)));
}
