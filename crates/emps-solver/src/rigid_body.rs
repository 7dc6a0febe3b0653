//! Rigid bodies made of particles: the passively moving solid model (METHOD.md section 7) with a
//! pose kept as centre of mass and unit quaternion, and a spring-dashpot contact with Coulomb
//! friction against walls and other bodies. Friction has a tangential spring per contact (the
//! Cundall-Strack model of DEM codes), so a block under a sideways load below the Coulomb limit
//! sticks instead of creeping; the springs' stretches are part of the body's state.
//!
//! Body particles take part in steps 1 to 6 like fluid, with mass `rho_s l0^3`. After the step,
//! the change of their momentum (less gravity) is the force the fluid exerted, F, with torque T
//! about the centre of mass. The body then moves as a rigid body of mass M and inertia I:
//!
//! ```text
//! V_G <- V_G + (F + F_contact) dt / M + g dt
//! L   <- L + (T + T_contact) dt,          omega = I_world^-1 L,   I_world = R I_body R^T
//! x_G <- x_G + V_G dt,   q <- exp(omega dt / 2) q,   r_k = x_G + R q_k,   u_k = V_G + omega x (r_k - x_G)
//! ```
//!
//! With M and I taken from the particles this is exactly the projection of METHOD.md section 7
//! (M = sum m_k, V_G = sum m_k u_k / M, L = sum m_k q_k x u_k, omega = I^-1 L); by default they come
//! from the CAD solid, so the block weighs the same at every resolution.

use glam::{DMat3, DQuat, DVec3};

/// One rigid body.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct RigidBody {
    pub name: String,
    /// Density rho_s (kg/m^3) of its particles (for their mass in steps 1 to 6).
    pub density: f64,
    /// Mass M (kg).
    pub mass: f64,
    /// Inertia tensor about the centre of mass in the body frame (kg m^2), row-major.
    pub inertia_body: [[f64; 3]; 3],
    /// Centre of mass (m).
    pub position: DVec3,
    /// Orientation: body frame to world.
    pub orientation: DQuat,
    /// Velocity of the centre of mass (m/s).
    pub velocity: DVec3,
    /// Angular velocity (rad/s).
    pub angular_velocity: DVec3,
    /// Body-frame offsets of its particles from the centre of mass, indexed by particle id minus
    /// `first_id` (ids of a body are consecutive).
    pub offsets: Vec<DVec3>,
    pub first_id: u32,
    /// Coulomb friction coefficient of its contacts.
    pub friction: f64,
    /// Fluid force and torque of the last step (N, N m), for output.
    pub fluid_force: DVec3,
    pub fluid_torque: DVec3,
    /// Contact force and torque of the last step.
    pub contact_force: DVec3,
    pub contact_torque: DVec3,
    /// Tangential springs of the contacts that held at the last step, sorted by key.
    #[serde(default)]
    pub springs: Vec<TangentialSpring>,
}

/// The tangential spring of one contact between a body particle and something else.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct TangentialSpring {
    /// Id of the body particle.
    pub particle: u32,
    /// Id of the other particle, or `PLANE - k` for face k of the tank.
    pub other: u32,
    /// Accumulated tangential displacement of the particle relative to the other (m).
    pub stretch: DVec3,
}

/// Contact keys of the tank's faces: `PLANE - k` for face k.
pub const PLANE: u32 = u32::MAX;

impl TangentialSpring {
    pub fn key(&self) -> (u32, u32) {
        (self.particle, self.other)
    }
}

impl RigidBody {
    /// A body at rest from particle positions (lattice points), with mass properties given (the
    /// CAD solid's) or None to take them from the particles (mass rho_s l0^3 each, each a cube).
    pub fn new(
        name: &str,
        positions: &[DVec3],
        first_id: u32,
        spacing: f64,
        density: f64,
        mass_properties: Option<(f64, DVec3, DMat3)>,
        friction: f64,
    ) -> RigidBody {
        let (mass, com, inertia) = mass_properties.unwrap_or_else(|| particle_mass_properties(positions, spacing, density));
        let offsets = positions.iter().map(|p| *p - com).collect();
        let t = inertia.transpose();
        RigidBody {
            name: name.to_string(),
            density,
            mass,
            inertia_body: [t.x_axis.to_array(), t.y_axis.to_array(), t.z_axis.to_array()],
            position: com,
            orientation: DQuat::IDENTITY,
            velocity: DVec3::ZERO,
            angular_velocity: DVec3::ZERO,
            offsets,
            first_id,
            friction,
            fluid_force: DVec3::ZERO,
            fluid_torque: DVec3::ZERO,
            contact_force: DVec3::ZERO,
            contact_torque: DVec3::ZERO,
            springs: Vec::new(),
        }
    }

    /// The stretch of the spring of contact `key` at the last step (zero for a new contact).
    pub fn stretch(&self, key: (u32, u32)) -> DVec3 {
        self.springs.binary_search_by_key(&key, TangentialSpring::key).map(|k| self.springs[k].stretch).unwrap_or(DVec3::ZERO)
    }

    pub fn inertia_body_matrix(&self) -> DMat3 {
        DMat3::from_cols_array_2d(&self.inertia_body).transpose()
    }

    /// World-frame inertia R I R^T.
    pub fn inertia_world(&self) -> DMat3 {
        let r = DMat3::from_quat(self.orientation);
        r * self.inertia_body_matrix() * r.transpose()
    }

    /// Angular momentum about the centre of mass.
    pub fn angular_momentum(&self) -> DVec3 {
        self.inertia_world() * self.angular_velocity
    }

    /// Position and velocity of the particle with this offset index.
    #[inline]
    pub fn particle_state(&self, k: usize) -> (DVec3, DVec3) {
        let q = self.orientation * self.offsets[k];
        (self.position + q, self.velocity + self.angular_velocity.cross(q))
    }

    /// Advances the body by dt under `force` and `torque` (about the centre of mass) plus gravity.
    /// The angular momentum is advanced, then the orientation by the rotation omega dt.
    pub fn integrate(&mut self, force: DVec3, torque: DVec3, gravity: DVec3, dt: f64) {
        self.velocity += force * (dt / self.mass) + gravity * dt;
        let l = self.angular_momentum() + torque * dt;
        self.angular_velocity = self.inertia_world().inverse() * l;
        self.position += self.velocity * dt;
        let angle = self.angular_velocity.length() * dt;
        if angle > 0.0 {
            let axis = self.angular_velocity / self.angular_velocity.length();
            self.orientation = (DQuat::from_axis_angle(axis, angle) * self.orientation).normalize();
            // Keep L: the new orientation changes I_world, so recompute omega from the same L.
            self.angular_velocity = self.inertia_world().inverse() * l;
        }
    }
}

/// Mass, centre of mass and inertia about it of cubic particles of one density (the particle-set
/// mass properties of the pre-processor, times the density).
pub fn particle_mass_properties(positions: &[DVec3], spacing: f64, density: f64) -> (f64, DVec3, DMat3) {
    let m = emps_geometry::particle_mass_properties(positions, spacing);
    (m.volume * density, m.centre_of_mass, m.inertia_matrix() * density)
}

/// Contact parameters, sized from the body's mass and the time step (see [`spring_dashpot`]).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ContactModel {
    /// Normal stiffness per particle pair (N/m).
    pub stiffness: f64,
    /// Tangential stiffness per pair (N/m): 2/7 of the normal one, the ratio of DEM practice.
    pub tangential_stiffness: f64,
    /// Normal and tangential damping per pair (N s/m).
    pub damping: f64,
    /// Coulomb coefficient.
    pub friction: f64,
    /// Pairs closer than this touch (m): the lattice spacing.
    pub distance: f64,
}

impl ContactModel {
    /// Stiffness such that the body on `pairs` simultaneous contacts oscillates at
    /// `0.2 / dt` (well inside the explicit limit), damped at half the critical rate.
    pub fn sized(mass: f64, dt: f64, pairs: usize, friction: f64, spacing: f64) -> ContactModel {
        let omega = 0.2 / dt;
        let k_total = mass * omega * omega;
        let stiffness = k_total / pairs.max(1) as f64;
        let damping = 2.0 * 0.5 * (k_total * mass).sqrt() / pairs.max(1) as f64;
        ContactModel { stiffness, tangential_stiffness: stiffness * 2.0 / 7.0, damping, friction, distance: spacing }
    }
}

/// The contact of a body particle with another particle at `d` (d = r_other - r_k), relative
/// velocity `v` = u_other - u_k, touching closer than `model.distance`: the force on the body
/// particle and the new stretch of its tangential spring (`None` when they do not touch).
#[inline]
pub fn contact_force(model: &ContactModel, d: DVec3, v: DVec3, stretch: DVec3, dt: f64) -> Option<(DVec3, DVec3)> {
    let r = d.length();
    if r >= model.distance || r == 0.0 {
        return None;
    }
    Some(spring_dashpot(model, model.distance - r, -d / r, -v, stretch, dt))
}

/// Force on a body particle pressed `overlap` into something along the unit normal `n` (pointing
/// from the contact towards the particle), with velocity `v` relative to it, and the new stretch
/// of the contact's tangential spring (`stretch` is the last step's):
///
/// ```text
/// F_n = max(k_n overlap - c v.n, 0) n
/// s   = (s_old - (s_old.n) n) + v_t dt,     F_t = -k_t s - c v_t
/// |F_t| > mu |F_n|:  F_t <- mu |F_n| F_t / |F_t|,  s <- -(F_t + c v_t) / k_t     (sliding)
/// ```
#[inline]
pub fn spring_dashpot(model: &ContactModel, overlap: f64, n: DVec3, v: DVec3, stretch: DVec3, dt: f64) -> (DVec3, DVec3) {
    let vn = v.dot(n);
    let normal = (model.stiffness * overlap - model.damping * vn).max(0.0);
    let vt = v - vn * n;
    let mut s = stretch - stretch.dot(n) * n + vt * dt;
    let mut friction = -model.tangential_stiffness * s - model.damping * vt;
    let limit = model.friction * normal;
    let f = friction.length();
    if f > limit {
        friction *= if f > 0.0 { limit / f } else { 0.0 };
        s = -(friction + model.damping * vt) / model.tangential_stiffness;
    }
    (normal * n + friction, s)
}
