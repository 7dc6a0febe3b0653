//! A headless software renderer for particle snapshots and body surfaces: a camera (orthographic
//! or perspective), particles drawn as shaded spheres of their diameter, triangles flat-shaded,
//! both through one depth buffer. No I/O: it fills an RGB buffer; the caller adds text and writes
//! the file.

use glam::DVec3;

/// Where the picture is taken from.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Camera {
    pub eye: DVec3,
    pub target: DVec3,
    /// Roughly up in the picture (made orthogonal to the view direction).
    pub up: DVec3,
    /// Vertical field of view (degrees) of a perspective camera; None: orthographic.
    pub fov_deg: Option<f64>,
    /// Orthographic: metres per pixel.
    pub metres_per_pixel: f64,
    pub width: u32,
    pub height: u32,
}

/// A point seen by the camera: pixel coordinates (x right, y down, from the top-left corner),
/// depth along the view direction (m) and metres per pixel at that depth.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Projected {
    pub x: f64,
    pub y: f64,
    pub depth: f64,
    pub metres_per_pixel: f64,
}

impl Camera {
    fn frame(&self) -> (DVec3, DVec3, DVec3) {
        let forward = (self.target - self.eye).normalize();
        let right = forward.cross(self.up).normalize();
        let up = right.cross(forward);
        (right, up, forward)
    }

    /// The unit vector the camera looks along.
    pub fn forward(&self) -> DVec3 {
        self.frame().2
    }

    /// Where `p` lands in the picture; None behind a perspective camera.
    pub fn project(&self, p: DVec3) -> Option<Projected> {
        let (right, up, forward) = self.frame();
        let d = p - self.eye;
        let (x, y, z) = (d.dot(right), d.dot(up), d.dot(forward));
        let (cx, cy) = (0.5 * self.width as f64, 0.5 * self.height as f64);
        match self.fov_deg {
            None => {
                let t = self.target - self.eye;
                let (tx, ty) = (t.dot(right), t.dot(up));
                let m = self.metres_per_pixel;
                Some(Projected { x: cx + (x - tx) / m, y: cy - (y - ty) / m, depth: z, metres_per_pixel: m })
            }
            Some(fov) => {
                if z <= 1e-9 {
                    return None;
                }
                let f = 0.5 * self.height as f64 / (0.5 * fov.to_radians()).tan();
                Some(Projected { x: cx + f * x / z, y: cy - f * y / z, depth: z, metres_per_pixel: z / f })
            }
        }
    }

    /// An orthographic camera looking along `dir` at the box [lo, hi], `up` up, fitting the box
    /// with a margin into width x height pixels.
    pub fn fit_orthographic(lo: DVec3, hi: DVec3, dir: DVec3, up: DVec3, width: u32, height: u32) -> Camera {
        let centre = 0.5 * (lo + hi);
        let diag = (hi - lo).length().max(1e-9);
        let mut cam =
            Camera { eye: centre - dir.normalize() * 2.0 * diag, target: centre, up, fov_deg: None, metres_per_pixel: 1.0, width, height };
        let (right, up, _) = cam.frame();
        let (mut w, mut h) = (0.0f64, 0.0f64);
        for k in 0..8 {
            let c = DVec3::new(
                if k & 1 == 0 { lo.x } else { hi.x },
                if k & 2 == 0 { lo.y } else { hi.y },
                if k & 4 == 0 { lo.z } else { hi.z },
            );
            w = w.max((c - centre).dot(right).abs());
            h = h.max((c - centre).dot(up).abs());
        }
        cam.metres_per_pixel = (2.0 * w / (0.88 * width as f64)).max(2.0 * h / (0.80 * height as f64)).max(1e-12);
        cam
    }

    /// A perspective camera at `eye` looking at the box [lo, hi]'s centre, moved along its line of
    /// sight until the box fits.
    pub fn fit_perspective(lo: DVec3, hi: DVec3, eye_dir: DVec3, up: DVec3, fov_deg: f64, width: u32, height: u32) -> Camera {
        let centre = 0.5 * (lo + hi);
        let radius = 0.5 * (hi - lo).length().max(1e-9);
        // The bounding sphere within the narrower of the two half angles.
        let half = 0.5 * fov_deg.to_radians();
        let narrow = half.min((half.tan() * width as f64 / height as f64).atan());
        let distance = radius / narrow.sin() * 1.02;
        Camera {
            eye: centre + eye_dir.normalize() * distance,
            target: centre,
            up,
            fov_deg: Some(fov_deg),
            metres_per_pixel: 0.0,
            width,
            height,
        }
    }
}

/// An RGB picture with a depth buffer.
pub struct Canvas {
    pub width: u32,
    pub height: u32,
    /// RGB, row after row from the top.
    pub rgb: Vec<u8>,
    depth: Vec<f32>,
}

/// Direction the light comes from, in the camera's frame (right, up, towards the viewer).
const LIGHT: [f64; 3] = [-0.35, 0.55, 0.76];

impl Canvas {
    pub fn new(width: u32, height: u32, background: [u8; 3]) -> Canvas {
        let n = width as usize * height as usize;
        Canvas { width, height, rgb: background.iter().copied().cycle().take(3 * n).collect(), depth: vec![f32::INFINITY; n] }
    }

    fn put(&mut self, x: i64, y: i64, depth: f64, c: [u8; 3]) {
        if x < 0 || y < 0 || x >= self.width as i64 || y >= self.height as i64 {
            return;
        }
        let k = y as usize * self.width as usize + x as usize;
        let d = depth as f32;
        if d < self.depth[k] {
            self.depth[k] = d;
            self.rgb[3 * k..3 * k + 3].copy_from_slice(&c);
        }
    }

    /// Lays `layer` (drawn with the same camera) over this picture with opacity `alpha`, where it
    /// is nearer than what is drawn here: one translucent layer (the water over the bodies).
    pub fn composite(&mut self, layer: &Canvas, alpha: f64) {
        let a = alpha.clamp(0.0, 1.0);
        for k in 0..self.depth.len() {
            if layer.depth[k] < self.depth[k] {
                for c in 0..3 {
                    let (w, o) = (layer.rgb[3 * k + c] as f64, self.rgb[3 * k + c] as f64);
                    self.rgb[3 * k + c] = (a * w + (1.0 - a) * o).round() as u8;
                }
                if a >= 1.0 {
                    self.depth[k] = layer.depth[k];
                }
            }
        }
    }

    /// The colour at pixel (x, y).
    pub fn pixel(&self, x: u32, y: u32) -> [u8; 3] {
        let k = 3 * (y as usize * self.width as usize + x as usize);
        [self.rgb[k], self.rgb[k + 1], self.rgb[k + 2]]
    }

    /// A sphere of diameter `diameter` (m) at `p`, shaded as lit from the upper left (at least
    /// one pixel across).
    pub fn sphere(&mut self, cam: &Camera, p: DVec3, diameter: f64, colour: [u8; 3]) {
        let Some(q) = cam.project(p) else { return };
        let r = (0.5 * diameter / q.metres_per_pixel).max(0.5);
        let (x0, x1) = ((q.x - r).floor() as i64, (q.x + r).ceil() as i64);
        let (y0, y1) = ((q.y - r).floor() as i64, (q.y + r).ceil() as i64);
        for y in y0..=y1 {
            for x in x0..=x1 {
                let (dx, dy) = ((x as f64 + 0.5 - q.x) / r, (y as f64 + 0.5 - q.y) / r);
                let d2 = dx * dx + dy * dy;
                if d2 > 1.0 && !(r < 1.0 && x == q.x.floor() as i64 && y == q.y.floor() as i64) {
                    continue;
                }
                let nz = (1.0 - d2.min(1.0)).sqrt();
                let lambert = (dx * LIGHT[0] - dy * LIGHT[1] + nz * LIGHT[2]).max(0.0);
                let shade = 0.45 + 0.55 * lambert;
                let c = colour.map(|v| (v as f64 * shade).round().clamp(0.0, 255.0) as u8);
                self.put(x, y, q.depth - nz * 0.5 * diameter, c);
            }
        }
    }

    /// A triangle, flat-shaded by its normal (both sides lit).
    pub fn triangle(&mut self, cam: &Camera, v: [DVec3; 3], colour: [u8; 3]) {
        let (Some(a), Some(b), Some(c)) = (cam.project(v[0]), cam.project(v[1]), cam.project(v[2])) else { return };
        let n = (v[1] - v[0]).cross(v[2] - v[0]);
        if n.length_squared() == 0.0 {
            return;
        }
        let (right, up, forward) = cam.frame();
        let n = n.normalize();
        let n = if n.dot(forward) > 0.0 { -n } else { n };
        let lambert = (n.dot(right) * LIGHT[0] + n.dot(up) * LIGHT[1] - n.dot(forward) * LIGHT[2]).max(0.0);
        let shade = 0.4 + 0.6 * lambert;
        let col = colour.map(|x| (x as f64 * shade).round().clamp(0.0, 255.0) as u8);
        let area = (b.x - a.x) * (c.y - a.y) - (b.y - a.y) * (c.x - a.x);
        if area.abs() < 1e-12 {
            return;
        }
        let x0 = a.x.min(b.x).min(c.x).floor().max(0.0) as i64;
        let x1 = a.x.max(b.x).max(c.x).ceil().min(self.width as f64) as i64;
        let y0 = a.y.min(b.y).min(c.y).floor().max(0.0) as i64;
        let y1 = a.y.max(b.y).max(c.y).ceil().min(self.height as f64) as i64;
        for y in y0..y1 {
            for x in x0..x1 {
                let (px, py) = (x as f64 + 0.5, y as f64 + 0.5);
                let w0 = ((b.x - px) * (c.y - py) - (b.y - py) * (c.x - px)) / area;
                let w1 = ((c.x - px) * (a.y - py) - (c.y - py) * (a.x - px)) / area;
                let w2 = 1.0 - w0 - w1;
                if w0 < 0.0 || w1 < 0.0 || w2 < 0.0 {
                    continue;
                }
                self.put(x, y, w0 * a.depth + w1 * b.depth + w2 * c.depth, col);
            }
        }
    }
}

/// A perceptually ordered colour map (viridis, by five stops), t in [0, 1].
pub fn viridis(t: f64) -> [u8; 3] {
    const STOPS: [[f64; 3]; 5] = [[68.0, 1.0, 84.0], [59.0, 82.0, 139.0], [33.0, 145.0, 140.0], [94.0, 201.0, 98.0], [253.0, 231.0, 37.0]];
    let t = if t.is_finite() { t.clamp(0.0, 1.0) } else { 0.0 } * 4.0;
    let k = (t.floor() as usize).min(3);
    let f = t - k as f64;
    let (a, b) = (STOPS[k], STOPS[k + 1]);
    [0, 1, 2].map(|i| (a[i] + (b[i] - a[i]) * f).round() as u8)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_particle_lands_where_the_camera_says() {
        // Side view of the box [0, 1] x [0, 1] x [0, 0.5]: looking along +y, x to the right, z up.
        let cam = Camera::fit_orthographic(DVec3::ZERO, DVec3::new(1.0, 1.0, 0.5), DVec3::Y, DVec3::Z, 200, 100);
        let m = cam.metres_per_pixel;
        // The box's centre is the picture's centre; x grows to the right, z upwards.
        let c = cam.project(DVec3::new(0.5, 0.5, 0.25)).unwrap();
        assert!((c.x - 100.0).abs() < 1e-9 && (c.y - 50.0).abs() < 1e-9);
        let p = DVec3::new(0.8, 0.3, 0.1);
        let q = cam.project(p).unwrap();
        assert!((q.x - (100.0 + 0.3 / m)).abs() < 1e-9 && (q.y - (50.0 + 0.15 / m)).abs() < 1e-9);
        let mut canvas = Canvas::new(200, 100, [255, 255, 255]);
        canvas.sphere(&cam, p, 10.0 * m, [0, 0, 255]);
        // A disc of 5 pixels radius there, background elsewhere.
        let (px, py) = (q.x as u32, q.y as u32);
        assert!(canvas.pixel(px, py)[2] > 100 && canvas.pixel(px, py)[0] == 0);
        assert_eq!(canvas.pixel(px + 7, py), [255, 255, 255]);
        assert_eq!(canvas.pixel(px, py - 7), [255, 255, 255]);
        assert_ne!(canvas.pixel(px + 3, py), [255, 255, 255]);
        // A nearer particle hides it, a farther one does not.
        canvas.sphere(&cam, p - DVec3::Y * 0.1, 10.0 * m, [255, 0, 0]);
        assert!(canvas.pixel(px, py)[0] > 100);
        canvas.sphere(&cam, p + DVec3::Y * 0.2, 10.0 * m, [0, 255, 0]);
        assert_eq!(canvas.pixel(px, py)[1], 0);
        // Every corner of the box is inside the picture.
        for k in 0..8 {
            let v = DVec3::new((k & 1) as f64, ((k >> 1) & 1) as f64, 0.5 * ((k >> 2) & 1) as f64);
            let q = cam.project(v).unwrap();
            assert!(q.x >= 0.0 && q.x <= 200.0 && q.y >= 0.0 && q.y <= 100.0, "{v} at {q:?}");
        }
    }

    #[test]
    fn perspective_puts_the_target_in_the_middle_and_shrinks_with_distance() {
        let cam = Camera::fit_perspective(DVec3::ZERO, DVec3::ONE, DVec3::new(-1.0, -2.0, 1.0), DVec3::Z, 40.0, 300, 200);
        let c = cam.project(DVec3::splat(0.5)).unwrap();
        assert!((c.x - 150.0).abs() < 1e-9 && (c.y - 100.0).abs() < 1e-9);
        let near = cam.project(cam.eye + (cam.target - cam.eye) * 0.5).unwrap();
        assert!(near.metres_per_pixel < c.metres_per_pixel);
        assert!(cam.project(cam.eye - (cam.target - cam.eye)).is_none());
        for k in 0..8 {
            let v = DVec3::new((k & 1) as f64, ((k >> 1) & 1) as f64, ((k >> 2) & 1) as f64);
            let q = cam.project(v).unwrap();
            assert!(q.x >= 0.0 && q.x <= 300.0 && q.y >= 0.0 && q.y <= 200.0, "{v} at {q:?}");
        }
    }

    #[test]
    fn a_translucent_layer_lets_what_is_behind_show() {
        let cam = Camera::fit_orthographic(DVec3::ZERO, DVec3::ONE, DVec3::Y, DVec3::Z, 50, 50);
        let mut back = Canvas::new(50, 50, [255, 255, 255]);
        back.sphere(&cam, DVec3::splat(0.5), 0.2, [255, 0, 0]);
        let mut front = Canvas::new(50, 50, [255, 255, 255]);
        front.sphere(&cam, DVec3::new(0.5, 0.2, 0.5), 0.2, [0, 0, 255]);
        let behind = Canvas::new(50, 50, [0, 0, 0]);
        let before = back.pixel(25, 25);
        back.composite(&front, 0.5);
        let after = back.pixel(25, 25);
        // Half red, half blue where the blue sphere is in front.
        assert!(after[0] > 0 && after[0] < before[0] && after[2] > 0, "{before:?} -> {after:?}");
        // An empty layer changes nothing.
        let same = back.pixel(10, 10);
        back.composite(&behind, 0.5);
        assert_eq!(back.pixel(10, 10), same);
    }

    #[test]
    fn a_triangle_fills_its_pixels() {
        let cam = Camera::fit_orthographic(DVec3::ZERO, DVec3::new(1.0, 0.0, 1.0), DVec3::Y, DVec3::Z, 100, 100);
        let mut canvas = Canvas::new(100, 100, [0, 0, 0]);
        canvas.triangle(&cam, [DVec3::new(0.0, 0.5, 0.0), DVec3::new(1.0, 0.5, 0.0), DVec3::new(0.0, 0.5, 1.0)], [200, 200, 200]);
        let inside = cam.project(DVec3::new(0.2, 0.5, 0.2)).unwrap();
        let outside = cam.project(DVec3::new(0.8, 0.5, 0.8)).unwrap();
        assert_ne!(canvas.pixel(inside.x as u32, inside.y as u32), [0, 0, 0]);
        assert_eq!(canvas.pixel(outside.x as u32, outside.y as u32), [0, 0, 0]);
        assert_eq!(viridis(0.0), [68, 1, 84]);
        assert_eq!(viridis(1.0), [253, 231, 37]);
    }
}
