//! Input gradients: fused path vs candle autograd vs finite differences, for every architecture.

use crate::common::{architectures, observations};
use rlattack::engine::divergence::{gauss_bhattacharyya, gauss_grad_wrt_q, ExpMemo, Gauss};
use rlattack::engine::model::{DifferentiablePolicy, DistBatch, DistKind};
use rlattack::engine::LoadedPolicy;

/// A fixed linear functional of the outputs: L = Σ c·primary + Σ e·log_std.
fn weights(n: usize, seed: f32) -> Vec<f32> {
    (0..n).map(|i| ((i as f32 + 1.0) * seed).sin()).collect()
}

fn functional(d: &DistBatch, state_dependent: bool) -> f64 {
    let c = weights(d.primary.len(), 0.7);
    let e = weights(d.log_std.len(), 1.3);
    let mut v: f64 = d.primary.iter().zip(&c).map(|(a, b)| (*a as f64) * (*b as f64)).sum();
    if state_dependent {
        v += d.log_std.iter().zip(&e).map(|(a, b)| (*a as f64) * (*b as f64)).sum::<f64>();
    }
    v
}

fn vjp(net: &dyn DifferentiablePolicy, obs: &[f32], rows: usize) -> (DistBatch, Vec<f32>) {
    let mut grad = vec![0.0; obs.len()];
    let mut up = |d: &DistBatch, g: &mut DistBatch| {
        g.primary.copy_from_slice(&weights(d.primary.len(), 0.7));
        g.log_std.copy_from_slice(&weights(d.log_std.len(), 1.3));
    };
    let dist = net.forward_vjp(obs, rows, &mut up, &mut grad).unwrap();
    (dist, grad)
}

#[test]
fn fused_and_candle_agree_on_outputs_and_input_gradients() {
    for (name, model) in architectures() {
        let p = LoadedPolicy::new(model).unwrap();
        let d = p.model().obs_dim();
        let rows = 11;
        let obs = observations(rows, d, 4);
        let (df, gf) = vjp(p.fused(), &obs, rows);
        let (dc, gc) = vjp(p.candle(), &obs, rows);
        for (a, b) in df.primary.iter().chain(&df.log_std).zip(dc.primary.iter().chain(&dc.log_std)) {
            assert!((a - b).abs() <= 2e-5 * (1.0 + b.abs()), "{name}: output {a} vs candle {b}");
        }
        let norm = gc.iter().map(|v| v * v).sum::<f32>().sqrt();
        assert!(norm > 1e-4, "{name}: candle input gradient is zero");
        for (a, b) in gf.iter().zip(&gc) {
            assert!((a - b).abs() <= 2e-5 * (1.0 + norm), "{name}: gradient {a} vs candle {b}");
        }
    }
}

#[test]
fn input_gradients_match_finite_differences() {
    for (name, model) in architectures() {
        let p = LoadedPolicy::new(model).unwrap();
        let sd = p.model().state_dependent_std();
        let d = p.model().obs_dim();
        let rows = 3;
        // Inside the normalizer's clip range so the finite difference sees the same branch.
        let obs: Vec<f32> = observations(rows, d, 8).iter().map(|v| 0.5 * v).collect();
        for net in [p.fused() as &dyn DifferentiablePolicy, p.candle()] {
            let (_, grad) = vjp(net, &obs, rows);
            let h = 2e-3f32;
            let mut worst = 0.0f64;
            let mut scale = 0.0f64;
            for k in 0..obs.len() {
                let (mut a, mut b) = (obs.clone(), obs.clone());
                a[k] += h;
                b[k] -= h;
                let fd = (functional(&net.forward(&a, rows).unwrap(), sd) - functional(&net.forward(&b, rows).unwrap(), sd)) / (a[k] - b[k]) as f64;
                worst = worst.max((fd - grad[k] as f64).abs());
                scale = scale.max(fd.abs());
            }
            assert!(scale > 1e-3, "{name}: finite differences are all zero");
            assert!(worst <= 5e-3 * scale, "{name}: max |analytic − finite difference| = {worst} (scale {scale})");
        }
    }
}

/// The DAPGD objective end to end: ∇ₛ D_B(π(s₀), π(s)) through the policy, against finite
/// differences of the objective itself.
#[test]
fn dapgd_objective_gradient_matches_finite_differences() {
    for (name, model) in architectures() {
        if model.kind() != DistKind::Gaussian {
            continue;
        }
        let p = LoadedPolicy::new(model).unwrap();
        let d = p.model().obs_dim();
        let x0 = observations(1, d, 21).iter().map(|v| 0.5 * v).collect::<Vec<f32>>();
        let x: Vec<f32> = x0.iter().enumerate().map(|(i, v)| v + 0.05 * ((i as f32) * 1.7).sin()).collect();
        let clean = p.fused().forward(&x0, 1).unwrap();
        let objective = |s: &[f32]| {
            let q = p.fused().forward(s, 1).unwrap();
            gauss_bhattacharyya(Gauss { mean: &clean.primary, log_std: &clean.log_std }, Gauss { mean: &q.primary, log_std: &q.log_std })
        };
        let mut grad = vec![0.0; d];
        let mut up = |q: &DistBatch, g: &mut DistBatch| {
            let (gm, gl) = (&mut g.primary, &mut g.log_std);
            gauss_grad_wrt_q(
                rlattack::engine::divergence::Divergence::Bhattacharyya,
                Gauss { mean: &clean.primary, log_std: &clean.log_std },
                Gauss { mean: &q.primary, log_std: &q.log_std },
                None,
                &[],
                &mut ExpMemo::default(),
                gm,
                gl,
            );
        };
        p.fused().forward_vjp(&x, 1, &mut up, &mut grad).unwrap();
        let h = 2e-3f32;
        let mut scale = 0.0f64;
        let mut worst = 0.0f64;
        for k in 0..d {
            let (mut a, mut b) = (x.clone(), x.clone());
            a[k] += h;
            b[k] -= h;
            let fd = (objective(&a) - objective(&b)) / (a[k] - b[k]) as f64;
            scale = scale.max(fd.abs());
            worst = worst.max((fd - grad[k] as f64).abs());
        }
        assert!(scale > 1e-6, "{name}: objective is flat");
        assert!(worst <= 1e-2 * scale, "{name}: max error {worst} vs scale {scale}");
    }
}
