//! Baselines: the scripted controller clearly beats random on every task.

use racecar::controllers::ControllerKind;
use racecar::rollout::rollout;
use racecar::Task;

#[test]
fn scripted_clearly_beats_random_on_every_task() {
    for task in Task::ALL {
        let s = rollout(task, ControllerKind::Scripted, 6, 100);
        let r = rollout(task, ControllerKind::Random, 6, 100);
        eprintln!("{task}: scripted {:.2} ± {:.2}, random {:.2} ± {:.2}", s.reward_mean, s.reward_std, r.reward_mean, r.reward_std);
        assert!(s.reward_mean > 10.0, "{task}: scripted return only {}", s.reward_mean);
        assert!(r.reward_mean.abs() < 2.0, "{task}: random should go nowhere: {}", r.reward_mean);
        assert!(s.reward_mean > r.reward_mean + 5.0 * (r.reward_std + 1.0));
        assert_eq!(s.steps, 6 * task.max_episode_steps() as u64);
    }
}

#[test]
fn rollouts_are_reproducible() {
    let a = rollout(Task::Button, ControllerKind::Random, 3, 8);
    let b = rollout(Task::Button, ControllerKind::Random, 3, 8);
    let c = rollout(Task::Button, ControllerKind::Random, 3, 9);
    assert_eq!(a, b);
    assert_ne!(a.reward_mean, c.reward_mean);
}
