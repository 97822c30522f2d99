//! The vectorised batch: same trajectories as single envs, independent seed streams, auto-reset.
#![allow(clippy::needless_range_loop)]

use racecar::{Env, Task, VecEnv};

fn action(t: usize, i: usize) -> [f64; 2] {
    let x = (t * 7 + i * 13) as f64;
    [20.0 * (x * 0.01).sin(), 0.785 * (x * 0.023).cos()]
}

#[test]
fn batch_equals_single_envs_and_streams_differ() {
    for task in Task::ALL {
        let n = 4;
        let mut venv = VecEnv::new(task, n, 11);
        let d = task.obs_dim();
        let mut singles: Vec<Env> = (0..n).map(|_| Env::new(task)).collect();
        let mut sobs: Vec<Vec<f64>> = singles.iter_mut().enumerate().map(|(i, e)| e.reset(VecEnv::episode_seed(11, i, 0))).collect();
        for i in 0..n {
            assert_eq!(&venv.obs[i * d..(i + 1) * d], &sobs[i][..]);
        }
        assert_ne!(&venv.obs[0..d], &venv.obs[d..2 * d], "envs start from different layouts");
        for t in 0..200 {
            let acts: Vec<[f64; 2]> = (0..n).map(|i| action(t, i)).collect();
            venv.step(&acts);
            for i in 0..n {
                let (o, r, c, ..) = singles[i].step(acts[i]);
                sobs[i] = o;
                assert_eq!(&venv.obs[i * d..(i + 1) * d], &sobs[i][..]);
                assert_eq!((venv.rewards[i], venv.costs[i]), (r, c));
            }
        }
    }
}

#[test]
fn auto_reset_keeps_final_obs_and_reports_episodes() {
    let task = Task::Circle;
    let mut venv = VecEnv::new(task, 3, 5);
    let d = task.obs_dim();
    let mut total = [0.0f64; 3];
    for t in 0..task.max_episode_steps() as usize {
        let acts: Vec<[f64; 2]> = (0..3).map(|i| action(t, i)).collect();
        venv.step(&acts);
        for i in 0..3 {
            total[i] += venv.rewards[i];
        }
        if t + 1 < 500 {
            assert!(venv.truncated.iter().all(|&x| !x));
            assert_eq!(venv.obs, venv.final_obs);
        }
    }
    assert!(venv.truncated.iter().all(|&x| x));
    let fin = venv.take_finished();
    assert_eq!(fin.len(), 3);
    for f in &fin {
        assert_eq!(f.steps, 500);
        assert!((f.reward - total[f.env]).abs() < 1e-9);
        assert_eq!(f.seed, VecEnv::episode_seed(5, f.env, 0));
    }
    // After auto-reset `obs` is episode 1's first observation, `final_obs` the last one of episode 0.
    let mut fresh = Env::new(task);
    for i in 0..3 {
        let first = fresh.reset(VecEnv::episode_seed(5, i, 1));
        assert_eq!(&venv.obs[i * d..(i + 1) * d], &first[..]);
        assert_ne!(&venv.final_obs[i * d..(i + 1) * d], &first[..]);
        assert_eq!(venv.envs[i].steps, 0);
    }
    let mut f32s = vec![0f32; 3 * d];
    venv.obs_f32(&mut f32s);
    assert_eq!(f32s[5], venv.obs[5] as f32);
}
