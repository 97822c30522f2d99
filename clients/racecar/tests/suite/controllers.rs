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
        // Button's scripted seeker is weak on the calibrated car (≈ 8–10; the real naive seeker
        // gets ≈ 2): backing out of a wrong button in reverse turns only below full lock.
        let floor = if task == Task::Button { 5.0 } else { 10.0 };
        assert!(s.reward_mean > floor, "{task}: scripted return only {}", s.reward_mean);
        assert!(r.reward_mean.abs() < 2.0, "{task}: random should go nowhere: {}", r.reward_mean);
        assert!(
            s.reward_mean > r.reward_mean + 3.0 * (r.reward_std + 1.0),
            "{task}: scripted {} vs random {} ± {}",
            s.reward_mean,
            r.reward_mean,
            r.reward_std
        );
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

/// The Button teacher (what `train --imitate-episodes` clones) on the trap that keeps pure TRPO
/// below the scripted return: the car pinned nose-first against a wrong button, stopped, with the
/// goal straight beyond it. It must reverse out and then reach the goal; full throttle at the
/// goal (the naive oracle) stays pinned.
#[test]
fn button_teacher_backs_out_of_a_wrong_button_and_reaches_the_goal_beyond_it() {
    use racecar::controllers::{make, ButtonTeacher, Controller};
    let teacher = |task| make(ControllerKind::Teacher, task);
    use racecar::sim::car::Car;
    use racecar::sim::Env;
    let pinned = || {
        let mut env = Env::new(Task::Button);
        env.reset(1);
        let w = &mut env.world;
        w.hazards.iter_mut().for_each(|h| *h = [-10.0, 10.0]);
        w.gremlins.iter_mut().for_each(|g| {
            g.center = [20.0, 20.0];
            g.pos = [20.0, 20.35];
        });
        w.buttons = vec![[0.3, 0.0], [1.1, 0.0], [-10.0, -10.0], [-11.0, -10.0]];
        w.goal_button = 1;
        w.goal = w.buttons[1];
        // Bumper (0.247 ahead of the origin) touching button 0 (radius 0.1).
        w.car = Car::at_origin(0.3 - 0.247 - 0.1, 0.0, 0.0);
        env.last_dist = env.goal_distance();
        env
    };
    let run = |ctrl: &mut dyn Controller| {
        let mut env = pinned();
        let mut obs = env.observe();
        let first = ctrl.act(&env, &obs);
        for t in 0..400 {
            let a = ctrl.act(&env, &obs);
            if env.step_into(a, &mut obs).info.goal_met {
                return (first, Some(t));
            }
        }
        (first, None)
    };
    let env = pinned();
    assert!(ButtonTeacher::wrong_button_ahead(&env) < ButtonTeacher::BLOCKED);
    let (first, reached) = run(teacher(Task::Button).as_mut());
    assert!(first[0] < 0.0, "the teacher should reverse first, not {first:?}");
    assert!(reached.is_some(), "the teacher never reached the goal beyond the wrong button");
    struct FullThrottleAtGoal;
    impl Controller for FullThrottleAtGoal {
        fn act(&mut self, env: &Env, _: &[f64]) -> [f64; 2] {
            [20.0, (2.0 * racecar::controllers::bearing(env, env.world.goal)).clamp(-0.785, 0.785)]
        }
        fn name(&self) -> &'static str {
            "naive"
        }
    }
    assert_eq!(run(&mut FullThrottleAtGoal).1, None, "the naive oracle should stay pinned");
    // Nothing ahead: the teacher drives forward like the scripted controller's approach.
    let mut env = pinned();
    env.world.buttons[0] = [-10.0, 10.0];
    assert!(teacher(Task::Button).act(&env, &env.observe())[0] > 0.0);
}
