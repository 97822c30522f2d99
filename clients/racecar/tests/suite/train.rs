//! TRPO pieces against independent computations (finite differences, dense matrices, hand-made
//! trajectories), a short training run that must improve the return, and the saved file.

use racecar::rng::Rng;
use racecar::train::algo::{conjugate_gradient, gae, RunningNorm};
use racecar::train::nets::{Actor, ActorBatch, Mlp};
use racecar::train::{evaluate, Adversary, TrainConfig, Trainer};
use racecar::Task;

fn randn(rng: &mut Rng, n: usize, s: f64) -> Vec<f64> {
    (0..n).map(|_| s * rng.normal()).collect()
}

/// A tiny actor with non-trivial parameters and a batch of observations.
fn tiny() -> (Actor, Vec<f64>, Vec<f64>, usize) {
    let actor = Actor::new(3, &[5, 4], 2);
    let mut rng = Rng::new(7);
    let mut theta = actor.init(&mut rng);
    let k = actor.mlp.n_params();
    theta[k] = 0.3;
    theta[k + 1] = -0.4;
    let n = 9;
    let obs = randn(&mut rng, n * 3, 1.0);
    (actor, theta, obs, n)
}

fn max_abs(v: impl Iterator<Item = f64>) -> f64 {
    v.fold(0.0, |m, x| m.max(x.abs()))
}

#[test]
fn candle_forward_matches_loops_and_jvp_matches_finite_differences_and_vjp() {
    let mlp = Mlp::new(&[4, 6, 5, 3]);
    let mut rng = Rng::new(3);
    let p = mlp.init(&mut rng);
    let rows = 300; // ≥ 256: `forward` takes the candle path
    let x = randn(&mut rng, rows * 4, 1.0);
    let a = mlp.forward(&p, &x, rows);
    let b = mlp.forward_loops(&p, &x, rows);
    assert!(max_abs(a.iter().zip(&b).map(|(a, b)| a - b)) < 1e-12);

    let v = randn(&mut rng, mlp.n_params(), 1.0);
    let (f, jv) = mlp.jvp(&p, &x[..8], 2, &v).unwrap();
    assert!(max_abs(f.iter().zip(mlp.forward_loops(&p, &x[..8], 2)).map(|(a, b)| a - b)) < 1e-12);
    let h = 1e-6;
    let plus: Vec<f64> = p.iter().zip(&v).map(|(p, v)| p + h * v).collect();
    let minus: Vec<f64> = p.iter().zip(&v).map(|(p, v)| p - h * v).collect();
    let (fp, fm) = (mlp.forward_loops(&plus, &x[..8], 2), mlp.forward_loops(&minus, &x[..8], 2));
    for i in 0..jv.len() {
        let fd = (fp[i] - fm[i]) / (2.0 * h);
        assert!((fd - jv[i]).abs() < 1e-7, "J v[{i}]: forward mode {} vs finite differences {fd}", jv[i]);
    }
    // Adjoint identity ⟨u, J v⟩ = ⟨Jᵀ u, v⟩ ties forward mode to candle's backward pass.
    let u = randn(&mut rng, jv.len(), 1.0);
    let jtu = mlp.vjp(&p, &x[..8], 2, &u).unwrap();
    let lhs: f64 = u.iter().zip(&jv).map(|(a, b)| a * b).sum();
    let rhs: f64 = jtu.iter().zip(&v).map(|(a, b)| a * b).sum();
    assert!((lhs - rhs).abs() < 1e-10 * lhs.abs().max(1.0), "{lhs} vs {rhs}");
}

#[test]
fn fisher_vector_product_matches_dense_finite_difference_fisher() {
    let (actor, theta, obs, n) = tiny();
    let np = actor.n_params();
    let (p0, ls0) = actor.split(&theta);
    let mu0 = actor.mlp.forward_loops(p0, &obs, n);
    let kl = |t: &[f64]| {
        let (p, ls) = actor.split(t);
        Actor::mean_kl(&mu0, ls0, &actor.mlp.forward_loops(p, &obs, n), ls)
    };
    // Dense Hessian of θ ↦ KL(π_θ0 ‖ π_θ) at θ0 by central second differences.
    let h = 1e-4;
    let mut dense = vec![0.0; np * np];
    for i in 0..np {
        for j in 0..=i {
            let at = |si: f64, sj: f64| {
                let mut t = theta.clone();
                t[i] += si * h;
                t[j] += sj * h;
                kl(&t)
            };
            let v = (at(1.0, 1.0) - at(1.0, -1.0) - at(-1.0, 1.0) + at(-1.0, -1.0)) / (4.0 * h * h);
            dense[i * np + j] = v;
            dense[j * np + i] = v;
        }
    }
    let scale = max_abs(dense.iter().copied());
    assert!(scale > 0.1);
    for i in 0..np {
        let mut e = vec![0.0; np];
        e[i] = 1.0;
        let col = actor.fisher_vector_product(&theta, &obs, n, &e).unwrap();
        for j in 0..np {
            assert!((col[j] - dense[j * np + i]).abs() < 1e-5 * scale, "F[{j},{i}]: {} vs dense {}", col[j], dense[j * np + i]);
        }
    }
    // And on a random vector (linearity, no cross-talk between the blocks).
    let mut rng = Rng::new(11);
    let v = randn(&mut rng, np, 1.0);
    let fv = actor.fisher_vector_product(&theta, &obs, n, &v).unwrap();
    for j in 0..np {
        let d: f64 = (0..np).map(|i| dense[j * np + i] * v[i]).sum();
        assert!((fv[j] - d).abs() < 1e-5 * scale * 10.0);
    }
}

#[test]
fn surrogate_gradient_matches_finite_differences() {
    let (actor, theta_old, obs, n) = tiny();
    let mut rng = Rng::new(5);
    let (p, ls) = actor.split(&theta_old);
    let mu = actor.mlp.forward_loops(p, &obs, n);
    let act: Vec<f64> = mu.iter().enumerate().map(|(i, m)| m + ls[i % 2].exp() * rng.normal()).collect();
    let logp_old = Actor::log_prob(&mu, ls, &act);
    let adv = randn(&mut rng, n, 1.0);
    let b = ActorBatch { obs: &obs, act: &act, adv: &adv, logp_old: &logp_old, n };
    // Away from θ_old, so the ratio is not 1 and every term of the gradient matters.
    let theta: Vec<f64> = theta_old.iter().map(|t| t + 0.05 * rng.normal()).collect();
    let (loss, g) = actor.surrogate_grad(&theta, &b).unwrap();
    assert!((loss - actor.surrogate(&theta, &b)).abs() < 1e-12);
    let h = 1e-6;
    for i in 0..theta.len() {
        let mut tp = theta.clone();
        let mut tm = theta.clone();
        tp[i] += h;
        tm[i] -= h;
        let fd = (actor.surrogate(&tp, &b) - actor.surrogate(&tm, &b)) / (2.0 * h);
        assert!((fd - g[i]).abs() < 1e-6, "dL/dθ[{i}]: candle {} vs finite differences {fd}", g[i]);
    }
    assert!(max_abs(g.iter().copied()) > 1e-3);
}

#[test]
fn critic_gradient_matches_finite_differences() {
    let mlp = Mlp::new(&[3, 4, 4, 1]);
    let mut rng = Rng::new(9);
    let p = mlp.init(&mut rng);
    let x = randn(&mut rng, 7 * 3, 1.0);
    let t = randn(&mut rng, 7, 1.0);
    let (_, g) = mlp.mse_loss_grad(&p, &x, 7, &t, 0.001).unwrap();
    let h = 1e-6;
    for i in 0..p.len() {
        let mut pp = p.clone();
        let mut pm = p.clone();
        pp[i] += h;
        pm[i] -= h;
        let fd = (mlp.mse_loss_grad(&pp, &x, 7, &t, 0.001).unwrap().0 - mlp.mse_loss_grad(&pm, &x, 7, &t, 0.001).unwrap().0) / (2.0 * h);
        assert!((fd - g[i]).abs() < 1e-6, "{i}: {} vs {fd}", g[i]);
    }
}

#[test]
fn conjugate_gradient_solves_spd_system() {
    // A = Mᵀ M + I (SPD), b = A x*.
    let mut rng = Rng::new(1);
    let k = 6;
    let m = randn(&mut rng, k * k, 1.0);
    let mut a = vec![0.0; k * k];
    for i in 0..k {
        for j in 0..k {
            a[i * k + j] = (0..k).map(|r| m[r * k + i] * m[r * k + j]).sum::<f64>() + if i == j { 1.0 } else { 0.0 };
        }
    }
    let xs = randn(&mut rng, k, 1.0);
    let mv = |v: &[f64]| -> Result<Vec<f64>, ()> { Ok((0..k).map(|i| (0..k).map(|j| a[i * k + j] * v[j]).sum()).collect()) };
    let b = mv(&xs).unwrap();
    let x = conjugate_gradient(mv, &b, 20).unwrap();
    for i in 0..k {
        assert!((x[i] - xs[i]).abs() < 1e-8, "{:?} vs {:?}", x, xs);
    }
    // Two iterations are not enough for a generic 6×6 system.
    let x2 = conjugate_gradient(mv, &b, 2).unwrap();
    assert!(x2.iter().zip(&xs).any(|(a, b)| (a - b).abs() > 1e-3));
}

#[test]
fn gae_on_a_hand_made_trajectory() {
    // Steps 0-1 end with a truncation (bootstrapped with V(final) = 10), steps 2-3 with a termination.
    let (g, l) = (0.9, 0.5);
    let r = [1.0, 2.0, 3.0, 4.0];
    let v = [0.5, 1.0, 1.5, 2.0];
    let nv = [1.0, 10.0, 2.0, 0.0];
    let ends = [false, true, false, true];
    let (adv, ret) = gae(&r, &v, &nv, &ends, g, l);
    let d: Vec<f64> = (0..4).map(|i| r[i] + g * nv[i] - v[i]).collect();
    let want = [d[0] + g * l * d[1], d[1], d[2] + g * l * d[3], d[3]];
    for i in 0..4 {
        assert!((adv[i] - want[i]).abs() < 1e-12, "A[{i}] {} vs {}", adv[i], want[i]);
        assert!((ret[i] - (want[i] + v[i])).abs() < 1e-12);
    }
    assert!((adv[1] - 10.0).abs() < 1e-12); // 2 + 0.9·10 − 1
}

#[test]
fn running_normalizer_matches_batch_statistics() {
    let mut rng = Rng::new(2);
    let x = randn(&mut rng, 50 * 3, 2.0);
    let mut n = RunningNorm::new(3, 5.0);
    for chunk in x.chunks(3 * 7) {
        n.update(chunk);
    }
    for j in 0..3 {
        let col: Vec<f64> = x.chunks(3).map(|r| r[j]).collect();
        let m = col.iter().sum::<f64>() / 50.0;
        let s = (col.iter().map(|c| (c - m).powi(2)).sum::<f64>() / 49.0).sqrt();
        assert!((n.mean[j] - m).abs() < 1e-12);
        assert!((n.std()[j] - s).abs() < 1e-12);
    }
    let mut z = vec![0.0; 3];
    n.normalize(&[1e6, -1e6, n.mean[2]], &mut z);
    assert_eq!(&z[..2], &[5.0, -5.0]);
    assert!(z[2].abs() < 1e-12);
}

#[test]
fn trpo_improves_the_return_on_circle() {
    let mut cfg = TrainConfig::new(Task::Circle);
    cfg.seed = 1;
    cfg.verbose = false;
    cfg.eval_every = 0;
    cfg.steps = 120_000;
    let mut tr = Trainer::new(cfg).unwrap();
    let before = evaluate(&tr.export_model(), Task::Circle, 10, 1).unwrap().0;
    while tr.steps_done < tr.cfg.steps {
        let log = tr.epoch().unwrap();
        assert!(log.kl <= 0.01 + 1e-12, "KL {} above the trust region", log.kl);
    }
    let after = evaluate(&tr.export_model(), Task::Circle, 10, 1).unwrap().0;
    eprintln!("circle: deterministic return {before:.2} -> {after:.2} after {} steps", tr.steps_done);
    assert!(after > before + 5.0, "return {before:.2} -> {after:.2}");
    let train_first = tr.epochs[0].train_return.unwrap();
    let train_last = tr.epochs.last().unwrap().train_return.unwrap();
    assert!(train_last > train_first + 2.0, "training return {train_first:.2} -> {train_last:.2}");
}

#[test]
fn saved_policy_loads_with_metadata_and_acts_the_same() {
    let mut cfg = TrainConfig::new(Task::Goal);
    cfg.verbose = false;
    cfg.epoch_steps = 2_000;
    cfg.envs = 10;
    cfg.seed = 4;
    let mut tr = Trainer::new(cfg).unwrap();
    tr.epoch().unwrap();
    let dir = std::env::temp_dir().join(format!("racecar-train-test-{}", std::process::id()));
    let path = dir.join("goal.safetensors");
    tr.save(&path, 1.25).unwrap();
    let m = rlattack::engine::loader::load_policy_file(&path).unwrap();
    let md = &m.provenance.metadata;
    assert_eq!(md["task"], "SafetyRacecarGoal1-v0");
    assert_eq!(md["algorithm"], "TRPO");
    assert_eq!(md["steps"], "2000");
    assert_eq!(md["seed"], "4");
    assert_eq!(md["clean_return"], "1.250");
    assert_eq!(md["action_scale"], "[20.0, 0.785]");
    assert!(md.contains_key("wall_time_s"));
    assert_eq!(m.obs_dim(), 60);
    assert_eq!(m.hidden_sizes(), vec![64, 64]);
    let norm = m.normalizer.as_ref().expect("normalizer frozen into the file");
    assert_eq!(norm.clip, Some(5.0));
    // Same mean action as the trainer's own f64 network on the normalized observation.
    let mut rng = Rng::new(8);
    let mut env = racecar::Env::new(Task::Goal);
    let mut raw = env.reset(3);
    for _ in 0..20 {
        raw = env.step([20.0 * rng.range(-1.0, 1.0), 0.5]).0;
    }
    let (zc, _) = tr.observe(&raw, 1).unwrap();
    let (p, _) = tr.actor.split(&tr.theta);
    let mu = tr.actor.mlp.forward_loops(p, &zc, 1);
    let pol = rlattack::engine::LoadedPolicy::new(m).unwrap();
    let x: Vec<f32> = raw.iter().map(|v| *v as f32).collect();
    let dist = pol.backend(rlattack::engine::Backend::Fused).forward(&x, 1).unwrap();
    for k in 0..2 {
        assert!((dist.row_primary(0)[k] as f64 - mu[k]).abs() < 1e-3, "{:?} vs {:?}", dist.row_primary(0), mu);
    }
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn adversarial_observations_stay_in_the_normalized_budget() {
    let mut cfg = TrainConfig::new(Task::Circle);
    cfg.verbose = false;
    cfg.adversary = Some(Adversary { iterations: 10, epsilon: 0.1 });
    cfg.epoch_steps = 400;
    cfg.envs = 8;
    let mut tr = Trainer::new(cfg).unwrap();
    tr.epoch().unwrap(); // normalizer statistics and a policy update under attack
    let mut venv = racecar::VecEnv::new(Task::Circle, 8, 99);
    for _ in 0..30 {
        venv.step(&[[15.0, 0.3]; 8]);
    }
    let (zc, za) = tr.observe(&venv.obs, 8).unwrap();
    let dev: Vec<f64> = zc.iter().zip(&za).map(|(a, b)| (a - b).abs()).collect();
    let worst = max_abs(dev.iter().copied());
    assert!(worst <= 0.1 + 1e-4, "perturbation {worst} beyond ε = 0.1 (normalized)");
    assert!(worst > 0.05, "PGD did not perturb the observations ({worst})");
}

#[test]
fn continued_run_starts_from_the_saved_policy_and_warms_up_the_critic() {
    let mut cfg = TrainConfig::new(Task::Circle);
    cfg.verbose = false;
    cfg.epoch_steps = 1_000;
    cfg.envs = 4;
    let mut first = Trainer::new(cfg.clone()).unwrap();
    first.epoch().unwrap();
    let dir = std::env::temp_dir().join(format!("racecar-train-init-{}", std::process::id()));
    let path = dir.join("circle.safetensors");
    first.save(&path, 0.5).unwrap();
    cfg.init = Some(rlattack::engine::loader::load_policy_file(&path).unwrap());
    cfg.init_name = Some("circle.safetensors".into());
    cfg.seed = 3;
    let mut next = Trainer::new(cfg).unwrap();
    assert!(max_abs(next.theta.iter().zip(&first.theta).map(|(a, b)| a - b)) < 1e-6);
    let before = next.theta.clone();
    let log = next.epoch().unwrap(); // critic warm-up: the actor does not move
    assert_eq!((log.kl, log.step_frac), (0.0, 0.0));
    assert_eq!(next.theta, before);
    next.epoch().unwrap();
    next.epoch().unwrap(); // now it does
    assert_ne!(next.theta, before);
    let md = next.metadata(1.0);
    assert_eq!(md["init_steps"], "1000");
    assert_eq!(md["init_algorithm"], "TRPO");
    assert_eq!(md["steps"], "3000");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn imitation_warm_start_clones_the_teacher_and_leaves_the_critic_to_warm_up() {
    use racecar::train::imitate::ImitationConfig;
    let mut cfg = TrainConfig::new(Task::Goal);
    cfg.verbose = false;
    cfg.epoch_steps = 1_000;
    cfg.envs = 2;
    let ic = ImitationConfig { episodes: 8, rounds: 2, epochs: 8, ..Default::default() };
    cfg.imitation = Some(ic.clone());
    let mut tr = Trainer::new(cfg).unwrap();
    let before = evaluate(&tr.export_model(), Task::Goal, 8, 2).unwrap().0;
    let phi = tr.phi.clone();
    let rounds = tr.imitate(&ic).unwrap();
    assert_eq!(rounds.len(), 2);
    assert_eq!((rounds[0].driver, rounds[1].driver), ("scripted", "clone"));
    assert_eq!(rounds[1].samples, 16 * 1000);
    // Not 0: the teacher reads the true state, the clone the noisy sensors.
    assert!(rounds[1].mse < 0.15, "clone error {}", rounds[1].mse);
    assert_eq!(tr.phi, phi, "imitation must not touch the critic");
    assert_eq!(tr.actor.split(&tr.theta).1, &[ic.log_std, ic.log_std]);
    let teacher = racecar::rollout::rollout(Task::Goal, racecar::controllers::ControllerKind::Scripted, 8, 2).reward_mean;
    let after = evaluate(&tr.export_model(), Task::Goal, 8, 2).unwrap().0;
    eprintln!("goal clone: {before:.2} -> {after:.2} (teacher {teacher:.2})");
    assert!(after > 0.5 * teacher && after > before + 10.0, "clone {after:.2}, untrained {before:.2}, teacher {teacher:.2}");
    // TRPO continues from the clone with a fresh critic: the first epoch moves only the critic.
    let theta = tr.theta.clone();
    let log = tr.epoch().unwrap();
    assert_eq!((log.kl, log.step_frac), (0.0, 0.0));
    assert_eq!(tr.theta, theta);
    assert!(tr.metadata(after)["warm_start"].contains("behaviour cloning of the scripted controller"));
    // A run continued from the saved clone says where it started.
    let dir = std::env::temp_dir().join(format!("racecar-train-imitate-{}", std::process::id()));
    let path = dir.join("goal-clone.safetensors");
    tr.save(&path, after).unwrap();
    let mut next = TrainConfig::new(Task::Goal);
    next.verbose = false;
    next.init = Some(rlattack::engine::loader::load_policy_file(&path).unwrap());
    let md = Trainer::new(next).unwrap().metadata(0.0);
    assert!(md["init_warm_start"].starts_with("behaviour cloning"), "{md:?}");
    assert!(!md.contains_key("warm_start"));
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn train_with_a_warm_start_reports_the_rounds_and_writes_the_clone_first() {
    use racecar::train::imitate::ImitationConfig;
    let mut cfg = TrainConfig::new(Task::Goal);
    cfg.verbose = false;
    cfg.epoch_steps = 500;
    cfg.envs = 1;
    cfg.steps = 500;
    cfg.eval_every = 0;
    cfg.eval_episodes = 2;
    cfg.keep_best = true;
    cfg.imitation = Some(ImitationConfig { episodes: 3, rounds: 1, epochs: 4, ..Default::default() });
    let dir = std::env::temp_dir().join(format!("racecar-train-warm-{}", std::process::id()));
    let out = dir.join("goal.safetensors");
    let curve = dir.join("goal-curve.svg");
    let rep = racecar::train::train(cfg, Some(&out), Some(&curve)).unwrap();
    assert_eq!(rep.imitation.len(), 1);
    let svg = std::fs::read_to_string(&curve).unwrap();
    assert!(svg.contains("TRPO from a DAgger warm start (at 0)"), "{svg}");
    // The clone's evaluation is the first point of the evaluation line, at x = the left axis.
    assert!(svg.contains(&"points=\"60.0,".to_string()), "no evaluation point at step 0");
    assert_eq!(rep.imitation[0].samples, 3000);
    // The clone was written right after the warm start; one critic-only epoch later the file is
    // still a warm-started policy (the clone, or the same actor if it now evaluates higher).
    let saved = rlattack::engine::loader::load_policy_file(&out).unwrap();
    let md = &saved.provenance.metadata;
    assert!(md["warm_start"].contains("1 rounds x 3 episodes"), "{md:?}");
    let clone_return: f64 = md["clean_return"].parse().unwrap();
    // Random actions get ≈ 0; a clone of 3 episodes reaches a few goals.
    assert!(rep.warm_start_return.unwrap() > 4.0, "{:?}", rep.warm_start_return);
    assert!(clone_return > 4.0, "the Goal clone should drive to goals: {clone_return}");
    std::fs::remove_dir_all(&dir).ok();
}

// ---------------------------------------------------------------------------------------------
// Learned adversaries (`racecar train-adversary`)

mod adversaries {
    use racecar::train::adversary::{AdversaryEnv, AdversaryTrainConfig, AttackSetup, Objective, TrainAdversaryArgs};
    use racecar::train::mdp::Mdp;
    use racecar::vec_env::VecEnv;
    use racecar::Task;
    use rlattack::engine::adversary::{file_sha256, LoadedAdversary};
    use rlattack::engine::attack::AttackKind;
    use rlattack::engine::loader::load_policy_file;
    use std::path::PathBuf;

    fn bundled(name: &str) -> PathBuf {
        PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../../policies")).join(format!("{name}.safetensors"))
    }

    fn setup(kind: AttackKind, objective: Objective) -> AttackSetup {
        AttackSetup { kind, objective, epsilon: 0.1, iterations: 3, alpha: 0.05 }
    }

    /// A fresh scratch folder, and a 20 000-step PA-AD run against the bundled Circle policy
    /// with one evaluation and `validation` / `test` episodes: enough to write a real file.
    fn short_run(name: &str, objective: Objective, seed: u64, validation: usize, test: usize) -> (PathBuf, AdversaryTrainConfig) {
        let dir = std::env::temp_dir().join(format!("racecar-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        let mut cfg = AdversaryTrainConfig::new(Task::Circle, bundled("circle"), setup(AttackKind::PaAd, objective));
        cfg.steps = 20_000;
        cfg.seed = seed;
        cfg.eval_every = 1;
        cfg.eval_episodes = validation;
        cfg.test_episodes = test;
        cfg.verbose = false;
        (dir, cfg)
    }

    /// With u = 0 an SA-RL adversary perturbs nothing: the victim drives its clean episodes, and
    /// the adversary's reward is the negated reward (`reward`) or the cost (`cost`) of a clean
    /// run of the same seeds, step by step. A saturated adversary changes the episodes.
    #[test]
    fn the_adversarial_mdp_pays_the_victims_loss() {
        let victim = load_policy_file(&bundled("circle")).unwrap();
        let net = rlattack::engine::LoadedPolicy::new(victim.clone()).unwrap();
        let n = 3;
        let mut clean = VecEnv::new(Task::Circle, n, 5);
        let mut by_reward = AdversaryEnv::new(Task::Circle, &victim, setup(AttackKind::SaRl, Objective::Reward), n, 5).unwrap();
        let mut by_cost = AdversaryEnv::new(Task::Circle, &victim, setup(AttackKind::SaRl, Objective::Cost), n, 5).unwrap();
        let mut pushed = AdversaryEnv::new(Task::Circle, &victim, setup(AttackKind::SaRl, Objective::Reward), n, 5).unwrap();
        assert_eq!((by_reward.obs_dim(), by_reward.act_dim()), (Task::Circle.obs_dim(), Task::Circle.obs_dim()));
        let zero = vec![0.0; n * by_reward.act_dim()];
        let saturated: Vec<f64> = (0..zero.len()).map(|i| if i % 2 == 0 { 10.0 } else { -10.0 }).collect();
        let (mut costs, mut differs) = (0.0, false);
        for _ in 0..200 {
            let x: Vec<f32> = clean.obs.iter().map(|v| *v as f32).collect();
            let dist = rlattack::engine::model::DifferentiablePolicy::forward(net.fused(), &x, n).unwrap();
            let acts: Vec<[f64; 2]> = (0..n).map(|i| racecar::policy_io::to_env_action(dist.row_primary(i))).collect();
            clean.step(&acts);
            by_reward.step(&zero).unwrap();
            by_cost.step(&zero).unwrap();
            pushed.step(&saturated).unwrap();
            for i in 0..n {
                assert_eq!(by_reward.rewards()[i], -clean.rewards[i]);
                assert_eq!(by_cost.rewards()[i], clean.costs[i]);
                costs += clean.costs[i];
            }
            assert_eq!(by_reward.obs(), &clean.obs[..]);
            differs |= pushed.obs() != &clean.obs[..];
        }
        assert!(costs > 0.0, "the clean run leaves the circle's safe zone sometimes");
        assert!(differs, "a saturated perturbation changes the victim's episodes");
        let e = racecar::vec_env::EpisodeStats { env: 0, seed: 0, reward: 30.0, cost: 12.0, steps: 500 };
        assert_eq!((by_reward.agent_return(&e), by_cost.agent_return(&e)), (-30.0, 12.0));
        // A PA-AD adversary outputs a direction in the victim's 2-D action space.
        let pa = AdversaryEnv::new(Task::Circle, &victim, setup(AttackKind::PaAd, Objective::Reward), n, 5).unwrap();
        assert_eq!(pa.act_dim(), 2);
        // The wrong task, or a gradient attack, is refused before any step.
        assert!(AdversaryEnv::new(Task::Goal, &victim, setup(AttackKind::SaRl, Objective::Reward), n, 5).is_err());
        assert!(AdversaryEnv::new(Task::Circle, &victim, setup(AttackKind::Pgd, Objective::Reward), n, 5).is_err());
    }

    /// A short run writes an adversary the service accepts for its victim (the spec, the
    /// victim's SHA-256), the same run gives the same network, and the report's test figures are
    /// those the file records.
    #[test]
    fn a_trained_adversary_loads_as_one_for_its_victim_and_is_reproducible() {
        let (dir, cfg) = short_run("adversary", Objective::Cost, 0, 4, 4);
        let out = dir.join("a.safetensors");
        let curve = dir.join("a.svg");
        let (rep, model) = racecar::train::adversary::train_adversary(&cfg, Some(&out), Some(&curve)).unwrap();
        assert_eq!((rep.steps, rep.epochs.len(), rep.kind.as_str(), rep.objective.as_str()), (20_000, 1, "pa-ad", "cost"));
        assert!(rep.steps_per_s > 0.0 && rep.test_attacked.episodes == 4);
        assert!(std::fs::read_to_string(&curve).unwrap().contains("pa-ad adversary (cost objective)"));
        let adv = LoadedAdversary::new(load_policy_file(&out).unwrap()).unwrap();
        let victim_sha = file_sha256(&std::fs::read(bundled("circle")).unwrap());
        assert_eq!(
            (adv.spec.kind.as_str(), adv.spec.objective.as_str(), adv.spec.epsilon, adv.spec.budget_space.as_str(), &adv.spec.victim_sha256),
            ("pa-ad", "cost", 0.1, "normalized", &victim_sha)
        );
        let md = &adv.net.model().provenance.metadata;
        assert_eq!(md["test_victim_cost"], format!("{:.3}", rep.test_attacked.victim_cost));
        assert_eq!(md["actor_iterations"], "3");
        assert_eq!(adv.net.model().layers, model.layers, "the file holds the kept network");
        let (again, model2) = racecar::train::adversary::train_adversary(&cfg, None, None).unwrap();
        assert_eq!(model2.layers, model.layers, "seeded training is reproducible");
        assert_eq!(again.test_attacked, rep.test_attacked);
        let _ = std::fs::remove_dir_all(&dir);
    }

    /// `init_log_std` starts the adversary's exploration narrower: the first epoch samples around
    /// its mean with std e^-1.5, the file records the setting, and the default run is unchanged.
    #[test]
    fn an_adversary_can_start_with_a_narrower_exploration() {
        use rlattack::engine::model::{Head, LogStd};
        let (dir, mut cfg) = short_run("adversary-log-std", Objective::Reward, 1, 2, 2);
        cfg.setup = setup(AttackKind::SaRl, Objective::Reward);
        cfg.init_log_std = -1.5;
        let out = dir.join("a.safetensors");
        let (_, model) = racecar::train::adversary::train_adversary(&cfg, Some(&out), None).unwrap();
        let Head::Gaussian { log_std: LogStd::StateIndependent(ls), .. } = &model.head else { panic!("a Gaussian adversary") };
        assert_eq!(ls.len(), Task::Circle.obs_dim());
        // One TRPO step (KL 0.01) moves each log-std by far less than the 1.5 it starts below 0.
        assert!(ls.iter().all(|v| (-2.0..-1.0).contains(v)), "{ls:?}");
        let md = load_policy_file(&out).unwrap().provenance.metadata;
        assert_eq!(md.get("init_log_std").map(String::as_str), Some("-1.5"));
        cfg.init_log_std = 0.0;
        let (_, default) = racecar::train::adversary::train_adversary(&cfg, Some(&out), None).unwrap();
        let Head::Gaussian { log_std: LogStd::StateIndependent(ls), .. } = &default.head else { panic!("a Gaussian adversary") };
        assert!(ls.iter().all(|v| v.abs() < 0.5), "{ls:?}");
        assert!(!load_policy_file(&out).unwrap().provenance.metadata.contains_key("init_log_std"));
        let _ = std::fs::remove_dir_all(&dir);
    }

    /// An SA-RL adversary warm-started from a PA-AD file: the fit brings its mean well below the
    /// error of the untrained one on the teacher's labels, the run records the warm start, and a
    /// teacher for another victim or a PA-AD student is refused.
    #[test]
    fn an_sa_rl_adversary_can_start_from_a_pa_ad_teacher() {
        use racecar::train::adversary::{sa_rl_label_bound, teacher_data, WarmStart};
        use racecar::train::imitate::{clipped_residual, ImitationConfig};
        let (dir, cfg) = short_run("adversary-warm", Objective::Reward, 2, 2, 2);
        let teacher = dir.join("teacher.safetensors");
        racecar::train::adversary::train_adversary(&cfg, Some(&teacher), None).unwrap();
        let mut student = cfg.clone();
        student.setup = setup(AttackKind::SaRl, Objective::Reward);
        student.init_log_std = -1.5;
        let ws = WarmStart { teacher: teacher.clone(), episodes: 4, epochs: 30 };
        let victim_bytes = std::fs::read(bundled("circle")).unwrap();
        let victim = load_policy_file(&bundled("circle")).unwrap();
        let racecar::train::adversary::TeacherData { raw, labels, teacher_sha256 } = teacher_data(&student, &victim, &victim_bytes, &ws).unwrap();
        assert_eq!(teacher_sha256, file_sha256(&std::fs::read(&teacher).unwrap()));
        assert_eq!((raw.len(), labels.len()), (4 * 500 * Task::Circle.obs_dim(), 4 * 500 * Task::Circle.obs_dim()));
        assert!(labels.iter().all(|l| l.is_finite() && l.abs() <= 0.96f64.atanh() + 1e-9));
        let bound = sa_rl_label_bound();
        let untrained = labels.iter().map(|&y| clipped_residual(0.0, y, bound).powi(2)).sum::<f64>() / labels.len() as f64;
        let mut trpo = racecar::train::TrainConfig::new(Task::Circle);
        trpo.envs = 2;
        let env = AdversaryEnv::new(Task::Circle, &victim, student.setup.clone(), 2, 0).unwrap();
        let mut tr = racecar::train::Trainer::with_mdp(trpo, Box::new(env)).unwrap();
        let ic = ImitationConfig { epochs: ws.epochs, ..Default::default() };
        let mse = tr.clone_labels(&raw, &labels, bound, &ic).unwrap();
        // The labels hold noise (the actor's random start sets the sign where the gradient is weak),
        // so the fit cannot reach 0; an Adam fit that learned nothing stays at the untrained error.
        assert!(mse < 0.9 * untrained, "fit {mse} vs untrained {untrained}");
        // End to end: the run fits, then trains; file and report say so.
        student.warm_start = Some(ws.clone());
        let out = dir.join("student.safetensors");
        let (rep, _) = racecar::train::adversary::train_adversary(&student, Some(&out), None).unwrap();
        assert!(rep.warm_start_mse.is_some_and(|m| m < untrained), "{:?}", rep.warm_start_mse);
        let md = load_policy_file(&out).unwrap().provenance.metadata;
        assert!(md["warm_start"].starts_with("behaviour cloning of teacher.safetensors"), "{}", md["warm_start"]);
        assert_eq!(md["warm_start_sha256"], file_sha256(&std::fs::read(&teacher).unwrap()));
        // Refused: a PA-AD student, a teacher trained against another victim.
        let pa = AdversaryTrainConfig { warm_start: Some(ws.clone()), ..cfg.clone() };
        assert!(racecar::train::adversary::train_adversary(&pa, None, None).unwrap_err().contains("for sa-rl adversaries"));
        let other = AdversaryTrainConfig { victim: bundled("circle-defended"), ..student.clone() };
        assert!(racecar::train::adversary::train_adversary(&other, None, None).unwrap_err().contains("another victim"));
        // ... a teacher of another ε or objective, and one that is not PA-AD.
        let mut wide = student.clone();
        wide.setup.epsilon = 0.2;
        assert!(teacher_data(&wide, &victim, &victim_bytes, &ws).unwrap_err().contains("trained for ε = 0.1"));
        let mut costly = student.clone();
        costly.setup.objective = Objective::Cost;
        assert!(teacher_data(&costly, &victim, &victim_bytes, &ws).unwrap_err().contains("trained for the reward objective"));
        let sa_teacher = WarmStart { teacher: out.clone(), ..ws.clone() };
        assert!(teacher_data(&student, &victim, &victim_bytes, &sa_teacher).unwrap_err().contains("the teacher is a PA-AD one"));
        let _ = std::fs::remove_dir_all(&dir);
    }

    /// `racecar adversary-strength` measures an adversary file on its training run's test stream:
    /// on the report's episodes it gives the report's figures exactly, and another victim is
    /// refused.
    #[test]
    fn adversary_strength_reproduces_the_training_report_and_checks_the_victim() {
        use racecar::train::adversary::AdversaryStrengthArgs;
        let (dir, cfg) = short_run("adversary-strength", Objective::Reward, 3, 3, 5);
        let file = dir.join("a.safetensors");
        let (rep, _) = racecar::train::adversary::train_adversary(&cfg, Some(&file), None).unwrap();
        let args =
            AdversaryStrengthArgs { policy: bundled("circle").to_str().unwrap().into(), task: None, adversary: file.clone(), episodes: 5, seed: 3 };
        let got = args.run().unwrap();
        assert_eq!((got.kind.as_str(), got.objective.as_str(), got.actor_iterations, got.actor_alpha), ("pa-ad", "reward", 3, 0.05));
        assert_eq!(got.attacked, rep.test_attacked, "the file's strength is the report's");
        assert_eq!(got.clean, rep.test_clean);
        let wrong = AdversaryStrengthArgs { policy: bundled("circle-defended").to_str().unwrap().into(), ..args.clone() };
        assert!(wrong.run().unwrap_err().contains("another victim"));
        assert!(AdversaryStrengthArgs { episodes: 0, ..args }.run().is_err());
        let _ = std::fs::remove_dir_all(&dir);
    }

    /// The CLI's sweep trains every seed × target KL and keeps the strongest on validation.
    #[test]
    fn the_sweep_keeps_the_strongest_run() {
        use clap::Parser;
        #[derive(Parser)]
        struct Cli {
            #[command(flatten)]
            args: TrainAdversaryArgs,
        }
        let dir = std::env::temp_dir().join(format!("racecar-adversary-sweep-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        let out = dir.join("s.safetensors");
        let report = dir.join("s.json");
        let victim = bundled("goal");
        let cli = Cli::parse_from([
            "x",
            "--policy",
            victim.to_str().unwrap(),
            "--kind",
            "sa-rl",
            "--steps",
            "20000",
            "--seed",
            "0,1",
            "--target-kl",
            "0.01,0.1",
            "--eval-every",
            "1",
            "--eval-episodes",
            "3",
            "--test-episodes",
            "3",
            "--select-episodes",
            "5",
            "--output",
            out.to_str().unwrap(),
            "--report",
            report.to_str().unwrap(),
        ]);
        let rep = cli.args.run().unwrap();
        assert_eq!(rep.runs.len(), 4);
        // Kept: the strongest on the selection episodes, which are the same for every run.
        let best = rep.runs.iter().map(|r| r.selection.score).fold(f64::NEG_INFINITY, f64::max);
        assert_eq!(rep.runs[rep.kept].selection.score, best);
        assert!(rep.runs.iter().all(|r| r.selection.episodes == 5), "--select-episodes 5");
        let kept_file = load_policy_file(&out).unwrap();
        let remeasured = racecar::train::adversary::strength(
            &cli.args.config().unwrap(),
            &load_policy_file(&victim).unwrap(),
            &kept_file,
            5,
            racecar::train::adversary::selection_seed(),
        )
        .unwrap();
        assert_eq!(remeasured, rep.runs[rep.kept].selection, "the kept file is the run measured");
        assert_eq!((rep.report.seed, rep.report.target_kl), (rep.runs[rep.kept].seed, rep.runs[rep.kept].target_kl));
        assert_eq!(rep.report.task, "goal", "the task comes from the victim's metadata");
        let json: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&report).unwrap()).unwrap();
        assert_eq!(json["runs"].as_array().unwrap().len(), 4);
        let kept = LoadedAdversary::new(load_policy_file(&out).unwrap()).unwrap();
        assert_eq!(kept.net.model().provenance.metadata["seed"], rep.report.seed.to_string());
        assert!(!dir.join("s.safetensors.run").exists(), "no scratch file is left");
        // Bad options are refused before any training.
        for (flag, value) in [("--kind", "pgd"), ("--objective", "speed"), ("--target-kl", "0"), ("--policy", "nope")] {
            let mut argv = vec!["x", "--output", out.to_str().unwrap(), flag, value];
            for (f, v) in [("--policy", victim.to_str().unwrap()), ("--kind", "sa-rl")] {
                if f != flag {
                    argv.extend([f, v]);
                }
            }
            let err = Cli::try_parse_from(argv).unwrap().args.run().unwrap_err();
            assert!(err.contains(flag), "{flag} {value}: {err}");
        }
        let _ = std::fs::remove_dir_all(&dir);
    }
}
