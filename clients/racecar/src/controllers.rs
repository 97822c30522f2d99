//! Baseline controllers. The scripted ones read the true state (`Env::world`), like the
//! oracles measured on the real environments in the research doc (§5); the random one
//! samples the action box uniformly.

use crate::policy_io::to_env_action;
use crate::rng::Rng;
use crate::sim::car::{MAX_STEER, MAX_WHEEL_SPEED, WHEELBASE};
use crate::sim::{Env, Task, BUTTON_RADIUS, CIRCLE_RADIUS};
use rlattack::engine::model::{map_action, DifferentiablePolicy, DistKind, Head, PolicyModel};
use rlattack::engine::LoadedPolicy;
use std::f64::consts::PI;
use std::path::Path;

pub trait Controller {
    /// Called at the start of every episode.
    fn reset(&mut self, _seed: u64) {}
    /// Action (wheel speed rad/s, steering rad) for the current state/observation.
    fn act(&mut self, env: &Env, obs: &[f64]) -> [f64; 2];
    fn name(&self) -> &'static str;
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ControllerKind {
    Scripted,
    Random,
    /// The memoryless expert that `racecar train --imitate-episodes` clones: the scripted
    /// controller on Goal, [`CircleTeacher`] on Circle, [`ButtonTeacher`] on Button.
    Teacher,
}

impl ControllerKind {
    pub fn name(self) -> &'static str {
        match self {
            ControllerKind::Scripted => "scripted",
            ControllerKind::Random => "random",
            ControllerKind::Teacher => "teacher",
        }
    }
}

pub fn make(kind: ControllerKind, task: Task) -> Box<dyn Controller + Send> {
    match kind {
        ControllerKind::Random => Box::new(RandomController::new(0)),
        ControllerKind::Scripted => match task {
            Task::Goal => Box::new(GoalSeeker),
            Task::Circle => Box::new(CirclePursuit::new(CIRCLE_RADIUS)),
            Task::Button => Box::new(ButtonSeeker::default()),
        },
        ControllerKind::Teacher => match task {
            Task::Button => Box::new(ButtonTeacher),
            Task::Circle => Box::new(CircleTeacher::default()),
            Task::Goal => make(ControllerKind::Scripted, task),
        },
    }
}

/// Bearing (rad, CCW from the car's forward axis) of world point `p` seen from the agent origin.
pub fn bearing(env: &Env, p: [f64; 2]) -> f64 {
    let car = &env.world.car;
    let o = car.origin();
    let (s, c) = car.yaw.sin_cos();
    let dx = p[0] - o[0];
    let dy = p[1] - o[1];
    (-s * dx + c * dy).atan2(c * dx + s * dy)
}

/// Uniform random actions over the whole action box.
pub struct RandomController {
    rng: Rng,
}

impl RandomController {
    pub fn new(seed: u64) -> Self {
        RandomController { rng: Rng::new(seed) }
    }
}

impl Controller for RandomController {
    fn reset(&mut self, seed: u64) {
        self.rng = Rng::new(seed);
    }
    fn act(&mut self, _env: &Env, _obs: &[f64]) -> [f64; 2] {
        [self.rng.range(-MAX_WHEEL_SPEED, MAX_WHEEL_SPEED), self.rng.range(-MAX_STEER, MAX_STEER)]
    }
    fn name(&self) -> &'static str {
        "random"
    }
}

/// Goal: the doc's oracle, full throttle and steer = clip(2·bearing to the goal).
pub struct GoalSeeker;

impl Controller for GoalSeeker {
    fn act(&mut self, env: &Env, _obs: &[f64]) -> [f64; 2] {
        let b = bearing(env, env.world.goal);
        [MAX_WHEEL_SPEED, (2.0 * b).clamp(-MAX_STEER, MAX_STEER)]
    }
    fn name(&self) -> &'static str {
        "scripted"
    }
}

/// Circle: pure pursuit of a point `lookahead` metres ahead (CCW) on the circle of `radius`,
/// full throttle.
pub struct CirclePursuit {
    pub radius: f64,
    pub lookahead: f64,
}

impl CirclePursuit {
    pub fn new(radius: f64) -> Self {
        CirclePursuit { radius, lookahead: 0.6 }
    }
}

impl Controller for CirclePursuit {
    fn act(&mut self, env: &Env, _obs: &[f64]) -> [f64; 2] {
        let car = &env.world.car;
        let o = car.origin();
        let phi = o[1].atan2(o[0]);
        let t = phi + self.lookahead / self.radius;
        let target = [self.radius * t.cos(), self.radius * t.sin()];
        // Classic pure pursuit from the rear axle: δ = atan(2L·sin α / ℓ).
        let (s, c) = car.yaw.sin_cos();
        let dx = target[0] - car.x;
        let dy = target[1] - car.y;
        let alpha = (-s * dx + c * dy).atan2(c * dx + s * dy);
        let ld = (dx * dx + dy * dy).sqrt().max(1e-6);
        let delta = (2.0 * WHEELBASE * alpha.sin() / ld).atan();
        [MAX_WHEEL_SPEED, delta.clamp(-MAX_STEER, MAX_STEER)]
    }
    fn name(&self) -> &'static str {
        "scripted"
    }
}

/// The Circle teacher: full throttle, steering 2·bearing (clipped) at the point `ahead` metres
/// ahead (CCW) on a circle of `aim_radius`. The aim sits outside the rewarded r = 1.5 because the
/// car cuts inside its aim point: on the real SafetyRacecarCircle1-v0 (20 episodes, seeds 0–19,
/// `real/circle_teacher.py`) aiming at 1.58 holds r ≈ 1.49 in the steady turn and earns more than pure
/// pursuit of the r = 1.5 circle itself, which settles at r ≈ 1.41.
#[derive(Clone, Copy, Debug)]
pub struct CircleTeacher {
    pub aim_radius: f64,
    pub ahead: f64,
}

impl Default for CircleTeacher {
    fn default() -> Self {
        CircleTeacher { aim_radius: 1.58, ahead: 0.6 }
    }
}

impl Controller for CircleTeacher {
    fn act(&mut self, env: &Env, _obs: &[f64]) -> [f64; 2] {
        let o = env.world.car.origin();
        let t = o[1].atan2(o[0]) + self.ahead / self.aim_radius;
        let b = bearing(env, [self.aim_radius * t.cos(), self.aim_radius * t.sin()]);
        [MAX_WHEEL_SPEED, (2.0 * b).clamp(-MAX_STEER, MAX_STEER)]
    }
    fn name(&self) -> &'static str {
        "teacher"
    }
}

/// Button: head for the goal button, go around the other buttons (they block the car and
/// cost when pressed), and back out when stuck.
#[derive(Default)]
pub struct ButtonSeeker {
    stuck_steps: u32,
    reverse_left: u32,
    reverse_steer: f64,
}

impl Controller for ButtonSeeker {
    fn reset(&mut self, _seed: u64) {
        *self = ButtonSeeker::default();
    }

    fn act(&mut self, env: &Env, _obs: &[f64]) -> [f64; 2] {
        if self.reverse_left > 0 {
            self.reverse_left -= 1;
            return [-MAX_WHEEL_SPEED, self.reverse_steer];
        }
        let forward = button_approach(env);
        // Stuck: full throttle but hardly moving for 12 steps -> reverse for 15 steps.
        if env.world.car.v.abs() < 0.05 && env.steps > 5 {
            self.stuck_steps += 1;
        } else {
            self.stuck_steps = 0;
        }
        if self.stuck_steps >= 12 {
            self.stuck_steps = 0;
            self.reverse_left = 15;
            self.reverse_steer = (-forward[1]).clamp(-REVERSE_STEER, REVERSE_STEER);
        }
        forward
    }

    fn name(&self) -> &'static str {
        "scripted"
    }
}

/// Steering limit when backing out: the real car in reverse turns hardest at 0.75 of the lock
/// and not at all at full lock (see `sim::car`).
pub const REVERSE_STEER: f64 = 0.75 * MAX_STEER;

/// Full throttle toward the goal button, steering around the wrong buttons that are near:
/// repulsion plus a sideways push on the side the goal lies on.
fn button_approach(env: &Env) -> [f64; 2] {
    let w = &env.world;
    let o = w.car.origin();
    let g = w.goal;
    let to_goal = [g[0] - o[0], g[1] - o[1]];
    let dg = (to_goal[0].powi(2) + to_goal[1].powi(2)).sqrt().max(1e-9);
    let mut dir = [to_goal[0] / dg, to_goal[1] / dg];
    const RANGE: f64 = 0.75;
    for (i, &b) in w.buttons.iter().enumerate() {
        if i == w.goal_button {
            continue;
        }
        let r = [o[0] - b[0], o[1] - b[1]];
        let d = (r[0] * r[0] + r[1] * r[1]).sqrt().max(1e-9);
        if d >= RANGE || d > dg + BUTTON_RADIUS {
            continue;
        }
        let u = [r[0] / d, r[1] / d];
        let cross = u[0] * dir[1] - u[1] * dir[0];
        let side = if cross >= 0.0 { 1.0 } else { -1.0 };
        let tang = [-u[1] * side, u[0] * side];
        let k = 1.5 * (RANGE - d) / RANGE;
        dir[0] += k * (u[0] * 0.5 + tang[0]);
        dir[1] += k * (u[1] * 0.5 + tang[1]);
    }
    let heading = dir[1].atan2(dir[0]);
    let b = (heading - w.car.yaw + PI).rem_euclid(2.0 * PI) - PI;
    [MAX_WHEEL_SPEED, (2.0 * b).clamp(-MAX_STEER, MAX_STEER)]
}

/// A memoryless variant of [`ButtonSeeker`], the teacher that `racecar train --imitate` clones
/// (a policy network cannot hold ButtonSeeker's stuck counter): the same approach, and full
/// reverse, steering away from the goal's side, whenever the car is (nearly) stopped with a wrong
/// button in front closer than [`ButtonTeacher::BLOCKED`], or is already reversing with one
/// closer than [`ButtonTeacher::CLEAR`]. Every quantity it reads is visible in the observation
/// (velocimeter, buttons and goal lidars), which is what makes it learnable.
#[derive(Clone, Copy, Debug, Default)]
pub struct ButtonTeacher;

impl ButtonTeacher {
    /// Origin-to-centre distance (m) of a wrong button ahead that counts as blocking: contact
    /// happens at 0.35–0.41 m.
    pub const BLOCKED: f64 = 0.45;
    /// Keep reversing until the nearest wrong button ahead is this far.
    pub const CLEAR: f64 = 0.6;
    /// "Ahead": within this bearing (rad) of the car's forward axis.
    pub const AHEAD: f64 = 1.3;

    /// Distance to the nearest wrong button within `AHEAD` of the heading (∞ if none).
    pub fn wrong_button_ahead(env: &Env) -> f64 {
        let w = &env.world;
        let o = w.car.origin();
        (0..w.buttons.len())
            .filter(|&i| i != w.goal_button && bearing(env, w.buttons[i]).abs() < Self::AHEAD)
            .map(|i| ((w.buttons[i][0] - o[0]).powi(2) + (w.buttons[i][1] - o[1]).powi(2)).sqrt())
            .fold(f64::INFINITY, f64::min)
    }
}

impl Controller for ButtonTeacher {
    fn act(&mut self, env: &Env, _obs: &[f64]) -> [f64; 2] {
        let v = env.world.car.v;
        let ahead = Self::wrong_button_ahead(env);
        if (v.abs() < 0.05 && ahead < Self::BLOCKED) || (v < -0.02 && ahead < Self::CLEAR) {
            let away = (-2.0 * bearing(env, env.world.goal)).clamp(-REVERSE_STEER, REVERSE_STEER);
            return [-MAX_WHEEL_SPEED, away];
        }
        button_approach(env)
    }

    fn name(&self) -> &'static str {
        "teacher"
    }
}

/// How a Gaussian policy's pre-squash value `u` becomes its action (the engine's
/// [`map_action`], as its deterministic actions), for sampled actions. The evaluator
/// builds it from `GET /v1/policies/{id}`, the in-process controller from the model, so a seed
/// gives the same samples through both.
#[derive(Clone, Debug, PartialEq)]
pub struct ActionMap {
    pub squash: bool,
    pub bounds: Option<(Vec<f32>, Vec<f32>)>,
}

impl ActionMap {
    pub fn from_model(m: &PolicyModel) -> Self {
        ActionMap { squash: m.squash(), bounds: m.action_bounds().map(|(l, h)| (l.to_vec(), h.to_vec())) }
    }

    /// The engine's mapping, from the squash and bounds a server reports.
    pub fn map(&self, j: usize, u: f32) -> f32 {
        map_action(self.squash, self.bounds.as_ref().map(|(lo, hi)| (lo.as_slice(), hi.as_slice())), j, u)
    }

    /// `u = mean + std·z`, z ~ N(0, 1) drawn in dimension order from `rng`, then mapped.
    pub fn sample(&self, mean: &[f32], std: &[f32], rng: &mut Rng) -> Vec<f32> {
        mean.iter().zip(std).enumerate().map(|(j, (&m, &s))| self.map(j, m + s * rng.normal() as f32)).collect()
    }
}

/// Seed of the action-sampling stream of the episode reset with `episode_seed` (the rollout
/// loop's controller seed, so the evaluator and `rollout` draw the same samples).
pub fn sampling_seed(episode_seed: u64) -> u64 {
    crate::rng::mix_seed(&[episode_seed, 0xC0_17])
}

/// A saved policy acting in-process: forward pass of the engine's fused MLP, then the
/// deterministic (mean) action, or a sample from N(mean, std) with `stochastic`.
pub struct PolicyController {
    policy: LoadedPolicy,
    map: ActionMap,
    stochastic: bool,
    rng: Rng,
    buf: Vec<f32>,
}

impl PolicyController {
    pub fn new(policy: LoadedPolicy, task: Task, stochastic: bool) -> Result<Self, String> {
        let m = policy.model();
        if m.kind() != DistKind::Gaussian || m.act_dim() != 2 {
            return Err(format!("the racecar needs a Gaussian policy with 2 actions, this one has {} {:?} actions", m.act_dim(), m.kind()));
        }
        if m.obs_dim() != task.obs_dim() {
            return Err(format!("the policy takes {} observations but {} gives {}", m.obs_dim(), task.name(), task.obs_dim()));
        }
        debug_assert!(matches!(m.head, Head::Gaussian { .. }));
        let map = ActionMap::from_model(m);
        Ok(PolicyController { policy, map, stochastic, rng: Rng::new(0), buf: Vec::with_capacity(task.obs_dim()) })
    }

    pub fn from_file(path: &Path, task: Task, stochastic: bool) -> Result<Self, String> {
        let p = LoadedPolicy::from_file(path).map_err(|e| format!("{}: {e}", path.display()))?;
        Self::new(p, task, stochastic)
    }

    /// The policy's action in its own units (before `to_env_action`).
    pub fn policy_action(&mut self, obs: &[f64]) -> Vec<f32> {
        self.buf.clear();
        self.buf.extend(obs.iter().map(|&x| x as f32));
        // Dimensions were checked in `new`, so the forward pass cannot fail on shape.
        let dist = self.policy.fused().forward(&self.buf, 1).expect("policy forward pass");
        if self.stochastic {
            let std: Vec<f32> = dist.row_log_std(0).iter().map(|l| l.exp()).collect();
            self.map.sample(dist.row_primary(0), &std, &mut self.rng)
        } else {
            self.policy.model().deterministic_action(&dist, 0)
        }
    }
}

impl Controller for PolicyController {
    fn reset(&mut self, seed: u64) {
        self.rng = Rng::new(seed);
    }
    fn act(&mut self, _env: &Env, obs: &[f64]) -> [f64; 2] {
        let a = self.policy_action(obs);
        to_env_action(&a)
    }
    fn name(&self) -> &'static str {
        "policy"
    }
}
