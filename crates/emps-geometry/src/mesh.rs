//! Indexed triangle meshes and the repair of CAD exports: welding, degenerate and duplicate
//! triangles, topology (open and non-manifold edges, bodies) and consistent outward orientation.

use std::collections::HashMap;

use glam::DVec3;

use crate::bvh::Bvh;
use crate::stl::Triangle;

/// An indexed triangle mesh. Triangles list corner indices counter-clockwise seen from outside
/// once [`repair`] has run.
#[derive(Clone, Debug, Default)]
pub struct Mesh {
    pub vertices: Vec<DVec3>,
    pub triangles: Vec<[u32; 3]>,
}

/// Axis-aligned box.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
pub struct Aabb {
    pub min: DVec3,
    pub max: DVec3,
}

impl Aabb {
    pub const EMPTY: Aabb = Aabb { min: DVec3::splat(f64::INFINITY), max: DVec3::splat(f64::NEG_INFINITY) };

    pub fn of_points<'a>(points: impl IntoIterator<Item = &'a DVec3>) -> Aabb {
        let mut b = Aabb::EMPTY;
        for p in points {
            b.grow(*p);
        }
        b
    }

    pub fn grow(&mut self, p: DVec3) {
        self.min = self.min.min(p);
        self.max = self.max.max(p);
    }

    pub fn union(&self, o: &Aabb) -> Aabb {
        Aabb { min: self.min.min(o.min), max: self.max.max(o.max) }
    }

    pub fn diagonal(&self) -> f64 {
        (self.max - self.min).length()
    }

    pub fn contains_box(&self, o: &Aabb) -> bool {
        self.min.cmple(o.min).all() && self.max.cmpge(o.max).all()
    }
}

impl Mesh {
    /// Corner positions of triangle `t`.
    #[inline]
    pub fn corners(&self, t: usize) -> Triangle {
        let [a, b, c] = self.triangles[t];
        [self.vertices[a as usize], self.vertices[b as usize], self.vertices[c as usize]]
    }

    pub fn bounds(&self) -> Aabb {
        Aabb::of_points(&self.vertices)
    }

    /// The triangles as corner positions (for writing STL).
    pub fn triangle_soup(&self) -> Vec<Triangle> {
        (0..self.triangles.len()).map(|t| self.corners(t)).collect()
    }

    /// Applies `f` to every vertex. A transform with negative determinant (a mirror) reverses the
    /// corner order so that orientation is kept.
    pub fn transform(&mut self, f: impl Fn(DVec3) -> DVec3, mirrors: bool) {
        for v in &mut self.vertices {
            *v = f(*v);
        }
        if mirrors {
            for t in &mut self.triangles {
                t.swap(1, 2);
            }
        }
    }
}

impl Mesh {
    /// A lighter copy for display: vertices clustered on a grid of edge `cell` (each cluster
    /// becomes the mean of its vertices, in vertex order), triangles that collapse dropped, and
    /// repeated ones kept once. Orientation is kept; the shape moves by less than a cell.
    pub fn clustered(&self, cell: f64) -> Mesh {
        use std::collections::HashMap;
        let mut index: HashMap<[i64; 3], u32> = HashMap::new();
        let mut sums: Vec<(DVec3, f64)> = Vec::new();
        let map: Vec<u32> = self
            .vertices
            .iter()
            .map(|v| {
                let c = (*v / cell).floor();
                let key = [c.x as i64, c.y as i64, c.z as i64];
                let k = *index.entry(key).or_insert_with(|| {
                    sums.push((DVec3::ZERO, 0.0));
                    (sums.len() - 1) as u32
                });
                sums[k as usize].0 += *v;
                sums[k as usize].1 += 1.0;
                k
            })
            .collect();
        let vertices = sums.iter().map(|(s, n)| *s / *n).collect();
        let mut seen = std::collections::HashSet::new();
        let mut triangles = Vec::new();
        for t in &self.triangles {
            let [a, b, c] = t.map(|k| map[k as usize]);
            if a == b || b == c || a == c {
                continue;
            }
            let mut key = [a, b, c];
            key.sort_unstable();
            if seen.insert(key) {
                triangles.push([a, b, c]);
            }
        }
        Mesh { vertices, triangles }
    }
}

/// Options of [`repair`].
#[derive(Clone, Copy, Debug)]
pub struct RepairOptions {
    /// Corners closer than this fraction of the bounding-box diagonal are welded into one vertex.
    pub weld_tolerance: f64,
}

impl Default for RepairOptions {
    fn default() -> Self {
        RepairOptions { weld_tolerance: 1e-6 }
    }
}

/// What [`repair`] found and did.
#[derive(Clone, Debug, Default, serde::Serialize)]
pub struct MeshReport {
    /// Triangles in the input.
    pub input_triangles: usize,
    /// Triangles kept.
    pub triangles: usize,
    pub vertices: usize,
    /// Absolute weld distance used (file units after transforms).
    pub weld_distance: f64,
    /// Triangles with two corners welded together (removed).
    pub degenerate_triangles: usize,
    /// Triangles of zero area with three distinct corners (kept: they add nothing to any inside test).
    pub zero_area_triangles: usize,
    /// Repeated triangles removed (a same-orientation copy, or both of an opposite pair).
    pub duplicate_triangles: usize,
    /// Pieces connected through edges shared by exactly two triangles.
    pub bodies: usize,
    /// Edges used by one triangle only.
    pub open_edges: usize,
    /// Edges used by more than two triangles.
    pub non_manifold_edges: usize,
    /// Triangles whose corner order was reversed to make their body consistent.
    pub flipped_triangles: usize,
    /// Bodies turned over as a whole to face outward (or inward, for cavities).
    pub flipped_bodies: usize,
    /// Closed bodies found nested inside an odd number of others: oriented inward, as cavities.
    pub cavities: usize,
    /// Bodies that cannot be oriented consistently (a Moebius-like piece).
    pub non_orientable_bodies: usize,
    /// Every edge shared by exactly two triangles with opposite directions.
    pub watertight: bool,
}

/// Welds `soup` into an indexed mesh, removes degenerate and duplicate triangles, and orients each
/// body consistently and outward (closed bodies nested in an odd number of others inward).
pub fn repair(soup: &[Triangle], options: RepairOptions) -> (Mesh, MeshReport) {
    let bounds = Aabb::of_points(soup.iter().flatten());
    let weld_distance = if soup.is_empty() { 0.0 } else { options.weld_tolerance.max(0.0) * bounds.diagonal() };
    let mut report = MeshReport { input_triangles: soup.len(), weld_distance, ..Default::default() };

    let (vertices, corner_ids) = weld(soup, weld_distance);
    let mut triangles = Vec::with_capacity(soup.len());
    for ids in corner_ids.chunks_exact(3) {
        let ids = [ids[0], ids[1], ids[2]];
        if ids[0] == ids[1] || ids[1] == ids[2] || ids[0] == ids[2] {
            report.degenerate_triangles += 1;
            continue;
        }
        triangles.push(ids);
    }
    let triangles = remove_duplicates(triangles, &mut report);
    let mut mesh = Mesh { vertices, triangles };
    report.zero_area_triangles = (0..mesh.triangles.len())
        .filter(|&t| {
            let [a, b, c] = mesh.corners(t);
            (b - a).cross(c - a).length_squared() == 0.0
        })
        .count();
    orient(&mut mesh, &mut report);
    report.triangles = mesh.triangles.len();
    report.vertices = mesh.vertices.len();
    (mesh, report)
}

/// Grid-hash welding: each corner joins the lowest-numbered earlier vertex within `distance`,
/// else starts a new one. Sequential, so the result does not depend on threads.
///
/// Corners with the same bits always end on the same vertex (the first of them either joins a
/// vertex, which stays the lowest within reach of the later ones since new vertices only get
/// higher numbers, or becomes one, at distance 0 of the later ones), so the exact duplicates
/// (in an STL every corner appears about six times) are merged first by their bits, and only the
/// distinct points, in the order they first appear, go through the grid: the same vertices as
/// welding every corner, at a sixth of the cost.
fn weld(soup: &[Triangle], distance: f64) -> (Vec<DVec3>, Vec<u32>) {
    use rustc_hash::FxHashMap;
    let mut points: Vec<DVec3> = Vec::with_capacity(soup.len() / 2 + 3);
    let mut ids: Vec<u32> = Vec::with_capacity(soup.len() * 3);
    let mut exact: FxHashMap<[u64; 3], u32> = FxHashMap::default();
    exact.reserve(soup.len() / 2 + 3);
    for p in soup.iter().flatten() {
        let key = [p.x.to_bits(), p.y.to_bits(), p.z.to_bits()];
        let id = *exact.entry(key).or_insert_with(|| {
            points.push(*p);
            (points.len() - 1) as u32
        });
        ids.push(id);
    }
    drop(exact);
    if distance <= 0.0 {
        return (points, ids);
    }
    // Cells of edge 2 d: a ball of radius d around a point reaches its own cell and, along each
    // axis, the neighbour on the side of the cell's half it lies in (both near the middle).
    let inv = 0.5 / distance;
    let d2 = distance * distance;
    let mut head: FxHashMap<[i64; 3], u32> = FxHashMap::default();
    let mut next: Vec<u32> = Vec::with_capacity(points.len());
    let mut vertices: Vec<DVec3> = Vec::with_capacity(points.len());
    let mut map: Vec<u32> = Vec::with_capacity(points.len());
    const NONE: u32 = u32::MAX;
    for p in &points {
        let s = *p * inv;
        let c = [s.x.floor() as i64, s.y.floor() as i64, s.z.floor() as i64];
        let side = |v: f64, c: i64| -> (i64, i64) {
            let f = v - c as f64;
            if f < 0.5 - 1e-9 {
                (-1, 0)
            } else if f > 0.5 + 1e-9 {
                (0, 1)
            } else {
                (-1, 1)
            }
        };
        let (sx, sy, sz) = (side(s.x, c[0]), side(s.y, c[1]), side(s.z, c[2]));
        let mut found = NONE;
        for dz in sz.0..=sz.1 {
            for dy in sy.0..=sy.1 {
                for dx in sx.0..=sx.1 {
                    let mut v = head.get(&[c[0] + dx, c[1] + dy, c[2] + dz]).copied().unwrap_or(NONE);
                    while v != NONE {
                        if v < found && vertices[v as usize].distance_squared(*p) <= d2 {
                            found = v;
                        }
                        v = next[v as usize];
                    }
                }
            }
        }
        if found == NONE {
            found = vertices.len() as u32;
            vertices.push(*p);
            let h = head.entry(c).or_insert(NONE);
            next.push(*h);
            *h = found;
        }
        map.push(found);
    }
    for id in &mut ids {
        *id = map[*id as usize];
    }
    (vertices, ids)
}

/// Removes repeated triangles: same corners in the same cyclic order keep one copy; a pair with
/// opposite orientation (an internal double wall) cancels and both go.
fn remove_duplicates(triangles: Vec<[u32; 3]>, report: &mut MeshReport) -> Vec<[u32; 3]> {
    // Key: sorted corners; value: (orientation parity, index).
    let mut order: Vec<(u32, [u32; 3], bool)> = triangles
        .iter()
        .enumerate()
        .map(|(i, t)| {
            let mut s = *t;
            s.sort_unstable();
            // Even permutation of the sorted triple means the same orientation as sorted.
            let rot = |a: [u32; 3]| [[a[0], a[1], a[2]], [a[1], a[2], a[0]], [a[2], a[0], a[1]]];
            let same = rot(*t).contains(&s);
            (i as u32, s, same)
        })
        .collect();
    // Distinct keys (the index breaks ties): the same order from the parallel sort.
    use rayon::slice::ParallelSliceMut;
    order.par_sort_unstable_by(|a, b| a.1.cmp(&b.1).then(a.0.cmp(&b.0)));
    let mut keep = vec![true; triangles.len()];
    let mut i = 0;
    while i < order.len() {
        let mut j = i + 1;
        while j < order.len() && order[j].1 == order[i].1 {
            j += 1;
        }
        if j - i > 1 {
            let pos = order[i..j].iter().filter(|e| e.2).count() as i64;
            let neg = (j - i) as i64 - pos;
            // Opposite copies cancel pairwise; what is left keeps one representative.
            let net = pos - neg;
            let mut kept = false;
            for e in &order[i..j] {
                let wanted = net != 0 && !kept && (e.2 == (net > 0));
                if wanted {
                    kept = true;
                } else {
                    keep[e.0 as usize] = false;
                    report.duplicate_triangles += 1;
                }
            }
        }
        i = j;
    }
    triangles.into_iter().zip(keep).filter_map(|(t, k)| k.then_some(t)).collect()
}

/// Edge table: for each undirected edge, the triangles that use it and in which direction.
struct Edges {
    /// (low vertex, high vertex, triangle, forward = the triangle walks low -> high)
    entries: Vec<(u32, u32, u32, bool)>,
}

impl Edges {
    fn new(mesh: &Mesh) -> Edges {
        // Sorted by (low, high, triangle, forward): a counting sort on the low vertex, then each
        // vertex's few entries sorted (every entry is distinct, so this is the one sorted order).
        let nv = mesh.vertices.len();
        let mut start = vec![0u32; nv + 1];
        for tri in &mesh.triangles {
            for k in 0..3 {
                let (a, b) = (tri[k], tri[(k + 1) % 3]);
                start[a.min(b) as usize + 1] += 1;
            }
        }
        for v in 0..nv {
            start[v + 1] += start[v];
        }
        let mut fill = start.clone();
        let mut entries = vec![(0u32, 0u32, 0u32, false); mesh.triangles.len() * 3];
        for (t, tri) in mesh.triangles.iter().enumerate() {
            for k in 0..3 {
                let (a, b) = (tri[k], tri[(k + 1) % 3]);
                let lo = a.min(b) as usize;
                entries[fill[lo] as usize] = (a.min(b), a.max(b), t as u32, a < b);
                fill[lo] += 1;
            }
        }
        for v in 0..nv {
            entries[start[v] as usize..start[v + 1] as usize].sort_unstable();
        }
        Edges { entries }
    }

    /// Calls `f` with each group of entries sharing one undirected edge.
    fn groups(&self, mut f: impl FnMut(&[(u32, u32, u32, bool)])) {
        let e = &self.entries;
        let mut i = 0;
        while i < e.len() {
            let mut j = i + 1;
            while j < e.len() && e[j].0 == e[i].0 && e[j].1 == e[i].1 {
                j += 1;
            }
            f(&e[i..j]);
            i = j;
        }
    }
}

fn orient(mesh: &mut Mesh, report: &mut MeshReport) {
    let n = mesh.triangles.len();
    let edges = Edges::new(mesh);
    // Adjacency through manifold edges: (neighbour, same direction along the edge); a triangle
    // has at most three, one per edge.
    let mut adjacency: Vec<[(u32, bool); 3]> = vec![[(u32::MAX, false); 3]; n];
    let mut degree: Vec<u8> = vec![0; n];
    let mut link = |a: usize, b: u32, same: bool| {
        adjacency[a][degree[a] as usize] = (b, same);
        degree[a] += 1;
    };
    let mut open_tris = vec![false; n];
    edges.groups(|g| match g.len() {
        1 => {
            report.open_edges += 1;
            open_tris[g[0].2 as usize] = true;
        }
        2 => {
            let same = g[0].3 == g[1].3;
            link(g[0].2 as usize, g[1].2, same);
            link(g[1].2 as usize, g[0].2, same);
        }
        _ => {
            report.non_manifold_edges += 1;
            for e in g {
                open_tris[e.2 as usize] = true;
            }
        }
    });

    // Bodies by breadth-first search; `flip[t]` makes t agree with the body's seed.
    let mut body = vec![u32::MAX; n];
    let mut flip = vec![false; n];
    let mut bodies: Vec<Vec<u32>> = Vec::new();
    let mut inconsistent_bodies = Vec::new();
    let mut queue = std::collections::VecDeque::new();
    for seed in 0..n {
        if body[seed] != u32::MAX {
            continue;
        }
        let id = bodies.len() as u32;
        let mut members = vec![seed as u32];
        let mut consistent = true;
        body[seed] = id;
        queue.push_back(seed as u32);
        while let Some(t) = queue.pop_front() {
            for &(u, same) in &adjacency[t as usize][..degree[t as usize] as usize] {
                // Two triangles agree when they walk their shared edge in opposite directions.
                let want = flip[t as usize] ^ same;
                if body[u as usize] == u32::MAX {
                    body[u as usize] = id;
                    flip[u as usize] = want;
                    members.push(u);
                    queue.push_back(u);
                } else if flip[u as usize] != want {
                    consistent = false;
                }
            }
        }
        // Keep the orientation most of the file's triangles already had.
        let flipped = members.iter().filter(|&&t| flip[t as usize]).count();
        if 2 * flipped > members.len() {
            for &t in &members {
                flip[t as usize] = !flip[t as usize];
            }
        }
        inconsistent_bodies.push(!consistent);
        bodies.push(members);
    }
    report.bodies = bodies.len();
    report.non_orientable_bodies = inconsistent_bodies.iter().filter(|&&b| b).count();
    for t in 0..n {
        if flip[t] {
            mesh.triangles[t].swap(1, 2);
            report.flipped_triangles += 1;
        }
    }

    // Each body outward (positive signed volume).
    let mut closed = vec![true; bodies.len()];
    for (b, members) in bodies.iter().enumerate() {
        if members.iter().any(|&t| open_tris[t as usize]) || inconsistent_bodies[b] {
            closed[b] = false;
        }
        if signed_volume(mesh, members) < 0.0 {
            for &t in members {
                mesh.triangles[t as usize].swap(1, 2);
            }
            report.flipped_bodies += 1;
        }
    }

    // Closed bodies nested inside an odd number of other closed bodies are cavities.
    let boxes: Vec<Aabb> = bodies
        .iter()
        .map(|m| {
            let mut b = Aabb::of_points(std::iter::once(&mesh.vertices[mesh.triangles[m[0] as usize][0] as usize]));
            for &t in m {
                for v in mesh.triangles[t as usize] {
                    b.grow(mesh.vertices[v as usize]);
                }
            }
            b
        })
        .collect();
    let closed_ids: Vec<usize> = (0..bodies.len()).filter(|&b| closed[b]).collect();
    if closed_ids.len() > 1 {
        let mut sub_meshes: HashMap<usize, (Mesh, Bvh)> = HashMap::new();
        let mut depth = vec![0usize; bodies.len()];
        for &a in &closed_ids {
            for &b in &closed_ids {
                if a == b || !boxes[b].contains_box(&boxes[a]) || boxes[a] == boxes[b] {
                    continue;
                }
                let (sub, bvh) = sub_meshes.entry(b).or_insert_with(|| {
                    let sub = Mesh {
                        vertices: mesh.vertices.clone(),
                        triangles: bodies[b].iter().map(|&t| mesh.triangles[t as usize]).collect(),
                    };
                    let bvh = Bvh::new(&sub);
                    (sub, bvh)
                });
                // A is inside B when sample corners of A all lie inside B.
                let members = &bodies[a];
                let step = (members.len() / 16).max(1);
                let inside = members.iter().step_by(step).all(|&t| {
                    let p = mesh.corners(t as usize);
                    let centroid = (p[0] + p[1] + p[2]) / 3.0;
                    bvh.winding_number(sub, centroid, 2.0).abs() > 0.5
                });
                if inside {
                    depth[a] += 1;
                }
            }
        }
        for &a in &closed_ids {
            if depth[a] % 2 == 1 {
                for &t in &bodies[a] {
                    mesh.triangles[t as usize].swap(1, 2);
                }
                report.cavities += 1;
            }
        }
    }
    report.watertight = report.open_edges == 0 && report.non_manifold_edges == 0 && report.non_orientable_bodies == 0 && n > 0;
}

/// Signed volume of a set of triangles (about the centre of their corners, for precision).
fn signed_volume(mesh: &Mesh, members: &[u32]) -> f64 {
    let mut centre = DVec3::ZERO;
    for &t in members {
        let c = mesh.corners(t as usize);
        centre += c[0] + c[1] + c[2];
    }
    centre /= (3 * members.len().max(1)) as f64;
    members
        .iter()
        .map(|&t| {
            let [a, b, c] = mesh.corners(t as usize);
            (a - centre).dot((b - centre).cross(c - centre)) / 6.0
        })
        .sum()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The definition, corner by corner over every vertex made so far.
    fn weld_brute_force(soup: &[Triangle], distance: f64) -> (Vec<DVec3>, Vec<u32>) {
        let mut vertices: Vec<DVec3> = Vec::new();
        let mut ids = Vec::new();
        for p in soup.iter().flatten() {
            let hit = vertices.iter().position(|v| v.distance_squared(*p) <= distance * distance);
            ids.push(match hit {
                Some(v) => v as u32,
                None => {
                    vertices.push(*p);
                    (vertices.len() - 1) as u32
                }
            });
        }
        (vertices, ids)
    }

    #[test]
    fn welding_matches_the_brute_force_definition() {
        // Corners repeated exactly, nudged within and beyond the distance, near cell borders.
        let d = 1e-3;
        let mut seed = 12345u64;
        let mut rnd = move || {
            seed = seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            (seed >> 11) as f64 / (1u64 << 53) as f64
        };
        let base: Vec<DVec3> = (0..60).map(|_| DVec3::new(rnd(), rnd(), rnd()) * 0.02).collect();
        for trial in 0..20 {
            let mut soup = Vec::new();
            for _ in 0..200 {
                let mut corner = || {
                    let b = base[(rnd() * base.len() as f64) as usize];
                    match (rnd() * 4.0) as u32 {
                        0 => b,
                        1 => b + DVec3::new(rnd() - 0.5, rnd() - 0.5, rnd() - 0.5) * 1.1 * d,
                        2 => (b / (2.0 * d)).round() * 2.0 * d + DVec3::splat(d * (rnd() - 0.5) * 1e-6),
                        _ => b + DVec3::new(rnd(), rnd(), rnd()) * 3.0 * d,
                    }
                };
                soup.push([corner(), corner(), corner()]);
            }
            let (fast, fast_ids) = weld(&soup, d);
            let (slow, slow_ids) = weld_brute_force(&soup, d);
            assert_eq!(fast, slow, "trial {trial}");
            assert_eq!(fast_ids, slow_ids, "trial {trial}");
        }
        // Exact welding (distance 0): identical bits only.
        let soup = vec![[DVec3::ZERO, DVec3::X, DVec3::Y], [DVec3::X, DVec3::ZERO, DVec3::new(1e-300, 0.0, 0.0)]];
        assert_eq!(weld(&soup, 0.0).1, vec![0, 1, 2, 1, 0, 3]);
    }

    #[test]
    fn clustering_lightens_a_fine_sphere_and_keeps_its_shape() {
        let (mesh, _) = repair(&crate::shapes::uv_sphere(DVec3::splat(0.3), 0.1, 96), RepairOptions::default());
        let cell = 0.02;
        let light = mesh.clustered(cell);
        assert!(light.triangles.len() * 4 < mesh.triangles.len(), "{} of {}", light.triangles.len(), mesh.triangles.len());
        for v in &light.vertices {
            assert!(((*v - DVec3::splat(0.3)).length() - 0.1).abs() < cell * 3f64.sqrt(), "{v}");
        }
        // A box with corners farther apart than a cell is left as it is.
        let (cube, _) = repair(&crate::shapes::box_soup(DVec3::ONE), RepairOptions::default());
        let same = cube.clustered(0.1);
        assert_eq!((same.vertices.len(), same.triangles.len()), (cube.vertices.len(), cube.triangles.len()));
    }

    pub(crate) fn cube_soup(min: DVec3, size: f64) -> Vec<Triangle> {
        let p = |i: u32| min + size * DVec3::new((i & 1) as f64, ((i >> 1) & 1) as f64, ((i >> 2) & 1) as f64);
        let quads = [[0, 2, 3, 1], [4, 5, 7, 6], [0, 1, 5, 4], [2, 6, 7, 3], [0, 4, 6, 2], [1, 3, 7, 5]];
        quads.iter().flat_map(|q| [[p(q[0]), p(q[1]), p(q[2])], [p(q[0]), p(q[2]), p(q[3])]]).collect()
    }

    #[test]
    fn cube_is_watertight_and_outward() {
        let (m, r) = repair(&cube_soup(DVec3::ZERO, 1.0), RepairOptions::default());
        assert!(r.watertight);
        assert_eq!((r.bodies, r.open_edges, r.vertices, r.flipped_triangles, r.flipped_bodies), (1, 0, 8, 0, 0));
        assert!((signed_volume(&m, &(0..12).collect::<Vec<_>>()) - 1.0).abs() < 1e-12);
    }

    #[test]
    fn noisy_flipped_cube_is_repaired() {
        let mut soup = cube_soup(DVec3::ZERO, 1.0);
        // Noise below the weld tolerance, three triangles flipped, the whole thing inside out.
        for (i, t) in soup.iter_mut().enumerate() {
            for (k, v) in t.iter_mut().enumerate() {
                *v += DVec3::splat(((i * 3 + k) % 5) as f64 * 1e-8);
            }
            t.swap(1, 2);
        }
        for t in [0, 5, 9] {
            soup[t].swap(1, 2);
        }
        let (m, r) = repair(&soup, RepairOptions::default());
        assert!(r.watertight, "{r:?}");
        assert_eq!(r.vertices, 8);
        assert_eq!(r.flipped_triangles, 3);
        assert_eq!(r.flipped_bodies, 1);
        assert!((signed_volume(&m, &(0..12).collect::<Vec<_>>()) - 1.0).abs() < 1e-6);
    }

    #[test]
    fn nested_cube_becomes_a_cavity_and_partial_overlap_does_not() {
        let mut soup = cube_soup(DVec3::ZERO, 3.0);
        soup.extend(cube_soup(DVec3::ONE, 1.0));
        let (_, r) = repair(&soup, RepairOptions::default());
        assert_eq!((r.bodies, r.cavities), (2, 1));
        let mut soup = cube_soup(DVec3::ZERO, 2.0);
        soup.extend(cube_soup(DVec3::ONE, 2.0));
        let (_, r) = repair(&soup, RepairOptions::default());
        assert_eq!((r.bodies, r.cavities), (2, 0));
    }

    #[test]
    fn open_and_duplicate_faces_are_counted() {
        let mut soup = cube_soup(DVec3::ZERO, 1.0);
        soup.pop();
        let dup = soup[0];
        soup.push(dup);
        let (_, r) = repair(&soup, RepairOptions::default());
        assert_eq!(r.duplicate_triangles, 1);
        assert_eq!(r.open_edges, 3);
        assert!(!r.watertight);
    }
}
