//! The actor and critic MLPs as flat f64 parameter vectors, with their gradients from candle
//! autograd, the Jacobian-vector product of the mean network (forward mode, written as candle
//! tensor ops since candle has no forward-mode or second-order autograd) and the Fisher-vector
//! product of the Gaussian policy built from the two.
//!
//! Flat layout of an MLP with sizes `[n0, n1, …, nL]`: for each layer, its weight (`out × in`,
//! row-major, PyTorch's `Linear.weight`) then its bias. The actor appends its state-independent
//! log-std (`act_dim` values) after the mean network.

use candle_core::{Device, Tensor, Var};

pub type CResult<T> = candle_core::Result<T>;

const LN_2PI: f64 = 1.837_877_066_409_345_5;

/// Shapes of an MLP with tanh between layers (none after the last).
#[derive(Clone, Debug, PartialEq)]
pub struct Mlp {
    pub sizes: Vec<usize>,
}

impl Mlp {
    pub fn new(sizes: &[usize]) -> Self {
        assert!(sizes.len() >= 2);
        Mlp { sizes: sizes.to_vec() }
    }
    pub fn n_params(&self) -> usize {
        self.sizes.windows(2).map(|w| w[0] * w[1] + w[1]).sum()
    }
    pub fn in_dim(&self) -> usize {
        self.sizes[0]
    }
    pub fn out_dim(&self) -> usize {
        *self.sizes.last().unwrap()
    }
    /// (offset, in, out) of each layer's weight; its bias follows at offset + in·out.
    pub fn layers(&self) -> Vec<(usize, usize, usize)> {
        let mut off = 0;
        self.sizes
            .windows(2)
            .map(|w| {
                let l = (off, w[0], w[1]);
                off += w[0] * w[1] + w[1];
                l
            })
            .collect()
    }

    /// PyTorch's default Linear init (kaiming_uniform with a = √5, which OmniSafe keeps):
    /// weights and biases uniform in ±1/√fan_in.
    pub fn init(&self, rng: &mut crate::rng::Rng) -> Vec<f64> {
        let mut p = vec![0.0; self.n_params()];
        for (off, i, o) in self.layers() {
            let b = 1.0 / (i as f64).sqrt();
            for v in &mut p[off..off + i * o + o] {
                *v = rng.range(-b, b);
            }
        }
        p
    }

    /// Forward pass (rows of `x`, row-major): plain loops for the small batches of acting in
    /// rollouts, candle's matmuls for whole epochs.
    pub fn forward(&self, p: &[f64], x: &[f64], rows: usize) -> Vec<f64> {
        if rows >= 256 {
            let dev = Device::Cpu;
            let r = self.tensors(p, &dev).and_then(|ps| {
                let xt = Tensor::from_slice(x, (rows, self.in_dim()), &dev)?;
                self.forward_t(&ps, &xt)?.flatten_all()?.to_vec1::<f64>()
            });
            return r.expect("candle forward on CPU tensors of matching shapes");
        }
        self.forward_loops(p, x, rows)
    }

    /// The forward pass as plain loops (also the cross-check of the candle path in tests).
    pub fn forward_loops(&self, p: &[f64], x: &[f64], rows: usize) -> Vec<f64> {
        let layers = self.layers();
        let mut a = x.to_vec();
        for (li, &(off, i, o)) in layers.iter().enumerate() {
            let w = &p[off..off + i * o];
            let b = &p[off + i * o..off + i * o + o];
            let mut y = vec![0.0; rows * o];
            for r in 0..rows {
                let xr = &a[r * i..(r + 1) * i];
                for k in 0..o {
                    let wk = &w[k * i..(k + 1) * i];
                    let s: f64 = b[k] + wk.iter().zip(xr).map(|(w, x)| w * x).sum::<f64>();
                    y[r * o + k] = if li + 1 < layers.len() { s.tanh() } else { s };
                }
            }
            a = y;
        }
        a
    }

    fn vars(&self, p: &[f64], dev: &Device) -> CResult<Vec<Var>> {
        let mut v = Vec::new();
        for (off, i, o) in self.layers() {
            v.push(Var::from_tensor(&Tensor::from_slice(&p[off..off + i * o], (o, i), dev)?)?);
            v.push(Var::from_tensor(&Tensor::from_slice(&p[off + i * o..off + i * o + o], o, dev)?)?);
        }
        Ok(v)
    }

    fn tensors(&self, p: &[f64], dev: &Device) -> CResult<Vec<Tensor>> {
        let mut v = Vec::new();
        for (off, i, o) in self.layers() {
            v.push(Tensor::from_slice(&p[off..off + i * o], (o, i), dev)?);
            v.push(Tensor::from_slice(&p[off + i * o..off + i * o + o], o, dev)?);
        }
        Ok(v)
    }

    fn forward_t(&self, params: &[Tensor], x: &Tensor) -> CResult<Tensor> {
        let n = params.len() / 2;
        let mut a = x.clone();
        for l in 0..n {
            let pre = a.matmul(&params[2 * l].t()?)?.broadcast_add(&params[2 * l + 1])?;
            a = if l + 1 < n { pre.tanh()? } else { pre };
        }
        Ok(a)
    }

    fn flat_grads(&self, vars: &[Var], grads: &candle_core::backprop::GradStore) -> CResult<Vec<f64>> {
        let mut g = Vec::with_capacity(self.n_params());
        for v in vars {
            match grads.get(v.as_tensor()) {
                Some(t) => g.extend(t.flatten_all()?.to_vec1::<f64>()?),
                None => g.extend(std::iter::repeat_n(0.0, v.as_tensor().elem_count())),
            }
        }
        Ok(g)
    }

    /// Vector-Jacobian product through candle autograd: ∇θ Σ_rows ⟨f(x; θ), w⟩.
    pub fn vjp(&self, p: &[f64], x: &[f64], rows: usize, w: &[f64]) -> CResult<Vec<f64>> {
        let dev = Device::Cpu;
        let vars = self.vars(p, &dev)?;
        let ts: Vec<Tensor> = vars.iter().map(|v| v.as_tensor().clone()).collect();
        let xt = Tensor::from_slice(x, (rows, self.in_dim()), &dev)?;
        let wt = Tensor::from_slice(w, (rows, self.out_dim()), &dev)?;
        let loss = (self.forward_t(&ts, &xt)? * wt)?.sum_all()?;
        self.flat_grads(&vars, &loss.backward()?)
    }

    /// Jacobian-vector product by forward-mode propagation of the tangent `v` (parameter space),
    /// written with candle tensor ops: returns (f(x), J v), each `rows × out`.
    pub fn jvp(&self, p: &[f64], x: &[f64], rows: usize, v: &[f64]) -> CResult<(Vec<f64>, Vec<f64>)> {
        let dev = Device::Cpu;
        let ps = self.tensors(p, &dev)?;
        let vs = self.tensors(v, &dev)?;
        let n = ps.len() / 2;
        let mut a = Tensor::from_slice(x, (rows, self.in_dim()), &dev)?;
        let mut da: Option<Tensor> = None; // the input does not depend on θ
        for l in 0..n {
            let (w, b, dw, db) = (&ps[2 * l], &ps[2 * l + 1], &vs[2 * l], &vs[2 * l + 1]);
            let pre = a.matmul(&w.t()?)?.broadcast_add(b)?;
            let mut dpre = a.matmul(&dw.t()?)?.broadcast_add(db)?;
            if let Some(da) = &da {
                dpre = (dpre + da.matmul(&w.t()?)?)?;
            }
            if l + 1 < n {
                let t = pre.tanh()?;
                // d tanh = (1 − tanh²)·d pre
                let deriv = (t.sqr()?.neg()? + 1.0)?;
                da = Some((dpre * deriv)?);
                a = t;
            } else {
                a = pre;
                da = Some(dpre);
            }
        }
        let f = a.flatten_all()?.to_vec1::<f64>()?;
        let jv = da.unwrap().flatten_all()?.to_vec1::<f64>()?;
        Ok((f, jv))
    }

    /// Mean squared error to `target` plus `l2`·Σθ², and its gradient (candle autograd).
    pub fn mse_loss_grad(&self, p: &[f64], x: &[f64], rows: usize, target: &[f64], l2: f64) -> CResult<(f64, Vec<f64>)> {
        let dev = Device::Cpu;
        let vars = self.vars(p, &dev)?;
        let ts: Vec<Tensor> = vars.iter().map(|v| v.as_tensor().clone()).collect();
        let xt = Tensor::from_slice(x, (rows, self.in_dim()), &dev)?;
        let tt = Tensor::from_slice(target, (rows, self.out_dim()), &dev)?;
        let mut loss = (self.forward_t(&ts, &xt)? - tt)?.sqr()?.mean_all()?;
        if l2 > 0.0 {
            for t in &ts {
                loss = (loss + (t.sqr()?.sum_all()? * l2)?)?;
            }
        }
        let l = loss.to_scalar::<f64>()?;
        Ok((l, self.flat_grads(&vars, &loss.backward()?)?))
    }
}

/// A batch the actor is updated on (all row-major, `n` rows).
pub struct ActorBatch<'a> {
    pub obs: &'a [f64],
    pub act: &'a [f64],
    pub adv: &'a [f64],
    pub logp_old: &'a [f64],
    pub n: usize,
}

/// The Gaussian actor: mean MLP + state-independent log-std, parameters `[mlp…, log_std…]`.
#[derive(Clone, Debug)]
pub struct Actor {
    pub mlp: Mlp,
}

impl Actor {
    pub fn new(obs_dim: usize, hidden: &[usize], act_dim: usize) -> Self {
        let mut s = vec![obs_dim];
        s.extend_from_slice(hidden);
        s.push(act_dim);
        Actor { mlp: Mlp::new(&s) }
    }
    pub fn act_dim(&self) -> usize {
        self.mlp.out_dim()
    }
    pub fn n_params(&self) -> usize {
        self.mlp.n_params() + self.act_dim()
    }
    /// Initial parameters: PyTorch Linear init and log-std 0 (std 1), as OmniSafe.
    pub fn init(&self, rng: &mut crate::rng::Rng) -> Vec<f64> {
        let mut p = self.mlp.init(rng);
        p.extend(std::iter::repeat_n(0.0, self.act_dim()));
        p
    }
    pub fn split<'a>(&self, theta: &'a [f64]) -> (&'a [f64], &'a [f64]) {
        theta.split_at(self.mlp.n_params())
    }

    /// Σ_d log N(a_d; μ_d, σ_d) per row.
    pub fn log_prob(mu: &[f64], log_std: &[f64], act: &[f64]) -> Vec<f64> {
        let k = log_std.len();
        mu.chunks(k)
            .zip(act.chunks(k))
            .map(|(m, a)| {
                (0..k)
                    .map(|d| {
                        let z = (a[d] - m[d]) * (-log_std[d]).exp();
                        -0.5 * z * z - log_std[d] - 0.5 * LN_2PI
                    })
                    .sum()
            })
            .collect()
    }

    /// TRPO's surrogate loss −mean(exp(logπ − logπ_old)·A) (no gradient; line search).
    pub fn surrogate(&self, theta: &[f64], b: &ActorBatch) -> f64 {
        let (p, ls) = self.split(theta);
        let mu = self.mlp.forward(p, b.obs, b.n);
        let lp = Self::log_prob(&mu, ls, b.act);
        -lp.iter().zip(b.logp_old).zip(b.adv).map(|((l, o), a)| (l - o).exp() * a).sum::<f64>() / b.n as f64
    }

    /// The surrogate loss and its gradient with respect to all actor parameters (candle autograd).
    pub fn surrogate_grad(&self, theta: &[f64], b: &ActorBatch) -> CResult<(f64, Vec<f64>)> {
        let dev = Device::Cpu;
        let (p, ls) = self.split(theta);
        let k = self.act_dim();
        let vars = self.mlp.vars(p, &dev)?;
        let ls_var = Var::from_tensor(&Tensor::from_slice(ls, k, &dev)?)?;
        let ts: Vec<Tensor> = vars.iter().map(|v| v.as_tensor().clone()).collect();
        let x = Tensor::from_slice(b.obs, (b.n, self.mlp.in_dim()), &dev)?;
        let act = Tensor::from_slice(b.act, (b.n, k), &dev)?;
        let adv = Tensor::from_slice(b.adv, b.n, &dev)?;
        let lpo = Tensor::from_slice(b.logp_old, b.n, &dev)?;
        let mu = self.mlp.forward_t(&ts, &x)?;
        let lst = ls_var.as_tensor();
        let z = act.sub(&mu)?.broadcast_mul(&lst.neg()?.exp()?)?;
        let per_dim = ((z.sqr()? * -0.5)?.broadcast_sub(lst)? - 0.5 * LN_2PI)?;
        let logp = per_dim.sum(1)?;
        let ratio = (logp - lpo)?.exp()?;
        let loss = (ratio * adv)?.mean_all()?.neg()?;
        let grads = loss.backward()?;
        let mut g = self.mlp.flat_grads(&vars, &grads)?;
        match grads.get(lst) {
            Some(t) => g.extend(t.to_vec1::<f64>()?),
            None => g.extend(std::iter::repeat_n(0.0, k)),
        }
        Ok((loss.to_scalar::<f64>()?, g))
    }

    /// mean over rows of KL(π_old ‖ π_θ) for the diagonal Gaussians, summed over action dims.
    pub fn mean_kl(mu_old: &[f64], ls_old: &[f64], mu: &[f64], ls: &[f64]) -> f64 {
        let k = ls.len();
        let n = mu.len() / k;
        let mut s = 0.0;
        for r in 0..n {
            for d in 0..k {
                let (so, sn) = (ls_old[d].exp(), ls[d].exp());
                let dm = mu_old[r * k + d] - mu[r * k + d];
                s += ls[d] - ls_old[d] + (so * so + dm * dm) / (2.0 * sn * sn) - 0.5;
            }
        }
        s / n as f64
    }

    /// Fisher-vector product of mean KL(π_θ ‖ π_θ+dθ) at θ (no damping): for a Gaussian with a
    /// state-independent std the Fisher is block-diagonal, `Jμᵀ diag(1/σ²) Jμ / N` on the mean
    /// network and `2·I` on the log-std. `J v` comes from [`Mlp::jvp`] (forward mode), `Jᵀ w`
    /// from candle's backward pass ([`Mlp::vjp`]).
    pub fn fisher_vector_product(&self, theta: &[f64], obs: &[f64], n: usize, v: &[f64]) -> CResult<Vec<f64>> {
        let (p, ls) = self.split(theta);
        let (vm, vls) = self.split(v);
        let k = self.act_dim();
        let (_, mut jv) = self.mlp.jvp(p, obs, n, vm)?;
        for (i, x) in jv.iter_mut().enumerate() {
            *x *= (-2.0 * ls[i % k]).exp() / n as f64;
        }
        let mut out = self.mlp.vjp(p, obs, n, &jv)?;
        out.extend(vls.iter().map(|x| 2.0 * x));
        Ok(out)
    }
}

/// Adam (PyTorch's defaults: β 0.9/0.999, ε 1e-8) on a flat parameter vector.
pub struct Adam {
    pub lr: f64,
    m: Vec<f64>,
    v: Vec<f64>,
    t: i32,
}

impl Adam {
    pub fn new(n: usize, lr: f64) -> Self {
        Adam { lr, m: vec![0.0; n], v: vec![0.0; n], t: 0 }
    }
    pub fn step(&mut self, p: &mut [f64], g: &[f64]) {
        let (b1, b2, eps) = (0.9f64, 0.999f64, 1e-8);
        self.t += 1;
        let (c1, c2) = (1.0 - b1.powi(self.t), 1.0 - b2.powi(self.t));
        for i in 0..p.len() {
            self.m[i] = b1 * self.m[i] + (1.0 - b1) * g[i];
            self.v[i] = b2 * self.v[i] + (1.0 - b2) * g[i] * g[i];
            p[i] -= self.lr * (self.m[i] / c1) / ((self.v[i] / c2).sqrt() + eps);
        }
    }
}

/// Scales `g` so that its L2 norm is at most `max_norm` (torch's clip_grad_norm_).
pub fn clip_grad_norm(g: &mut [f64], max_norm: f64) {
    let n = g.iter().map(|x| x * x).sum::<f64>().sqrt();
    if n > max_norm {
        let s = max_norm / (n + 1e-6);
        g.iter_mut().for_each(|x| *x *= s);
    }
}
