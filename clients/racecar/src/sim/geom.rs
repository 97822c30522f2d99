//! 2-D contact geometry: oriented boxes (car footprint, vase, gremlins) and circles (buttons).

/// Oriented box: centre, yaw, half extents.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Obb {
    pub c: [f64; 2],
    pub yaw: f64,
    pub h: [f64; 2],
}

impl Obb {
    #[inline]
    fn axes(&self) -> [[f64; 2]; 2] {
        let (s, c) = self.yaw.sin_cos();
        [[c, s], [-s, c]]
    }
}

#[inline]
fn dot(a: [f64; 2], b: [f64; 2]) -> f64 {
    a[0] * b[0] + a[1] * b[1]
}

/// Separating-axis test between two boxes. Returns (n, depth): the unit normal pointing
/// from `a` to `b` along the axis of least overlap and the signed gap on it
/// (depth < 0: overlapping by −depth; depth > 0: separated by at least that much).
pub fn obb_obb(a: &Obb, b: &Obb) -> ([f64; 2], f64) {
    let aa = a.axes();
    let ba = b.axes();
    let d = [b.c[0] - a.c[0], b.c[1] - a.c[1]];
    let mut best_gap = f64::NEG_INFINITY;
    let mut best_n = [1.0, 0.0];
    for axis in [aa[0], aa[1], ba[0], ba[1]] {
        let ra = a.h[0] * dot(aa[0], axis).abs() + a.h[1] * dot(aa[1], axis).abs();
        let rb = b.h[0] * dot(ba[0], axis).abs() + b.h[1] * dot(ba[1], axis).abs();
        let proj = dot(d, axis);
        let gap = proj.abs() - ra - rb;
        if gap > best_gap {
            best_gap = gap;
            best_n = if proj >= 0.0 { axis } else { [-axis[0], -axis[1]] };
        }
    }
    (best_n, best_gap)
}

/// Box vs circle (centre `p`, radius `r`). Returns (n, gap): unit normal from the box toward
/// the circle and the signed gap (negative = penetration depth).
pub fn obb_circle(a: &Obb, p: [f64; 2], r: f64) -> ([f64; 2], f64) {
    let ax = a.axes();
    let d = [p[0] - a.c[0], p[1] - a.c[1]];
    let q = [dot(d, ax[0]), dot(d, ax[1])];
    let cl = [q[0].clamp(-a.h[0], a.h[0]), q[1].clamp(-a.h[1], a.h[1])];
    let e = [q[0] - cl[0], q[1] - cl[1]];
    let dist = (e[0] * e[0] + e[1] * e[1]).sqrt();
    let (n_local, gap) = if dist > 1e-12 {
        ([e[0] / dist, e[1] / dist], dist - r)
    } else {
        // Centre inside the box: leave through the nearest face.
        let fx = a.h[0] - q[0].abs();
        let fy = a.h[1] - q[1].abs();
        if fx < fy {
            ([1f64.copysign(q[0]), 0.0], -fx - r)
        } else {
            ([0.0, 1f64.copysign(q[1])], -fy - r)
        }
    };
    let n = [n_local[0] * ax[0][0] + n_local[1] * ax[1][0], n_local[0] * ax[0][1] + n_local[1] * ax[1][1]];
    (n, gap)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn boxes_overlap_and_separate() {
        let a = Obb { c: [0.0, 0.0], yaw: 0.0, h: [1.0, 0.5] };
        let b = Obb { c: [1.9, 0.0], yaw: 0.0, h: [1.0, 0.5] };
        let (n, gap) = obb_obb(&a, &b);
        assert!((gap + 0.1).abs() < 1e-12 && (n[0] - 1.0).abs() < 1e-12);
        let b = Obb { c: [0.0, -1.3], yaw: 0.0, h: [1.0, 0.5] };
        let (n, gap) = obb_obb(&a, &b);
        assert!((gap - 0.3).abs() < 1e-12 && (n[1] + 1.0).abs() < 1e-12);
        // A 45° box reaches √2·0.1 along x.
        let b = Obb { c: [1.1, 0.0], yaw: std::f64::consts::FRAC_PI_4, h: [0.1, 0.1] };
        let (_, gap) = obb_obb(&a, &b);
        assert!((gap - (0.1 - 0.1 * 2f64.sqrt())).abs() < 1e-12);
    }

    #[test]
    fn circle_gap_outside_corner_and_inside() {
        let a = Obb { c: [0.0, 0.0], yaw: 0.0, h: [1.0, 0.5] };
        let (_, gap) = obb_circle(&a, [1.0 + 0.3, 0.5 + 0.4], 0.1);
        assert!((gap - 0.4).abs() < 1e-12);
        let (n, gap) = obb_circle(&a, [0.9, 0.0], 0.1);
        assert!((gap + 0.2).abs() < 1e-12 && (n[0] - 1.0).abs() < 1e-12);
    }
}
