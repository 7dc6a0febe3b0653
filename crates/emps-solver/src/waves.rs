//! Wave theory for the wave makers and for reading the waves they make: linear dispersion, the
//! first-order wavemaker transfer functions (Biesel), Goring's solitary-wave paddle motion, a
//! JONSWAP sea as a sum of sines, zero-crossing analysis of a gauge record, and the separation of
//! incident and reflected waves from two gauges (Goda and Suzuki 1976). No I/O.
//!
//! Conventions: `d` is the still-water depth (m), `k` the wavenumber (rad/m), `omega` the angular
//! frequency (rad/s), `g` the magnitude of gravity (m/s^2). A paddle's stroke is its horizontal
//! displacement at the still-water level, peak to peak `S`; a wave's height `H` is crest to
//! trough.

use std::f64::consts::PI;

use thiserror::Error;

/// Why a wave cannot be made as asked.
#[non_exhaustive]
#[derive(Debug, Error, PartialEq)]
pub enum WaveError {
    #[error("{what} must be a positive number, got {value}")]
    NotPositive { what: &'static str, value: f64 },
    #[error("H / L = {steepness:.4} is beyond the breaking limit 0.142 tanh(kd) = {limit:.4} (Miche) for H = {height} m, L = {length:.4} m in d = {depth} m")]
    TooSteep { steepness: f64, limit: f64, height: f64, length: f64, depth: f64 },
    #[error("H / d = {ratio:.3} is beyond the depth-limited breaking ratio {limit} (H = {height} m in d = {depth} m)")]
    TooHigh { ratio: f64, limit: f64, height: f64, depth: f64 },
    #[error("the wavelength {length:.4} m is only {per:.1} particle spacings (l0 = {spacing} m); at least {need} are needed: a longer period or a finer spacing")]
    TooShort { length: f64, per: f64, spacing: f64, need: f64 },
    #[error("gamma = {0} must be at least 1 (1 is the Pierson-Moskowitz spectrum, 3.3 the mean JONSWAP)")]
    Gamma(f64),
}

/// Depth-limited breaking ratio H / d used to refuse waves (McCowan's 0.78).
pub const BREAKING_RATIO: f64 = 0.78;
/// Fewest particle spacings per wavelength accepted.
pub const MIN_SPACINGS_PER_WAVELENGTH: f64 = 20.0;

/// The wavenumber of linear waves of angular frequency `omega` in depth `d`:
/// `omega^2 = g k tanh(k d)`, by Newton's method from Fenton's explicit approximation.
pub fn wavenumber(omega: f64, d: f64, g: f64) -> f64 {
    let k0 = omega * omega / g;
    // Eckart's approximation as the start; Newton converges in a few steps from there.
    let mut k = k0 / (k0 * d).tanh().sqrt().max(1e-300);
    for _ in 0..100 {
        let t = (k * d).tanh();
        let f = g * k * t - omega * omega;
        let df = g * t + g * k * d * (1.0 - t * t);
        let step = f / df;
        k -= step;
        if step.abs() <= 1e-15 * k {
            break;
        }
    }
    k
}

/// Kind of wave maker, for the transfer function.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub enum Maker {
    /// A plate moving as a whole: the same displacement at every depth.
    Piston,
    /// A plate rotating about a horizontal hinge `hinge` metres above the floor (0 <= hinge < d):
    /// displacement growing linearly from the hinge to the still-water level.
    Flap { hinge: f64 },
}

/// First-order wavemaker theory (Biesel 1951; Dean and Dalrymple 1991, section 6.2): the ratio
/// H / S of the progressive wave's height to the stroke, for a paddle whose displacement over
/// depth is `S/2 f(z)` with f = 1 at the still-water level:
///
/// ```text
/// H / S = 4 sinh(kd) / (sinh(2kd) + 2kd) * integral_{-d}^{0} f(z) k cosh(k (d + z)) dz
/// piston (f = 1):                 4 sinh^2(kd) / (sinh(2kd) + 2kd)
/// flap, hinge l above the floor:  4 sinh(kd) / (sinh(2kd) + 2kd) * (sinh(kd) - (cosh(kd) - cosh(kl)) / (k (d - l)))
/// ```
pub fn height_to_stroke(maker: Maker, k: f64, d: f64) -> f64 {
    let kd = k * d;
    let front = 4.0 * kd.sinh() / ((2.0 * kd).sinh() + 2.0 * kd);
    let integral = match maker {
        Maker::Piston => kd.sinh(),
        Maker::Flap { hinge } => kd.sinh() - (kd.cosh() - (k * hinge).cosh()) / (k * (d - hinge)),
    };
    front * integral
}

/// A regular wave of height `height` and period `period` in depth `depth`, checked against the
/// breaking limits and the resolution `spacing`. Returns (k, wavelength).
pub fn check_regular(height: f64, period: f64, depth: f64, g: f64, spacing: f64) -> Result<(f64, f64), WaveError> {
    for (what, value) in [("the wave height", height), ("the period", period), ("the depth", depth)] {
        if !(value.is_finite() && value > 0.0) {
            return Err(WaveError::NotPositive { what, value });
        }
    }
    let k = wavenumber(2.0 * PI / period, depth, g);
    let length = 2.0 * PI / k;
    if height / depth > BREAKING_RATIO {
        return Err(WaveError::TooHigh { ratio: height / depth, limit: BREAKING_RATIO, height, depth });
    }
    let limit = 0.142 * (k * depth).tanh();
    if height / length > limit {
        return Err(WaveError::TooSteep { steepness: height / length, limit, height, length, depth });
    }
    check_length(length, spacing)?;
    Ok((k, length))
}

fn check_length(length: f64, spacing: f64) -> Result<(), WaveError> {
    if length / spacing < MIN_SPACINGS_PER_WAVELENGTH {
        return Err(WaveError::TooShort { length, per: length / spacing, spacing, need: MIN_SPACINGS_PER_WAVELENGTH });
    }
    Ok(())
}

/// A paddle stroke as a sum of sines, `s(t) = ramp(t) sum_i X_i sin(omega_i t + phase_i)` (m), with
/// the half-cosine ramp `ramp(t) = (1 - cos(pi t / T_r)) / 2` over the first `ramp` seconds
/// (start at rest, no jerk); a regular wave is one term.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Sines {
    pub amplitude: Vec<f64>,
    pub omega: Vec<f64>,
    pub phase: Vec<f64>,
    /// Ramp duration (s).
    pub ramp: f64,
}

impl Sines {
    /// The stroke of a regular wave of height H and period T in depth d from the paddle's
    /// transfer function: X = (H / 2) / (H / S).
    pub fn regular(maker: Maker, height: f64, period: f64, depth: f64, g: f64, ramp: f64) -> Sines {
        let omega = 2.0 * PI / period;
        let k = wavenumber(omega, depth, g);
        Sines { amplitude: vec![0.5 * height / height_to_stroke(maker, k, depth)], omega: vec![omega], phase: vec![0.0], ramp }
    }

    pub fn stroke(&self, t: f64) -> f64 {
        if t <= 0.0 {
            return 0.0;
        }
        let r = if t < self.ramp { 0.5 * (1.0 - (PI * t / self.ramp).cos()) } else { 1.0 };
        let mut s = 0.0;
        for i in 0..self.amplitude.len() {
            s += self.amplitude[i] * (self.omega[i] * t + self.phase[i]).sin();
        }
        r * s
    }

    /// A bound on |stroke| (the sum of the amplitudes).
    pub fn bound(&self) -> f64 {
        self.amplitude.iter().map(|a| a.abs()).sum()
    }
}

/// JONSWAP spectral density (m^2 s) at frequency `f` (Hz) for peak frequency `fp`, up to the
/// factor that sets Hs: `f^-5 exp(-5/4 (fp/f)^4) gamma^exp(-(f - fp)^2 / (2 sigma^2 fp^2))`,
/// sigma = 0.07 below the peak and 0.09 above.
pub fn jonswap_shape(f: f64, fp: f64, gamma: f64) -> f64 {
    let sigma = if f <= fp { 0.07 } else { 0.09 };
    let r = (-(f - fp).powi(2) / (2.0 * sigma * sigma * fp * fp)).exp();
    f.powi(-5) * (-1.25 * (fp / f).powi(4)).exp() * gamma.powf(r)
}

/// A JONSWAP sea of significant height `hs` (4 sqrt(m0)) and peak period `tp` as `components`
/// sines at equally spaced frequencies from 0.5 fp to 2.5 fp (the bin centres), amplitudes
/// sqrt(2 S(f) df) scaled so that 4 sqrt(sum a^2 / 2) = hs, phases uniform in [0, 2 pi) from
/// `seed` (SplitMix64, so the same seed gives the same sea everywhere). The strokes follow from
/// each component's transfer function. Returns the stroke and the components' wave amplitudes.
#[allow(clippy::too_many_arguments)]
pub fn jonswap(
    maker: Maker,
    hs: f64,
    tp: f64,
    gamma: f64,
    depth: f64,
    g: f64,
    components: usize,
    seed: u64,
    ramp: f64,
    spacing: f64,
) -> Result<(Sines, Vec<f64>), WaveError> {
    for (what, value) in [("hs", hs), ("tp", tp), ("the depth", depth)] {
        if !(value.is_finite() && value > 0.0) {
            return Err(WaveError::NotPositive { what, value });
        }
    }
    if !(gamma.is_finite() && gamma >= 1.0) {
        return Err(WaveError::Gamma(gamma));
    }
    if hs / depth > BREAKING_RATIO {
        return Err(WaveError::TooHigh { ratio: hs / depth, limit: BREAKING_RATIO, height: hs, depth });
    }
    let n = components.max(1);
    let fp = 1.0 / tp;
    let (f0, f1) = (0.5 * fp, 2.5 * fp);
    let df = (f1 - f0) / n as f64;
    let mut rng = crate::armour::SplitMix64(seed);
    let mut raw = Vec::with_capacity(n);
    let (mut omega, mut phase) = (Vec::with_capacity(n), Vec::with_capacity(n));
    for i in 0..n {
        let f = f0 + (i as f64 + 0.5) * df;
        raw.push((2.0 * jonswap_shape(f, fp, gamma) * df).sqrt());
        omega.push(2.0 * PI * f);
        phase.push(2.0 * PI * rng.unit());
    }
    // The shortest component must be resolved too.
    check_length(2.0 * PI / wavenumber(2.0 * PI * f1, depth, g), spacing)?;
    let m0: f64 = raw.iter().map(|a| 0.5 * a * a).sum();
    let scale = hs / (4.0 * m0.sqrt());
    let waves: Vec<f64> = raw.iter().map(|a| a * scale).collect();
    let amplitude = waves.iter().zip(&omega).map(|(a, w)| a / height_to_stroke(maker, wavenumber(*w, depth, g), depth)).collect();
    Ok((Sines { amplitude, omega, phase, ramp }, waves))
}

/// Goring's (1978) piston motion for a solitary wave of height H in depth d: the paddle follows
/// the water's depth-averaged speed, `dX/dt = c eta / (d + eta)`, which integrates to
///
/// ```text
/// X(tau) = (H / (kappa d)) tanh(kappa (c tau - X(tau))),  kappa = sqrt(3 H / (4 d^3)),  c = sqrt(g (d + H))
/// ```
///
/// solved by Newton's method at each time. The motion starts at t = 0 where
/// kappa (c tau - X) = -3.8 (tanh = -0.999) and covers the stroke S = 2 H / (kappa d).
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Solitary {
    pub height: f64,
    pub depth: f64,
    pub kappa: f64,
    pub celerity: f64,
    /// tau = t - centre.
    pub centre: f64,
}

impl Solitary {
    pub fn new(height: f64, depth: f64, g: f64) -> Result<Solitary, WaveError> {
        for (what, value) in [("the wave height", height), ("the depth", depth)] {
            if !(value.is_finite() && value > 0.0) {
                return Err(WaveError::NotPositive { what, value });
            }
        }
        if height / depth > BREAKING_RATIO {
            return Err(WaveError::TooHigh { ratio: height / depth, limit: BREAKING_RATIO, height, depth });
        }
        let kappa = (3.0 * height / (4.0 * depth.powi(3))).sqrt();
        let celerity = (g * (depth + height)).sqrt();
        let a = height / (kappa * depth);
        let x0 = -a * 3.8f64.tanh();
        let centre = (3.8 / kappa - x0) / celerity;
        Ok(Solitary { height, depth, kappa, celerity, centre })
    }

    fn x(&self, tau: f64) -> f64 {
        let a = self.height / (self.kappa * self.depth);
        let mut x = a * (self.kappa * self.celerity * tau).tanh();
        for _ in 0..60 {
            let th = (self.kappa * (self.celerity * tau - x)).tanh();
            let f = x - a * th;
            let df = 1.0 + a * self.kappa * (1.0 - th * th);
            let step = f / df;
            x -= step;
            if step.abs() <= 1e-15 * a {
                break;
            }
        }
        x
    }

    /// Paddle displacement from its start (m), 0 before t = 0.
    pub fn stroke(&self, t: f64) -> f64 {
        if t <= 0.0 {
            return 0.0;
        }
        self.x(t - self.centre) - self.x(-self.centre)
    }

    /// The whole stroke 2 H / (kappa d) (m).
    pub fn full_stroke(&self) -> f64 {
        2.0 * self.height / (self.kappa * self.depth)
    }

    /// The surface elevation of the analytic wave at distance `x` from the paddle's rest
    /// position at time t, its crest leaving the paddle at t = centre:
    /// `eta = H sech^2(kappa (x - c (t - centre)))`.
    pub fn elevation(&self, x: f64, t: f64) -> f64 {
        let s = 1.0 / (self.kappa * (x - self.celerity * (t - self.centre))).cosh();
        self.height * s * s
    }
}

/// One wave of a zero-crossing analysis.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CrossedWave {
    /// Time of the up-crossing that starts it (s).
    pub start: f64,
    pub height: f64,
    pub period: f64,
}

/// Zero up-crossing analysis of a surface elevation record `eta` (m) sampled at `times` (s),
/// about its mean: each wave runs from one up-crossing (interpolated linearly) to the next; its
/// height is the highest minus the lowest sample between.
pub fn zero_crossing(times: &[f64], eta: &[f64]) -> Vec<CrossedWave> {
    let n = times.len().min(eta.len());
    if n < 3 {
        return Vec::new();
    }
    let mean = eta[..n].iter().sum::<f64>() / n as f64;
    let mut ups: Vec<(usize, f64)> = Vec::new();
    for i in 1..n {
        let (a, b) = (eta[i - 1] - mean, eta[i] - mean);
        if a < 0.0 && b >= 0.0 {
            let t = times[i - 1] + (times[i] - times[i - 1]) * (-a / (b - a));
            ups.push((i, t));
        }
    }
    ups.windows(2)
        .map(|w| {
            let (i0, t0) = w[0];
            let (i1, t1) = w[1];
            let (lo, hi) = eta[i0 - 1..i1].iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(l, h), &e| (l.min(e), h.max(e)));
            CrossedWave { start: t0, height: hi - lo, period: t1 - t0 }
        })
        .collect()
}

/// Amplitudes of the incident and reflected waves of angular frequency `omega` from two gauges
/// `spacing` metres apart along the wave's direction (gauge 2 farther from the paddle), by Goda
/// and Suzuki (1976). Each record is fitted by `A cos(omega t) + B sin(omega t)` (least squares
/// with its mean) over the samples given (best over a whole number of periods). Returns
/// (incident amplitude, reflected amplitude), or None where `k spacing` is too close to a
/// multiple of pi (the method is singular there; choose the gauges 0.05 to 0.45 L apart).
pub fn incident_reflected(times: &[f64], eta1: &[f64], eta2: &[f64], omega: f64, k: f64, spacing: f64) -> Option<(f64, f64)> {
    let (a1, b1) = fit_harmonic(times, eta1, omega)?;
    let (a2, b2) = fit_harmonic(times, eta2, omega)?;
    let phi = k * spacing;
    let s = phi.sin();
    if s.abs() < 0.1 {
        return None;
    }
    let c = phi.cos();
    let incident = ((a2 - a1 * c - b1 * s).powi(2) + (b2 + a1 * s - b1 * c).powi(2)).sqrt() / (2.0 * s.abs());
    let reflected = ((a2 - a1 * c + b1 * s).powi(2) + (b2 - a1 * s - b1 * c).powi(2)).sqrt() / (2.0 * s.abs());
    Some((incident, reflected))
}

/// Least-squares fit of `m + A cos(omega t) + B sin(omega t)`; returns (A, B).
pub fn fit_harmonic(times: &[f64], eta: &[f64], omega: f64) -> Option<(f64, f64)> {
    let n = times.len().min(eta.len());
    if n < 4 {
        return None;
    }
    // Normal equations of the 3 x 3 system in (m, A, B).
    let mut m = [[0.0f64; 3]; 3];
    let mut r = [0.0f64; 3];
    for i in 0..n {
        let (c, s) = ((omega * times[i]).cos(), (omega * times[i]).sin());
        let row = [1.0, c, s];
        for a in 0..3 {
            for b in 0..3 {
                m[a][b] += row[a] * row[b];
            }
            r[a] += row[a] * eta[i];
        }
    }
    let x = solve3(m, r)?;
    Some((x[1], x[2]))
}

#[allow(clippy::needless_range_loop)]
fn solve3(mut m: [[f64; 3]; 3], mut r: [f64; 3]) -> Option<[f64; 3]> {
    for c in 0..3 {
        let p = (c..3).max_by(|&a, &b| m[a][c].abs().total_cmp(&m[b][c].abs()))?;
        if m[p][c].abs() < 1e-300 {
            return None;
        }
        m.swap(c, p);
        r.swap(c, p);
        for row in c + 1..3 {
            let f = m[row][c] / m[c][c];
            for col in c..3 {
                m[row][col] -= f * m[c][col];
            }
            r[row] -= f * r[c];
        }
    }
    let mut x = [0.0; 3];
    for c in (0..3).rev() {
        let mut v = r[c];
        for col in c + 1..3 {
            v -= m[c][col] * x[col];
        }
        x[c] = v / m[c][c];
    }
    Some(x)
}

#[cfg(test)]
mod tests {
    use super::*;

    const G: f64 = 9.81;

    #[test]
    fn dispersion_meets_its_relation_and_limits() {
        for &(t, d) in &[(0.5, 1.0), (1.2, 0.3), (2.0, 0.5), (10.0, 0.2), (1.0, 100.0)] {
            let w = 2.0 * PI / t;
            let k = wavenumber(w, d, G);
            assert!((G * k * (k * d).tanh() - w * w).abs() < 1e-12 * w * w, "T {t} d {d}");
        }
        // Deep water L = g T^2 / 2 pi; shallow c = sqrt(g d).
        let k = wavenumber(2.0 * PI / 0.5, 50.0, G);
        assert!((2.0 * PI / k - G * 0.25 / (2.0 * PI)).abs() < 1e-9);
        let (t, d) = (20.0, 0.1);
        let k = wavenumber(2.0 * PI / t, d, G);
        assert!(((2.0 * PI / t) / k / (G * d).sqrt() - 1.0).abs() < 1e-3);
    }

    #[test]
    fn transfer_functions_have_their_limits() {
        // Deep water: piston H/S -> 2, bottom-hinged flap -> 2 (1 - 1/kd) (Dean and Dalrymple fig. 6.4).
        let k = 40.0;
        assert!((height_to_stroke(Maker::Piston, k, 1.0) - 2.0).abs() < 1e-9);
        assert!((height_to_stroke(Maker::Flap { hinge: 0.0 }, k, 1.0) - 2.0 * (1.0 - 1.0 / 40.0)).abs() < 1e-6);
        // Shallow water: piston H/S -> kd, flap -> kd / 2.
        let (k, d) = (1e-3, 1.0);
        assert!((height_to_stroke(Maker::Piston, k, d) / (k * d) - 1.0).abs() < 1e-5);
        assert!((height_to_stroke(Maker::Flap { hinge: 0.0 }, k, d) / (k * d / 2.0) - 1.0).abs() < 1e-5);
        // A flap hinged near the still-water level tends to nothing; a hinge at the floor is the
        // plain flap; the integral against quadrature.
        let (k, d, l) = (3.0, 0.5, 0.2);
        let n = 20000;
        let mut q = 0.0;
        for i in 0..n {
            let u = l + (d - l) * (i as f64 + 0.5) / n as f64;
            q += (u - l) / (d - l) * k * (k * u).cosh() * (d - l) / n as f64;
        }
        let kd = k * d;
        let expect = 4.0 * kd.sinh() / ((2.0 * kd).sinh() + 2.0 * kd) * q;
        assert!((height_to_stroke(Maker::Flap { hinge: l }, k, d) - expect).abs() < 1e-7);
    }

    #[test]
    fn regular_waves_are_checked() {
        assert!(check_regular(0.04, 1.2, 0.3, G, 0.005).is_ok());
        assert!(matches!(check_regular(0.3, 1.2, 0.3, G, 0.005), Err(WaveError::TooHigh { .. })));
        assert!(matches!(check_regular(0.2, 0.6, 2.0, G, 0.005), Err(WaveError::TooSteep { .. })));
        assert!(matches!(check_regular(0.01, 0.3, 0.3, G, 0.01), Err(WaveError::TooShort { .. })));
        assert!(matches!(check_regular(-0.01, 1.0, 0.3, G, 0.01), Err(WaveError::NotPositive { .. })));
    }

    #[test]
    fn sines_ramp_and_bound() {
        let s = Sines::regular(Maker::Piston, 0.04, 1.0, 0.3, G, 2.0);
        assert_eq!(s.stroke(0.0), 0.0);
        assert!(s.stroke(1e-4).abs() < 1e-9);
        let a = s.amplitude[0];
        // After the ramp the stroke is the plain sine.
        assert!((s.stroke(2.25) - a).abs() < 1e-12);
        for i in 0..1000 {
            assert!(s.stroke(i as f64 * 0.01).abs() <= s.bound() + 1e-15);
        }
    }

    #[test]
    fn jonswap_has_its_significant_height_and_peak() {
        let (s, waves) = jonswap(Maker::Piston, 0.05, 1.5, 3.3, 0.5, G, 256, 7, 3.0, 0.005).unwrap();
        let m0: f64 = waves.iter().map(|a| 0.5 * a * a).sum();
        assert!((4.0 * m0.sqrt() - 0.05).abs() < 1e-12);
        // The largest component is at the peak frequency (within a bin).
        let (imax, _) = waves.iter().enumerate().fold((0, 0.0), |b, (i, &a)| if a > b.1 { (i, a) } else { b });
        let fpeak = s.omega[imax] / (2.0 * PI);
        assert!((fpeak - 1.0 / 1.5).abs() < 2.0 / 1.5 / 256.0 + 1e-12);
        // The same seed gives the same phases; another seed others.
        let (s2, _) = jonswap(Maker::Piston, 0.05, 1.5, 3.3, 0.5, G, 256, 7, 3.0, 0.005).unwrap();
        assert_eq!(s, s2);
        let (s3, _) = jonswap(Maker::Piston, 0.05, 1.5, 3.3, 0.5, G, 256, 8, 3.0, 0.005).unwrap();
        assert_ne!(s.phase, s3.phase);
        // gamma = 1 is Pierson-Moskowitz; below it is refused; so is a negative one.
        assert!(jonswap(Maker::Piston, 0.05, 1.5, 1.0, 0.5, G, 16, 7, 3.0, 0.005).is_ok());
        assert_eq!(jonswap(Maker::Piston, 0.05, 1.5, -1.0, 0.5, G, 16, 7, 3.0, 0.005).unwrap_err(), WaveError::Gamma(-1.0));
        // Phases are uniform: their mean resultant is small.
        let (c, sn) = s.phase.iter().fold((0.0, 0.0), |a, p| (a.0 + p.cos(), a.1 + p.sin()));
        assert!((c * c + sn * sn).sqrt() / 256.0 < 0.2);
    }

    #[test]
    fn goring_motion_follows_the_water_speed() {
        let w = Solitary::new(0.05, 0.2, G).unwrap();
        // dX/dt = c eta / (d + eta) with eta the wave's elevation at the paddle.
        let dt = 1e-6;
        for i in 1..40 {
            let t = i as f64 * 0.05;
            let v = (w.stroke(t + dt) - w.stroke(t - dt)) / (2.0 * dt);
            let x = w.stroke(t) + w.x(-w.centre);
            let eta = w.height / (w.kappa * (w.celerity * (t - w.centre) - x)).cosh().powi(2);
            let expect = w.celerity * eta / (w.depth + eta);
            assert!((v - expect).abs() < 1e-6 * w.celerity, "t {t}: {v} against {expect}");
        }
        // Starts almost at rest and covers almost the whole stroke.
        assert!(w.stroke(1e-3).abs() < 1e-5);
        let end = w.stroke(2.0 * w.centre + 1.0);
        assert!((end / w.full_stroke() - 1.0).abs() < 2e-3, "{end} of {}", w.full_stroke());
        assert!(Solitary::new(0.2, 0.2, G).is_err());
    }

    #[test]
    fn zero_crossing_of_a_sine() {
        let (h, t) = (0.03, 0.8);
        let times: Vec<f64> = (0..8000).map(|i| i as f64 * 1e-3).collect();
        let eta: Vec<f64> = times.iter().map(|&x| 0.01 + 0.5 * h * (2.0 * PI * x / t + 0.3).sin()).collect();
        let waves = zero_crossing(&times, &eta);
        assert!(waves.len() >= 8);
        for w in &waves {
            assert!((w.height - h).abs() < 1e-6 && (w.period - t).abs() < 1e-6, "{w:?}");
        }
    }

    #[test]
    fn goda_suzuki_separates_a_partial_standing_wave() {
        let (omega, d) = (2.0 * PI / 1.2, 0.4);
        let k = wavenumber(omega, d, G);
        let (ai, ar, x1, dx) = (0.02, 0.005, 1.3, 0.25);
        let times: Vec<f64> = (0..6000).map(|i| i as f64 * 2e-3).collect();
        let eta =
            |x: f64| -> Vec<f64> { times.iter().map(|&t| ai * (k * x - omega * t).cos() + ar * (k * x + omega * t + 0.7).cos()).collect() };
        let (i, r) = incident_reflected(&times, &eta(x1), &eta(x1 + dx), omega, k, dx).unwrap();
        assert!((i - ai).abs() < 1e-9 && (r - ar).abs() < 1e-9, "{i} {r}");
        // Gauges half a wavelength apart cannot tell the two apart.
        assert!(incident_reflected(&times, &eta(x1), &eta(x1 + PI / k), omega, k, PI / k).is_none());
    }
}
