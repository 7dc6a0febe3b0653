//! Free-slip walls: the wall lattice pushes the fluid along the wall's normal only.
//!
//! In the study's model ([`WallSlip::Study`]) a fluid particle next to a wall feels the sum of
//! central pair forces `(P_i + P_j) r_ij / r^2 w_grad` from the wall particles of step 5. Over a
//! cubic lattice of wall particles that sum is normal to the wall only where the fluid particle
//! sits in a symmetric spot; elsewhere it has a tangential part that changes sign every spacing:
//! a corrugated surface. Water sliding over it is held back as by a rough wall: measured in a
//! periodic wave flume (l0 = 10 mm, d = 0.1 m), the wave's orbital velocity in the fluid layer on
//! the floor is 0.43 of linear theory's and 0.79 one spacing higher, a boundary layer two spacings
//! thick where the real one (`sqrt(2 nu / omega)`) is half a millimetre. The wave loses its height
//! into it.
//!
//! [`WallSlip::Free`] keeps of each wall or dummy particle's pair force on a fluid particle (and of
//! its pair term in the viscous Laplacian) the part along that particle's wall normal `n_j`:
//! `F -> (F . n_j) n_j`. The wall still holds the water up and back (pressure acts normal to a
//! wall), but no longer drags it: the free-slip wall of potential flow, which is what a wall is to
//! water at a resolution whose spacing is far thicker than the physical boundary layer.
//!
//! The normals are geometry, from the boundary particles' own lattice ([`Slip::new`]): for each
//! fixed wall or dummy particle, the sum `m` of the lattice offsets e to the sites that hold no
//! fixed boundary particle (a periodic axis wraps), over the nearest shell |e|^2 = 1, 2, 3, ...
//! (up to 3 spacings, more for a larger re) in which that sum is not zero (integers, so exact);
//! the normal's axis is `m / |m|` (its sign does not matter: `(F . n) n` is the same for `-n`).
//! So a face's particles, down to the row beside an edge, get the face's normal, and only the
//! edge's own line of particles a diagonal one. Where every shell sums to zero (the middle layer
//! of a thin plate with open space on both sides) the axis is the plate's thin axis: the
//! coordinate axis along which the occupied sites within reach are least spread, when their
//! second-moment matrix is diagonal with one smallest entry; otherwise the particle has no normal
//! and keeps the full force.
//!
//! Moving walls (gates, paddles) keep the full force: their normals would have to follow them
//! past walls they left (a lifted gate's lower edge, which the lattice at t = 0 shows sitting on
//! the floor, must hold the water from below once it is up), and a wave maker is meant to push
//! the water. Obstacles are fixed walls and slip.

use std::collections::HashSet;

use glam::DVec3;

use crate::params::Parameters;
use crate::particles::Particles;

/// How the wall lattice acts along a wall (see the module docs).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum WallSlip {
    /// The study's: full central pair forces from wall and dummy particles (a rough wall).
    #[default]
    Study,
    /// Only the part along each wall particle's normal (a free-slip wall).
    Free,
}

/// The wall normals of the fixed boundary particles.
#[derive(Clone, Debug, PartialEq)]
pub struct Slip {
    /// Unit normal axis by particle id; zero where none.
    normals: Vec<DVec3>,
}

impl Slip {
    /// Normals of the fixed boundary particles (group 0) of `particles`.
    pub fn new(particles: &Particles, params: &Parameters) -> Slip {
        let l0 = params.spacing;
        let reach = (params.effective_radius.ceil() as i64).max(3);
        let max_id = particles.id.iter().copied().max().map_or(0, |m| m as usize + 1);
        let mut normals = vec![DVec3::ZERO; max_id];
        // Fixed boundary particles in id order (the same whatever the sort order).
        let mut list: Vec<(u32, DVec3)> = (0..particles.len())
            .filter(|&i| particles.kind[i].is_fixed_boundary(particles.group[i]))
            .map(|i| (particles.id[i], particles.pos[i]))
            .collect();
        if list.is_empty() {
            return Slip { normals };
        }
        list.sort_by_key(|e| e.0);
        let period = params.period_cells();
        let wrap = |mut c: [i64; 3]| {
            if let Some(n) = period {
                c[1] = c[1].rem_euclid(n);
            }
            c
        };
        // Fixed walls sit on the lattice: offsets from the first one are whole spacings.
        let base = list[0].1;
        let cells: Vec<[i64; 3]> = list
            .iter()
            .map(|(_, p)| {
                let c = ((*p - base) / l0).round();
                wrap([c.x as i64, c.y as i64, c.z as i64])
            })
            .collect();
        let occupied: HashSet<[i64; 3]> = cells.iter().copied().collect();
        // Lattice offsets within the reach, nearest shells first.
        let r2max = reach * reach;
        let mut offsets = Vec::new();
        for dz in -reach..=reach {
            for dy in -reach..=reach {
                for dx in -reach..=reach {
                    let e2 = dx * dx + dy * dy + dz * dz;
                    if e2 > 0 && e2 <= r2max {
                        offsets.push((e2, [dx, dy, dz]));
                    }
                }
            }
        }
        offsets.sort();
        let open = |c: &[i64; 3], e: &[i64; 3]| !occupied.contains(&wrap([c[0] + e[0], c[1] + e[1], c[2] + e[2]]));
        for ((id, _), c) in list.iter().zip(&cells) {
            let mut m = [0i64; 3];
            for shell in offsets.chunk_by(|a, b| a.0 == b.0) {
                for (_, e) in shell.iter().filter(|(_, e)| open(c, e)) {
                    (0..3).for_each(|a| m[a] += e[a]);
                }
                if m != [0; 3] {
                    break;
                }
            }
            normals[*id as usize] = if m != [0; 3] {
                DVec3::new(m[0] as f64, m[1] as f64, m[2] as f64).normalize()
            } else {
                // No shell has an open side: the thin axis of the occupied sites.
                let mut second = [[0i64; 3]; 3];
                for (_, e) in offsets.iter().filter(|(_, e)| !open(c, e)) {
                    for a in 0..3 {
                        for b in 0..3 {
                            second[a][b] += e[a] * e[b];
                        }
                    }
                }
                thin_axis(second)
            };
        }
        Slip { normals }
    }

    /// The part of `f` (a wall or dummy particle's pair term) along that particle's normal;
    /// all of it for a particle with no normal (moving walls, see the module docs).
    #[inline(always)]
    pub fn project(&self, id: u32, f: DVec3) -> DVec3 {
        let n = self.normals[id as usize];
        if n == DVec3::ZERO {
            return f;
        }
        n * f.dot(n)
    }

    /// The normal axis of the particle with this id (zero: none).
    pub fn normal(&self, id: u32) -> DVec3 {
        self.normals[id as usize]
    }
}

/// The coordinate axis along which sites with these second moments are least spread, when the
/// moments are diagonal with one smallest entry; zero otherwise (see the module docs).
fn thin_axis(second: [[i64; 3]; 3]) -> DVec3 {
    let diagonal = (0..3).all(|a| (0..3).all(|b| a == b || second[a][b] == 0));
    let d = [second[0][0], second[1][1], second[2][2]];
    let least = (0..3).min_by_key(|&a| d[a]).unwrap_or(0);
    if !diagonal || (0..3).any(|a| a != least && d[a] == d[least]) {
        return DVec3::ZERO;
    }
    DVec3::AXES[least]
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::particles::Kind;
    use crate::scene::{build_scene, Box3, GateSpec, SceneSpec, TankSpec};

    fn scene(periodic: bool, gate: bool) -> (Particles, Parameters) {
        let l0 = 0.01;
        let tank = Box3 { min: DVec3::ZERO, max: DVec3::new(0.2, 0.1, 0.1) };
        let spec = SceneSpec {
            spacing: l0,
            origin: DVec3::ZERO,
            tank: Some(TankSpec { interior: tank, wall_layers: 2, dummy_layers: 2, periodic_y: periodic }),
            fluids: vec![Box3 { min: DVec3::ZERO, max: DVec3::new(0.08, 0.1, 0.05) }],
            gates: if gate {
                vec![GateSpec {
                    region: Box3 { min: DVec3::new(0.1, 0.0, 0.0), max: DVec3::new(0.13, 0.1, 0.1) },
                    motion: crate::gate::Motion::Gate(crate::gate::Gate { velocity: DVec3::Z, start_time: 0.0, travel: 0.1 }),
                }]
            } else {
                vec![]
            },
            solids: vec![],
            bodies: vec![],
        };
        let (p, _, _, _) = build_scene(&spec).unwrap();
        let params = Parameters::new(l0, 1.0, DVec3::splat(-0.05), DVec3::new(0.25, if periodic { 0.1 } else { 0.15 }, 0.2));
        let mut params = params;
        if periodic {
            params.domain_min.y = 0.0;
            params.periodic_y = true;
        }
        (p, params)
    }

    #[test]
    fn faces_get_their_axes_and_moving_walls_none() {
        let (p, params) = scene(false, true);
        let slip = Slip::new(&p, &params);
        let (mut floor, mut side, mut edge, mut plate) = (0, 0, 0, 0);
        let diagonal = DVec3::new(1.0, 0.0, 1.0).normalize();
        for i in 0..p.len() {
            let (x, n) = (p.pos[i], slip.normal(p.id[i]));
            if !matches!(p.kind[i], Kind::Wall | Kind::Dummy) {
                assert_eq!(n, DVec3::ZERO);
                continue;
            }
            let under = x.x > 0.0 && x.x < 0.2 && x.y > 0.0 && x.y < 0.1;
            if p.group[i] == 0 && x.z < 0.0 && x.z > -0.03 && under {
                // The whole floor under the interior, up to the rows beside the side walls: its
                // walls and first dummy layer point up.
                assert_eq!(n.abs(), DVec3::Z, "floor particle at {x}");
                floor += 1;
            }
            if p.group[i] == 0 && x.x < 0.0 && x.x > -0.03 && x.z > 0.0 && x.z < 0.07 && x.y > 0.0 && x.y < 0.1 {
                // The x_min wall down to its row beside the floor (below the reach of its open top).
                assert_eq!(n.abs(), DVec3::X, "x_min wall particle at {x}");
                side += 1;
            }
            if p.group[i] == 0 && (x.x + 0.005).abs() < 1e-9 && (x.z + 0.005).abs() < 1e-9 && x.y > 0.0 && x.y < 0.1 {
                // The edge between them: only its own line is diagonal.
                assert!((n.abs() - diagonal).length() < 1e-12, "edge particle at {x}: {n}");
                edge += 1;
            }
            if p.group[i] == 1 {
                assert_eq!(n, DVec3::ZERO, "gate particle at {x}");
                plate += 1;
            }
        }
        assert!(floor == 3 * 20 * 10 && side == 3 * 7 * 10 && edge == 10 && plate == 3 * 10 * 10, "{floor} {side} {edge} {plate}");
    }

    #[test]
    fn periodic_floors_point_up_across_the_seam() {
        let (p, params) = scene(true, false);
        let slip = Slip::new(&p, &params);
        let mut seen = 0;
        for i in 0..p.len() {
            let x = p.pos[i];
            if p.kind[i] == Kind::Wall && x.z < 0.0 && x.x > 0.03 && x.x < 0.17 {
                assert_eq!(slip.normal(p.id[i]).abs(), DVec3::Z, "floor particle at {x}");
                seen += 1;
            }
        }
        // Two wall layers, 14 x 10 each, including the rows at the seam (y = 0.005 and 0.095).
        assert_eq!(seen, 2 * 14 * 10);
    }

    #[test]
    fn a_projection_keeps_the_normal_part() {
        let (p, params) = scene(false, false);
        let slip = Slip::new(&p, &params);
        let i = (0..p.len()).find(|&i| p.kind[i] == Kind::Wall && (p.pos[i] - DVec3::new(0.105, 0.055, -0.005)).length() < 1e-9).unwrap();
        let f = DVec3::new(1.0, -2.0, 3.0);
        assert_eq!(slip.project(p.id[i], f), DVec3::new(0.0, 0.0, 3.0));
    }
}
