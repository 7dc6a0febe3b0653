//! Armour layers: many copies of one block with random orientations, dropped in air onto the
//! structure until they rest (a settling phase before the water), then put into the water; and
//! the damage count of armour tests (blocks moved by more than half a block size).
//!
//! The copies are placed at the slots of a regular grid in a drop region, the lowest row first,
//! at a pitch of the block's reach (its farthest particle from the centre of mass, plus l0 / 2)
//! times two plus l0, so that no two copies come closer than l0 whatever their orientations.
//! Each copy carries the same particles (the block voxelised once, in its own frame), turned by
//! its orientation, so every copy has the same mass, inertia and particle count. The particles of
//! a turned copy are off the lattice; the water is built on the lattice around the settled
//! blocks, without the lattice points closer than l0 to a block particle.

use std::collections::HashMap;

use glam::{DQuat, DVec3};
use thiserror::Error;

use crate::particles::{Kind, Particles};
use crate::rigid_body::RigidBody;
use crate::scene::Box3;
use crate::simulation::{Simulation, StepError};

/// SplitMix64 (Steele, Lea and Flood 2014): a small generator whose stream follows from its seed
/// alone, so the same case gives the same sea and the same armour layer everywhere.
#[derive(Clone, Copy, Debug)]
pub struct SplitMix64(pub u64);

impl SplitMix64 {
    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Uniform in [0, 1) with 53 bits.
    pub fn unit(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64
    }
}

/// A rotation drawn uniformly over all rotations (Shoemake's method from three uniform numbers).
pub fn random_orientation(rng: &mut SplitMix64) -> DQuat {
    use std::f64::consts::TAU;
    let (u1, u2, u3) = (rng.unit(), rng.unit(), rng.unit());
    let (a, b) = ((1.0 - u1).sqrt(), u1.sqrt());
    DQuat::from_xyzw(a * (TAU * u2).sin(), a * (TAU * u2).cos(), b * (TAU * u3).sin(), b * (TAU * u3).cos()).normalize()
}

#[non_exhaustive]
#[derive(Debug, Error, PartialEq)]
pub enum ArmourError {
    #[error("the drop region holds {slots} block(s) at a pitch of {pitch:.4} m (twice the block's reach of {reach:.4} m plus l0), fewer than the {count} asked for; make it larger")]
    TooFewSlots { slots: usize, count: usize, pitch: f64, reach: f64 },
    #[error("block '{name}' comes within {distance:.4} m of a {what} particle at {at:?} (at least l0 = {spacing} m); move the drop region clear of the walls and obstacles")]
    NotClear { name: String, what: &'static str, distance: f64, at: [f64; 3], spacing: f64 },
    #[error("too many bodies: {count} (at most 65534 with the gates)")]
    TooMany { count: usize },
}

/// The farthest particle of a body from its centre of mass, plus l0 / 2 (the particle's half
/// width): no point of its particles' cubes lies farther.
pub fn reach(body: &RigidBody, spacing: f64) -> f64 {
    body.offsets.iter().map(|o| o.length()).fold(0.0, f64::max) + 0.5 * spacing
}

/// `count` copies of `block` (its pose and velocities ignored), named `name_001`, ..., at the
/// slots of the drop region, lowest row first, then along y, then along x, each turned by an
/// orientation drawn from `seed`. The region must hold each copy whole.
pub fn lay(block: &RigidBody, name: &str, count: usize, region: &Box3, seed: u64, spacing: f64) -> Result<Vec<RigidBody>, ArmourError> {
    let reach = reach(block, spacing);
    let pitch = 2.0 * reach + spacing;
    let size = region.max - region.min;
    let along = |len: f64| if len >= 2.0 * reach { ((len - 2.0 * reach) / pitch).floor() as usize + 1 } else { 0 };
    let (nx, ny, nz) = (along(size.x), along(size.y), along(size.z));
    let slots = nx * ny * nz;
    if count == 0 {
        return Ok(Vec::new());
    }
    if slots < count {
        return Err(ArmourError::TooFewSlots { slots, count, pitch, reach });
    }
    // Centre the rows in the region across x and y; the lowest row at the bottom.
    let start = DVec3::new(
        region.min.x + 0.5 * (size.x - (nx - 1) as f64 * pitch),
        region.min.y + 0.5 * (size.y - (ny - 1) as f64 * pitch),
        region.min.z + reach,
    );
    let mut rng = SplitMix64(seed);
    let width = (count.max(1) as f64).log10().floor() as usize + 1;
    Ok((0..count)
        .map(|k| {
            let (i, j, l) = (k / ny % nx, k % ny, k / (nx * ny));
            let mut b = block.clone();
            b.name = format!("{name}_{:0w$}", k + 1, w = width.max(3));
            b.position = start + pitch * DVec3::new(i as f64, j as f64, l as f64);
            b.orientation = random_orientation(&mut rng);
            b.velocity = DVec3::ZERO;
            b.angular_velocity = DVec3::ZERO;
            b.springs.clear();
            b
        })
        .collect())
}

/// What to do with particles near the bodies being placed.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Clearance {
    /// Refuse a wall, dummy or body particle closer than l0 (bodies dropped in air).
    Refuse,
    /// Remove the fluid particles closer than l0; walls, dummies and other bodies may be closer
    /// (settled bodies rest on them).
    RemoveFluid,
}

/// Adds the particles of `bodies[first..]` at their poses (with their rigid velocities) to
/// `particles`, as bodies `first + 1, ...` (the particle group), with ids after the largest id
/// there. Returns how many fluid particles were removed.
pub fn place_bodies(
    particles: &mut Particles,
    bodies: &mut [RigidBody],
    first: usize,
    spacing: f64,
    clearance: Clearance,
) -> Result<usize, ArmourError> {
    if bodies.len() > 65534 {
        return Err(ArmourError::TooMany { count: bodies.len() });
    }
    // The new bodies' particles by cell of size l0, in body then particle order.
    let cell = |x: DVec3| (x / spacing).floor().as_i64vec3().to_array();
    let mut near: HashMap<[i64; 3], Vec<(DVec3, usize)>> = HashMap::new();
    for (b, body) in bodies.iter().enumerate().skip(first) {
        for k in 0..body.offsets.len() {
            let x = body.particle_state(k).0;
            near.entry(cell(x)).or_default().push((x, b));
        }
    }
    // The nearest new body particle closer than l0 to x, with its distance (bodies other than
    // `skip`, where x is one of body `skip`'s own particles).
    let closest = |x: DVec3, skip: Option<usize>| -> Option<(f64, usize)> {
        let c = cell(x);
        let mut best: Option<(f64, usize)> = None;
        for dz in -1..=1 {
            for dy in -1..=1 {
                for dx in -1..=1 {
                    for &(y, b) in near.get(&[c[0] + dx, c[1] + dy, c[2] + dz]).map(|v| v.as_slice()).unwrap_or(&[]) {
                        let d = (y - x).length();
                        if Some(b) != skip && d < spacing && best.is_none_or(|(e, _)| d < e) {
                            best = Some((d, b));
                        }
                    }
                }
            }
        }
        best
    };
    let mut removed = 0;
    if clearance == Clearance::Refuse {
        for i in 0..particles.len() {
            if let Some((d, b)) = closest(particles.pos[i], None) {
                let x = particles.pos[i];
                return Err(ArmourError::NotClear {
                    name: bodies[b].name.clone(),
                    what: particles.kind[i].name(),
                    distance: d,
                    at: x.to_array(),
                    spacing,
                });
            }
        }
        for (b, body) in bodies.iter().enumerate().skip(first) {
            for k in 0..body.offsets.len() {
                let x = body.particle_state(k).0;
                if let Some((d, _)) = closest(x, Some(b)) {
                    return Err(ArmourError::NotClear {
                        name: body.name.clone(),
                        what: "another block's",
                        distance: d,
                        at: x.to_array(),
                        spacing,
                    });
                }
            }
        }
    } else {
        let keep: Vec<u32> = (0..particles.len())
            .filter(|&i| particles.kind[i] != Kind::Fluid || closest(particles.pos[i], None).is_none())
            .map(|i| i as u32)
            .collect();
        removed = particles.len() - keep.len();
        particles.select(&keep);
    }
    let mut next = particles.id.iter().map(|&i| i + 1).max().unwrap_or(0);
    for (b, body) in bodies.iter_mut().enumerate().skip(first) {
        body.first_id = next;
        for k in 0..body.offsets.len() {
            let (x, u) = body.particle_state(k);
            particles.push_moving(x, u, Kind::Rigid, (b + 1) as u16, next);
            next += 1;
        }
    }
    Ok(removed)
}

/// When a settling phase ends.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct SettleOptions {
    /// Every block's fastest point slower than this (m/s)...
    pub speed: f64,
    /// ...for this long without a break (s) ends it...
    pub quiet_time: f64,
    /// ...or this much time in all (s), settled or not.
    pub max_time: f64,
}

impl Default for SettleOptions {
    fn default() -> SettleOptions {
        SettleOptions { speed: 1e-3, quiet_time: 0.2, max_time: 5.0 }
    }
}

/// How a settling phase ended.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct SettleReport {
    /// Whether every block was slower than the speed for the quiet time.
    pub settled: bool,
    /// Time the phase took (s) and its steps.
    pub time: f64,
    pub steps: u64,
    /// The fastest point of any block at the end (m/s).
    pub max_speed: f64,
}

/// The speed of a body's fastest point: |V| + |omega| times its reach.
pub fn fastest_point(body: &RigidBody, reach: f64) -> f64 {
    body.velocity.length() + body.angular_velocity.length() * reach
}

/// Steps a simulation of the scene without its water until the bodies rest (see
/// [`SettleOptions`]), then stops them: velocities zero, contact springs kept (see
/// [`carry_springs`] for taking them into the scene with water). The steps are the run's own, so the blocks rest on the
/// same contacts and wall-particle pressures as they will in the water (a phase with contacts
/// and gravity alone left them 8 to 10 mm and 10 to 15 degrees from where the full step then
/// took them, measured on four tetrapods at l0 = 10 mm; docs/armour.md).
pub fn settle(sim: &mut Simulation, options: &SettleOptions) -> Result<SettleReport, StepError> {
    let dt = sim.params.dt;
    let reaches: Vec<f64> = sim.state.bodies.iter().map(|b| reach(b, sim.params.spacing)).collect();
    let (mut quiet, mut steps) = (0.0, 0u64);
    let max_steps = (options.max_time / dt).ceil() as u64;
    let mut report = SettleReport { settled: false, time: 0.0, steps: 0, max_speed: 0.0 };
    while steps < max_steps {
        sim.advance()?;
        steps += 1;
        let speed = sim.state.bodies.iter().zip(&reaches).map(|(b, &r)| fastest_point(b, r)).fold(0.0, f64::max);
        report.max_speed = speed;
        quiet = if speed < options.speed { quiet + dt } else { 0.0 };
        if quiet >= options.quiet_time {
            report.settled = true;
            break;
        }
    }
    report.steps = steps;
    report.time = steps as f64 * dt;
    for b in &mut sim.state.bodies {
        b.velocity = DVec3::ZERO;
        b.angular_velocity = DVec3::ZERO;
        b.contact_force = DVec3::ZERO;
        b.contact_torque = DVec3::ZERO;
    }
    Ok(report)
}

/// Carries the bodies' contact springs from the particles they settled among (`from`, where
/// body b's ids started at `old_first[b]`) to the particles they go on with (`to`, with the
/// bodies' first ids now): a body particle by its index in its body, a wall or dummy particle by
/// its position (the same lattice point in both sets, bit for bit), a tank face as it is. A
/// spring whose other particle is not in `to` is dropped. So the friction that held a block at
/// the end of the settling phase still holds it when the water comes.
pub fn carry_springs(bodies: &mut [RigidBody], old_first: &[u32], from: &Particles, to: &Particles) {
    let index: HashMap<u32, usize> = from.id.iter().enumerate().map(|(i, &id)| (id, i)).collect();
    let bits = |x: DVec3| [x.x.to_bits(), x.y.to_bits(), x.z.to_bits()];
    let fixed: HashMap<[u64; 3], u32> =
        (0..to.len()).filter(|&i| matches!(to.kind[i], Kind::Wall | Kind::Dummy)).map(|i| (bits(to.pos[i]), to.id[i])).collect();
    let new_first: Vec<u32> = bodies.iter().map(|b| b.first_id).collect();
    for (b, body) in bodies.iter_mut().enumerate() {
        let springs = std::mem::take(&mut body.springs);
        for mut s in springs {
            s.particle = s.particle - old_first[b] + new_first[b];
            if s.other <= crate::rigid_body::PLANE - 8 {
                let Some(&i) = index.get(&s.other) else { continue };
                let other = match from.kind[i] {
                    Kind::Rigid => {
                        let g = from.group[i] as usize - 1;
                        Some(s.other - old_first[g] + new_first[g])
                    }
                    Kind::Wall | Kind::Dummy => fixed.get(&bits(from.pos[i])).copied(),
                    Kind::Fluid => None,
                };
                let Some(other) = other else { continue };
                s.other = other;
            }
            body.springs.push(s);
        }
        body.springs.sort_unstable_by_key(crate::rigid_body::TangentialSpring::key);
    }
}

/// How far a block has moved from a pose: the displacement of its centre of mass (m) and the
/// angle of its rotation (rad, 0 to pi).
pub fn movement(body: &RigidBody, x0: DVec3, q0: DQuat) -> (f64, f64) {
    let r = body.orientation * q0.inverse();
    // The angle from the vector part (accurate near zero, where acos(w) is not).
    ((body.position - x0).length(), 2.0 * r.xyz().length().atan2(r.w.abs()))
}

/// A block's nominal size D_n = V^(1/3), V = M / rho_s (the CAD solid's volume with the default
/// mass), the size of the stability number H / (Delta D_n).
pub fn nominal_size(body: &RigidBody) -> f64 {
    (body.mass / body.density).cbrt()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cube_block(spacing: f64, n: usize) -> RigidBody {
        let mut pos = Vec::new();
        for k in 0..n {
            for j in 0..n {
                for i in 0..n {
                    pos.push(spacing * (DVec3::new(i as f64, j as f64, k as f64) + DVec3::splat(0.5)));
                }
            }
        }
        RigidBody::new("cube", &pos, 0, spacing, 2300.0, None, 0.6)
    }

    #[test]
    fn orientations_are_unit_and_spread_over_all_rotations() {
        let mut rng = SplitMix64(7);
        let q: Vec<DQuat> = (0..20000).map(|_| random_orientation(&mut rng)).collect();
        assert!(q.iter().all(|q| (q.length() - 1.0).abs() < 1e-12));
        // Uniform rotations turn the x axis uniformly over the sphere: each octant gets 1/8,
        // and the mean of z^2 is 1/3.
        let axes: Vec<DVec3> = q.iter().map(|q| *q * DVec3::X).collect();
        let mut octants = [0usize; 8];
        for a in &axes {
            octants[(a.x > 0.0) as usize + 2 * (a.y > 0.0) as usize + 4 * (a.z > 0.0) as usize] += 1;
        }
        for o in octants {
            assert!((o as f64 / 2500.0 - 1.0).abs() < 0.08, "{octants:?}");
        }
        let z2 = axes.iter().map(|a| a.z * a.z).sum::<f64>() / axes.len() as f64;
        assert!((z2 - 1.0 / 3.0).abs() < 0.01, "{z2}");
        // The rotation angle of a uniform rotation has density (1 - cos a) / pi: mean pi/2 + 2/pi.
        let mean = q.iter().map(|q| 2.0 * q.w.abs().min(1.0).acos()).sum::<f64>() / q.len() as f64;
        assert!((mean - (std::f64::consts::FRAC_PI_2 + 2.0 / std::f64::consts::PI)).abs() < 0.02, "{mean}");
        // The same seed, the same stream.
        let mut again = SplitMix64(7);
        assert_eq!(random_orientation(&mut again), q[0]);
    }

    #[test]
    fn laid_blocks_keep_clear_of_each_other_whatever_their_orientations() {
        let l0 = 0.01;
        let block = cube_block(l0, 4);
        let region = Box3 { min: DVec3::ZERO, max: DVec3::new(0.3, 0.2, 0.2) };
        let blocks = lay(&block, "cube", 10, &region, 3, l0).unwrap();
        assert_eq!(blocks.len(), 10);
        assert_eq!(blocks[9].name, "cube_010");
        // Brute force: every pair of particles of different blocks at least l0 apart, and
        // every particle inside the region.
        let pts: Vec<(usize, DVec3)> =
            blocks.iter().enumerate().flat_map(|(b, body)| (0..body.offsets.len()).map(move |k| (b, body.particle_state(k).0))).collect();
        for &(a, x) in &pts {
            assert!(region.contains(x), "{x:?}");
            for &(b, y) in &pts {
                if a != b {
                    assert!((x - y).length() >= l0, "blocks {a} and {b}");
                }
            }
        }
        // The lowest row first.
        let lowest = blocks[0].position.z;
        assert!(blocks.iter().all(|b| b.position.z >= lowest));
        assert!(lay(&block, "cube", 0, &Box3 { min: DVec3::ZERO, max: DVec3::splat(0.01) }, 3, l0).unwrap().is_empty());
        let err = lay(&block, "cube", 1000, &region, 3, l0).unwrap_err();
        assert!(matches!(err, ArmourError::TooFewSlots { count: 1000, .. }), "{err}");
    }

    #[test]
    fn placing_bodies_in_water_removes_the_fluid_they_cover_and_nothing_else() {
        let l0 = 0.01;
        let mut particles = Particles::default();
        for k in 0..12 {
            for j in 0..12 {
                for i in 0..12 {
                    particles.push(l0 * (DVec3::new(i as f64, j as f64, k as f64) + DVec3::splat(0.5)), Kind::Fluid, 0);
                }
            }
        }
        let before = particles.clone();
        let mut bodies = vec![cube_block(l0, 3)];
        bodies[0].position = DVec3::splat(0.06);
        bodies[0].orientation = DQuat::from_rotation_z(0.4) * DQuat::from_rotation_x(0.3);
        let removed = place_bodies(&mut particles, &mut bodies, 0, l0, Clearance::RemoveFluid).unwrap();
        let body: Vec<DVec3> = (0..27).map(|k| bodies[0].particle_state(k).0).collect();
        // Brute force: exactly the fluid points closer than l0 to a body particle are gone.
        let expect = before.pos.iter().filter(|x| body.iter().any(|y| (**x - *y).length() < l0)).count();
        assert_eq!(removed, expect);
        assert!(removed >= 27);
        assert_eq!(particles.len(), before.len() - removed + 27);
        assert_eq!(bodies[0].first_id, before.len() as u32);
        let ids: std::collections::HashSet<u32> = particles.id.iter().copied().collect();
        assert_eq!(ids.len(), particles.len());
        for i in 0..particles.len() {
            if particles.kind[i] == Kind::Fluid {
                assert!(body.iter().all(|y| (particles.pos[i] - *y).length() >= l0));
                assert_eq!(before.pos[particles.id[i] as usize], particles.pos[i]);
            }
        }
        // In air the same placement is refused, naming the block.
        let mut again = before.clone();
        let err = place_bodies(&mut again, &mut bodies, 0, l0, Clearance::Refuse).unwrap_err();
        assert!(matches!(err, ArmourError::NotClear { .. }), "{err}");
    }
}
