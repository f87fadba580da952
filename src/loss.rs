//! The scalar LaneGCN loss from the four terms every backend's `pred_loss` returns. Plain
//! arithmetic on host values, shared by training, validation and the reference check, so it
//! belongs to no backend.

/// `cls_sum / num_cls + reg_sum / num_reg` (the terms already carry their coefficients); the
/// epsilon keeps a batch without a positive actor finite.
pub fn loss_from_terms(terms: &[f64]) -> f64 {
    terms[0] / (terms[1] + 1e-10) + terms[2] / (terms[3] + 1e-10)
}
