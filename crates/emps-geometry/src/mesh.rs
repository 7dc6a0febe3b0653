//! Indexed triangle meshes and the repair of CAD exports: welding, degenerate and duplicate
//! triangles, topology (open and non-manifold edges, bodies) and consistent outward orientation.

use std::collections::HashMap;

use glam::DVec3;

use rayon::prelude::*;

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
    let triangles = remove_duplicates(triangles, vertices.len(), &mut report);
    let mut mesh = Mesh { vertices, triangles };
    report.zero_area_triangles = (0..mesh.triangles.len())
        .into_par_iter()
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
/// else starts a new one (the definition; `weld_brute_force` in the tests).
///
/// Corners with the same bits always end on the same vertex (the first of them either joins a
/// vertex, which stays the lowest within reach of the later ones since new vertices only get
/// higher numbers, or becomes one, at distance 0 of the later ones), so the exact duplicates
/// (in an STL every corner appears about six times) are merged first by their bits
/// ([`merge_exact`]), and only the distinct points, in the order they first appear, go through
/// the grid ([`weld_points`]). Both run in parallel; the result does not depend on the threads.
fn weld(soup: &[Triangle], distance: f64) -> (Vec<DVec3>, Vec<u32>) {
    let (points, mut ids) = merge_exact(soup.as_flattened());
    if distance <= 0.0 {
        return (points, ids);
    }
    let (vertices, map) = weld_points(&points, distance);
    for id in &mut ids {
        *id = map[*id as usize];
    }
    (vertices, ids)
}

/// The distinct corners (by their bits) in the order they first appear, and each corner's index
/// among them.
///
/// The corners are split between rayon's threads by a mix of their bits; each shard scans all
/// corners in order and lists, for each of its corners, the first corner that has its point, so
/// every corner learns the same first whatever the number of shards. A pass in corner order then
/// numbers the firsts, taking each corner's first from its shard's list in turn.
fn merge_exact(corners: &[DVec3]) -> (Vec<DVec3>, Vec<u32>) {
    let n = corners.len();
    assert!(n < u32::MAX as usize, "more corners than u32 indices");
    let bits = |p: &DVec3| [p.x.to_bits(), p.y.to_bits(), p.z.to_bits()];
    let mix = |b: [u64; 3]| {
        let h = (b[0].wrapping_mul(0x9e37_79b9_7f4a_7c15) ^ b[1]).wrapping_mul(0xc2b2_ae3d_27d4_eb4f).rotate_left(31);
        (h ^ b[2]).wrapping_mul(0x1656_67b1_9e37_79f9)
    };
    let shards = rayon::current_num_threads().clamp(1, 64) as u64;
    // The shard from the mix's top 32 bits, by a multiply rather than a division.
    let shard_of = |h: u64| (((h >> 32) * shards) >> 32) as usize;
    let firsts: Vec<Vec<u32>> = (0..shards as usize)
        .into_par_iter()
        .map(|shard| {
            // Each point's first corner, looked up by the point's bits (4 bytes an entry, so
            // that the table stays in cache; its hash from the mix's low bits). About six
            // corners share a point in a closed mesh.
            let mut table: hashbrown::HashTable<u32> = hashbrown::HashTable::with_capacity(n / 5 / shards as usize + 16);
            let mut out = Vec::with_capacity(n / shards as usize + 16);
            for (i, p) in corners.iter().enumerate() {
                let key = bits(p);
                let h = mix(key);
                if shard_of(h) != shard {
                    continue;
                }
                let rehash = |&f: &u32| mix(bits(&corners[f as usize])).rotate_left(32);
                out.push(*table.entry(h.rotate_left(32), |&f| bits(&corners[f as usize]) == key, rehash).or_insert(i as u32).get());
            }
            out
        })
        .collect();
    let mut taken = vec![0usize; firsts.len()];
    let mut points = Vec::with_capacity(n / 5 + 3);
    let mut ids = vec![0u32; n];
    for (i, p) in corners.iter().enumerate() {
        let shard = shard_of(mix(bits(p)));
        let f = firsts[shard][taken[shard]] as usize;
        taken[shard] += 1;
        ids[i] = if f == i {
            points.push(*p);
            (points.len() - 1) as u32
        } else {
            ids[f]
        };
    }
    (points, ids)
}

/// Welds distinct points: each joins the lowest-numbered earlier vertex within `distance`, else
/// becomes a vertex. Returns the vertices and each point's vertex.
///
/// Cells of edge 16 d (more where the points span over 2^21 of those along an axis) from the
/// points' lowest corner, packed into one u64 key. Each point is entered in every cell that its
/// ball of radius d reaches (its own, and a neighbour along an axis where it lies within d of the
/// face, with a margin: about 1.5 cells a point), so every point within d of a point p shares p's
/// own cell. The entries are sorted by cell (in parallel); a pass in point order then decides
/// which points become vertices, looking only where a point's own cell holds others.
fn weld_points(points: &[DVec3], distance: f64) -> (Vec<DVec3>, Vec<u32>) {
    const NONE: u32 = u32::MAX;
    const BITS: u32 = 21;
    let bounds = Aabb::of_points(points);
    let span = (bounds.max - bounds.min).max_element();
    // Cells 0 ..= 2^21 - 3 along each axis, so that a neighbour's index + 1 fits in 21 bits.
    let edge = (16.0 * distance).max(span / ((1u64 << BITS) - 4) as f64);
    let inv = 1.0 / edge;
    // The ball reaches a neighbour when within d / edge of the face; 1/128 more for rounding (an
    // extra entry costs a distance test, a missing one a wrong weld).
    let near = distance / edge + 1.0 / 128.0;
    let d2 = distance * distance;
    let top = ((1i64 << BITS) - 3) as f64;
    // Entries (cell, 2 p + 1 in p's own cell, 2 p in a neighbour), built in chunks of points.
    const CHUNK: usize = 16384;
    let chunks: Vec<Vec<(u64, u32)>> = points
        .par_chunks(CHUNK)
        .enumerate()
        .map(|(c, chunk)| {
            let mut out = Vec::with_capacity(chunk.len() * 2);
            for (k, p) in chunk.iter().enumerate() {
                let i = (c * CHUNK + k) as u32;
                let s = (*p - bounds.min) * inv;
                let cell = |v: f64| v.floor().clamp(0.0, top) as i64;
                let c = [cell(s.x), cell(s.y), cell(s.z)];
                let reach = |v: f64, c: i64| -> [i64; 2] {
                    let f = v - c as f64;
                    [if f < near { -1 } else { 0 }, if f > 1.0 - near { 1 } else { 0 }]
                };
                let (rx, ry, rz) = (reach(s.x, c[0]), reach(s.y, c[1]), reach(s.z, c[2]));
                for dz in rz[0]..=rz[1] {
                    for dy in ry[0]..=ry[1] {
                        for dx in rx[0]..=rx[1] {
                            let key = (c[0] + dx + 1) as u64 | ((c[1] + dy + 1) as u64) << BITS | ((c[2] + dz + 1) as u64) << (2 * BITS);
                            out.push((key, (2 * i) | (dx == 0 && dy == 0 && dz == 0) as u32));
                        }
                    }
                }
            }
            out
        })
        .collect();
    let mut entries = chunks.concat();
    drop(chunks);
    entries.par_sort_unstable();
    // For each point whose own cell holds other points: (point, the cell's entries).
    let same_cell = |a: &(u64, u32), b: &(u64, u32)| a.0 == b.0;
    let mut shared: Vec<(u32, usize, usize)> = chunk_cuts(&entries, CHUNK, same_cell)
        .par_windows(2)
        .flat_map_iter(|w| {
            let e = &entries[w[0]..w[1]];
            let mut found = Vec::new();
            for r in runs(e, same_cell).filter(|r| r.len() > 1) {
                found.extend(e[r.clone()].iter().filter(|x| x.1 & 1 == 1).map(|x| (x.1 >> 1, w[0] + r.start, w[0] + r.end)));
            }
            found
        })
        .collect();
    shared.sort_unstable();
    let mut vertices: Vec<DVec3> = Vec::with_capacity(points.len());
    let mut map: Vec<u32> = Vec::with_capacity(points.len());
    let mut is_vertex = vec![false; points.len()];
    let mut k = 0;
    for (p, point) in points.iter().enumerate() {
        // The lowest earlier point within d that is a vertex has the lowest vertex number.
        let mut found = NONE;
        if k < shared.len() && shared[k].0 as usize == p {
            for e in &entries[shared[k].1..shared[k].2] {
                let q = e.1 >> 1;
                if q < found && (q as usize) < p && is_vertex[q as usize] && points[q as usize].distance_squared(*point) <= d2 {
                    found = q;
                }
            }
            k += 1;
        }
        map.push(if found == NONE {
            is_vertex[p] = true;
            vertices.push(*point);
            (vertices.len() - 1) as u32
        } else {
            map[found as usize]
        });
    }
    (vertices, map)
}

/// Removes repeated triangles: same corners in the same cyclic order keep one copy; a pair with
/// opposite orientation (an internal double wall) cancels and both go.
fn remove_duplicates(triangles: Vec<[u32; 3]>, nv: usize, report: &mut MeshReport) -> Vec<[u32; 3]> {
    // Key: sorted corners, then the index (so all entries differ and there is one sorted order),
    // then whether the triangle has the sorted triple's orientation (an even permutation).
    let entry = |i: usize| {
        let t = triangles[i];
        let mut s = t;
        s.sort_unstable();
        let rot = |a: [u32; 3]| [[a[0], a[1], a[2]], [a[1], a[2], a[0]], [a[2], a[0], a[1]]];
        (s, i as u32, rot(t).contains(&s))
    };
    let order = bucket_sort(triangles.len(), nv, |i| triangles[i].iter().min().copied().unwrap() as usize, entry);
    let mut keep = vec![true; triangles.len()];
    for std::ops::Range { start: i, end: j } in runs(&order, |a, b| a.0 == b.0) {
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
                    keep[e.1 as usize] = false;
                    report.duplicate_triangles += 1;
                }
            }
        }
    }
    triangles.into_iter().zip(keep).filter_map(|(t, k)| k.then_some(t)).collect()
}

/// The ranges of the runs of consecutive items that `same` puts together.
fn runs<'a, T>(items: &'a [T], same: impl Fn(&T, &T) -> bool + 'a) -> impl Iterator<Item = std::ops::Range<usize>> + 'a {
    let mut i = 0;
    std::iter::from_fn(move || {
        if i >= items.len() {
            return None;
        }
        let mut j = i + 1;
        while j < items.len() && same(&items[j], &items[i]) {
            j += 1;
        }
        let run = i..j;
        i = j;
        Some(run)
    })
}

/// Cuts `0, .., items.len()` about every `chunk` items, never inside a run of [`runs`].
fn chunk_cuts<T>(items: &[T], chunk: usize, same: impl Fn(&T, &T) -> bool) -> Vec<usize> {
    let mut cuts = vec![0usize];
    while *cuts.last().unwrap() < items.len() {
        let mut c = (cuts.last().unwrap() + chunk).min(items.len());
        while c < items.len() && same(&items[c], &items[c - 1]) {
            c += 1;
        }
        cuts.push(c);
    }
    cuts
}

/// Items `0..len` made into entries and sorted, where `bucket(i) < buckets` is a key that the
/// entries' order puts first. A counting sort on the bucket, in parallel: each of rayon's threads
/// takes a range of buckets, scans all items for those of its range (so each bucket keeps the
/// items' order) and sorts its buckets. All entries must differ, so that there is one sorted
/// order whatever the threads.
fn bucket_sort<T: Ord + Send + Sync + Copy + Default>(
    len: usize,
    buckets: usize,
    bucket: impl Fn(usize) -> usize + Sync,
    entry: impl Fn(usize) -> T + Sync,
) -> Vec<T> {
    let parts = rayon::current_num_threads().clamp(1, 64);
    let ranges: Vec<std::ops::Range<usize>> = (0..parts).map(|k| k * buckets / parts..(k + 1) * buckets / parts).collect();
    // Each part's bucket starts, relative to the part.
    let starts: Vec<Vec<u32>> = ranges
        .par_iter()
        .map(|r| {
            let mut start = vec![0u32; r.len() + 1];
            for i in 0..len {
                let b = bucket(i);
                if r.contains(&b) {
                    start[b - r.start + 1] += 1;
                }
            }
            for b in 0..r.len() {
                start[b + 1] += start[b];
            }
            start
        })
        .collect();
    let mut out = vec![T::default(); len];
    let mut slices: Vec<&mut [T]> = Vec::with_capacity(parts);
    let mut rest: &mut [T] = &mut out;
    for start in &starts {
        let (part, tail) = std::mem::take(&mut rest).split_at_mut(*start.last().unwrap() as usize);
        slices.push(part);
        rest = tail;
    }
    slices.into_par_iter().zip(ranges.par_iter().zip(starts.par_iter())).for_each(|(part, (r, start))| {
        let mut fill = start.clone();
        for i in 0..len {
            let b = bucket(i);
            if r.contains(&b) {
                part[fill[b - r.start] as usize] = entry(i);
                fill[b - r.start] += 1;
            }
        }
        for b in 0..r.len() {
            part[start[b] as usize..start[b + 1] as usize].sort_unstable();
        }
    });
    out
}

/// What [`manifold_adjacency`] finds for one triangle: its neighbours across its manifold edges
/// (edges that exactly one other triangle shares) as (neighbour, whether both walk the edge in
/// the same direction), in the order of the edges' (low vertex, high vertex); how many; whether
/// it has an open or non-manifold edge; and the open edges and non-manifold edges it counts.
#[derive(Clone, Copy, Debug, PartialEq)]
struct Adjacent {
    neighbours: [(u32, bool); 3],
    count: u8,
    open: bool,
    open_edges: u8,
    non_manifold_edges: u8,
}

/// Every triangle's [`Adjacent`]. Through each vertex's corners: the triangles that share edge
/// (a, b) of t are those with a corner at a, other than t's, whose next or previous corner is b
/// (any two corners of a triangle are joined by one of its edges). The corners at a vertex
/// are listed as (slot `3 u + k`, next corner's vertex, previous corner's vertex), in slot
/// order. Each triangle is then done on its own, in parallel; a non-manifold edge is counted by
/// the lowest of its slots, an open edge by its one slot.
fn manifold_adjacency(mesh: &Mesh) -> Vec<Adjacent> {
    let tris = &mesh.triangles;
    assert!(tris.len() < (1 << 31) / 3, "more triangles than 31-bit edge slots");
    let nv = mesh.vertices.len();
    let mut start = vec![0u32; nv + 1];
    for t in tris {
        for &v in t {
            start[v as usize + 1] += 1;
        }
    }
    for v in 0..nv {
        start[v + 1] += start[v];
    }
    let mut fill = start.clone();
    let mut corners = vec![[0u32; 3]; 3 * tris.len()];
    for (t, tri) in tris.iter().enumerate() {
        for k in 0..3 {
            let v = tri[k] as usize;
            corners[fill[v] as usize] = [(3 * t + k) as u32, tri[(k + 1) % 3], tri[(k + 2) % 3]];
            fill[v] += 1;
        }
    }
    drop(fill);
    (0..tris.len())
        .into_par_iter()
        .map(|t| {
            let tri = tris[t];
            let mut found = [((0u32, 0u32), 0u32, false); 3];
            let mut out = Adjacent { neighbours: [(0, false); 3], count: 0, open: false, open_edges: 0, non_manifold_edges: 0 };
            for k in 0..3 {
                let (a, b) = (tri[k], tri[(k + 1) % 3]);
                let slot = (3 * t + k) as u32;
                let (mut sharing, mut lowest, mut other) = (0, slot, (0u32, false));
                for &[s, next, prev] in &corners[start[a as usize] as usize..start[a as usize + 1] as usize] {
                    // The other triangle's slot of the edge: its edge from a when it walks a ->
                    // b (b next), else its edge from b, the corner before a.
                    let edge = if s == slot {
                        continue;
                    } else if next == b {
                        s
                    } else if prev == b {
                        s - s % 3 + (s % 3 + 2) % 3
                    } else {
                        continue;
                    };
                    lowest = lowest.min(edge);
                    other = (s / 3, next == b);
                    sharing += 1;
                }
                match sharing {
                    0 => {
                        out.open = true;
                        out.open_edges += 1;
                    }
                    1 => {
                        found[out.count as usize] = ((a.min(b), a.max(b)), other.0, other.1);
                        out.count += 1;
                    }
                    _ => {
                        out.open = true;
                        out.non_manifold_edges += (lowest == slot) as u8;
                    }
                }
            }
            // Three at most: a sorting network.
            let count = out.count as usize;
            let mut swap_if = |i: usize, j: usize| {
                if j < count && found[j].0 < found[i].0 {
                    found.swap(i, j);
                }
            };
            swap_if(0, 1);
            swap_if(1, 2);
            swap_if(0, 1);
            out.neighbours = found.map(|f| (f.1, f.2));
            out
        })
        .collect()
}

fn orient(mesh: &mut Mesh, report: &mut MeshReport) {
    let n = mesh.triangles.len();
    let adjacency = manifold_adjacency(mesh);
    report.open_edges += adjacency.par_iter().map(|a| a.open_edges as usize).sum::<usize>();
    report.non_manifold_edges += adjacency.par_iter().map(|a| a.non_manifold_edges as usize).sum::<usize>();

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
            let a = &adjacency[t as usize];
            for &(u, same) in &a.neighbours[..a.count as usize] {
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
    for (triangle, &flip) in mesh.triangles.iter_mut().zip(&flip) {
        if flip {
            triangle.swap(1, 2);
            report.flipped_triangles += 1;
        }
    }

    // Each body outward (positive signed volume).
    let mut closed = vec![true; bodies.len()];
    for (b, members) in bodies.iter().enumerate() {
        if members.iter().any(|&t| adjacency[t as usize].open) || inconsistent_bodies[b] {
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
    let closed_ids: Vec<usize> = (0..bodies.len()).filter(|&b| closed[b]).collect();
    if closed_ids.len() > 1 {
        let boxes: Vec<Aabb> = bodies
            .par_iter()
            .map(|m| Aabb::of_points(m.iter().flat_map(|&t| mesh.triangles[t as usize]).map(|v| &mesh.vertices[v as usize])))
            .collect();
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
    fn welding_matches_the_brute_force_definition_on_any_thread_count() {
        // Corners repeated exactly, nudged within and beyond the distance, on multiples of d (the
        // cells' faces and the lines d inside them, since one corner sits at the origin, the
        // grid's), and clusters of many corners within d of each other (a UV sphere's pole).
        let d = 1e-3;
        let mut seed = 12345u64;
        let mut rnd = move || {
            seed = seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            (seed >> 11) as f64 / (1u64 << 53) as f64
        };
        let base: Vec<DVec3> = (0..60).map(|_| DVec3::splat(0.01) + DVec3::new(rnd(), rnd(), rnd()) * 0.04).collect();
        let pools: Vec<rayon::ThreadPool> =
            [1, 2, 3].iter().map(|&t| rayon::ThreadPoolBuilder::new().num_threads(t).build().unwrap()).collect();
        for trial in 0..20 {
            let mut soup = vec![[DVec3::ZERO, DVec3::X * 0.001, DVec3::Y * 0.001]];
            for _ in 0..300 {
                let mut corner = || {
                    let b = base[(rnd() * base.len() as f64) as usize];
                    match (rnd() * 5.0) as u32 {
                        0 => b,
                        1 => b + DVec3::new(rnd() - 0.5, rnd() - 0.5, rnd() - 0.5) * 1.1 * d,
                        2 => (b / d).round() * d + DVec3::new(rnd() - 0.5, rnd() - 0.5, rnd() - 0.5) * d * 1e-6,
                        3 => b + DVec3::new(rnd() - 0.5, rnd() - 0.5, rnd() - 0.5) * 0.3 * d,
                        _ => b + DVec3::new(rnd(), rnd(), rnd()) * 3.0 * d,
                    }
                };
                soup.push([corner(), corner(), corner()]);
            }
            let (slow, slow_ids) = weld_brute_force(&soup, d);
            for pool in &pools {
                let (fast, fast_ids) = pool.install(|| weld(&soup, d));
                assert_eq!(fast, slow, "trial {trial}, {} threads", pool.current_num_threads());
                assert_eq!(fast_ids, slow_ids, "trial {trial}, {} threads", pool.current_num_threads());
            }
            // Exact welding: identical bits only (0.0 and -0.0 differ).
            let (slow, slow_ids) = weld_brute_force(&soup, 0.0);
            for pool in &pools {
                assert_eq!(pool.install(|| weld(&soup, 0.0)), (slow.clone(), slow_ids.clone()), "trial {trial}");
            }
        }
        let soup = vec![[DVec3::ZERO, DVec3::X, DVec3::Y], [DVec3::X, DVec3::ZERO, DVec3::new(1e-300, 0.0, 0.0)]];
        assert_eq!(weld(&soup, 0.0).1, vec![0, 1, 2, 1, 0, 3]);
        let soup = vec![[DVec3::ZERO, DVec3::X, DVec3::Y], [DVec3::X, DVec3::new(-0.0, 0.0, 0.0), DVec3::Y]];
        assert_eq!(weld(&soup, 0.0).1, vec![0, 1, 2, 1, 3, 2]);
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

    /// The definition of [`manifold_adjacency`]: the slots grouped by undirected edge.
    #[allow(clippy::type_complexity)]
    fn adjacency_brute_force(mesh: &Mesh) -> (Vec<([(u32, bool); 3], u8)>, Vec<bool>, usize, usize) {
        let tris = &mesh.triangles;
        let mut groups: std::collections::BTreeMap<(u32, u32), Vec<(usize, bool)>> = Default::default();
        for (t, tri) in tris.iter().enumerate() {
            for k in 0..3 {
                let (a, b) = (tri[k], tri[(k + 1) % 3]);
                groups.entry((a.min(b), a.max(b))).or_default().push((t, a < b));
            }
        }
        let mut open = vec![false; tris.len()];
        let mut links: Vec<Vec<((u32, u32), u32, bool)>> = vec![Vec::new(); tris.len()];
        let (mut open_edges, mut non_manifold) = (0, 0);
        for (edge, g) in &groups {
            match g.len() {
                1 => {
                    open[g[0].0] = true;
                    open_edges += 1;
                }
                2 => {
                    let same = g[0].1 == g[1].1;
                    links[g[0].0].push((*edge, g[1].0 as u32, same));
                    links[g[1].0].push((*edge, g[0].0 as u32, same));
                }
                _ => {
                    non_manifold += 1;
                    g.iter().for_each(|&(t, _)| open[t] = true);
                }
            }
        }
        let adjacency = links
            .into_iter()
            .map(|mut l| {
                l.sort();
                let mut out = [(0u32, false); 3];
                for (q, &(_, u, same)) in l.iter().enumerate() {
                    out[q] = (u, same);
                }
                (out, l.len() as u8)
            })
            .collect();
        (adjacency, open, open_edges, non_manifold)
    }

    #[test]
    fn manifold_adjacency_matches_the_edge_groups() {
        let mut rnd = {
            let mut state = 99u64;
            move || {
                state = state.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
                (state >> 33) as usize
            }
        };
        let sphere = repair(&crate::shapes::uv_sphere(DVec3::ZERO, 1.0, 12), RepairOptions::default()).0;
        let mut meshes = vec![sphere.clone()];
        // Open: triangles removed; flipped: some reversed; non-manifold: fins on edges, a
        // fan of four around one edge.
        let mut holed = sphere.clone();
        for _ in 0..10 {
            let t = rnd() % holed.triangles.len();
            holed.triangles.remove(t);
        }
        meshes.push(holed);
        let mut flipped = sphere.clone();
        for t in 0..flipped.triangles.len() {
            if rnd() % 3 == 0 {
                flipped.triangles[t].swap(1, 2);
            }
        }
        meshes.push(flipped);
        let mut fins = sphere.clone();
        for _ in 0..6 {
            let tri = fins.triangles[rnd() % fins.triangles.len()];
            fins.vertices.push(DVec3::new(3.0, rnd() as f64, 0.0));
            let v = (fins.vertices.len() - 1) as u32;
            fins.triangles.push(if rnd() % 2 == 0 { [tri[0], tri[1], v] } else { [tri[1], tri[0], v] });
        }
        meshes.push(fins);
        let fan = Mesh {
            vertices: (0..6).map(|k| DVec3::new(k as f64, (k * k) as f64, 1.0)).collect(),
            triangles: vec![[0, 1, 2], [1, 0, 3], [0, 1, 4], [5, 1, 0], [2, 1, 3]],
        };
        meshes.push(fan);
        let summary = |mesh: &Mesh| {
            let a = manifold_adjacency(mesh);
            let open: usize = a.iter().map(|a| a.open_edges as usize).sum();
            let non_manifold: usize = a.iter().map(|a| a.non_manifold_edges as usize).sum();
            (
                a.iter().map(|a| (a.neighbours, a.count)).collect::<Vec<_>>(),
                a.iter().map(|a| a.open).collect::<Vec<_>>(),
                open,
                non_manifold,
            )
        };
        for (m, mesh) in meshes.iter().enumerate() {
            assert_eq!(summary(mesh), adjacency_brute_force(mesh), "mesh {m}");
        }
        let (_, _, open, non_manifold) = summary(&meshes[3]);
        assert!(open > 0 && non_manifold > 0, "the fins make open and non-manifold edges");
        assert_eq!(summary(&meshes[4]).3, 1);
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
