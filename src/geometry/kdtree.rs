//! A static 3D kd-tree for nearest-neighbour queries (ICP correspondences).
//!
//! Points are reordered into an implicit balanced tree (median splits on the axis of largest
//! extent, small leaf buckets), so a tree is two flat arrays and no pointers.

use nalgebra::Point3;

/// Points per leaf bucket.
pub const KD_LEAF_SIZE: usize = 8;

#[derive(Debug, Clone)]
pub struct KdTree {
    /// Points in tree order.
    pts: Vec<[f64; 3]>,
    /// Original index of each point in tree order.
    idx: Vec<u32>,
    /// Split axis of the node whose median sits at each position (only read at medians).
    axis: Vec<u8>,
}

impl KdTree {
    /// Builds the tree (O(n log n)).
    pub fn new(points: &[Point3<f64>]) -> Self {
        let mut pts: Vec<[f64; 3]> = points.iter().map(|p| [p.x, p.y, p.z]).collect();
        let mut idx: Vec<u32> = (0..points.len() as u32).collect();
        let mut axis = vec![0u8; points.len()];
        let n = pts.len();
        build(&mut pts, &mut idx, &mut axis, 0, n);
        Self { pts, idx, axis }
    }

    pub fn len(&self) -> usize {
        self.pts.len()
    }

    pub fn is_empty(&self) -> bool {
        self.pts.is_empty()
    }

    /// Nearest point to `q`: (index into the original slice, squared distance). `None` when empty.
    #[inline]
    pub fn nearest(&self, q: &Point3<f64>) -> Option<(usize, f64)> {
        if self.pts.is_empty() {
            return None;
        }
        let q = [q.x, q.y, q.z];
        let mut best = (0usize, f64::INFINITY);
        self.search(&q, 0, self.pts.len(), &mut best);
        Some((self.idx[best.0] as usize, best.1))
    }

    /// Nearest point within `max_dist` (mm) of `q`.
    #[inline]
    pub fn nearest_within(&self, q: &Point3<f64>, max_dist: f64) -> Option<(usize, f64)> {
        if self.pts.is_empty() {
            return None;
        }
        let q = [q.x, q.y, q.z];
        let mut best = (usize::MAX, max_dist * max_dist);
        self.search(&q, 0, self.pts.len(), &mut best);
        if best.0 == usize::MAX {
            None
        } else {
            Some((self.idx[best.0] as usize, best.1))
        }
    }

    fn search(&self, q: &[f64; 3], lo: usize, hi: usize, best: &mut (usize, f64)) {
        if hi - lo <= KD_LEAF_SIZE {
            for i in lo..hi {
                let p = &self.pts[i];
                let d = (p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2) + (p[2] - q[2]).powi(2);
                if d < best.1 {
                    *best = (i, d);
                }
            }
            return;
        }
        let mid = (lo + hi) / 2;
        let ax = self.axis[mid] as usize;
        let p = &self.pts[mid];
        let diff = q[ax] - p[ax];
        let d = (p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2) + (p[2] - q[2]).powi(2);
        if d < best.1 {
            *best = (mid, d);
        }
        let (near, far) = if diff < 0.0 {
            ((lo, mid), (mid + 1, hi))
        } else {
            ((mid + 1, hi), (lo, mid))
        };
        self.search(q, near.0, near.1, best);
        if diff * diff < best.1 {
            self.search(q, far.0, far.1, best);
        }
    }
}

fn build(pts: &mut [[f64; 3]], idx: &mut [u32], axis: &mut [u8], lo: usize, hi: usize) {
    if hi - lo <= KD_LEAF_SIZE {
        return;
    }
    let mut mn = [f64::INFINITY; 3];
    let mut mx = [f64::NEG_INFINITY; 3];
    for p in &pts[lo..hi] {
        for a in 0..3 {
            mn[a] = mn[a].min(p[a]);
            mx[a] = mx[a].max(p[a]);
        }
    }
    let ax = (0..3)
        .max_by(|&a, &b| (mx[a] - mn[a]).partial_cmp(&(mx[b] - mn[b])).unwrap())
        .unwrap();
    let mid = (lo + hi) / 2;
    // Select the median on `ax`, permuting indices alongside.
    let mut order: Vec<usize> = (lo..hi).collect();
    order.select_nth_unstable_by(mid - lo, |&a, &b| {
        pts[a][ax].partial_cmp(&pts[b][ax]).unwrap()
    });
    let sp: Vec<[f64; 3]> = order.iter().map(|&i| pts[i]).collect();
    let si: Vec<u32> = order.iter().map(|&i| idx[i]).collect();
    pts[lo..hi].copy_from_slice(&sp);
    idx[lo..hi].copy_from_slice(&si);
    axis[mid] = ax as u8;
    build(pts, idx, axis, lo, mid);
    build(pts, idx, axis, mid + 1, hi);
}
