//! Helpers shared by the solver's integration tests.

/// Running sums of a least-squares line y = a + b x, so long runs need not keep their samples.
#[derive(Default)]
pub struct Fit {
    n: f64,
    x: f64,
    y: f64,
    xx: f64,
    xy: f64,
}

impl Fit {
    /// The fit of `points` (x, y).
    #[allow(dead_code)]
    pub fn of(points: impl IntoIterator<Item = (f64, f64)>) -> Fit {
        let mut f = Fit::default();
        points.into_iter().for_each(|(x, y)| f.add(x, y));
        f
    }

    pub fn add(&mut self, x: f64, y: f64) {
        (self.n, self.x, self.y, self.xx, self.xy) = (self.n + 1.0, self.x + x, self.y + y, self.xx + x * x, self.xy + x * y);
    }

    /// Samples added.
    #[allow(dead_code)]
    pub fn count(&self) -> usize {
        self.n as usize
    }

    /// The slope b.
    pub fn slope(&self) -> f64 {
        (self.n * self.xy - self.x * self.y) / (self.n * self.xx - self.x * self.x)
    }
}
