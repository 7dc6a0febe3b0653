//! Building the particles of a scene on one global lattice: a tank with wall and dummy layers,
//! fluid blocks, gates, and solids given as lattice cells (voxelised STL files).
//!
//! Lattice cell `i` (integer triple) has its particle at `origin + l0 (i + 1/2)`. The origin is a
//! cell node; by default the tank's interior corner, so the walls' inner faces lie on cell faces.

use std::collections::HashMap;

use glam::DVec3;
use thiserror::Error;

use crate::gate::Motion;
use crate::particles::{Kind, Particles};
use crate::rigid_body::RigidBody;

/// An axis-aligned box (m).
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Box3 {
    pub min: DVec3,
    pub max: DVec3,
}

impl Box3 {
    pub fn contains(&self, p: DVec3) -> bool {
        p.cmpge(self.min).all() && p.cmple(self.max).all()
    }

    pub fn contains_box(&self, o: &Box3, tolerance: f64) -> bool {
        (o.min - self.min).min_element() >= -tolerance && (self.max - o.max).min_element() >= -tolerance
    }
}

/// An open-top tank: `interior` is the water side; walls surround it below and on four sides.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TankSpec {
    pub interior: Box3,
    pub wall_layers: usize,
    pub dummy_layers: usize,
    /// No side walls across y: the tank repeats across its width (a periodic y axis).
    pub periodic_y: bool,
}

/// A plate of wall particles with a prescribed motion (a gate or a wave maker).
#[derive(Clone, Debug, PartialEq)]
pub struct GateSpec {
    pub region: Box3,
    pub motion: Motion,
}

/// A solid given as lattice cells (from the voxeliser): its outer `wall_layers` become wall
/// particles, the next `dummy_layers` dummies, and deeper cells are left out.
#[derive(Clone, Debug, PartialEq)]
pub struct SolidSpec {
    pub name: String,
    pub cells: Vec<[i64; 3]>,
    pub wall_layers: usize,
    pub dummy_layers: usize,
}

/// A rigid body given as lattice cells, with its density and, optionally, the mass, centre of mass
/// and inertia (about the centre of mass) of its CAD solid; without them they come from the cells.
#[derive(Clone, Debug, PartialEq)]
pub struct BodySpec {
    pub name: String,
    pub cells: Vec<[i64; 3]>,
    /// kg/m^3
    pub density: f64,
    pub mass_properties: Option<(f64, DVec3, glam::DMat3)>,
    pub friction: f64,
    /// Initial velocity (m/s) and angular velocity (rad/s).
    pub velocity: DVec3,
    pub angular_velocity: DVec3,
}

/// A whole scene.
#[derive(Clone, Debug, PartialEq)]
pub struct SceneSpec {
    pub spacing: f64,
    pub origin: DVec3,
    pub tank: Option<TankSpec>,
    pub fluids: Vec<Box3>,
    pub gates: Vec<GateSpec>,
    pub solids: Vec<SolidSpec>,
    pub bodies: Vec<BodySpec>,
}

/// What building made, besides the particles.
#[derive(Clone, Debug, Default, PartialEq, serde::Serialize)]
pub struct SceneReport {
    /// Fluid cells not created because a wall, gate or solid occupied them.
    pub fluid_overlap_removed: usize,
    /// Particles by kind: fluid, wall, dummy, rigid.
    pub counts: [usize; 4],
    /// Ids of the wall and dummy particles of each solid (obstacle), in the order of the spec.
    #[serde(skip)]
    pub solid_ids: Vec<Vec<u32>>,
    /// What the hydrostatic initial state did, where the water starts in it.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub hydrostatic: Option<crate::initial::HydrostaticReport>,
    /// How the bodies' settling phase in air ended, where the case has one.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub settle: Option<crate::armour::SettleReport>,
    /// Each body's pose before the settling phase (centre of mass, orientation), where the case
    /// has one; the bodies start the run where they settled.
    #[serde(skip)]
    pub drop_poses: Vec<(DVec3, glam::DQuat)>,
}

#[non_exhaustive]
#[derive(Debug, Error, PartialEq)]
pub enum SceneError {
    #[error("the scene would have about {count:.3e} lattice cells to fill, more than the limit of {limit:.1e}")]
    TooLarge { count: f64, limit: f64 },
    #[error("the scene has no fluid particles")]
    NoFluid,
    #[error("body '{name}' overlaps {what} ({cells} cells)")]
    BodyOverlap { name: String, what: &'static str, cells: usize },
    #[error("body '{name}' has no particles at this spacing")]
    EmptyBody { name: String },
    #[error("more than 65534 gates and bodies")]
    TooManyGroups,
}

/// Lattice cells (for `l0`, `origin`) whose centres lie in `b`.
pub fn cells_in_box(b: &Box3, l0: f64, origin: DVec3) -> impl Iterator<Item = [i64; 3]> {
    let lo = ((b.min - origin) / l0 - DVec3::splat(0.5)).ceil();
    let hi = ((b.max - origin) / l0 - DVec3::splat(0.5)).floor();
    let (lo, hi) = (lo.as_i64vec3(), hi.as_i64vec3());
    (lo.z..=hi.z).flat_map(move |k| (lo.y..=hi.y).flat_map(move |j| (lo.x..=hi.x).map(move |i| [i, j, k])))
}

fn count_in_box(b: &Box3, l0: f64) -> f64 {
    let e = ((b.max - b.min) / l0 + DVec3::ONE).max(DVec3::ZERO);
    e.x * e.y * e.z
}

/// Builds the particles and gates of `spec`. Order of precedence: tank walls, then solids, then
/// gates, then fluid (fluid never overwrites anything; the overlap is counted).
pub fn build_scene(spec: &SceneSpec) -> Result<(Particles, Vec<Motion>, Vec<RigidBody>, SceneReport), SceneError> {
    build(spec, true)
}

/// Like [`build_scene`] without the fluid blocks, and without fluid: the walls, obstacles, gates
/// and bodies alone (for a settling phase in air).
pub fn build_dry_scene(spec: &SceneSpec) -> Result<(Particles, Vec<Motion>, Vec<RigidBody>, SceneReport), SceneError> {
    let dry = SceneSpec { fluids: Vec::new(), ..spec.clone() };
    build(&dry, false)
}

fn build(spec: &SceneSpec, need_fluid: bool) -> Result<(Particles, Vec<Motion>, Vec<RigidBody>, SceneReport), SceneError> {
    let l0 = spec.spacing;
    let o = spec.origin;
    let mut budget = 0.0;
    if let Some(t) = &spec.tank {
        let grow = (t.wall_layers + t.dummy_layers) as f64 * l0;
        budget += count_in_box(&Box3 { min: t.interior.min - DVec3::splat(grow), max: t.interior.max + DVec3::splat(grow) }, l0);
    }
    budget += spec.fluids.iter().map(|b| count_in_box(b, l0)).sum::<f64>();
    budget += spec.gates.iter().map(|g| count_in_box(&g.region, l0)).sum::<f64>();
    budget += spec.solids.iter().map(|s| s.cells.len() as f64).sum::<f64>();
    const LIMIT: f64 = 2e8;
    if budget > LIMIT {
        return Err(SceneError::TooLarge { count: budget, limit: LIMIT });
    }

    // Lattice cell -> (kind, group). Insertion order is kept in `order` for determinism.
    let mut occupied: HashMap<[i64; 3], (Kind, u16)> = HashMap::new();
    let mut order: Vec<[i64; 3]> = Vec::new();
    let put = |occupied: &mut HashMap<[i64; 3], (Kind, u16)>, order: &mut Vec<[i64; 3]>, c: [i64; 3], v: (Kind, u16)| {
        if !occupied.contains_key(&c) {
            order.push(c);
        }
        occupied.insert(c, v);
    };

    if let Some(t) = &spec.tank {
        let layers = (t.wall_layers + t.dummy_layers) as i64;
        let lo = ((t.interior.min - o) / l0).round().as_i64vec3();
        let hi = ((t.interior.max - o) / l0).round().as_i64vec3() - glam::I64Vec3::ONE;
        for k in lo.z - layers..=hi.z {
            let side = if t.periodic_y { 0 } else { layers };
            for j in lo.y - side..=hi.y + side {
                for i in lo.x - layers..=hi.x + layers {
                    // Layer: how many cells outside the interior (max over the axes; no top wall).
                    let out = |v: i64, a: i64, b: i64| {
                        if v < a {
                            a - v
                        } else if v > b {
                            v - b
                        } else {
                            0
                        }
                    };
                    let layer = out(i, lo.x, hi.x).max(out(j, lo.y, hi.y)).max(out(k, lo.z, i64::MAX));
                    if layer == 0 {
                        continue;
                    }
                    let kind = if layer as usize <= t.wall_layers { Kind::Wall } else { Kind::Dummy };
                    put(&mut occupied, &mut order, [i, j, k], (kind, 0));
                }
            }
        }
    }

    let mut solid_of: HashMap<[i64; 3], usize> = HashMap::new();
    for (k, s) in spec.solids.iter().enumerate() {
        for &c in &s.cells {
            solid_of.insert(c, k);
        }
        let set: std::collections::HashSet<[i64; 3]> = s.cells.iter().copied().collect();
        for (c, layer) in solid_layers(&s.cells, &set) {
            if layer <= s.wall_layers {
                put(&mut occupied, &mut order, c, (Kind::Wall, 0));
            } else if layer <= s.wall_layers + s.dummy_layers {
                put(&mut occupied, &mut order, c, (Kind::Dummy, 0));
            }
        }
    }

    for (g, gs) in spec.gates.iter().enumerate() {
        for c in cells_in_box(&gs.region, l0, o) {
            put(&mut occupied, &mut order, c, (Kind::Wall, (g + 1) as u16));
        }
    }

    // Bodies: they may not overlap walls, gates, obstacles or each other.
    if spec.gates.len() + spec.bodies.len() > 65534 {
        return Err(SceneError::TooManyGroups);
    }
    for (b, body) in spec.bodies.iter().enumerate() {
        if body.cells.is_empty() {
            return Err(SceneError::EmptyBody { name: body.name.clone() });
        }
        let mut clash: HashMap<&'static str, usize> = HashMap::new();
        for c in &body.cells {
            if let Some((k, _)) = occupied.get(c) {
                let what = match k {
                    Kind::Rigid => "another body",
                    _ => "a wall, gate or obstacle",
                };
                *clash.entry(what).or_default() += 1;
            }
        }
        if let Some((what, cells)) = clash.into_iter().max_by_key(|e| (e.1, e.0)) {
            return Err(SceneError::BodyOverlap { name: body.name.clone(), what, cells });
        }
        for c in &body.cells {
            put(&mut occupied, &mut order, *c, (Kind::Rigid, (b + 1) as u16));
        }
    }

    let mut report = SceneReport::default();
    for b in &spec.fluids {
        for c in cells_in_box(b, l0, o) {
            if occupied.contains_key(&c) {
                if occupied[&c].0 != Kind::Fluid {
                    report.fluid_overlap_removed += 1;
                }
                continue;
            }
            put(&mut occupied, &mut order, c, (Kind::Fluid, 0));
        }
    }

    // Fluid first, then walls, dummies (the order only matters until the first sort).
    let mut particles = Particles::default();
    let mut by_kind: Vec<([i64; 3], Kind, u16)> = order.iter().map(|c| (*c, occupied[c].0, occupied[c].1)).collect();
    // Ids are consecutive within each body (sorted by kind, then group).
    by_kind.sort_by_key(|&(c, k, g)| (k, g, c[2], c[1], c[0]));
    report.solid_ids = vec![Vec::new(); spec.solids.len()];
    for (c, kind, group) in by_kind {
        let p = o + l0 * (DVec3::new(c[0] as f64, c[1] as f64, c[2] as f64) + DVec3::splat(0.5));
        if kind.is_fixed_boundary(group) {
            if let Some(&k) = solid_of.get(&c) {
                report.solid_ids[k].push(particles.len() as u32);
            }
        }
        particles.push(p, kind, group);
    }
    report.counts = particles.counts();
    if need_fluid && report.counts[Kind::Fluid as usize] == 0 && spec.bodies.is_empty() {
        return Err(SceneError::NoFluid);
    }
    let mut bodies = Vec::new();
    for (b, body) in spec.bodies.iter().enumerate() {
        let group = (b + 1) as u16;
        let ids: Vec<usize> = (0..particles.len()).filter(|&i| particles.kind[i] == Kind::Rigid && particles.group[i] == group).collect();
        let positions: Vec<DVec3> = ids.iter().map(|&i| particles.pos[i]).collect();
        let mut rb = RigidBody::new(&body.name, &positions, ids[0] as u32, l0, body.density, body.mass_properties, body.friction);
        rb.velocity = body.velocity;
        rb.angular_velocity = body.angular_velocity;
        for &i in &ids {
            let (_, u) = rb.particle_state(i - ids[0]);
            particles.vel[i] = u;
        }
        bodies.push(rb);
    }
    Ok((particles, spec.gates.iter().map(|g| g.motion.clone()).collect(), bodies, report))
}

/// Chebyshev layer (1 = touches the outside) of every cell of a solid, by breadth-first search.
fn solid_layers(cells: &[[i64; 3]], set: &std::collections::HashSet<[i64; 3]>) -> Vec<([i64; 3], usize)> {
    let mut layer: HashMap<[i64; 3], usize> = HashMap::new();
    let mut frontier: Vec<[i64; 3]> = Vec::new();
    let neighbours =
        |c: [i64; 3]| (-1..=1).flat_map(move |dz| (-1..=1).flat_map(move |dy| (-1..=1).map(move |dx| [c[0] + dx, c[1] + dy, c[2] + dz])));
    for &c in cells {
        if neighbours(c).any(|n| !set.contains(&n)) {
            layer.insert(c, 1);
            frontier.push(c);
        }
    }
    let mut depth = 1;
    while !frontier.is_empty() {
        depth += 1;
        let mut next = Vec::new();
        for c in &frontier {
            for n in neighbours(*c) {
                if set.contains(&n) && !layer.contains_key(&n) {
                    layer.insert(n, depth);
                    next.push(n);
                }
            }
        }
        next.sort();
        next.dedup();
        frontier = next;
    }
    cells.iter().map(|c| (*c, layer[c])).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tank_layers_and_fluid_counts() {
        let l0 = 0.01;
        let spec = SceneSpec {
            spacing: l0,
            origin: DVec3::ZERO,
            tank: Some(TankSpec {
                interior: Box3 { min: DVec3::ZERO, max: DVec3::new(0.1, 0.05, 0.1) },
                wall_layers: 2,
                dummy_layers: 2,
                periodic_y: false,
            }),
            fluids: vec![Box3 { min: DVec3::ZERO, max: DVec3::new(0.04, 0.05, 0.06) }],
            gates: vec![],
            solids: vec![],
            bodies: vec![],
        };
        let (p, _, _, r) = build_scene(&spec).unwrap();
        assert_eq!(r.counts[0], 4 * 5 * 6);
        // Interior 10 x 5 x 10 cells; walls two layers on five sides up to the top.
        let ring = |a: i64, b: i64, k: i64| (a + 2 * k) * (b + 2 * k) - (a + 2 * (k - 1)) * (b + 2 * (k - 1));
        let side_walls: i64 = (1..=2).map(|k| ring(10, 5, k) * 10).sum();
        let walls = r.counts[1] as i64;
        // The two floor layers span the tank plus both side-wall layers.
        let expected_walls = side_walls + 2 * (10 + 4) * (5 + 4);
        assert_eq!(walls, expected_walls, "{:?}", r.counts);
        // Every particle is on the lattice.
        for x in &p.pos {
            let k = *x / l0 - DVec3::splat(0.5);
            assert!((k - k.round()).abs().max_element() < 1e-9);
        }
    }

    #[test]
    fn solid_layers_are_walls_then_dummies() {
        let cells: Vec<[i64; 3]> = (0..7).flat_map(|k| (0..7).flat_map(move |j| (0..7).map(move |i| [i, j, k]))).collect();
        let spec = SceneSpec {
            spacing: 0.01,
            origin: DVec3::ZERO,
            tank: None,
            fluids: vec![Box3 { min: DVec3::splat(0.1), max: DVec3::splat(0.12) }],
            gates: vec![],
            solids: vec![SolidSpec { name: "cube".into(), cells, wall_layers: 1, dummy_layers: 2 }],
            bodies: vec![],
        };
        let (_, _, _, r) = build_scene(&spec).unwrap();
        // 7^3 cube: layer 1 = 7^3 - 5^3 walls, layers 2-3 = 5^3 - 1 dummies, centre left out.
        assert_eq!(r.counts[1], 343 - 125);
        assert_eq!(r.counts[2], 125 - 1);
    }
}
