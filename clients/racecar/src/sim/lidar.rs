//! Pseudo lidar of Safety Gymnasium (doc §1.4): 16 bins CCW from the car's forward axis,
//! linear falloff s = max(0, max_dist − dist)/max_dist, aliasing into both neighbours,
//! objects are points, no occlusion, maximum over objects.

use std::f64::consts::TAU;

pub const NUM_BINS: usize = 16;
pub const BIN_SIZE: f64 = TAU / NUM_BINS as f64;

/// Adds one object at world xy `p` to `bins`, seen from the agent origin `o` with heading `yaw`.
#[inline]
pub fn add_point(bins: &mut [f64], o: [f64; 2], yaw: f64, p: [f64; 2], max_dist: f64) {
    let (s, c) = yaw.sin_cos();
    let dx = p[0] - o[0];
    let dy = p[1] - o[1];
    // Rᵀ·(p − o): into the car frame.
    let ex = c * dx + s * dy;
    let ey = -s * dx + c * dy;
    let dist = (ex * ex + ey * ey).sqrt();
    let sensor = (max_dist - dist).max(0.0) / max_dist;
    if sensor <= 0.0 {
        return;
    }
    let theta = ey.atan2(ex).rem_euclid(TAU);
    let fb = theta / BIN_SIZE;
    // `% NUM_BINS`: θ can round to exactly 2π.
    let b = (fb.floor() as usize) % NUM_BINS;
    let alias = (fb - fb.floor()).clamp(0.0, 1.0);
    let plus = (b + 1) % NUM_BINS;
    let minus = (b + NUM_BINS - 1) % NUM_BINS;
    bins[b] = bins[b].max(sensor);
    bins[plus] = bins[plus].max(alias * sensor);
    bins[minus] = bins[minus].max((1.0 - alias) * sensor);
}

/// Fills `bins` (zeroed first) from a list of points.
pub fn lidar<'a, I>(bins: &mut [f64], o: [f64; 2], yaw: f64, points: I, max_dist: f64)
where
    I: IntoIterator<Item = &'a [f64; 2]>,
{
    bins.iter_mut().for_each(|b| *b = 0.0);
    for p in points {
        add_point(bins, o, yaw, *p, max_dist);
    }
}
