//! Divergences against known-answer vectors (the textbook closed forms of the diagonal-Gaussian
//! Bhattacharyya distance, KL and W2, and the categorical sums, evaluated for the fixed
//! distributions below) and their gradients against finite differences.

use rlattack::engine::divergence::*;
use rlattack::engine::Rng;

fn close(got: f64, want: f64, tol: f64, what: &str) {
    assert!((got - want).abs() <= tol, "{what}: got {got}, want {want} (tol {tol})");
}

fn ln(v: &[f32]) -> Vec<f32> {
    v.iter().map(|x| x.ln()).collect()
}

fn g<'a>(mean: &'a [f32], log_std: &'a [f32]) -> Gauss<'a> {
    Gauss { mean, log_std }
}

#[test]
fn gaussian_1d_vector() {
    let (m1, l1) = ([0.3f32], ln(&[0.5]));
    let (m2, l2) = ([-0.4f32], ln(&[1.2]));
    let (p, q) = (g(&m1, &l1), g(&m2, &l2));
    close(gauss_bhattacharyya(p, q), 0.2436886932, 1e-6, "D_B");
    close(gauss_kl(p, q), 0.6324131818, 1e-6, "KL(P||Q)");
    close(gauss_kl(q, p), 2.4845312626, 1e-5, "KL(Q||P)");
    close(gauss_w2_sq(p, q, None), 0.98, 1e-6, "W2^2");
    let (_, h2) = js_bounds(gauss_bhattacharyya(p, q));
    close(h2, 0.2162684227, 1e-6, "H^2");
    // Monte Carlo: 200k draws per side; the estimator's standard error is well under 0.002 here.
    let js = gauss_js_mc(p, q, 200_000, &mut Rng::new(11));
    close(js, 0.1802248345, 0.003, "JS (Monte Carlo)");
    let (lo, hi) = js_bounds(gauss_bhattacharyya(p, q));
    assert!(lo <= 0.1802248345 && 0.1802248345 <= hi, "JS bounds {lo}..{hi}");
}

#[test]
fn gaussian_2d_vector() {
    let (m1, l1) = ([0.3f32, -1.0], ln(&[0.5, 0.2]));
    let (m2, l2) = ([-0.4f32, -0.7], ln(&[1.2, 0.25]));
    let (p, q) = (g(&m1, &l1), g(&m2, &l2));
    close(gauss_bhattacharyya(p, q), 0.4755471946, 1e-6, "D_B");
    close(gauss_kl(p, q), 1.3955567331, 1e-5, "KL(P||Q)");
    close(gauss_kl(q, p), 3.6676377113, 1e-5, "KL(Q||P)");
    close(gauss_w2_sq(p, q, None), 1.0725, 1e-6, "W2^2");
}

#[test]
fn gaussian_shared_std_vector() {
    let ls = ln(&[0.6, 0.6]);
    let (m1, m2) = ([0.1f32, 0.2], [0.4f32, -0.1]);
    let (p, q) = (g(&m1, &ls), g(&m2, &ls));
    close(gauss_bhattacharyya(p, q), 0.0625, 1e-7, "D_B");
    close(gauss_kl(p, q), 0.25, 1e-6, "KL(P||Q)");
    close(gauss_kl(q, p), 0.25, 1e-6, "KL(Q||P)");
    close(gauss_w2_sq(p, q, None), 0.18, 1e-7, "W2^2");
}

#[test]
fn categorical_probability_vector() {
    let (p, q) = (ln(&[0.7, 0.2, 0.1]), ln(&[0.2, 0.5, 0.3]));
    let (db, kl, js) = categorical_all(&p, &q);
    close(db, 0.1466472183, 1e-6, "D_B");
    close(kl, 0.5838147027, 1e-6, "KL(p||q)");
    close(js, 0.1329180061, 1e-6, "JS");
    let (_, klr, _) = categorical_all(&q, &p);
    close(klr, 0.5371764588, 1e-6, "KL(q||p)");
    close(js_bounds(db).1, 0.1364014145, 1e-6, "H^2");
}

#[test]
fn categorical_logit_vector() {
    let (db, kl, _) = categorical_all(&[2.0, 0.5, -1.0], &[0.0, 1.0, 0.3]);
    close(db, 0.2201535805, 1e-6, "D_B");
    close(kl, 0.8143652431, 1e-6, "KL");
}

#[test]
fn tanh_squash_vector() {
    let (m1, l1) = ([0.3f32], ln(&[0.5]));
    let (m2, l2) = ([-0.4f32], ln(&[1.2]));
    let (p, q) = (g(&m1, &l1), g(&m2, &l2));
    // Bhattacharyya is invariant under the squash, so it is computed on the pre-squash parameters.
    close((-gauss_bhattacharyya(p, q)).exp(), 0.7837315773, 1e-6, "BC");
    close(gauss_w2_sq(p, q, Some(&[1.0])), 0.3110757207, 1e-6, "squashed W2^2");
    // With bounds [-3, 3] the half-width 3 scales W2² by 9.
    close(gauss_w2_sq(p, q, Some(&[3.0])), 9.0 * 0.3110757207, 1e-5, "scaled squashed W2^2");
}

#[test]
fn js_bounds_hold_for_random_categoricals() {
    let mut rng = Rng::new(3);
    for _ in 0..2000 {
        let a: Vec<f32> = (0..5).map(|_| 3.0 * rng.normal() as f32).collect();
        let b: Vec<f32> = (0..5).map(|_| 3.0 * rng.normal() as f32).collect();
        let (db, _, js) = categorical_all(&a, &b);
        let (lo, hi) = js_bounds(db);
        assert!(lo <= js + 1e-9 && js <= hi + 1e-9, "{lo} <= {js} <= {hi}");
    }
}

#[test]
fn gauss_hermite_integrates_normal_moments() {
    let (z, w) = hermite_normal();
    let m = |k: i32| z.iter().zip(w).map(|(z, w)| w * z.powi(k)).sum::<f64>();
    close(m(0), 1.0, 1e-12, "E[1]");
    close(m(2), 1.0, 1e-10, "E[z^2]");
    close(m(4), 3.0, 1e-9, "E[z^4]");
    close(m(6), 15.0, 1e-8, "E[z^6]");
}

/// Central finite differences (f64 values, f32 inputs) of `value` w.r.t. q's mean and log-std.
fn fd_gauss(value: &dyn Fn(&[f32], &[f32]) -> f64, m2: &[f32], l2: &[f32]) -> (Vec<f64>, Vec<f64>) {
    let h = 1e-3f32;
    let mut gm = vec![];
    let mut gl = vec![];
    for i in 0..m2.len() {
        let (mut a, mut b) = (m2.to_vec(), m2.to_vec());
        a[i] += h;
        b[i] -= h;
        gm.push((value(&a, l2) - value(&b, l2)) / (a[i] - b[i]) as f64);
        let (mut a, mut b) = (l2.to_vec(), l2.to_vec());
        a[i] += h;
        b[i] -= h;
        gl.push((value(m2, &a) - value(m2, &b)) / (a[i] - b[i]) as f64);
    }
    (gm, gl)
}

fn assert_grad(analytic: &[f32], fd: &[f64], what: &str) {
    let scale = fd.iter().map(|v| v.abs()).fold(0.0, f64::max).max(1e-3);
    for (i, (a, f)) in analytic.iter().zip(fd).enumerate() {
        assert!((*a as f64 - f).abs() <= 2e-3 * scale, "{what}[{i}]: analytic {a} vs finite difference {f}");
    }
}

#[test]
fn gaussian_divergence_gradients_match_finite_differences() {
    let m1 = [0.3f32, -1.0, 0.2];
    let l1 = ln(&[0.5, 0.2, 0.9]);
    let m2 = [-0.4f32, -0.7, 0.25];
    let l2 = ln(&[1.2, 0.25, 0.7]);
    let mut rng = Rng::new(9);
    let noise: Vec<f32> = (0..2 * JS_LOSS_SAMPLES * 3).map(|_| rng.normal() as f32).collect();
    let p = g(&m1, &l1);
    for (div, squash) in [
        (Divergence::Bhattacharyya, None),
        (Divergence::Kl, None),
        (Divergence::Wasserstein, None),
        (Divergence::Wasserstein, Some(vec![1.0f32, 2.0, 0.5])),
        (Divergence::Js, None),
    ] {
        let sq = squash.clone();
        let noise = &noise;
        let value = move |m: &[f32], l: &[f32]| -> f64 {
            let q = g(m, l);
            match div {
                Divergence::Bhattacharyya => gauss_bhattacharyya(p, q),
                Divergence::Kl => gauss_kl(p, q),
                Divergence::Wasserstein => gauss_w2_sq(p, q, sq.as_deref()),
                Divergence::Js => gauss_js_fixed(p, q, noise),
            }
        };
        let (mut gm, mut gl) = (vec![0.0f32; 3], vec![0.0f32; 3]);
        gauss_grad_wrt_q(div, p, g(&m2, &l2), squash.as_deref(), &noise_for(div, noise), &mut ExpMemo::default(), &mut gm, &mut gl);
        let (fm, fl) = fd_gauss(&value, &m2, &l2);
        assert_grad(&gm, &fm, &format!("{div:?} d/dmean"));
        assert_grad(&gl, &fl, &format!("{div:?} d/dlog_std"));
    }
}

fn noise_for(div: Divergence, noise: &[f32]) -> Vec<f32> {
    if div == Divergence::Js {
        noise.to_vec()
    } else {
        vec![]
    }
}

#[test]
fn categorical_divergence_gradients_match_finite_differences() {
    let l1 = [2.0f32, 0.5, -1.0, 0.1];
    let l2 = [0.0f32, 1.0, 0.3, -0.5];
    for div in [Divergence::Bhattacharyya, Divergence::Kl, Divergence::Js] {
        let value = |l: &[f32]| {
            let (db, kl, js) = categorical_all(&l1, l);
            match div {
                Divergence::Bhattacharyya => db,
                Divergence::Kl => kl,
                _ => js,
            }
        };
        let mut grad = vec![0.0f32; 4];
        categorical_grad_wrt_q(div, &l1, &l2, &mut grad);
        let h = 1e-3f32;
        let fd: Vec<f64> = (0..4)
            .map(|i| {
                let (mut a, mut b) = (l2.to_vec(), l2.to_vec());
                a[i] += h;
                b[i] -= h;
                (value(&a) - value(&b)) / (a[i] - b[i]) as f64
            })
            .collect();
        assert_grad(&grad, &fd, &format!("{div:?}"));
    }
}

/// The block-at-once Bhattacharyya gradient of a shared std gives, row by row, the bytes of the
/// per-row gradient (with zero where the means are equal, as the attack's stationary point), asks
/// only for the mean's part (which is the same with or without the log-std's), and declines when
/// one row's log-std differs.
#[test]
fn shared_std_bhattacharyya_block_is_the_per_row_gradient() {
    let mut rng = Rng::new(23);
    let (rows, act) = (37, 3);
    let shared = [-0.5f32, 0.2, -1.3];
    let log_std: Vec<f32> = (0..rows).flat_map(|_| shared).collect();
    let p_mean: Vec<f32> = (0..rows * act).map(|_| rng.normal() as f32).collect();
    let mut q_mean: Vec<f32> = p_mean.iter().map(|m| m + 0.3 * rng.normal() as f32).collect();
    q_mean[5 * act..6 * act].copy_from_slice(&p_mean[5 * act..6 * act]); // a stationary row
    let mut got = vec![f32::NAN; rows * act];
    assert!(bhattacharyya_mean_grad_shared_std(&p_mean, &q_mean, &log_std, &log_std, act, &mut ExpMemo::default(), &mut got));
    for r in 0..rows {
        let row = r * act..(r + 1) * act;
        let (mut gm, mut gl) = (vec![0.0f32; act], vec![0.0f32; act]);
        let (p, q) = (g(&p_mean[row.clone()], &shared), g(&q_mean[row.clone()], &shared));
        gauss_grad_wrt_q(Divergence::Bhattacharyya, p, q, None, &[], &mut ExpMemo::default(), &mut gm, &mut gl);
        let mut mean_only = vec![0.0f32; act];
        gauss_grad_wrt_q(Divergence::Bhattacharyya, p, q, None, &[], &mut ExpMemo::default(), &mut mean_only, &mut []);
        let want = if r == 5 { vec![0.0; act] } else { gm.clone() };
        let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(&got[row]), bits(&want), "row {r}");
        assert_eq!(bits(&mean_only), bits(&gm), "row {r}: the mean's part alone");
        assert!(r == 5 || gm.iter().all(|v| *v != 0.0), "row {r}: a gradient that could tell orders apart");
    }
    let mut other = log_std.clone();
    other[7 * act + 1] = 0.25;
    let mut untouched = vec![f32::NAN; rows * act];
    assert!(!bhattacharyya_mean_grad_shared_std(&p_mean, &q_mean, &log_std, &other, act, &mut ExpMemo::default(), &mut untouched));
    assert!(!bhattacharyya_mean_grad_shared_std(&p_mean, &q_mean, &other, &log_std, act, &mut ExpMemo::default(), &mut untouched));
    assert!(untouched.iter().all(|v| v.is_nan()), "nothing written when declined");
}
