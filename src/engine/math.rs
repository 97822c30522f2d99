//! Small numeric helpers the attack and the diagnostics share.

/// The index of the largest value (the first of ties).
pub fn argmax(v: &[f32]) -> usize {
    let mut best = 0;
    for i in 1..v.len() {
        if v[i] > v[best] {
            best = i;
        }
    }
    best
}

/// The softmax of logits, shifted by their maximum so that it cannot overflow.
pub fn softmax(v: &[f32]) -> Vec<f32> {
    let mut out = vec![0.0; v.len()];
    softmax_into(v, &mut out);
    out
}

/// [`softmax`] into `out` (as long as `v`), without allocating: the attack loop's per-row form.
pub fn softmax_into(v: &[f32], out: &mut [f32]) {
    assert_eq!(v.len(), out.len(), "one probability per logit");
    let m = v.iter().cloned().fold(f32::NEG_INFINITY, f32::max);
    for (o, x) in out.iter_mut().zip(v) {
        *o = (x - m).exp();
    }
    let s: f32 = out.iter().sum();
    out.iter_mut().for_each(|x| *x /= s);
}
