//! The case file's wave makers (`[[paddle]]`) and damping zones (`[[damping]]`): reading,
//! checking against the tank and the wave theory, and building their motions.
//! The fields are documented in docs/case-file.md and docs/waves.md.

use std::path::Path;

use emps_geometry::DVec3;
use emps_solver::waves::{self, Maker, Sines, Solitary};
use emps_solver::{Box3, Damping, Motion, Paddle, Signal};
use serde::Deserialize;

/// `[[paddle]]`: a wave maker.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PaddleSection {
    /// "piston" or "flap".
    #[serde(rename = "type")]
    pub kind: String,
    /// The plate at rest (wall particles), like a gate's.
    pub min: [f64; 3],
    pub max: [f64; 3],
    /// The way the waves go: "+x" (default), "-x", "+y" or "-y".
    pub direction: Option<String>,
    /// Still-water depth at the paddle (m; default: the top of the highest [[fluid]] block above
    /// the tank's floor).
    pub depth: Option<f64>,
    /// Flap: the hinge's height above the tank's floor (m; default the plate's bottom).
    pub hinge: Option<f64>,
    #[serde(default)]
    pub start_time: f64,
    /// "regular", "solitary", "jonswap" or "file".
    pub wave: String,
    /// regular, solitary: the wave height H (m).
    pub height: Option<f64>,
    /// regular: the period T (s).
    pub period: Option<f64>,
    /// regular, jonswap: seconds over which the stroke grows from nothing (default 2 T or 2 Tp).
    pub ramp: Option<f64>,
    /// jonswap: significant height Hs (m), peak period Tp (s), peak enhancement gamma (default
    /// 3.3), random-phase seed (default 1), number of components (default 200).
    pub hs: Option<f64>,
    pub tp: Option<f64>,
    pub gamma: Option<f64>,
    pub seed: Option<u64>,
    pub components: Option<usize>,
    /// file: a CSV of the paddle's signal, relative to the case file: a column "time" (s) and a
    /// column "stroke" (m, at the still-water level) or, for a flap, "angle" (degrees).
    pub file: Option<String>,
}

/// `[[damping]]`: a zone where the water's velocity is relaxed (see emps_solver::damping).
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DampingSection {
    /// Where the damping begins and where it is strongest (m).
    pub start: [f64; 3],
    pub end: [f64; 3],
    /// beta (1/s; default 10).
    pub strength: Option<f64>,
}

/// An error at a field of the i-th section: (key, message).
pub type FieldError = (&'static str, String);

fn need(v: Option<f64>, key: &'static str, wave: &str) -> Result<f64, FieldError> {
    v.ok_or((key, format!("a {wave} wave needs {key}")))
}

/// A built paddle: its plate, its motion, and what it makes (for the summary and `emps check`).
pub struct BuiltPaddle {
    pub region: Box3,
    pub motion: Motion,
    pub info: serde_json::Value,
}

/// Builds a paddle's motion and checks that its plate stays in the tank. `water_level` is the
/// still-water level (m), `spacing` l0, `g` gravity.
pub fn paddle(
    p: &PaddleSection,
    case_dir: &Path,
    interior: &Box3,
    water_level: f64,
    spacing: f64,
    g: DVec3,
) -> Result<BuiltPaddle, FieldError> {
    use serde_json::json;
    let region = Box3 { min: DVec3::from_array(p.min), max: DVec3::from_array(p.max) };
    if !(region.min.is_finite() && region.max.is_finite()) || region.min.cmpge(region.max).any() || !interior.contains_box(&region, 1e-9) {
        return Err(("max", format!("the plate {:?} to {:?} must be a box inside the tank", p.min, p.max)));
    }
    let direction = match p.direction.as_deref().unwrap_or("+x") {
        "+x" => DVec3::X,
        "-x" => -DVec3::X,
        "+y" => DVec3::Y,
        "-y" => -DVec3::Y,
        other => return Err(("direction", format!("'{other}' is not one of \"+x\", \"-x\", \"+y\", \"-y\""))),
    };
    if (region.max - region.min).dot(direction).abs() < 2.0 * spacing - 1e-9 {
        return Err(("max", format!("the plate must be at least two spacings ({} m) thick along its direction", 2.0 * spacing)));
    }
    let up = -g.normalize_or_zero();
    if up.dot(DVec3::Z) < 1.0 - 1e-9 {
        return Err(("type", "paddles need gravity along -z".into()));
    }
    let floor = interior.min.z;
    let depth = p.depth.unwrap_or(water_level - floor);
    if !(depth.is_finite() && depth > 0.0) {
        return Err(("depth", format!("must be a positive number of metres, got {depth}")));
    }
    if !p.start_time.is_finite() {
        return Err(("start_time", "must be a number of seconds".into()));
    }
    let gm = g.length();
    let maker = match p.kind.as_str() {
        "piston" => Maker::Piston,
        "flap" => {
            let hinge = p.hinge.unwrap_or(region.min.z - floor);
            if !(hinge.is_finite() && hinge >= 0.0 && hinge < depth - spacing) {
                return Err(("hinge", format!("the hinge at {hinge} m above the floor must be at or above the floor and more than l0 below the still-water level (depth {depth} m)")));
            }
            Maker::Flap { hinge }
        }
        other => return Err(("type", format!("'{other}' is not \"piston\" or \"flap\""))),
    };
    let wave_err = |key: &'static str| move |e: waves::WaveError| (key, e.to_string());
    let mut info = json!({ "type": p.kind, "wave": p.wave, "depth_m": depth, "start_time_s": p.start_time, "direction": p.direction.as_deref().unwrap_or("+x") });
    if let Maker::Flap { hinge } = maker {
        info["hinge_above_floor_m"] = json!(hinge);
    }
    let signal = match p.wave.as_str() {
        "regular" => {
            let (h, t) = (need(p.height, "height", "regular")?, need(p.period, "period", "regular")?);
            let (k, length) = waves::check_regular(h, t, depth, gm, spacing).map_err(|e| match e {
                waves::WaveError::TooShort { .. } => ("period", e.to_string()),
                waves::WaveError::NotPositive { what: "the period", .. } => ("period", e.to_string()),
                waves::WaveError::NotPositive { what: "the depth", .. } => ("depth", e.to_string()),
                _ => ("height", e.to_string()),
            })?;
            let ramp = ramp(p.ramp, 2.0 * t)?;
            let ratio = waves::height_to_stroke(maker, k, depth);
            info["height_m"] = json!(h);
            info["period_s"] = json!(t);
            info["wavelength_m"] = json!(length);
            info["kd"] = json!(k * depth);
            info["height_to_stroke"] = json!(ratio);
            info["stroke_m"] = json!(h / ratio);
            info["ramp_s"] = json!(ramp);
            info["spacings_per_height"] = json!(h / spacing);
            info["spacings_per_wavelength"] = json!(length / spacing);
            Signal::Sines(Sines::regular(maker, h, t, depth, gm, ramp))
        }
        "solitary" => {
            if maker != Maker::Piston {
                return Err(("wave", "a solitary wave needs a piston (Goring's motion)".into()));
            }
            let h = need(p.height, "height", "solitary")?;
            let w = Solitary::new(h, depth, gm).map_err(wave_err("height"))?;
            info["height_m"] = json!(h);
            info["stroke_m"] = json!(w.full_stroke());
            info["celerity_m_per_s"] = json!(w.celerity);
            info["crest_leaves_paddle_s"] = json!(p.start_time + w.centre);
            info["spacings_per_height"] = json!(h / spacing);
            Signal::Solitary(w)
        }
        "jonswap" => {
            let (hs, tp) = (need(p.hs, "hs", "jonswap")?, need(p.tp, "tp", "jonswap")?);
            let components = p.components.unwrap_or(200);
            if components == 0 || components > 100_000 {
                return Err(("components", format!("must be 1 to 100000, got {components}")));
            }
            let ramp = ramp(p.ramp, 2.0 * tp)?;
            let gamma = p.gamma.unwrap_or(3.3);
            let (s, _) =
                waves::jonswap(maker, hs, tp, gamma, depth, gm, components, p.seed.unwrap_or(1), ramp, spacing).map_err(|e| match e {
                    waves::WaveError::Gamma(_) => ("gamma", e.to_string()),
                    waves::WaveError::TooShort { .. } => ("tp", e.to_string()),
                    _ => ("hs", e.to_string()),
                })?;
            info["hs_m"] = json!(hs);
            info["tp_s"] = json!(tp);
            info["gamma"] = json!(gamma);
            info["seed"] = json!(p.seed.unwrap_or(1));
            info["components"] = json!(components);
            info["frequencies_hz"] = json!([0.5 / tp, 2.5 / tp]);
            info["ramp_s"] = json!(ramp);
            info["stroke_bound_m"] = json!(2.0 * s.bound());
            Signal::Sines(s)
        }
        "file" => {
            let Some(f) = &p.file else { return Err(("file", "a \"file\" wave needs file = \"signal.csv\"".into())) };
            let t = table(&case_dir.join(f), maker != Maker::Piston).map_err(|m| ("file", m))?;
            info["file"] = json!(f);
            if let Signal::Table { time, angle, .. } = &t {
                info["rows"] = json!(time.len());
                info["column"] = json!(if *angle { "angle (degrees)" } else { "stroke (m)" });
            }
            t
        }
        other => return Err(("wave", format!("'{other}' is not \"regular\", \"solitary\", \"jonswap\" or \"file\""))),
    };
    let centre = 0.5 * (region.min + region.max);
    let (hinge, arm) = match maker {
        Maker::Piston => (None, 0.0),
        Maker::Flap { hinge } => (Some(DVec3::new(centre.x, centre.y, floor + hinge)), depth - hinge),
    };
    let paddle = Paddle { direction, hinge, arm, up, start_time: p.start_time, signal };
    // The plate's corners at the extremes of the motion must stay in the tank.
    let (lo, hi) = paddle.signal.range();
    let to_offset = |v: f64| match (paddle.hinge, paddle.signal.is_angle()) {
        (None, _) | (Some(_), true) => v,
        (Some(_), false) => (v / arm).atan(),
    };
    let (lo, hi) = (to_offset(lo), to_offset(hi));
    if paddle.hinge.is_some() && lo.abs().max(hi.abs()) >= 0.5 * std::f64::consts::PI {
        return Err(("wave", "the flap would turn 90 degrees or more".into()));
    }
    for extreme in [lo, hi] {
        for c in 0..8 {
            let corner = DVec3::new(
                if c & 1 == 0 { region.min.x } else { region.max.x },
                if c & 2 == 0 { region.min.y } else { region.max.y },
                if c & 4 == 0 { region.min.z } else { region.max.z },
            );
            let x = paddle.displaced(corner, extreme);
            // The box's corners lie l0 / 2 beyond its particles' centres; above the walls' top
            // the plate may stand in the air.
            let slack = DVec3::splat(0.5 * spacing + 1e-9);
            let inside = Box3 { min: interior.min - slack, max: interior.max + slack };
            if !inside.contains(DVec3::new(x.x, x.y, x.z.min(interior.max.z))) {
                return Err((
                    "min",
                    format!(
                        "the paddle leaves the tank: at its full {} of {:.4} {} a corner reaches {:?} (tank {:?} to {:?}); leave room behind and in front of the plate",
                        if paddle.hinge.is_some() { "angle" } else { "stroke" },
                        if paddle.hinge.is_some() { extreme.to_degrees() } else { extreme },
                        if paddle.hinge.is_some() { "degrees" } else { "m" },
                        x.to_array(),
                        interior.min.to_array(),
                        interior.max.to_array()
                    ),
                ));
            }
        }
    }
    Ok(BuiltPaddle { region, motion: Motion::Paddle(paddle), info })
}

fn ramp(v: Option<f64>, default: f64) -> Result<f64, FieldError> {
    match v {
        None => Ok(default),
        Some(r) if r.is_finite() && r >= 0.0 => Ok(r),
        Some(r) => Err(("ramp", format!("must be zero or a positive number of seconds, got {r}"))),
    }
}

/// Reads a paddle signal file: optional `#` comment lines, a header naming the columns `time`
/// and `stroke` (m) or `angle` (degrees, flaps only), then rows of numbers, times increasing.
pub fn table(path: &Path, flap: bool) -> Result<Signal, String> {
    let name = path.display().to_string();
    let text = std::fs::read_to_string(path).map_err(|e| format!("{name}: cannot read: {e}"))?;
    let mut header: Option<(usize, usize, bool)> = None;
    let (mut time, mut value) = (Vec::new(), Vec::new());
    for (n, raw) in text.lines().enumerate() {
        let line = raw.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let cols: Vec<&str> = line.split([',', ';', '\t']).map(str::trim).collect();
        let Some((ti, vi, angle)) = header else {
            let find = |k: &str| cols.iter().position(|c| c.eq_ignore_ascii_case(k));
            let t = find("time")
                .ok_or(format!("{name}:{}: the header must name the columns time and stroke (or angle), got '{line}'", n + 1))?;
            let (v, angle) = match (find("stroke"), find("angle")) {
                (Some(v), None) => (v, false),
                (None, Some(v)) if flap => (v, true),
                (None, Some(_)) => return Err(format!("{name}:{}: a piston's file gives stroke (m), not angle", n + 1)),
                _ => return Err(format!("{name}:{}: the header must name one of the columns stroke (m) or angle (degrees)", n + 1)),
            };
            header = Some((t, v, angle));
            continue;
        };
        let num = |i: usize, what: &str| -> Result<f64, String> {
            let s = cols.get(i).ok_or(format!("{name}:{}: no {what} column in '{line}'", n + 1))?;
            s.parse::<f64>().ok().filter(|v| v.is_finite()).ok_or(format!("{name}:{}: {what} '{s}' is not a number", n + 1))
        };
        let (t, v) = (num(ti, "time")?, num(vi, if angle { "angle" } else { "stroke" })?);
        if let Some(&last) = time.last() {
            if t <= last {
                return Err(format!("{name}:{}: time {t} s does not increase (the row before has {last} s)", n + 1));
            }
        }
        time.push(t);
        value.push(if angle { v.to_radians() } else { v });
    }
    let Some((_, _, angle)) = header else { return Err(format!("{name}: no header and no rows")) };
    if time.len() < 2 {
        return Err(format!("{name}: at least two rows are needed, found {}", time.len()));
    }
    Ok(Signal::Table { time, value, angle })
}

/// Builds a damping zone.
pub fn damping(d: &DampingSection) -> Result<Damping, FieldError> {
    let (start, end) = (DVec3::from_array(d.start), DVec3::from_array(d.end));
    if !(start.is_finite() && end.is_finite()) || (end - start).length() <= 0.0 {
        return Err(("end", format!("{:?} must differ from start {:?}", d.end, d.start)));
    }
    let strength = d.strength.unwrap_or(10.0);
    if !(strength.is_finite() && strength > 0.0) {
        return Err(("strength", format!("must be a positive number (1/s), got {strength}")));
    }
    Ok(Damping { start, end, strength })
}
