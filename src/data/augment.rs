//! Training-time augmentation: a random rotation of a scenario's agent frame.
//!
//! Everything the model sees is in the agent frame (actor displacements and centres, lane-node
//! centres and vectors), and the loss maps the predictions back to the world frame with the
//! scenario's rotation, where the targets are. Rotating the agent frame by φ therefore rotates
//! every input vector by R(φ) and replaces R(θ) by R(θ + φ); the targets, the lane graph and the
//! Att pairs (distances are unchanged by a rotation) stay as they are.

use super::Scenario;

/// `s` with its agent frame rotated by `phi` radians (counter-clockwise).
pub fn rotate_scenario(s: &Scenario, phi: f64) -> Scenario {
    let mut o = s.clone();
    rotate_in_place(&mut o, phi);
    o
}

/// `rotate_scenario` in place: a decoded scenario is rotated without a copy.
pub fn rotate_in_place(o: &mut Scenario, phi: f64) {
    let (sn, cs) = phi.sin_cos();
    let rot = |v: &mut [f32]| {
        for p in v.chunks_exact_mut(2) {
            let (x, y) = (p[0] as f64, p[1] as f64);
            p[0] = (cs * x - sn * y) as f32;
            p[1] = (sn * x + cs * y) as f32;
        }
    };
    // feats rows are (dx, dy, valid): rotate the displacement, keep the flag.
    for step in o.feats.chunks_exact_mut(3) {
        rot(&mut step[..2]);
    }
    rot(&mut o.ctrs);
    rot(&mut o.graph.ctrs);
    rot(&mut o.graph.feats);
    o.theta += phi;
    let (st, ct) = o.theta.sin_cos();
    o.rot = [ct as f32, -st as f32, st as f32, ct as f32];
}

/// The rotation angle (radians) of scenario `slot` of batch `batch` in epoch `epoch`: uniform in
/// [−max_deg, max_deg] degrees, a function of these numbers and the seed only, so a resumed run
/// draws the same angles as an uninterrupted one.
pub fn rotation_angle(seed: u64, epoch: usize, batch: usize, slot: usize, max_deg: f32) -> f64 {
    // splitmix64 over the four numbers.
    let mut z = seed
        ^ (epoch as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15)
        ^ (batch as u64).wrapping_mul(0xC2B2_AE3D_27D4_EB4F)
        ^ (slot as u64).wrapping_mul(0x1656_67B1_9E37_79F9);
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^= z >> 31;
    let u = (z >> 11) as f64 / (1u64 << 53) as f64; // [0, 1)
    (2.0 * u - 1.0) * (max_deg as f64).to_radians()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::ModelConfig;
    use crate::data::toy::toy_scenario;

    fn world(s: &Scenario, local: &[f32]) -> Vec<f64> {
        // world = local · R + orig (row vectors), as the loss maps predictions.
        let r = s.rot.map(|v| v as f64);
        local
            .chunks_exact(2)
            .flat_map(|p| {
                let (x, y) = (p[0] as f64, p[1] as f64);
                [
                    x * r[0] + y * r[2] + s.orig[0] as f64,
                    x * r[1] + y * r[3] + s.orig[1] as f64,
                ]
            })
            .collect()
    }

    #[test]
    fn rotation_keeps_world_positions_distances_and_inverts() {
        let s = toy_scenario(3, 6, 4, 5, &ModelConfig::default());
        for &phi in &[0.3, -2.5, std::f64::consts::PI] {
            let r = rotate_scenario(&s, phi);
            // The same points in the world, for actors and lane nodes.
            for (a, b) in world(&s, &s.ctrs).iter().zip(world(&r, &r.ctrs)) {
                assert!((a - b).abs() < 1e-3, "actor centre {a} vs {b}");
            }
            for (a, b) in world(&s, &s.graph.ctrs)
                .iter()
                .zip(world(&r, &r.graph.ctrs))
            {
                assert!((a - b).abs() < 1e-3, "node centre {a} vs {b}");
            }
            // Lengths unchanged (so are the Att pairs), validity flags untouched.
            for (a, b) in s.graph.feats.chunks(2).zip(r.graph.feats.chunks(2)) {
                let (la, lb) = (a[0].hypot(a[1]), b[0].hypot(b[1]));
                assert!((la - lb).abs() < 1e-4);
            }
            for (a, b) in s.feats.chunks(3).zip(r.feats.chunks(3)) {
                assert_eq!(a[2], b[2]);
            }
            assert_eq!(s.gt_preds, r.gt_preds);
            // And back.
            let back = rotate_scenario(&r, -phi);
            for (a, b) in s.ctrs.iter().zip(&back.ctrs) {
                assert!((a - b).abs() < 1e-4);
            }
            for (a, b) in s.rot.iter().zip(&back.rot) {
                assert!((a - b).abs() < 1e-6);
            }
        }
    }

    #[test]
    fn angles_are_bounded_reproducible_and_vary() {
        let a: Vec<f64> = (0..200).map(|i| rotation_angle(7, 2, i, 3, 30.0)).collect();
        let max = 30f64.to_radians();
        assert!(a.iter().all(|&x| x.abs() <= max));
        assert!(a.iter().any(|&x| x > 0.8 * max) && a.iter().any(|&x| x < -0.8 * max));
        assert_eq!(a[5], rotation_angle(7, 2, 5, 3, 30.0));
        assert_ne!(
            rotation_angle(7, 2, 5, 3, 30.0),
            rotation_angle(8, 2, 5, 3, 30.0)
        );
        assert_eq!(rotation_angle(7, 2, 5, 3, 0.0), 0.0);
    }
}
