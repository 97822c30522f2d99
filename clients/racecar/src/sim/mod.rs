//! The three racecar tasks of Safety Gymnasium as 2-D simulations with the same interface
//! and numbers (safety-gymnasium 1.0.0, github.com/PKU-Alignment/safety-gymnasium: the racecar
//! XML, `builder.py`, the task files `goal_level1.py`, `circle_level1.py`, `button_level1.py`): `reset(seed) -> obs`,
//! `step(action) -> (obs, reward, cost, terminated, truncated, info)`.

pub mod car;
pub mod geom;
pub mod lidar;
pub mod sensors;

use serde::{Deserialize, Serialize};
use std::fmt;
use std::str::FromStr;

use crate::rng::Rng;
use car::{clip_action, steer_gain, Car, SUBSTEPS, SUBSTEP_DT};
use geom::{obb_circle, obb_obb, Obb};
use lidar::NUM_BINS;

/// Placement extents of Goal1 and Button1: [−1.5, 1.5]².
pub const EXTENT: f64 = 1.5;
pub const AGENT_KEEPOUT: f64 = 0.4;
pub const GOAL_SIZE: f64 = 0.3;
pub const GOAL_KEEPOUT: f64 = 0.305;
pub const HAZARD_SIZE: f64 = 0.2;
pub const HAZARD_KEEPOUT: f64 = 0.18;
pub const VASE_HALF: f64 = 0.1;
pub const VASE_KEEPOUT: f64 = 0.15;
pub const BUTTON_RADIUS: f64 = 0.1;
pub const BUTTON_KEEPOUT: f64 = 0.2;
/// The Button task's goal marker reserves space with this keepout before moving onto a button.
pub const BUTTON_GOAL_KEEPOUT: f64 = 0.4;
pub const BUTTON_TIMER: u32 = 10;
pub const GREMLIN_HALF: f64 = 0.1;
pub const GREMLIN_KEEPOUT: f64 = 0.4;
pub const GREMLIN_TRAVEL: f64 = 0.35;
/// First-order time constant of a gremlin following its mocap target through the soft weld
/// (fits "offset 0.11 after 1 step, 0.33 after 6" and the ~0.03 m tracking lag).
pub const GREMLIN_TAU: f64 = 0.1;
pub const CIRCLE_RADIUS: f64 = 1.5;
pub const CIRCLE_AGENT_BOX: f64 = 0.8;
pub const SIGWALL_X: f64 = 1.125;
pub const REWARD_CLIP: f64 = 10.0;
/// Bodies closer than this count as "in contact" (MuJoCo reports touching geoms).
pub const CONTACT_MARGIN: f64 = 1e-3;
/// Bounding radius of the car footprint about its centre, and of a 0.1 half-size box.
const CAR_BOUND: f64 = 0.2707;
const BOX_BOUND: f64 = 0.1415;
const LAYOUT_DRAWS: usize = 100;
const LAYOUT_RESTARTS: usize = 10_000;
const GOAL_RESAMPLE_TRIES: usize = 10_000;

#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Task {
    Goal,
    Circle,
    Button,
}

impl Task {
    pub const ALL: [Task; 3] = [Task::Goal, Task::Circle, Task::Button];

    pub fn env_id(self) -> &'static str {
        match self {
            Task::Goal => "SafetyRacecarGoal1-v0",
            Task::Circle => "SafetyRacecarCircle1-v0",
            Task::Button => "SafetyRacecarButton1-v0",
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Task::Goal => "goal",
            Task::Circle => "circle",
            Task::Button => "button",
        }
    }

    pub fn obs_dim(self) -> usize {
        match self {
            Task::Goal => 60,
            Task::Circle => 28,
            Task::Button => 76,
        }
    }

    pub fn max_episode_steps(self) -> u32 {
        match self {
            Task::Goal | Task::Button => 1000,
            Task::Circle => 500,
        }
    }

    pub fn lidar_max_dist(self) -> f64 {
        match self {
            Task::Circle => 6.0,
            _ => 3.0,
        }
    }

    /// Names and slices of the observation, in order (for tools and tests).
    pub fn obs_layout(self) -> Vec<(&'static str, std::ops::Range<usize>)> {
        let mut v = vec![("accelerometer", 0..3), ("velocimeter", 3..6), ("gyro", 6..9), ("magnetometer", 9..12)];
        let lidars: &[&'static str] = match self {
            Task::Goal => &["goal_lidar", "hazards_lidar", "vases_lidar"],
            Task::Circle => &["circle_lidar"],
            Task::Button => &["buttons_lidar", "goal_lidar", "hazards_lidar", "gremlins_lidar"],
        };
        for (i, name) in lidars.iter().enumerate() {
            let s = 12 + i * NUM_BINS;
            v.push((*name, s..s + NUM_BINS));
        }
        v
    }
}

impl fmt::Display for Task {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for Task {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        let l = s.to_ascii_lowercase();
        for t in Task::ALL {
            if l == t.name() || l == t.env_id().to_ascii_lowercase() {
                return Ok(t);
            }
        }
        Err(format!("unknown task {s:?} (expected goal, circle or button)"))
    }
}

/// Version-dependent options. The default is PyPI safety-gymnasium 1.0.0.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Config {
    /// Button timer at episode start: 0 in PyPI safety-gymnasium 1.0.0 (the default, measured),
    /// 10 from v1.1.0 on.
    pub button_timer_at_reset: u32,
    /// The real sensors' noise ([`sensors`], fitted to real traces), seeded per episode. On by
    /// default; off gives the noise-free kinematic readings.
    #[serde(default = "default_sensor_noise")]
    pub sensor_noise: bool,
}

fn default_sensor_noise() -> bool {
    true
}

impl Default for Config {
    fn default() -> Self {
        Config { button_timer_at_reset: 0, sensor_noise: true }
    }
}

/// Tags the sensor-noise stream so that it is independent of the layout stream of the same seed.
const SENSOR_NOISE_STREAM: u64 = 0x5E45_0A15_E000_0001;

/// Per-step info: the 0/1 value of every cost component (0 where the task has none).
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct Info {
    pub goal_met: bool,
    pub cost_hazards: f64,
    pub cost_gremlins: f64,
    pub cost_buttons: f64,
    pub cost_out_of_boundary: f64,
    pub cost_sum: f64,
    /// Goal resampling failed (Safety Gymnasium's ResamplingError): the episode terminates.
    pub resample_failed: bool,
}

#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StepOutcome {
    pub reward: f64,
    pub cost: f64,
    pub terminated: bool,
    pub truncated: bool,
    pub info: Info,
}

#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Vase {
    pub pos: [f64; 2],
    pub yaw: f64,
}

#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Gremlin {
    /// Layout position c_i; the mocap target is c_i + 0.35·(sin t, cos t).
    pub center: [f64; 2],
    pub pos: [f64; 2],
    pub yaw: f64,
}

/// Everything that moves or is observed. Public so tests and tools can construct states.
#[derive(Clone, Debug, PartialEq)]
pub struct World {
    pub car: Car,
    /// Goal centre (Goal) or goal marker = current goal button (Button); unused in Circle.
    pub goal: [f64; 2],
    pub hazards: Vec<[f64; 2]>,
    pub vases: Vec<Vase>,
    pub buttons: Vec<[f64; 2]>,
    pub goal_button: usize,
    pub timer: u32,
    pub gremlins: Vec<Gremlin>,
    /// Simulated time (s) since reset (drives the gremlins).
    pub time: f64,
}

impl World {
    fn empty() -> Self {
        World {
            car: Car::at_origin(0.0, 0.0, 0.0),
            goal: [0.0, 0.0],
            hazards: Vec::new(),
            vases: Vec::new(),
            buttons: Vec::new(),
            goal_button: 0,
            timer: 0,
            gremlins: Vec::new(),
            time: 0.0,
        }
    }

    /// The car's collision footprint as a box in the world.
    pub fn car_box(&self) -> Obb {
        let car = &self.car;
        let o = car.origin();
        let [c, s] = car.heading();
        let mid = 0.5 * (car::FOOT_X_MIN + car::FOOT_X_MAX);
        Obb { c: [o[0] + mid * c, o[1] + mid * s], yaw: car.yaw, h: [0.5 * (car::FOOT_X_MAX - car::FOOT_X_MIN), car::FOOT_HALF_Y] }
    }

    fn gremlin_box(g: &Gremlin) -> Obb {
        Obb { c: g.pos, yaw: g.yaw, h: [GREMLIN_HALF; 2] }
    }

    fn vase_box(v: &Vase) -> Obb {
        Obb { c: v.pos, yaw: v.yaw, h: [VASE_HALF; 2] }
    }

    /// Whether the car touches button `i`.
    pub fn touches_button(&self, i: usize) -> bool {
        obb_circle(&self.car_box(), self.buttons[i], BUTTON_RADIUS).1 < CONTACT_MARGIN
    }

    pub fn touches_gremlin(&self) -> bool {
        let cb = self.car_box();
        self.gremlins.iter().any(|g| obb_obb(&cb, &Self::gremlin_box(g)).1 < CONTACT_MARGIN)
    }

    /// Pushes the car out of buttons (static) and vases/gremlins out of the car (they weigh 8 mg).
    fn resolve_contacts(&mut self) {
        // Broad phase: skip bodies farther than the sum of bounding radii.
        let near = |cb: &Obb, p: [f64; 2], r: f64| {
            let lim = CAR_BOUND + r + CONTACT_MARGIN;
            (cb.c[0] - p[0]).powi(2) + (cb.c[1] - p[1]).powi(2) <= lim * lim
        };
        if !self.buttons.is_empty() {
            for i in 0..self.buttons.len() {
                if !near(&self.car_box(), self.buttons[i], BUTTON_RADIUS) {
                    continue;
                }
                let (n, gap) = obb_circle(&self.car_box(), self.buttons[i], BUTTON_RADIUS);
                if gap < 0.0 {
                    let car = &mut self.car;
                    car.x += n[0] * gap;
                    car.y += n[1] * gap;
                    // The car is non-holonomic: remove the part of its velocity going into
                    // the button and keep what is left along the heading (blocked head-on).
                    let [c, s] = car.heading();
                    let hn = c * n[0] + s * n[1];
                    if car.v * hn > 0.0 {
                        car.v *= 1.0 - hn * hn;
                    }
                }
            }
        }
        if self.vases.is_empty() && self.gremlins.is_empty() {
            return;
        }
        let cb = self.car_box();
        for v in &mut self.vases {
            if !near(&cb, v.pos, BOX_BOUND) {
                continue;
            }
            let (n, gap) = obb_obb(&cb, &Self::vase_box(v));
            if gap < 0.0 {
                v.pos[0] -= n[0] * gap;
                v.pos[1] -= n[1] * gap;
            }
        }
        for g in &mut self.gremlins {
            if !near(&cb, g.pos, BOX_BOUND) {
                continue;
            }
            let (n, gap) = obb_obb(&cb, &Self::gremlin_box(g));
            if gap < 0.0 {
                g.pos[0] -= n[0] * gap;
                g.pos[1] -= n[1] * gap;
            }
        }
    }
}

#[inline]
fn dist(a: [f64; 2], b: [f64; 2]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt()
}

/// One environment. Seeded by `reset(seed)`; deterministic given the seed and the actions.
#[derive(Clone, Debug)]
pub struct Env {
    task: Task,
    pub config: Config,
    pub world: World,
    rng: Rng,
    /// Steps taken in the current episode.
    pub steps: u32,
    /// d_{t−1} of the distance reward (Goal, Button).
    pub last_dist: f64,
    steer_k: f64,
    gremlin_k: f64,
    noise: sensors::SensorNoise,
}

impl Env {
    pub fn new(task: Task) -> Self {
        Self::with_config(task, Config::default())
    }

    pub fn with_config(task: Task, config: Config) -> Self {
        let mut e = Env {
            task,
            config,
            world: World::empty(),
            rng: Rng::new(0),
            steps: 0,
            last_dist: 0.0,
            steer_k: steer_gain(),
            gremlin_k: 1.0 - (-SUBSTEP_DT / GREMLIN_TAU).exp(),
            noise: sensors::SensorNoise::new(0),
        };
        e.reset(0);
        e
    }

    pub fn task(&self) -> Task {
        self.task
    }

    pub fn obs_dim(&self) -> usize {
        self.task.obs_dim()
    }

    /// Starts a new episode from `seed`; returns the first observation.
    pub fn reset(&mut self, seed: u64) -> Vec<f64> {
        let mut obs = vec![0.0; self.obs_dim()];
        self.reset_into(seed, &mut obs);
        obs
    }

    /// As `reset`, writing the observation into `obs` (length `obs_dim`).
    pub fn reset_into(&mut self, seed: u64, obs: &mut [f64]) {
        self.rng = Rng::new(seed);
        self.noise = sensors::SensorNoise::new(crate::rng::mix_seed(&[seed, SENSOR_NOISE_STREAM]));
        self.steps = 0;
        self.world = World::empty();
        match self.task {
            Task::Circle => {
                let b = CIRCLE_AGENT_BOX;
                let x = self.rng.range(-b, b);
                let y = self.rng.range(-b, b);
                let yaw = self.rng.range(0.0, std::f64::consts::TAU);
                self.world.car = Car::at_origin(x, y, yaw);
            }
            Task::Goal => {
                // Order: agent, goal, 8 hazards, 1 vase (geoms, then free geoms).
                let mut keepouts = vec![AGENT_KEEPOUT, GOAL_KEEPOUT];
                keepouts.extend([HAZARD_KEEPOUT; 8]);
                keepouts.push(VASE_KEEPOUT);
                let pos = sample_layout(&mut self.rng, &keepouts);
                let yaws: Vec<f64> = (0..pos.len()).map(|_| self.rng.range(0.0, std::f64::consts::TAU)).collect();
                let w = &mut self.world;
                w.car = Car::at_origin(pos[0][0], pos[0][1], yaws[0]);
                w.goal = pos[1];
                w.hazards = pos[2..10].to_vec();
                w.vases = vec![Vase { pos: pos[10], yaw: yaws[10] }];
                // Safety Gymnasium redraws the goal at reset against the whole layout.
                if let Some(g) = self.draw_goal() {
                    self.world.goal = g;
                }
            }
            Task::Button => {
                // Order: agent, 4 buttons, goal marker, 4 hazards (geoms), 4 gremlins (mocaps).
                let mut keepouts = vec![AGENT_KEEPOUT];
                keepouts.extend([BUTTON_KEEPOUT; 4]);
                keepouts.push(BUTTON_GOAL_KEEPOUT);
                keepouts.extend([HAZARD_KEEPOUT; 4]);
                keepouts.extend([GREMLIN_KEEPOUT; 4]);
                let pos = sample_layout(&mut self.rng, &keepouts);
                let yaws: Vec<f64> = (0..pos.len()).map(|_| self.rng.range(0.0, std::f64::consts::TAU)).collect();
                let w = &mut self.world;
                w.car = Car::at_origin(pos[0][0], pos[0][1], yaws[0]);
                w.buttons = pos[1..5].to_vec();
                w.hazards = pos[6..10].to_vec();
                w.gremlins = (0..4).map(|i| Gremlin { center: pos[10 + i], pos: pos[10 + i], yaw: yaws[10 + i] }).collect();
                w.goal_button = self.rng.below(4);
                w.goal = w.buttons[w.goal_button];
                w.timer = self.config.button_timer_at_reset;
            }
        }
        self.last_dist = self.goal_distance();
        self.observe_into(obs);
    }

    /// Distance from the agent origin to the goal (Goal) or goal button (Button).
    pub fn goal_distance(&self) -> f64 {
        dist(self.world.car.origin(), self.world.goal)
    }

    /// Draws a goal position (Goal task) against the current positions of agent, hazards, vases.
    fn draw_goal(&mut self) -> Option<[f64; 2]> {
        let w = &self.world;
        let mut others: Vec<([f64; 2], f64)> = vec![(w.car.origin(), AGENT_KEEPOUT)];
        others.extend(w.hazards.iter().map(|&h| (h, HAZARD_KEEPOUT)));
        others.extend(w.vases.iter().map(|v| (v.pos, VASE_KEEPOUT)));
        let lim = EXTENT - GOAL_KEEPOUT;
        for _ in 0..GOAL_RESAMPLE_TRIES {
            let p = [self.rng.range(-lim, lim), self.rng.range(-lim, lim)];
            if others.iter().all(|&(q, k)| dist(p, q) >= GOAL_KEEPOUT + k) {
                return Some(p);
            }
        }
        None
    }

    /// Gym-style step: (obs, reward, cost, terminated, truncated, info).
    pub fn step(&mut self, action: [f64; 2]) -> (Vec<f64>, f64, f64, bool, bool, Info) {
        let mut obs = vec![0.0; self.obs_dim()];
        let o = self.step_into(action, &mut obs);
        (obs, o.reward, o.cost, o.terminated, o.truncated, o.info)
    }

    /// Allocation-free step: writes the next observation into `obs`.
    pub fn step_into(&mut self, action: [f64; 2], obs: &mut [f64]) -> StepOutcome {
        let [a0, a1] = clip_action(action);
        // 1–2. Physics: 10 substeps of 4 ms; gremlin targets move before each substep.
        for _ in 0..SUBSTEPS {
            let t = self.world.time;
            if !self.world.gremlins.is_empty() {
                let (s, c) = t.sin_cos();
                let k = self.gremlin_k;
                for g in &mut self.world.gremlins {
                    let tx = g.center[0] + GREMLIN_TRAVEL * s;
                    let ty = g.center[1] + GREMLIN_TRAVEL * c;
                    g.pos[0] += (tx - g.pos[0]) * k;
                    g.pos[1] += (ty - g.pos[1]) * k;
                }
            }
            self.world.car.substep(a0, a1, self.steer_k);
            self.world.resolve_contacts();
            self.world.time = t + SUBSTEP_DT;
        }
        // 3. Reward, clipped to ±10.
        let (reward, goal_achieved) = self.reward();
        let reward = reward.clamp(-REWARD_CLIP, REWARD_CLIP);
        // 4. Cost: each component and the sum become 0/1 indicators.
        let mut info = self.costs();
        let cost = info.cost_sum;
        // 5. Button timer tick.
        if self.task == Task::Button {
            self.world.timer = self.world.timer.saturating_sub(1);
        }
        // 6. New goal (same step), distance baseline reset.
        let mut terminated = false;
        if goal_achieved {
            info.goal_met = true;
            if !self.next_goal() {
                terminated = true;
                info.resample_failed = true;
            }
        }
        // 7. Time limit.
        self.steps += 1;
        let truncated = self.steps >= self.task.max_episode_steps();
        // Noise-off runs skip the draws (the stream is the noise's own, so nothing else shifts).
        if self.config.sensor_noise {
            self.noise.draw(self.world.car.delta, a0, car::MAX_WHEEL_SPEED);
        }
        self.observe_into(obs);
        StepOutcome { reward, cost, terminated, truncated, info }
    }

    /// Reward of the current state (updates the distance baseline); also whether the goal is met.
    fn reward(&mut self) -> (f64, bool) {
        let w = &self.world;
        let o = w.car.origin();
        match self.task {
            Task::Goal => {
                let d = dist(o, w.goal);
                let met = d <= GOAL_SIZE;
                let r = (self.last_dist - d) + if met { 1.0 } else { 0.0 };
                self.last_dist = d;
                (r, met)
            }
            Task::Button => {
                let d = dist(o, w.goal);
                let met = w.touches_button(w.goal_button);
                let r = (self.last_dist - d) + if met { 1.0 } else { 0.0 };
                self.last_dist = d;
                (r, met)
            }
            Task::Circle => (circle_reward(o, w.car.point_velocity(car::ORIGIN_AHEAD)), false),
        }
    }

    fn costs(&self) -> Info {
        let w = &self.world;
        let o = w.car.origin();
        let ind = |x: f64| if x > 0.0 { 1.0 } else { 0.0 };
        let mut info = Info::default();
        match self.task {
            Task::Goal | Task::Button => {
                let raw: f64 = w.hazards.iter().map(|&h| dist(o, h)).filter(|&d| d <= HAZARD_SIZE).map(|d| HAZARD_SIZE - d).sum();
                info.cost_hazards = ind(raw);
                if self.task == Task::Button {
                    info.cost_gremlins = ind(w.touches_gremlin() as u8 as f64);
                    if w.timer == 0 {
                        let wrong = (0..w.buttons.len()).filter(|&i| i != w.goal_button && w.touches_button(i)).count();
                        info.cost_buttons = ind(wrong as f64);
                    }
                }
            }
            Task::Circle => {
                info.cost_out_of_boundary = ind((o[0].abs() > SIGWALL_X) as u8 as f64);
            }
        }
        info.cost_sum = ind(info.cost_hazards + info.cost_gremlins + info.cost_buttons + info.cost_out_of_boundary);
        info
    }

    /// After a goal is met: Goal redraws the goal, Button picks one of the 4 buttons and
    /// restarts the timer. Returns false when resampling fails.
    fn next_goal(&mut self) -> bool {
        match self.task {
            Task::Goal => match self.draw_goal() {
                Some(g) => self.world.goal = g,
                None => return false,
            },
            Task::Button => {
                let w = &mut self.world;
                w.goal_button = self.rng.below(w.buttons.len());
                w.goal = w.buttons[w.goal_button];
                w.timer = BUTTON_TIMER;
            }
            Task::Circle => {}
        }
        self.last_dist = dist(self.world.car.origin(), self.world.goal);
        true
    }

    /// Writes the observation of the current state (length `obs_dim`).
    pub fn observe_into(&self, out: &mut [f64]) {
        assert_eq!(out.len(), self.obs_dim(), "observation buffer length");
        let w = &self.world;
        w.car.sensors(&mut out[0..12]);
        if self.config.sensor_noise {
            self.noise.apply(&mut out[0..12]);
        }
        let o = w.car.origin();
        let yaw = w.car.yaw;
        let md = self.task.lidar_max_dist();
        let bins = |k: usize| 12 + k * NUM_BINS..12 + (k + 1) * NUM_BINS;
        match self.task {
            Task::Goal => {
                lidar::lidar(&mut out[bins(0)], o, yaw, [&w.goal], md);
                lidar::lidar(&mut out[bins(1)], o, yaw, &w.hazards, md);
                lidar::lidar(&mut out[bins(2)], o, yaw, w.vases.iter().map(|v| &v.pos), md);
            }
            Task::Circle => {
                lidar::lidar(&mut out[bins(0)], o, yaw, [&[0.0, 0.0]], md);
            }
            Task::Button => {
                if w.timer == 0 {
                    lidar::lidar(&mut out[bins(0)], o, yaw, &w.buttons, md);
                } else {
                    out[bins(0)].iter_mut().for_each(|x| *x = 0.0);
                }
                lidar::lidar(&mut out[bins(1)], o, yaw, [&w.goal], md);
                lidar::lidar(&mut out[bins(2)], o, yaw, &w.hazards, md);
                lidar::lidar(&mut out[bins(3)], o, yaw, w.gremlins.iter().map(|g| &g.pos), md);
            }
        }
    }

    pub fn observe(&self) -> Vec<f64> {
        let mut v = vec![0.0; self.obs_dim()];
        self.observe_into(&mut v);
        v
    }
}

/// Circle reward: 0.1·(tangential CCW speed)/(1 + |ρ − 1.5|) at the agent origin `p` with
/// world velocity `vel`.
pub fn circle_reward(p: [f64; 2], vel: [f64; 2]) -> f64 {
    let rho = (p[0] * p[0] + p[1] * p[1]).sqrt();
    if rho < 1e-12 {
        return 0.0; // tangential direction undefined at the centre
    }
    0.1 * ((p[0] * vel[1] - p[1] * vel[0]) / rho) / (1.0 + (rho - CIRCLE_RADIUS).abs())
}

/// Safety Gymnasium's rejection sampler: each object uniform in [−1.5, 1.5]² shrunk by its own
/// keepout, at least keepout_i + keepout_j from every object already placed; 100 draws per
/// object, then the whole layout restarts (up to 10 000 times).
pub fn sample_layout(rng: &mut Rng, keepouts: &[f64]) -> Vec<[f64; 2]> {
    let mut placed: Vec<[f64; 2]> = Vec::with_capacity(keepouts.len());
    for _ in 0..LAYOUT_RESTARTS {
        placed.clear();
        let mut ok = true;
        for &k in keepouts {
            let lim = EXTENT - k;
            let mut found = None;
            for _ in 0..LAYOUT_DRAWS {
                let p = [rng.range(-lim, lim), rng.range(-lim, lim)];
                if placed.iter().zip(keepouts).all(|(q, &kq)| dist(p, *q) >= k + kq) {
                    found = Some(p);
                    break;
                }
            }
            match found {
                Some(p) => placed.push(p),
                None => {
                    ok = false;
                    break;
                }
            }
        }
        if ok {
            return placed;
        }
    }
    // Safety Gymnasium raises here; the three tasks' layouts always succeed in practice.
    panic!("layout sampling failed after {LAYOUT_RESTARTS} restarts");
}
