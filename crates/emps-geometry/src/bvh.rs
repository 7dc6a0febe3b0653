//! Bounding-volume hierarchy over a mesh's triangles, with the far-field data of the fast
//! generalised winding number (Barill et al. 2018, first-order dipole expansion).
//!
//! Generalised winding number of a point q (Jacobson et al. 2013):
//!
//! ```text
//! w(q) = 1/(4 pi) * sum_t Omega_t(q)
//! Omega_t(q) = 2 atan2( a . (b x c),  |a||b||c| + (a.b)|c| + (a.c)|b| + (b.c)|a| )   (a, b, c = corners - q)
//! ```
//!
//! A cluster of triangles far from q (distance > beta * cluster radius) is replaced by the first
//! two terms of its Taylor expansion about `p`, the area-weighted centre of the cluster
//! (r = p - q, N = sum of area vectors a_t n_t, M = sum a_t n_t (c_t - p)^T with c_t the centroids):
//!
//! ```text
//! Omega ~= N . r / |r|^3  +  tr(M) / |r|^3 - 3 r^T M r / |r|^5
//! ```
//!
//! (M is exact for flat triangles: the first moment of a triangle is its area times its centroid.)

use glam::{DMat3, DVec3};

use crate::mesh::{Aabb, Mesh};

const LEAF_SIZE: usize = 8;

#[derive(Clone, Debug)]
struct Node {
    bounds: Aabb,
    /// Leaf: first triangle in `order`; inner: index of the left child (right = left + 1).
    start: u32,
    /// Leaf: triangle count; inner: 0.
    count: u32,
    /// Area-weighted centre of the node's triangles.
    centre: DVec3,
    /// Largest distance from `centre` to a corner of the node's triangles.
    radius: f64,
    /// Sum of the triangles' area vectors (half the cross product).
    area_vector: DVec3,
    /// Sum of the triangles' areas.
    area: f64,
    /// Sum of area vector times centroid offset from `centre`, transposed: `a_t n_t (c_t - p)^T`.
    moment: DMat3,
}

/// The tree. Triangle indices refer to the mesh it was built from.
#[derive(Clone, Debug)]
pub struct Bvh {
    nodes: Vec<Node>,
    order: Vec<u32>,
}

impl Bvh {
    /// Builds the tree by median splits along the longest axis of the triangle centroids.
    pub fn new(mesh: &Mesh) -> Bvh {
        let n = mesh.triangles.len();
        let centroids: Vec<DVec3> = (0..n)
            .map(|t| {
                let c = mesh.corners(t);
                (c[0] + c[1] + c[2]) / 3.0
            })
            .collect();
        let mut order: Vec<u32> = (0..n as u32).collect();
        let mut nodes = Vec::with_capacity(2 * n / LEAF_SIZE + 2);
        nodes.push(Node {
            bounds: Aabb::EMPTY,
            start: 0,
            count: 0,
            centre: DVec3::ZERO,
            radius: 0.0,
            area_vector: DVec3::ZERO,
            area: 0.0,
            moment: DMat3::ZERO,
        });
        // Explicit stack of (node, range) to build.
        let mut stack = vec![(0usize, 0usize, n)];
        while let Some((node, lo, hi)) = stack.pop() {
            let cb = Aabb::of_points(order[lo..hi].iter().map(|&t| &centroids[t as usize]));
            if hi - lo <= LEAF_SIZE {
                nodes[node].start = lo as u32;
                nodes[node].count = (hi - lo) as u32;
                continue;
            }
            let ext = cb.max - cb.min;
            let axis = if ext.x >= ext.y && ext.x >= ext.z {
                0
            } else if ext.y >= ext.z {
                1
            } else {
                2
            };
            let mid = (lo + hi) / 2;
            order[lo..hi].select_nth_unstable_by(mid - lo, |&a, &b| {
                let (ca, cb) = (centroids[a as usize][axis], centroids[b as usize][axis]);
                ca.total_cmp(&cb).then(a.cmp(&b))
            });
            let left = nodes.len();
            let blank = nodes[0].clone();
            nodes.push(blank.clone());
            nodes.push(blank);
            nodes[node].start = left as u32;
            nodes[node].count = 0;
            stack.push((left, lo, mid));
            stack.push((left + 1, mid, hi));
        }
        let mut bvh = Bvh { nodes, order };
        bvh.fill(mesh, 0);
        bvh
    }

    /// Computes bounds and far-field data bottom-up.
    fn fill(&mut self, mesh: &Mesh, node: usize) {
        let (start, count) = (self.nodes[node].start as usize, self.nodes[node].count as usize);
        let tris: Vec<u32> = if count > 0 {
            self.order[start..start + count].to_vec()
        } else {
            self.fill(mesh, start);
            self.fill(mesh, start + 1);
            Vec::new()
        };
        let (bounds, area_vector, weighted, area) = if count > 0 {
            let mut b = Aabb::EMPTY;
            let (mut av, mut wc, mut area) = (DVec3::ZERO, DVec3::ZERO, 0.0);
            for &t in &tris {
                let c = mesh.corners(t as usize);
                for p in c {
                    b.grow(p);
                }
                let a = 0.5 * (c[1] - c[0]).cross(c[2] - c[0]);
                av += a;
                let al = a.length();
                wc += al * (c[0] + c[1] + c[2]) / 3.0;
                area += al;
            }
            (b, av, wc, area)
        } else {
            let (l, r) = (&self.nodes[start], &self.nodes[start + 1]);
            (l.bounds.union(&r.bounds), l.area_vector + r.area_vector, l.centre * l.area + r.centre * r.area, l.area + r.area)
        };
        let centre = if area > 0.0 { weighted / area } else { 0.5 * (bounds.min + bounds.max) };
        let outer = |a: DVec3, d: DVec3| DMat3::from_cols(a * d.x, a * d.y, a * d.z);
        let moment = if count > 0 {
            tris.iter()
                .map(|&t| {
                    let c = mesh.corners(t as usize);
                    outer(0.5 * (c[1] - c[0]).cross(c[2] - c[0]), (c[0] + c[1] + c[2]) / 3.0 - centre)
                })
                .fold(DMat3::ZERO, |x, y| x + y)
        } else {
            let (l, r) = (&self.nodes[start], &self.nodes[start + 1]);
            l.moment + outer(l.area_vector, l.centre - centre) + r.moment + outer(r.area_vector, r.centre - centre)
        };
        // The radius bounds every corner: the box corner farthest from the centre.
        let far = (bounds.max - centre).abs().max((centre - bounds.min).abs());
        let n = &mut self.nodes[node];
        n.bounds = bounds;
        n.area_vector = area_vector;
        n.area = area;
        n.moment = moment;
        n.centre = centre;
        n.radius = far.length();
    }

    /// Generalised winding number of `q` (about 1 inside a closed outward mesh, 0 outside).
    /// `beta` is the far-field acceptance ratio (2 is the usual choice; larger is more exact).
    pub fn winding_number(&self, mesh: &Mesh, q: DVec3, beta: f64) -> f64 {
        if self.order.is_empty() {
            return 0.0;
        }
        let mut total = 0.0;
        let mut stack = [0u32; 64];
        let mut top = 1usize;
        stack[0] = 0;
        while top > 0 {
            top -= 1;
            let node = &self.nodes[stack[top] as usize];
            let r = node.centre - q;
            let dist2 = r.length_squared();
            if dist2 > beta * beta * node.radius * node.radius {
                let inv3 = 1.0 / (dist2 * dist2.sqrt());
                let m = &node.moment;
                let trace = m.x_axis.x + m.y_axis.y + m.z_axis.z;
                total += node.area_vector.dot(r) * inv3 + (trace - 3.0 * r.dot(*m * r) / dist2) * inv3;
                continue;
            }
            if node.count > 0 {
                for &t in &self.order[node.start as usize..(node.start + node.count) as usize] {
                    total += solid_angle(mesh.corners(t as usize), q);
                }
            } else {
                stack[top] = node.start;
                stack[top + 1] = node.start + 1;
                top += 2;
            }
        }
        total / (4.0 * std::f64::consts::PI)
    }
}

/// Signed solid angle of triangle `t` seen from `q` (Van Oosterom and Strackee 1983).
#[inline]
pub fn solid_angle(t: [DVec3; 3], q: DVec3) -> f64 {
    let (a, b, c) = (t[0] - q, t[1] - q, t[2] - q);
    let (la, lb, lc) = (a.length(), b.length(), c.length());
    let num = a.dot(b.cross(c));
    let den = la * lb * lc + a.dot(b) * lc + a.dot(c) * lb + b.dot(c) * la;
    2.0 * num.atan2(den)
}

/// Exact generalised winding number by summing over every triangle (the oracle for tests).
pub fn winding_number_brute_force(mesh: &Mesh, q: DVec3) -> f64 {
    (0..mesh.triangles.len()).map(|t| solid_angle(mesh.corners(t), q)).sum::<f64>() / (4.0 * std::f64::consts::PI)
}
