//! Moving walls with a prescribed motion (the study's partition plate).

use glam::DVec3;

/// A group of wall (and dummy) particles that starts moving at `start_time` with `velocity`
/// and stops after travelling `travel` metres.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Gate {
    /// Velocity while moving (m/s).
    pub velocity: DVec3,
    /// When it starts (s).
    pub start_time: f64,
    /// How far it moves before it stops (m).
    pub travel: f64,
}

impl Gate {
    /// When it stops (s).
    pub fn end_time(&self) -> f64 {
        let speed = self.velocity.length();
        if speed > 0.0 {
            self.start_time + self.travel / speed
        } else {
            self.start_time
        }
    }

    /// Velocity during the step that starts at `t` and lasts `dt`: the gate moves during the
    /// steps that start in [start_time, end_time), so it covers `travel` to within one step.
    pub fn velocity_at(&self, t: f64, dt: f64) -> DVec3 {
        let end = self.end_time();
        if t + 0.5 * dt >= self.start_time && t + 0.5 * dt < end {
            self.velocity
        } else {
            DVec3::ZERO
        }
    }

    /// How far the gate has moved after `steps` steps of `dt` (the sum of the velocities of
    /// [`velocity_at`](Self::velocity_at) over those steps, times dt).
    pub fn displacement(&self, steps: u64, dt: f64) -> DVec3 {
        // The first step k whose midpoint k dt + dt / 2 is at or after t.
        let first_at = |t: f64| {
            let at = |k: u64| k as f64 * dt + 0.5 * dt >= t;
            let mut k = (t / dt - 0.5).ceil().clamp(0.0, 1e18) as u64;
            while k > 0 && at(k - 1) {
                k -= 1;
            }
            while !at(k) {
                k += 1;
            }
            k
        };
        let (a, b) = (first_at(self.start_time), first_at(self.end_time()));
        let moving = steps.clamp(a, b.max(a)) - a;
        self.velocity * dt * moving as f64
    }
}

/// What a paddle's signal gives: its stroke at the still-water level (m), or, for a flap driven
/// by a lab signal, its angle (rad).
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub enum Signal {
    /// A sum of sines (regular waves, a JONSWAP sea): stroke (m).
    Sines(crate::waves::Sines),
    /// Goring's solitary-wave motion: stroke (m).
    Solitary(crate::waves::Solitary),
    /// A table of times (s, increasing) and strokes (m) or angles (rad), linear between the
    /// rows, the first value before the first time and the last after the last, taken relative
    /// to the value at t = 0 (so the paddle starts where it was built).
    Table { time: Vec<f64>, value: Vec<f64>, angle: bool },
}

impl Signal {
    fn raw(&self, t: f64) -> f64 {
        match self {
            Signal::Sines(s) => s.stroke(t),
            Signal::Solitary(s) => s.stroke(t),
            Signal::Table { time, value, .. } => {
                if t <= time[0] {
                    return value[0];
                }
                let i = time.partition_point(|&x| x <= t);
                if i >= time.len() {
                    return value[value.len() - 1];
                }
                let (t0, t1) = (time[i - 1], time[i]);
                value[i - 1] + (value[i] - value[i - 1]) * (t - t0) / (t1 - t0)
            }
        }
    }

    /// The signal at motion time t (s from the paddle's start), less its value at 0.
    pub fn at(&self, t: f64) -> f64 {
        match self {
            Signal::Table { .. } => self.raw(t.max(0.0)) - self.raw(0.0),
            _ => self.raw(t),
        }
    }

    /// A bound on |at(t)| over all t.
    pub fn bound(&self) -> f64 {
        match self {
            Signal::Sines(s) => s.bound(),
            Signal::Solitary(s) => s.full_stroke(),
            Signal::Table { value, .. } => {
                let v0 = self.raw(0.0);
                value.iter().map(|v| (v - v0).abs()).fold(0.0, f64::max)
            }
        }
    }

    /// The least and greatest at(t) can be (bounds: the sum of a sum's amplitudes).
    pub fn range(&self) -> (f64, f64) {
        match self {
            Signal::Sines(s) => (-s.bound(), s.bound()),
            Signal::Solitary(s) => (0.0, s.full_stroke()),
            Signal::Table { value, .. } => {
                let v0 = self.raw(0.0);
                value.iter().fold((0.0f64, 0.0f64), |(lo, hi), v| (lo.min(v - v0), hi.max(v - v0)))
            }
        }
    }

    /// Whether the signal is an angle rather than a stroke.
    pub fn is_angle(&self) -> bool {
        matches!(self, Signal::Table { angle: true, .. })
    }
}

/// A wave maker: a plate of wall particles moved by a signal, as a piston (translation along
/// `direction`) or a flap (rotation about a horizontal hinge line across `direction`).
///
/// Over the step from t to t + dt each of its particles gets the velocity that carries it from
/// where it is to where the motion puts it at t + dt: `(s(t + dt) - s(t)) / dt` along `direction`
/// for a piston; `(h + R(dtheta)(x - h) - x) / dt` for a flap, R the rotation by
/// dtheta = theta(t + dt) - theta(t) about the hinge line through h. The particles of a flap so
/// move at their own speeds, growing with the distance from the hinge; the plate moves as a rigid
/// whole and lands where the signal says at each step (to rounding).
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Paddle {
    /// The way the waves go (a horizontal unit vector): the paddle's positive stroke.
    pub direction: DVec3,
    /// Flap: a point of the hinge line (its axis is up x direction); None for a piston.
    pub hinge: Option<DVec3>,
    /// Flap: from the hinge up to the still-water level (m), for the angle of a stroke.
    pub arm: f64,
    /// Unit vector against gravity.
    pub up: DVec3,
    /// When the motion starts (s).
    pub start_time: f64,
    pub signal: Signal,
}

impl Paddle {
    /// The stroke (m, piston) or angle (rad, flap) at simulated time t.
    pub fn offset(&self, t: f64) -> f64 {
        let v = self.signal.at(t - self.start_time);
        match self.hinge {
            Some(_) if !self.signal.is_angle() => (v / self.arm).atan(),
            _ => v,
        }
    }

    /// Where the point at `x` at time `t0` is at `t1`.
    pub fn carry(&self, x: DVec3, t0: f64, t1: f64) -> DVec3 {
        self.displaced(x, self.offset(t1) - self.offset(t0))
    }

    /// Where the point at `x` goes when the stroke (piston, m) or angle (flap, rad) grows by
    /// `change`.
    pub fn displaced(&self, x: DVec3, change: f64) -> DVec3 {
        match self.hinge {
            None => x + self.direction * change,
            Some(h) => {
                let axis = self.up.cross(self.direction).normalize();
                h + glam::DQuat::from_axis_angle(axis, change) * (x - h)
            }
        }
    }
}

/// A wall with a prescribed motion: the study's gate, or a wave maker.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub enum Motion {
    Gate(Gate),
    Paddle(Paddle),
}

impl Motion {
    /// Where the point of the wall at `x0` at t = 0 is after `steps` steps of `dt`.
    pub fn position(&self, x0: DVec3, steps: u64, dt: f64) -> DVec3 {
        match self {
            Motion::Gate(g) => x0 + g.displacement(steps, dt),
            Motion::Paddle(p) => p.carry(x0, 0.0, steps as f64 * dt),
        }
    }

    /// The wall's translation after `steps` steps, where it only translates (None for a flap).
    pub fn translation(&self, steps: u64, dt: f64) -> Option<DVec3> {
        match self {
            Motion::Paddle(Paddle { hinge: Some(_), .. }) => None,
            _ => Some(self.position(DVec3::ZERO, steps, dt)),
        }
    }

    /// When it starts moving (s).
    pub fn start_time(&self) -> f64 {
        match self {
            Motion::Gate(g) => g.start_time,
            Motion::Paddle(p) => p.start_time,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::waves::{Maker, Sines};

    fn flap(signal: Signal) -> Paddle {
        Paddle { direction: DVec3::X, hinge: Some(DVec3::new(0.1, 0.0, 0.0)), arm: 0.3, up: DVec3::Z, start_time: 0.5, signal }
    }

    #[test]
    fn a_flap_turns_its_top_towards_the_water() {
        let p = flap(Signal::Table { time: vec![0.0, 1.0], value: vec![0.0, 0.1], angle: true });
        assert_eq!(p.offset(0.4), 0.0);
        assert!((p.offset(1.0) - 0.05).abs() < 1e-15);
        let top = DVec3::new(0.1, 0.05, 0.3);
        let moved = p.carry(top, 0.0, 1.5);
        // 0.1 rad about the hinge: x grows by 0.3 sin(0.1), z shrinks, y stays.
        assert!((moved - DVec3::new(0.1 + 0.3 * 0.1f64.sin(), 0.05, 0.3 * 0.1f64.cos())).length() < 1e-14, "{moved}");
        // The hinge line itself does not move.
        assert!((p.carry(DVec3::new(0.1, 0.2, 0.0), 0.0, 1.5) - DVec3::new(0.1, 0.2, 0.0)).length() < 1e-15);
        // A stroke signal gives the angle whose tangent is stroke over arm.
        let s = Sines { amplitude: vec![0.02], omega: vec![3.0], phase: vec![0.0], ramp: 0.0 };
        let q = flap(Signal::Sines(s.clone()));
        let t = 1.2;
        assert!((q.offset(t) - (s.stroke(t - 0.5) / 0.3).atan()).abs() < 1e-15);
        assert!(Motion::Paddle(q).translation(3, 0.1).is_none());
    }

    #[test]
    fn steps_of_a_piston_add_up_to_its_stroke() {
        let s = Sines::regular(Maker::Piston, 0.04, 1.0, 0.3, 9.81, 2.0);
        let p = Paddle { direction: DVec3::X, hinge: None, arm: 0.0, up: DVec3::Z, start_time: 0.0, signal: Signal::Sines(s.clone()) };
        let dt = 1e-3;
        let mut x = DVec3::new(0.02, 0.0, 0.1);
        for n in 0..3000 {
            x = p.carry(x, n as f64 * dt, (n + 1) as f64 * dt);
        }
        assert!((x.x - 0.02 - s.stroke(3.0)).abs() < 1e-12);
        assert!((Motion::Paddle(p).position(DVec3::new(0.02, 0.0, 0.1), 3000, dt) - x).length() < 1e-12);
    }

    #[test]
    fn a_table_starts_from_its_value_at_zero_and_holds_its_ends() {
        let s = Signal::Table { time: vec![-1.0, 0.5, 1.5], value: vec![0.01, 0.03, -0.01], angle: false };
        assert!((s.at(0.0)).abs() < 1e-15);
        assert!((s.at(0.5) - (0.03 - (0.01 + 0.02 * 1.0 / 1.5))).abs() < 1e-15);
        assert!((s.at(5.0) - (-0.01 - (0.01 + 0.02 / 1.5))).abs() < 1e-15);
        assert!((s.bound() - (0.01 + 0.02 / 1.5 + 0.01)).abs() < 1e-15);
    }
}
