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
