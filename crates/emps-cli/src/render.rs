//! `emps render RUN`: pictures of a run's snapshots, headless: the particles as shaded spheres
//! of diameter l0 (water coloured by kind, speed or pressure), the tank's walls cut away on the
//! camera's side, the bodies as their CAD surfaces, with a time stamp, a colour bar and a scale.
//! One PNG (`--time`), a numbered series (`--every`), or an animated GIF (`--gif`).

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use clap::{Args, ValueEnum};
use emps_io::render::{viridis, Camera, Canvas};
use emps_io::vtu_read::{read_vtu, Vtu};
use glam::DVec3;
use plotters::prelude::*;

#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum View {
    /// Looking along +y (the tank's long side), orthographic.
    Side,
    /// Looking down, orthographic.
    Top,
    /// Looking along +x, orthographic.
    Front,
    /// From above the front-left corner, in perspective.
    Oblique,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum Colour {
    /// Water blue, walls grey, bodies brown.
    Kind,
    /// The water's speed (m/s).
    Speed,
    /// The water's pressure (Pa).
    Pressure,
}

#[derive(Args)]
pub struct RenderArgs {
    /// Output folder of a run (with particles.pvd).
    pub run: PathBuf,
    /// Simulated time to draw (s): the snapshot nearest to it (default: the last).
    #[arg(long, allow_hyphen_values = true)]
    pub time: Option<f64>,
    /// Draw every N-th snapshot into FILE_NNNNN.png (with -o FILE.png), or into the GIF.
    #[arg(long)]
    pub every: Option<usize>,
    /// Write an animated GIF of the snapshots (every --every, default all) instead of PNG.
    #[arg(long)]
    pub gif: Option<PathBuf>,
    /// Frames per second of the GIF.
    #[arg(long, default_value_t = 10.0)]
    pub fps: f64,
    /// Output PNG (default: RUN/render.png).
    #[arg(long, short)]
    pub output: Option<PathBuf>,
    #[arg(long, value_enum, default_value_t = View::Oblique)]
    pub view: View,
    /// Camera position (m) for a perspective view of your own (with --target).
    #[arg(long, value_parser = crate::parse_triple, value_name = "X,Y,Z", allow_hyphen_values = true)]
    pub eye: Option<[f64; 3]>,
    /// Point the camera looks at (m; default the tank's centre).
    #[arg(long, value_parser = crate::parse_triple, value_name = "X,Y,Z", allow_hyphen_values = true)]
    pub target: Option<[f64; 3]>,
    /// Vertical field of view of the perspective views (degrees).
    #[arg(long, default_value_t = 35.0)]
    pub fov: f64,
    #[arg(long = "color", value_enum, default_value_t = Colour::Kind)]
    pub colour: Colour,
    /// Colour range "MIN,MAX" for speed or pressure (default: 0 to the snapshot's largest).
    #[arg(long, allow_hyphen_values = true)]
    pub range: Option<String>,
    /// Draw the water as its reconstructed surface (from `emps surface RUN`) instead of particles.
    #[arg(long)]
    pub surface: bool,
    /// Opacity of the water (1: opaque; below 1 the bodies and walls show through it).
    #[arg(long, default_value_t = 1.0)]
    pub water_opacity: f64,
    /// Picture size in pixels.
    #[arg(long, default_value_t = 1280)]
    pub width: u32,
    #[arg(long, default_value_t = 720)]
    pub height: u32,
}

/// One time of the .pvd: its time and the file of each part.
pub(crate) struct Frame {
    pub(crate) time: f64,
    pub(crate) files: Vec<(u32, PathBuf)>,
}

pub(crate) fn read_pvd(run: &Path) -> Result<Vec<Frame>> {
    let path = run.join("particles.pvd");
    if !path.is_file() {
        bail!("{}: cannot read (is {} the output folder of a run with snapshots?)", path.display(), run.display());
    }
    let mut frames: Vec<Frame> = Vec::new();
    for (time, part, file) in emps_io::vtu_read::read_pvd(&path)? {
        match frames.last_mut() {
            Some(f) if f.time == time => f.files.push((part, run.join(file))),
            _ => frames.push(Frame { time, files: vec![(part, run.join(file))] }),
        }
    }
    if frames.is_empty() {
        bail!("{}: no snapshots (was the run made with snapshots = false?)", path.display());
    }
    Ok(frames)
}

/// The run's copy of its case (`case.toml`, written by `emps run`).
pub(crate) fn run_case(run: &Path) -> Result<toml::Value> {
    let path = run.join("case.toml");
    let text = std::fs::read_to_string(&path)
        .with_context(|| format!("{}: cannot read the run's case (runs write it since this version)", path.display()))?;
    toml::from_str(&text).with_context(|| format!("{}: not TOML", path.display()))
}

/// The tank interior, the spacing and the walls' thickness, from the run's copy of its case.
pub(crate) fn tank_of(run: &Path) -> Result<Tank> {
    let v = run_case(run)?;
    let path = run.join("case.toml");
    let triple = |key: &str| -> Option<DVec3> {
        let a = v.get("tank")?.get(key)?.as_array()?;
        let f = |k: usize| a.get(k).and_then(|x| x.as_float().or(x.as_integer().map(|i| i as f64)));
        Some(DVec3::new(f(0)?, f(1)?, f(2)?))
    };
    let l0 = v.get("simulation").and_then(|s| s.get("spacing")).and_then(|x| x.as_float());
    match (triple("min"), triple("max"), l0) {
        (Some(lo), Some(hi), Some(l0)) => {
            let walls = v.get("tank").and_then(|t| t.get("wall_layers")).and_then(|x| x.as_integer()).unwrap_or(2) as f64;
            Ok((lo, hi, l0, walls * l0))
        }
        _ => bail!("{}: no [tank] min, max or [simulation] spacing", path.display()),
    }
}

fn camera(a: &RenderArgs, lo: DVec3, hi: DVec3) -> Camera {
    let (w, h) = (a.width, a.height);
    if let Some(eye) = a.eye {
        let target = a.target.map(DVec3::from_array).unwrap_or(0.5 * (lo + hi));
        return Camera {
            eye: DVec3::from_array(eye),
            target,
            up: DVec3::Z,
            fov_deg: Some(a.fov),
            metres_per_pixel: 0.0,
            width: w,
            height: h,
        };
    }
    let mut cam = match a.view {
        View::Side => Camera::fit_orthographic(lo, hi, DVec3::Y, DVec3::Z, w, h),
        View::Front => Camera::fit_orthographic(lo, hi, DVec3::X, DVec3::Z, w, h),
        View::Top => Camera::fit_orthographic(lo, hi, -DVec3::Z, DVec3::Y, w, h),
        View::Oblique => Camera::fit_perspective(lo, hi, DVec3::new(-0.9, -1.6, 1.1), DVec3::Z, a.fov, w, h),
    };
    if let Some(t) = a.target {
        let shift = DVec3::from_array(t) - cam.target;
        cam.eye += shift;
        cam.target += shift;
    }
    cam
}

const WATER: [u8; 3] = [40, 110, 215];
const WALL: [u8; 3] = [190, 190, 190];
const GATE: [u8; 3] = [120, 120, 130];
const BODY: [u8; 3] = [190, 120, 70];

/// What one picture shows, read from one time of the .pvd.
struct Scene {
    time: f64,
    moving: Vtu,
    boundary: Option<Vtu>,
    bodies: Vec<Vtu>,
    surface: Option<Vtu>,
}

/// The snapshots of `frame` (the k-th of the run), and its water surface with `surface`.
fn load(run: &Path, k: usize, frame: &Frame, surface: bool) -> Result<Scene> {
    let mut scene = Scene { time: frame.time, moving: Vtu::default(), boundary: None, bodies: Vec::new(), surface: None };
    if surface {
        let path = run.join(crate::surface::surface_file(k));
        if !path.exists() {
            bail!("{}: no surface for t = {} s (run `emps surface {}` first)", path.display(), frame.time, run.display());
        }
        scene.surface = Some(read_vtu(&path)?);
    }
    for (part, file) in &frame.files {
        let v = read_vtu(file)?;
        match part {
            0 => scene.moving = v,
            1 => scene.boundary = Some(v),
            _ => scene.bodies.push(v),
        }
    }
    Ok(scene)
}

/// The colour range of speed or pressure.
fn range(a: &RenderArgs, values: &[f64]) -> Result<(f64, f64)> {
    if let Some(r) = &a.range {
        let p: Vec<f64> = r
            .split(',')
            .map(|v| v.trim().parse::<f64>())
            .collect::<Result<_, _>>()
            .map_err(|_| anyhow::anyhow!("--range '{r}': expected MIN,MAX"))?;
        if p.len() != 2 || p[0].partial_cmp(&p[1]) != Some(std::cmp::Ordering::Less) {
            bail!("--range '{r}': expected MIN,MAX with MIN < MAX");
        }
        return Ok((p[0], p[1]));
    }
    let hi = values.iter().copied().fold(0.0f64, f64::max);
    Ok((0.0, if hi > 0.0 { hi } else { 1.0 }))
}

/// The tank interior (min, max), the spacing and the walls' thickness.
pub(crate) type Tank = (DVec3, DVec3, f64, f64);

/// The value each moving particle is coloured by (None: by kind).
fn colour_values(a: &RenderArgs, m: &Vtu) -> Option<Vec<f64>> {
    match a.colour {
        Colour::Kind => None,
        Colour::Speed => {
            m.array("velocity").map(|v| v.values.chunks_exact(3).map(|c| (c[0] * c[0] + c[1] * c[1] + c[2] * c[2]).sqrt()).collect())
        }
        Colour::Pressure => m.array("pressure").map(|v| v.values.clone()),
    }
}

/// The colour range of a snapshot's water (None: coloured by kind).
fn colour_span(a: &RenderArgs, m: &Vtu) -> Result<Option<(f64, f64)>> {
    let Some(values) = colour_values(a, m) else { return Ok(None) };
    let kind = m.array("kind").map(|k| &k.values[..]).unwrap_or(&[]);
    let fluid: Vec<f64> = values.iter().zip(kind).filter(|(_, k)| **k == 0.0).map(|(x, _)| *x).collect();
    Ok(Some(range(a, &fluid)?))
}

/// Draws one picture into an RGB buffer, the water coloured over `span`.
fn draw(a: &RenderArgs, scene: &Scene, tank: Tank, span: Option<(f64, f64)>) -> Result<Vec<u8>> {
    let (lo, hi, l0, walls) = tank;
    // The picture holds the tank with its walls (below and around; the top is open).
    let grow = DVec3::new(walls, walls, 0.0);
    let cam = camera(a, lo - grow - DVec3::new(0.0, 0.0, walls), hi + grow);
    let forward = cam.forward();
    let mut canvas = Canvas::new(a.width, a.height, [255, 255, 255]);
    // Walls: those of faces turned towards the camera are left out (cut away); dummies never.
    if let Some(b) = &scene.boundary {
        let kind = b.array("kind").map(|k| &k.values[..]).unwrap_or(&[]);
        for (i, p) in b.points.iter().enumerate() {
            if kind.get(i).copied() != Some(1.0) {
                continue;
            }
            let p = DVec3::from_array(*p);
            let normals =
                [(p.x < lo.x, -DVec3::X), (p.x > hi.x, DVec3::X), (p.y < lo.y, -DVec3::Y), (p.y > hi.y, DVec3::Y), (p.z < lo.z, -DVec3::Z)];
            if normals.iter().any(|(outside, n)| *outside && n.dot(forward) < 0.0) {
                continue;
            }
            canvas.sphere(&cam, p, l0, WALL);
        }
    }
    let m = &scene.moving;
    let kind = m.array("kind").map(|k| k.values.clone()).unwrap_or_default();
    let values = colour_values(a, m);
    let draw_rigid = scene.bodies.is_empty();
    // The water goes on its own layer, laid over the rest with its opacity.
    let mut water = Canvas::new(a.width, a.height, [255, 255, 255]);
    for (i, p) in m.points.iter().enumerate() {
        let k = kind.get(i).copied().unwrap_or(0.0);
        let colour = match k as u8 {
            0 if scene.surface.is_some() => continue,
            0 => match (&values, span) {
                (Some(v), Some((a0, a1))) => viridis((v[i] - a0) / (a1 - a0)),
                _ => WATER,
            },
            3 if !draw_rigid => continue,
            3 => BODY,
            1 => GATE,
            _ => continue,
        };
        let target = if k == 0.0 { &mut water } else { &mut canvas };
        target.sphere(&cam, DVec3::from_array(*p), l0, colour);
    }
    if let Some(surface) = &scene.surface {
        for t in &surface.triangles {
            let v = t.map(|k| DVec3::from_array(surface.points[k as usize]));
            water.triangle(&cam, v, WATER);
        }
    }
    for body in &scene.bodies {
        for t in &body.triangles {
            let v = t.map(|k| DVec3::from_array(body.points[k as usize]));
            canvas.triangle(&cam, v, BODY);
        }
    }
    canvas.composite(&water, a.water_opacity);
    let mut rgb = canvas.rgb;
    overlay(a, &mut rgb, scene.time, &cam, span)?;
    Ok(rgb)
}

/// A round length near `x`: 1, 2 or 5 times a power of ten.
fn nice(x: f64) -> f64 {
    let p = 10f64.powf(x.log10().floor());
    let m = x / p;
    p * if m < 1.5 {
        1.0
    } else if m < 3.5 {
        2.0
    } else if m < 7.5 {
        5.0
    } else {
        10.0
    }
}

/// Time stamp, colour bar and scale bar, with the built-in font.
fn overlay(a: &RenderArgs, rgb: &mut [u8], time: f64, cam: &Camera, span: Option<(f64, f64)>) -> Result<()> {
    let (w, h) = (a.width, a.height);
    let fs = (h as f64 / 32.0).clamp(10.0, 40.0) as u32;
    let mut draw = || -> Result<(), Box<dyn std::error::Error>> {
        let root = BitMapBackend::with_buffer(rgb, (w, h)).into_drawing_area();
        root.draw(&Text::new(format!("t = {time:.3} s"), (fs as i32, fs as i32 / 2), ("sans-serif", fs).into_font().color(&BLACK)))?;
        // Scale: at the target's depth.
        let m = cam.project(cam.target).map(|q| q.metres_per_pixel).unwrap_or(0.0);
        if m > 0.0 {
            let len = nice(0.2 * w as f64 * m);
            let px = (len / m).round() as i32;
            let (x0, y0) = (fs as i32, h as i32 - fs as i32 * 2);
            root.draw(&Rectangle::new([(x0, y0), (x0 + px, y0 + (fs as i32 / 4).max(2))], BLACK.filled()))?;
            let label = if len >= 1.0 { format!("{len} m") } else { format!("{} mm", (len * 1000.0).round()) };
            let note = if cam.fov_deg.is_some() { " (at the centre)" } else { "" };
            root.draw(&Text::new(format!("{label}{note}"), (x0, y0 - fs as i32 - 2), ("sans-serif", fs).into_font().color(&BLACK)))?;
        }
        if let Some((lo, hi)) = span {
            let (bx, by, bw, bh) = (w as i32 - 3 * fs as i32 - 60, h as i32 / 6, fs as i32, h as i32 * 2 / 3);
            for k in 0..bh {
                let c = viridis(1.0 - k as f64 / (bh - 1).max(1) as f64);
                root.draw(&Rectangle::new([(bx, by + k), (bx + bw, by + k + 1)], RGBColor(c[0], c[1], c[2]).filled()))?;
            }
            root.draw(&Rectangle::new([(bx, by), (bx + bw, by + bh)], BLACK.stroke_width(1)))?;
            let unit = if a.colour == Colour::Speed { "speed [m/s]" } else { "pressure [Pa]" };
            root.draw(&Text::new(unit, (bx - 2 * fs as i32, by - 2 * fs as i32 - 6), ("sans-serif", fs).into_font().color(&BLACK)))?;
            for k in 0..=4 {
                let v = lo + (hi - lo) * k as f64 / 4.0;
                let y = by + bh - (bh as f64 * k as f64 / 4.0) as i32 - fs as i32 / 2;
                let label = if (hi - lo).abs() >= 100.0 { format!("{v:.0}") } else { format!("{v:.3}") };
                root.draw(&Text::new(label, (bx + bw + 6, y), ("sans-serif", fs * 4 / 5).into_font().color(&BLACK)))?;
            }
        }
        root.present()?;
        Ok(())
    };
    draw().map_err(|e| anyhow::anyhow!("drawing the labels: {e}"))
}

fn save_png(path: &Path, rgb: &[u8], w: u32, h: u32) -> Result<()> {
    let img = image::RgbImage::from_raw(w, h, rgb.to_vec()).context("picture size")?;
    let tmp = path.with_extension("png.tmp");
    img.save_with_format(&tmp, image::ImageFormat::Png).with_context(|| format!("{}: cannot write", path.display()))?;
    std::fs::rename(&tmp, path).with_context(|| format!("{}: cannot write", path.display()))?;
    Ok(())
}

pub fn run(a: RenderArgs) -> Result<()> {
    if a.width < 64 || a.height < 64 || a.width > 8192 || a.height > 8192 {
        bail!("--width and --height must be 64 to 8192 pixels, got {} x {}", a.width, a.height);
    }
    if let Some(0) = a.every {
        bail!("--every must be at least 1");
    }
    if !(a.water_opacity > 0.0 && a.water_opacity <= 1.0) {
        bail!("--water-opacity must be above 0 and at most 1, got {}", a.water_opacity);
    }
    if !(a.fov > 1.0 && a.fov < 170.0) {
        bail!("--fov must be between 1 and 170 degrees, got {}", a.fov);
    }
    if a.colour != Colour::Kind {
        range(&a, &[])?;
    }
    plotters::style::register_font("sans-serif", FontStyle::Normal, epaint_default_fonts::UBUNTU_LIGHT)
        .map_err(|_| anyhow::anyhow!("cannot load the built-in font"))?;
    let frames = read_pvd(&a.run)?;
    let tank = tank_of(&a.run)?;
    if let Some(gif) = &a.gif {
        let every = a.every.unwrap_or(1);
        let file = std::fs::File::create(gif.with_extension("gif.tmp")).with_context(|| format!("{}: cannot write", gif.display()))?;
        let mut enc = image::codecs::gif::GifEncoder::new_with_speed(file, 20);
        enc.set_repeat(image::codecs::gif::Repeat::Infinite)?;
        let delay = image::Delay::from_numer_denom_ms((1000.0 / a.fps.max(0.1)).round() as u32, 1);
        // One colour range for the whole animation: the last frame's water (the first is often
        // at rest).
        let last = frames.last().and_then(|f| f.files.iter().find(|(part, _)| *part == 0)).map(|(_, file)| read_vtu(file)).transpose()?;
        let span = match &last {
            Some(m) => colour_span(&a, m)?,
            None => None,
        };
        for (k, f) in frames.iter().enumerate().step_by(every) {
            let rgb = draw(&a, &load(&a.run, k, f, a.surface)?, tank, span)?;
            let rgba = image::RgbaImage::from_fn(a.width, a.height, |x, y| {
                let k = 3 * (y as usize * a.width as usize + x as usize);
                image::Rgba([rgb[k], rgb[k + 1], rgb[k + 2], 255])
            });
            enc.encode_frame(image::Frame::from_parts(rgba, 0, 0, delay))?;
        }
        drop(enc);
        std::fs::rename(gif.with_extension("gif.tmp"), gif).with_context(|| format!("{}: cannot write", gif.display()))?;
        eprintln!("{}: {} frames", gif.display(), frames.len().div_ceil(every));
        return Ok(());
    }
    let output = a.output.clone().unwrap_or_else(|| a.run.join("render.png"));
    if let Some(every) = a.every {
        let stem = output.with_extension("");
        for (k, f) in frames.iter().enumerate().step_by(every) {
            let scene = load(&a.run, k, f, a.surface)?;
            let rgb = draw(&a, &scene, tank, colour_span(&a, &scene.moving)?)?;
            save_png(&PathBuf::from(format!("{}_{k:05}.png", stem.display())), &rgb, a.width, a.height)?;
        }
        return Ok(());
    }
    let k = match a.time {
        None => frames.len() - 1,
        Some(t) => (0..frames.len()).min_by(|&x, &y| (frames[x].time - t).abs().total_cmp(&(frames[y].time - t).abs())).unwrap_or(0),
    };
    let scene = load(&a.run, k, &frames[k], a.surface)?;
    let rgb = draw(&a, &scene, tank, colour_span(&a, &scene.moving)?)?;
    save_png(&output, &rgb, a.width, a.height)?;
    Ok(())
}
