//! Cell-linked neighbour search with particles sorted by cell (the layout DualSPHysics uses:
//! particles reordered so each cell is a contiguous range, x-adjacent cells adjacent in memory).
//!
//! The search reach is `re + 2 skin`: a grid built from positions r_b still finds every pair within
//! re at positions r as long as no particle has moved farther than `skin` from r_b. The simulation
//! tracks that bound and rebuilds the grid when it would be exceeded.
//!
//! Cells have edge `reach / m_a` along axis a (`m_a` = cells per reach, 1 to 3), and each
//! particle's candidates are the particles of the `(2 m_x + 1)(2 m_y + 1)(2 m_z + 1)` cells around
//! its cell, scanned as `(2 m_y + 1)(2 m_z + 1)` contiguous ranges (one per (dy, dz) row of
//! x-cells). Smaller cells mean fewer candidates per particle but more, shorter rows. The
//! grid has `m_a` empty layers of padding cells on each side, so no scan needs a bounds test.
//!
//! Where the CPU has AVX-512 the filter takes 16 candidates per compare with masked loads (a row
//! needs no scalar remainder) and computes the exact distances of the survivors eight at a time;
//! otherwise SSE2, four at a time. Both give the same neighbours in the same order and bitwise the
//! same distance terms.

use std::mem::MaybeUninit;

use glam::DVec3;

use crate::kernel::inverse_sqrt;

/// For each 8-bit mask, the numbers of its set bits in increasing order (then zeros): the AVX2
/// pair path's packing of a filter's survivors.
#[cfg(target_arch = "x86_64")]
static COMPRESS8: [[u32; 8]; 256] = {
    let mut table = [[0u32; 8]; 256];
    let mut m = 0;
    while m < 256 {
        let (mut k, mut bit) = (0, 0);
        while bit < 8 {
            if m & (1 << bit) != 0 {
                table[m][k] = bit as u32;
                k += 1;
            }
            bit += 1;
        }
        m += 1;
    }
    table
};

/// For each 4-bit mask, the 32-bit lanes that gather its set 64-bit lanes first, in order (lanes
/// 2 k and 2 k + 1 for each set bit k, then zeros): the AVX2 pair path's compress of four f64.
#[cfg(target_arch = "x86_64")]
static COMPRESS4_PD: [[u32; 8]; 16] = {
    let mut table = [[0u32; 8]; 16];
    let mut m = 0;
    while m < 16 {
        let (mut k, mut bit) = (0, 0);
        while bit < 4 {
            if m & (1 << bit) != 0 {
                table[m][2 * k] = 2 * bit as u32;
                table[m][2 * k + 1] = 2 * bit as u32 + 1;
                k += 1;
            }
            bit += 1;
        }
        m += 1;
    }
    table
};

/// The grid and the cell of every (sorted) particle.
#[derive(Clone, Debug, Default)]
pub struct CellGrid {
    /// Lower corner of cell (1, 1, 1) (the first cell inside the padding).
    pub origin: DVec3,
    /// Cell edges per axis (reach / cells per reach on that axis).
    pub cell_size: DVec3,
    /// Cells per axis including the padding.
    pub dims: [usize; 3],
    /// `start[c]..start[c + 1]` are the particles of cell c.
    pub start: Vec<u32>,
    /// Cell of each particle, in sorted order.
    pub cell: Vec<u32>,
    /// Cells per reach on each axis (scan half-width in cells).
    pub per_reach: [usize; 3],
    /// Blocks of BLOCK^3 cells that hold at least one freely moving particle.
    block_busy: Vec<bool>,
    block_dims: [usize; 3],
    /// Block edge in cells per axis (about two reaches).
    block: [usize; 3],
    /// Single-precision copies of the positions (sorted order), for the candidate filter.
    xs: Vec<f32>,
    ys: Vec<f32>,
    zs: Vec<f32>,
    /// Bound on the filter's rounding error (m).
    filter_slack: f64,
    /// The most a particle may have moved since the grid was built (m).
    skin: f64,
    /// Offsets, from a particle's cell, of the first cell of each row.
    rows: Vec<isize>,
    /// The same for the 3 x 3 rows of 3 cells of the close scan.
    close_rows: Vec<isize>,
    /// The y offset (in cells) of each row of `rows` and of `close_rows`.
    row_dy: Vec<isize>,
    close_row_dy: Vec<isize>,
    /// The candidate filter: AVX-512 (16 candidates per compare, masked loads so a short row
    /// needs no scalar remainder), AVX2 (8, a masked load for the remainder) or SSE2 (4, then
    /// scalar). Detected at run time; all pass exactly the same candidates in the same order, so
    /// results do not depend on it.
    filter: Filter,
    /// The y axis wraps: the grid's y range is one period (see [`CellGrid::new_periodic_y`]).
    periodic_y: Option<PeriodicY>,
}

/// A periodic y axis: the unpadded cells `0..cells` cover `[min, min + length)`; a row of cells
/// past either end continues at the other, its particles seen shifted by one period.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PeriodicY {
    pub min: f64,
    pub length: f64,
    pub cells: usize,
}

/// The neighbour search's candidate filter (instruction set of its compares).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, PartialOrd, Ord)]
pub enum Filter {
    /// Four candidates per compare: the baseline, SSE2 on x86_64, NEON on aarch64 (scalar
    /// elsewhere).
    #[default]
    Sse2,
    /// Eight per compare.
    Avx2,
    /// Sixteen per compare, and the exact distances eight at a time.
    Avx512,
}

impl Filter {
    pub const ALL: [Filter; 3] = [Filter::Sse2, Filter::Avx2, Filter::Avx512];

    pub fn name(self) -> &'static str {
        match self {
            Filter::Sse2 if cfg!(target_arch = "aarch64") => "NEON",
            Filter::Sse2 if !cfg!(target_arch = "x86_64") => "scalar",
            Filter::Sse2 => "SSE2",
            Filter::Avx2 => "AVX2",
            Filter::Avx512 => "AVX-512",
        }
    }

    /// Whether this CPU runs it.
    pub fn available(self) -> bool {
        #[cfg(target_arch = "x86_64")]
        {
            use std::arch::is_x86_feature_detected as has;
            match self {
                Filter::Sse2 => true,
                Filter::Avx2 => has!("avx2") && has!("fma") && has!("popcnt") && has!("bmi1"),
                Filter::Avx512 => has!("avx512f") && has!("avx512vl") && has!("avx2") && has!("popcnt") && has!("bmi1"),
            }
        }
        #[cfg(not(target_arch = "x86_64"))]
        {
            self == Filter::Sse2
        }
    }

    /// The best filter this CPU runs, capped by the environment: `EMPS_FILTER=sse2|avx2|avx512`
    /// (or the older `EMPS_NO_AVX512`, which caps at AVX2).
    pub fn best() -> Filter {
        let cap = match std::env::var("EMPS_FILTER").ok().as_deref().map(str::to_ascii_lowercase).as_deref() {
            Some("sse2") => Filter::Sse2,
            Some("avx2") => Filter::Avx2,
            _ if std::env::var_os("EMPS_NO_AVX512").is_some() => Filter::Avx2,
            _ => Filter::Avx512,
        };
        Filter::ALL.into_iter().rev().find(|f| *f <= cap && f.available()).unwrap_or(Filter::Sse2)
    }
}

/// Defines a neighbour pass `fn NAME(grid: &CellGrid, ...)` compiled three times: as written,
/// for AVX2 and for AVX-512, the copy called being the one of `grid`'s filter. Everything
/// lexically inside a copy (the closures handed to rayon and to the neighbour loops included)
/// inherits its target features, so the filter's intrinsics inline into the pass.
macro_rules! neighbour_pass {
    ($(#[$meta:meta])* $vis:vis fn $name:ident($grid:ident: &CellGrid $(, $arg:ident: $ty:ty)* $(,)?) $(-> $ret:ty)? $body:block) => {
        $(#[$meta])*
        #[allow(clippy::too_many_arguments)]
        $vis fn $name($grid: &CellGrid $(, $arg: $ty)*) $(-> $ret)? {
            #[cfg(target_arch = "x86_64")]
            #[target_feature(enable = "avx512f,avx512vl,avx2,popcnt,bmi1")]
            #[allow(clippy::too_many_arguments)]
            unsafe fn wide($grid: &CellGrid $(, $arg: $ty)*) $(-> $ret)? $body
            #[cfg(target_arch = "x86_64")]
            #[target_feature(enable = "avx2,fma,popcnt,bmi1")]
            #[allow(clippy::too_many_arguments)]
            unsafe fn avx2($grid: &CellGrid $(, $arg: $ty)*) $(-> $ret)? $body
            #[allow(clippy::too_many_arguments)]
            fn narrow($grid: &CellGrid $(, $arg: $ty)*) $(-> $ret)? $body
            #[cfg(target_arch = "x86_64")]
            match $grid.filter() {
                // SAFETY: the grid uses a filter only where the CPU has what it needs.
                $crate::neighbours::Filter::Avx512 => return unsafe { wide($grid $(, $arg)*) },
                $crate::neighbours::Filter::Avx2 => return unsafe { avx2($grid $(, $arg)*) },
                $crate::neighbours::Filter::Sse2 => {}
            }
            narrow($grid $(, $arg)*)
        }
    };
}
pub(crate) use neighbour_pass;

/// `p` moved by `shift` along y (its own bits where the shift is 0): a particle's image from
/// [`CellGrid::for_each_image_in_box`]'s shift.
#[inline]
pub fn shifted_y(p: DVec3, shift: f64) -> DVec3 {
    if shift == 0.0 {
        p
    } else {
        DVec3::new(p.x, p.y + shift, p.z)
    }
}

/// A box's corners in unpadded cell coordinates (floored), and its padded cell ranges along x
/// and z clamped to the grid.
struct BoxCells {
    a: DVec3,
    b: DVec3,
    x: (usize, usize),
    z: (usize, usize),
}

/// Marks a particle outside the grid.
pub const OUTSIDE: u32 = u32::MAX;

/// A neighbour j of particle i, with the distance terms every weight function needs.
#[derive(Clone, Copy, Debug)]
pub struct Pair {
    pub j: usize,
    /// r_j - r_i.
    pub d: DVec3,
    /// |d|^2.
    pub r2: f64,
    /// |d|, as `r2 * inv_r` (within two ulps of the square root of r2).
    pub r: f64,
    /// 1 / |d|, as [`inverse_sqrt`]`(r2)` (not finite for coincident particles).
    pub inv_r: f64,
}

impl CellGrid {
    /// A grid covering `[min, max]` that finds every pair closer than `reach`, with
    /// `per_reach[axis]` cells per reach along each axis (1 to 3). `skin` is the most a particle
    /// may move between rebuilds (the close scan uses it to leave out rows).
    pub fn new(min: DVec3, max: DVec3, reach: f64, skin: f64, per_reach: [usize; 3]) -> CellGrid {
        Self::build(min, max, reach, skin, per_reach, false)
    }

    /// Like [`new`](Self::new), with the y axis periodic over `[min.y, max.y)`: its cells are
    /// widened so that a whole number of them spans the period. Returns None where the period
    /// holds fewer than `2 m_y + 1` cells of at least `reach / m_y` (a particle would meet
    /// another's images more than once).
    pub fn new_periodic_y(min: DVec3, max: DVec3, reach: f64, skin: f64, per_reach: [usize; 3]) -> Option<CellGrid> {
        let my = per_reach[1].max(1);
        let cells = ((max.y - min.y) / (reach / my as f64)).floor();
        if cells.is_nan() || cells < (2 * my + 1) as f64 {
            return None;
        }
        Some(Self::build(min, max, reach, skin, per_reach, true))
    }

    /// Cells per axis inside the padding, for a box `[min, max]` without a periodic axis.
    pub fn unpadded_cells(min: DVec3, max: DVec3, reach: f64, per_reach: [usize; 3]) -> [usize; 3] {
        let m = per_reach.map(|m| m.max(1));
        let cell_size = DVec3::new(reach / m[0] as f64, reach / m[1] as f64, reach / m[2] as f64);
        let n = ((max - min) / cell_size).ceil().max(DVec3::ONE);
        [n.x as usize, n.y as usize, n.z as usize]
    }

    fn build(min: DVec3, max: DVec3, reach: f64, skin: f64, per_reach: [usize; 3], periodic_y: bool) -> CellGrid {
        let m = per_reach.map(|m| m.max(1));
        let mut cell_size = DVec3::new(reach / m[0] as f64, reach / m[1] as f64, reach / m[2] as f64);
        let mut periodic = None;
        if periodic_y {
            let length = max.y - min.y;
            let cells = (length / cell_size.y).floor() as usize;
            cell_size.y = length / cells as f64;
            periodic = Some(PeriodicY { min: min.y, length, cells });
        }
        let mut n = CellGrid::unpadded_cells(min, max, reach, per_reach);
        if let Some(p) = periodic {
            n[1] = p.cells;
        }
        let dims = [n[0] + 2 * m[0], n[1] + 2 * m[1], n[2] + 2 * m[2]];
        let (gx, gxy) = (dims[0] as isize, (dims[0] * dims[1]) as isize);
        let mi = m.map(|m| m as isize);
        let (mut rows, mut row_dy) = (Vec::new(), Vec::new());
        for dz in -mi[2]..=mi[2] {
            for dy in -mi[1]..=mi[1] {
                rows.push(dz * gxy + dy * gx - mi[0]);
                row_dy.push(dy);
            }
        }
        let close_rows = (-1..=1).flat_map(|dz| (-1..=1).map(move |dy| dz * gxy + dy * gx - 1)).collect();
        let close_row_dy = (-1..=1).flat_map(|_| -1..=1).collect();
        let block = m.map(|m| 2 * m);
        let block_dims = [0, 1, 2].map(|a| dims[a].div_ceil(block[a]));
        CellGrid {
            origin: min,
            cell_size,
            dims,
            start: vec![0; dims[0] * dims[1] * dims[2] + 1],
            cell: Vec::new(),
            per_reach: m,
            block_busy: vec![false; block_dims.iter().product()],
            block_dims,
            block,
            xs: Vec::new(),
            ys: Vec::new(),
            zs: Vec::new(),
            filter_slack: 0.0,
            skin,
            rows,
            close_rows,
            row_dy,
            close_row_dy,
            filter: Filter::best(),
            periodic_y: periodic,
        }
    }

    /// The periodic y axis, where there is one.
    pub fn periodic_y(&self) -> Option<PeriodicY> {
        self.periodic_y
    }

    /// The first cell of a row `row` cells (offset) and `dy` cells (in y) from cell `c` at padded
    /// y index `y`, and the y to scan it from for a particle at `py`: `py` itself, or `py`
    /// shifted by a period where the row wraps, so that `pos[j] - (x, y, z)` is the distance to
    /// j's nearest image (the unshifted y is `py`'s own bits).
    #[inline(always)]
    fn row_start(&self, c: isize, row: isize, dy: isize, y: usize, py: f64) -> (usize, f64) {
        if let Some(p) = self.periodic_y {
            let m = self.per_reach[1] as isize;
            let yy = y as isize + dy;
            let gx = self.dims[0] as isize;
            if yy < m {
                // Below the first row: the last rows, whose particles lie one period up.
                return ((c + row + p.cells as isize * gx) as usize, py + p.length);
            }
            if yy >= m + p.cells as isize {
                return ((c + row - p.cells as isize * gx) as usize, py - p.length);
            }
        }
        ((c + row) as usize, py)
    }

    /// The single-precision y the filter scans a row from: the grid's own copy `py0` of the
    /// particle's `py`, or the shifted `y` rounded where the row wraps.
    #[inline(always)]
    fn filter_y(&self, y: f64, py: f64, py0: f32) -> f32 {
        if y.to_bits() == py.to_bits() {
            py0
        } else {
            y as f32
        }
    }

    /// Brings a position's y into the period `[min, min + length)` (unchanged without one).
    #[inline]
    pub fn wrap(&self, p: DVec3) -> DVec3 {
        let Some(q) = self.periodic_y else { return p };
        let top = q.min + q.length;
        let mut y = p.y;
        if y < q.min {
            y += q.length;
            if y >= top {
                y = q.min;
            }
        } else if y >= top {
            y -= q.length;
            if y < q.min {
                y = q.min;
            }
        }
        DVec3::new(p.x, y, p.z)
    }

    /// Whether the AVX-512 candidate filter is in use.
    pub fn wide_filter(&self) -> bool {
        self.filter == Filter::Avx512
    }

    /// Uses the AVX-512 filter where the CPU has it (`true`), or the SSE2 one (`false`).
    pub fn set_wide_filter(&mut self, on: bool) {
        self.set_filter(if on { Filter::Avx512 } else { Filter::Sse2 });
    }

    /// The candidate filter in use.
    pub fn filter(&self) -> Filter {
        self.filter
    }

    /// Uses `filter` where the CPU has it, else the best one below it. Returns the one in use.
    pub fn set_filter(&mut self, filter: Filter) -> Filter {
        self.filter = Filter::ALL.into_iter().rev().find(|f| *f <= filter && f.available()).unwrap_or(Filter::Sse2);
        self.filter
    }

    /// Bytes the grid holds on the heap.
    pub fn heap_bytes(&self) -> usize {
        4 * (self.start.capacity() + self.cell.capacity() + self.xs.capacity() + self.ys.capacity() + self.zs.capacity())
            + self.block_busy.capacity()
            + 8 * (self.rows.capacity() + self.close_rows.capacity())
    }

    pub fn cell_count(&self) -> usize {
        self.dims[0] * self.dims[1] * self.dims[2]
    }

    /// Cell of a position, or OUTSIDE when it is not strictly inside the unpadded grid.
    #[inline]
    pub fn cell_of(&self, p: DVec3) -> u32 {
        let q = (p - self.origin) / self.cell_size;
        let (x, mut y, z) = (q.x.floor(), q.y.floor(), q.z.floor());
        if let Some(per) = self.periodic_y {
            // A wrapped position just below the period's top may round onto it.
            if y >= per.cells as f64 && p.y < per.min + per.length {
                y = (per.cells - 1) as f64;
            }
        }
        let m = self.per_reach;
        let inside = x >= 0.0
            && y >= 0.0
            && z >= 0.0
            && x < (self.dims[0] - 2 * m[0]) as f64
            && y < (self.dims[1] - 2 * m[1]) as f64
            && z < (self.dims[2] - 2 * m[2]) as f64;
        if !inside {
            return OUTSIDE;
        }
        let (x, y, z) = (x as usize + m[0], y as usize + m[1], z as usize + m[2]);
        ((z * self.dims[1] + y) * self.dims[0] + x) as u32
    }

    /// Counting sort by cell, then by `ids` within each cell: the order is a function of the
    /// cells and ids alone, not of the order before (so a run split over processes, each
    /// holding some of the particles, sorts them as one process would). Returns the permutation
    /// (new index -> old index) of the particles kept and fills `start` and `cell`. `cells[i]`
    /// is the cell of old particle i (OUTSIDE for those to drop).
    pub fn sort(&mut self, cells: &[u32], ids: &[u32], permutation: &mut Vec<u32>) {
        let nc = self.cell_count();
        self.start.clear();
        self.start.resize(nc + 1, 0);
        for &c in cells {
            if c != OUTSIDE {
                self.start[c as usize + 1] += 1;
            }
        }
        for c in 0..nc {
            self.start[c + 1] += self.start[c];
        }
        let kept = self.start[nc] as usize;
        permutation.clear();
        permutation.resize(kept, 0);
        self.cell.clear();
        self.cell.resize(kept, 0);
        // Next free slot of each cell: reuse a running copy of the starts.
        let mut next: Vec<u32> = self.start[..nc].to_vec();
        for (i, &c) in cells.iter().enumerate() {
            if c != OUTSIDE {
                let slot = next[c as usize] as usize;
                next[c as usize] += 1;
                permutation[slot] = i as u32;
                self.cell[slot] = c;
            }
        }
        // Within a cell by id: insertion sort, as the previous order was mostly by id already.
        for c in 0..nc {
            let s = &mut permutation[self.start[c] as usize..self.start[c + 1] as usize];
            for k in 1..s.len() {
                let mut m = k;
                while m > 0 && ids[s[m - 1] as usize] > ids[s[m] as usize] {
                    s.swap(m - 1, m);
                    m -= 1;
                }
            }
        }
    }

    /// Whether the particles of each cell are in increasing id order (as [`sort`](Self::sort)
    /// leaves them).
    pub fn ids_ordered(&self, ids: &[u32]) -> bool {
        let nc = self.cell_count();
        (0..nc).all(|c| {
            let (a, b) = (self.start[c] as usize, self.start[c + 1] as usize);
            (a + 1..b).all(|k| ids[k - 1] < ids[k])
        })
    }

    /// Rebuilds `start` from the cells of particles already in cell order (a grid saved with
    /// [`cell`](Self::cell)). Returns false, changing nothing, when `cells` is not such a list.
    /// The same grid over `cells` (each particle's cell, non-decreasing), its positions to be
    /// refreshed: a view of other particles on this grid, without copying this grid's
    /// per-particle arrays. None where `cells` do not fit (see [`restore`](Self::restore)).
    pub fn over(&self, cells: &[u32]) -> Option<CellGrid> {
        let mut g = CellGrid {
            origin: self.origin,
            cell_size: self.cell_size,
            dims: self.dims,
            start: Vec::new(),
            cell: Vec::new(),
            per_reach: self.per_reach,
            block_busy: self.block_busy.clone(),
            block_dims: self.block_dims,
            block: self.block,
            xs: Vec::new(),
            ys: Vec::new(),
            zs: Vec::new(),
            filter_slack: 0.0,
            skin: self.skin,
            rows: self.rows.clone(),
            close_rows: self.close_rows.clone(),
            row_dy: self.row_dy.clone(),
            close_row_dy: self.close_row_dy.clone(),
            filter: self.filter,
            periodic_y: self.periodic_y,
        };
        g.restore(cells).then_some(g)
    }

    pub fn restore(&mut self, cells: &[u32]) -> bool {
        let nc = self.cell_count();
        if cells.windows(2).any(|w| w[0] > w[1]) || cells.last().is_some_and(|&c| c as usize >= nc) {
            return false;
        }
        self.start.clear();
        self.start.resize(nc + 1, 0);
        for &c in cells {
            self.start[c as usize + 1] += 1;
        }
        for c in 0..nc {
            self.start[c + 1] += self.start[c];
        }
        self.cell.clear();
        self.cell.extend_from_slice(cells);
        true
    }

    /// Calls `f(j)` for every particle j in the cells around particle i's cell (i itself
    /// included), in a fixed order.
    #[inline(always)]
    pub fn for_each_candidate(&self, i: usize, mut f: impl FnMut(usize)) {
        let c = self.cell[i] as isize;
        let span = 2 * self.per_reach[0] + 1;
        for &row in &self.rows {
            let first = (c + row) as usize;
            let (a, b) = (self.start[first] as usize, self.start[first + span] as usize);
            for j in a..b {
                f(j);
            }
        }
    }
}

impl CellGrid {
    /// Calls `f(j, image)` for every particle j within `radius` of the point `x` at positions `pos`,
    /// where no particle has moved farther than `margin` since the grid was built; in particle
    /// order within each row of cells, rows in a fixed order (so sums over them are deterministic).
    ///
    /// `f` gets j and the position of j's image seen from `x`: its own position, or on a periodic
    /// y axis the one shifted by a period where j lies across the seam (see
    /// [`for_each_image_in_box`](Self::for_each_image_in_box)).
    pub fn for_each_near_point(&self, x: DVec3, radius: f64, margin: f64, pos: &[DVec3], mut f: impl FnMut(usize, DVec3)) {
        if radius.is_nan() || radius < 0.0 {
            return;
        }
        let r2 = radius * radius;
        let reach = DVec3::splat(radius + margin);
        self.for_each_image_in_box(x - reach, x + reach, |j, shift| {
            let image = shifted_y(pos[j], shift);
            if image.distance_squared(x) <= r2 {
                f(j, image);
            }
        });
    }

    /// Like [`for_each_in_box`](Self::for_each_in_box), and on a periodic y axis also through
    /// the seam: the rows of cells past either end of the period are those at the other end,
    /// and `f(j, shift)` gets the y shift (0, or a whole number of periods) that brings j's
    /// position into the box's frame. A box longer than the period covers each row once, from
    /// its lower end. Without a periodic axis the shift is 0 and the order is
    /// `for_each_in_box`'s; with one, rows within the period come in the same order too.
    pub fn for_each_image_in_box(&self, lo: DVec3, hi: DVec3, mut f: impl FnMut(usize, f64)) {
        let Some(per) = self.periodic_y else {
            return self.for_each_in_box(lo, hi, |j| f(j, 0.0));
        };
        let Some(BoxCells { a, b, x, z }) = self.box_cells(lo, hi) else { return };
        let cells = per.cells as i64;
        // Unwrapped row numbers (0..cells is the period), bounded so that the casts cannot overflow.
        let bound = 1e15;
        let y0 = a.y.clamp(-bound, bound) as i64;
        let y1 = (b.y.clamp(-bound, bound) as i64).min(y0 + cells - 1);
        for z in z.0..=z.1 {
            for yy in y0..=y1 {
                let shift = yy.div_euclid(cells) as f64 * per.length;
                for j in self.row_particles(z, yy.rem_euclid(cells) as usize + self.per_reach[1], x) {
                    f(j, shift);
                }
            }
        }
    }

    /// Calls `f(j)` for every particle binned in a cell that overlaps the box `[lo, hi]`
    /// (clamped to the grid), rows of cells in a fixed order.
    pub fn for_each_in_box(&self, lo: DVec3, hi: DVec3, mut f: impl FnMut(usize)) {
        let Some(BoxCells { a, b, x, z }) = self.box_cells(lo, hi) else { return };
        let (y0, y1) = (self.clamp_cell(a.y, 1), self.clamp_cell(b.y, 1));
        for z in z.0..=z.1 {
            for y in y0..=y1 {
                for j in self.row_particles(z, y, x) {
                    f(j);
                }
            }
        }
    }

    /// The unpadded cell coordinates (floored) of a box's corners, and its padded cell ranges
    /// along x and z clamped to the grid; None for an empty grid or a box that is not finite.
    fn box_cells(&self, lo: DVec3, hi: DVec3) -> Option<BoxCells> {
        if self.cell.is_empty() || !lo.is_finite() || !hi.is_finite() {
            return None;
        }
        let a = ((lo - self.origin) / self.cell_size).floor();
        let b = ((hi - self.origin) / self.cell_size).floor();
        Some(BoxCells {
            a,
            b,
            x: (self.clamp_cell(a.x, 0), self.clamp_cell(b.x, 0)),
            z: (self.clamp_cell(a.z, 2), self.clamp_cell(b.z, 2)),
        })
    }

    /// An unpadded cell coordinate along `axis` as a padded index, clamped to the grid.
    #[inline]
    fn clamp_cell(&self, v: f64, axis: usize) -> usize {
        (v + self.per_reach[axis] as f64).clamp(0.0, (self.dims[axis] - 1) as f64) as usize
    }

    /// The particles binned in cells `x.0..=x.1` of the row at padded (y, z).
    #[inline]
    fn row_particles(&self, z: usize, y: usize, x: (usize, usize)) -> std::ops::Range<usize> {
        let row = (z * self.dims[1] + y) * self.dims[0];
        self.start[row + x.0] as usize..self.start[row + x.1 + 1] as usize
    }
}

impl CellGrid {
    #[inline(always)]
    fn coords(&self, c: usize) -> [usize; 3] {
        // 32-bit divisions (the grid has fewer than 2^32 cells): much cheaper than 64-bit ones.
        let (c, gx, gy) = (c as u32, self.dims[0] as u32, self.dims[1] as u32);
        let row = c / gx;
        [(c - row * gx) as usize, (row % gy) as usize, (row / gy) as usize]
    }

    /// Which blocks hold a freely moving particle (as last marked).
    pub fn block_flags(&self) -> &[bool] {
        &self.block_busy
    }

    /// Sets the block marks (those of all ranks' particles, on a split simulation).
    pub fn set_block_flags(&mut self, flags: &[bool]) {
        self.block_busy.copy_from_slice(flags);
    }

    /// Records which blocks hold a particle for which `busy(i)` is true (call after `sort`).
    pub fn mark_blocks(&mut self, busy: impl Fn(usize) -> bool) {
        self.block_busy.iter_mut().for_each(|b| *b = false);
        for i in 0..self.cell.len() {
            if busy(i) {
                let [x, y, z] = self.coords(self.cell[i] as usize);
                let [bx, by, bz] = self.block;
                let b = ((z / bz) * self.block_dims[1] + y / by) * self.block_dims[0] + x / bx;
                self.block_busy[b] = true;
            }
        }
    }

    /// Whether any particle marked by `mark_blocks` may lie within the search reach of particle i
    /// (false means certainly none).
    #[inline]
    pub fn near_busy(&self, i: usize) -> bool {
        let [mx, my, mz] = self.per_reach;
        let [kx, ky, kz] = self.block;
        let [x, y, z] = self.coords(self.cell[i] as usize);
        if let Some(p) = self.periodic_y {
            // Rows that wrap reach blocks at the other end: assume they are busy.
            if y < 2 * my || y + my >= my + p.cells {
                return true;
            }
        }
        let (bx0, bx1) = ((x - mx) / kx, (x + mx) / kx);
        let (by0, by1) = ((y - my) / ky, (y + my) / ky);
        let (bz0, bz1) = ((z - mz) / kz, (z + mz) / kz);
        for bz in bz0..=bz1 {
            for by in by0..=by1 {
                for bx in bx0..=bx1 {
                    if self.block_busy[(bz * self.block_dims[1] + by) * self.block_dims[0] + bx] {
                        return true;
                    }
                }
            }
        }
        false
    }

    /// Like [`for_each_neighbour`](Self::for_each_neighbour) for a radius below one cell: scans
    /// only the 3 x 3 x 3 cells around particle i's cell. `sqrt(r2max) + 2 skin` must not exceed
    /// the smallest cell edge.
    #[inline(always)]
    pub fn for_each_close_neighbour(&self, i: usize, pos: &[DVec3], r2max: f64, f: impl FnMut(usize, DVec3, f64)) {
        // A row of cells beside particle i's cell (in y or z) can hold a neighbour only if the
        // particle is within the radius plus one skin of that face (the neighbour may have moved
        // by a skin since it was binned). Rows that cannot are left out; the others keep their order.
        let [_, y, z] = self.coords(self.cell[i] as usize);
        let reach = r2max.sqrt() + self.skin;
        let p = pos[i];
        let lo_y = self.origin.y + (y as f64 - self.per_reach[1] as f64) * self.cell_size.y;
        let lo_z = self.origin.z + (z as f64 - self.per_reach[2] as f64) * self.cell_size.z;
        let (y0, y1) = ((p.y - lo_y < reach) as usize, (lo_y + self.cell_size.y - p.y < reach) as usize);
        let (z0, z1) = ((p.z - lo_z < reach) as usize, (lo_z + self.cell_size.z - p.z < reach) as usize);
        let mut rows = [0isize; 9];
        let mut dys = [0isize; 9];
        let mut n = 0;
        for dz in 1 - z0..=1 + z1 {
            for dy in 1 - y0..=1 + y1 {
                rows[n] = self.close_rows[3 * dz + dy];
                dys[n] = self.close_row_dy[3 * dz + dy];
                n += 1;
            }
        }
        self.scan(i, pos, r2max, &rows[..n], &dys[..n], 3, f);
    }

    /// Panics unless every candidate index (below the number of particles sorted) lies in `pos`
    /// and a whole vector from it in the single-precision arrays (refreshed since the sort):
    /// the wide filters and the exact stages read unchecked.
    #[inline(always)]
    fn check_lengths(&self, pos: &[DVec3]) {
        let sorted = self.start.last().map_or(0, |&s| s as usize);
        assert!(
            sorted <= pos.len() && sorted + PAD <= self.xs.len() && sorted + PAD <= self.ys.len() && sorted + PAD <= self.zs.len(),
            "the neighbour grid holds {sorted} particles: pass their positions, refreshed since the sort"
        );
    }

    /// Copies the positions into the single-precision arrays the candidate filter reads. Call
    /// after positions change and before the next neighbour pass.
    pub fn refresh_positions(&mut self, pos: &[DVec3]) {
        use rayon::prelude::*;
        self.xs.resize(pos.len() + PAD, 0.0);
        self.ys.resize(pos.len() + PAD, 0.0);
        self.zs.resize(pos.len() + PAD, 0.0);
        let largest = pos.par_iter().map(|p| p.abs().max_element()).reduce(|| 0.0, f64::max);
        // Rounding to f32 moves each coordinate by at most half an ulp of the largest.
        self.filter_slack = 4.0 * f32::EPSILON as f64 * largest.max(1e-30);
        self.xs.par_iter_mut().zip(self.ys.par_iter_mut()).zip(self.zs.par_iter_mut()).zip(pos.par_iter()).for_each(|(((x, y), z), p)| {
            *x = p.x as f32;
            *y = p.y as f32;
            *z = p.z as f32;
        });
    }

    /// Like [`refresh_positions`](Self::refresh_positions) for particles `which` only (the
    /// others' positions unchanged since the last refresh); the filter's margin only grows.
    pub fn refresh_positions_of(&mut self, pos: &[DVec3], which: &[u32]) {
        let mut largest: f64 = 0.0;
        for &i in which {
            let (i, p) = (i as usize, pos[i as usize]);
            largest = largest.max(p.abs().max_element());
            self.xs[i] = p.x as f32;
            self.ys[i] = p.y as f32;
            self.zs[i] = p.z as f32;
        }
        self.filter_slack = self.filter_slack.max(4.0 * f32::EPSILON as f64 * largest.max(1e-30));
    }

    /// Calls `f(j, r_j - r_i, |r_j - r_i|^2)` for every particle j != i closer than `sqrt(r2max)`
    /// to particle i, in a fixed order (the order of the sorted particles within each row).
    ///
    /// Candidates are first filtered eight at a time in single precision with a safety margin
    /// larger than the rounding error, without branches; the few that pass are tested exactly in
    /// double precision. The result is the same as testing every candidate in double precision.
    #[inline(always)]
    pub fn for_each_neighbour(&self, i: usize, pos: &[DVec3], r2max: f64, f: impl FnMut(usize, DVec3, f64)) {
        self.scan(i, pos, r2max, &self.rows, &self.row_dy, 2 * self.per_reach[0] + 1, f);
    }

    /// The candidate filter over `rows` of `span` cells each (offsets of the first cell of each
    /// row from particle i's cell, and their y offsets in cells `dys`, for a periodic y).
    #[inline(always)]
    #[allow(clippy::too_many_arguments)]
    fn scan(&self, i: usize, pos: &[DVec3], r2max: f64, rows: &[isize], dys: &[isize], span: usize, mut f: impl FnMut(usize, DVec3, f64)) {
        self.check_lengths(pos);
        let pi0 = pos[i];
        let (px, py0, pz) = (self.xs[i], self.ys[i], self.zs[i]);
        let loose = r2max.sqrt() + 2.0 * self.filter_slack;
        let lim = (loose * loose * (1.0 + 1e-6)) as f32;
        let c = self.cell[i] as isize;
        let yc = if self.periodic_y.is_some() { self.coords(c as usize)[1] } else { 0 };
        // The scanning position, shifted by a period for the rows that wrap (set for each row).
        #[allow(unused_assignments)]
        let mut pi = pi0;
        // A macro, not a closure: it must be inlined at both call sites.
        macro_rules! exact {
            ($j:expr) => {{
                let j = $j;
                let d = pos[j] - pi;
                let r2 = d.x * d.x + d.y * d.y + d.z * d.z;
                if r2 < r2max && j != i {
                    f(j, d, r2);
                }
            }};
        }
        #[cfg(target_arch = "x86_64")]
        if self.filter == Filter::Avx2 {
            use std::arch::x86_64::*;
            // SAFETY: the AVX2 filter is only chosen where the CPU has AVX2 and FMA; callers
            // compiled for it by `neighbour_pass!` inline it. Rows end within the arrays, and
            // whole vectors from below the particle count stay within their padding
            // (`check_lengths` above).
            unsafe {
                let (vx, vz, vl) = (_mm256_set1_ps(px), _mm256_set1_ps(pz), _mm256_set1_ps(lim));
                let (iota, eight) = (_mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7), _mm256_set1_epi32(8));
                for (&row, &dy) in rows.iter().zip(dys) {
                    let (first, y) = self.row_start(c, row, dy, yc, pi0.y);
                    pi = DVec3::new(pi0.x, y, pi0.z);
                    let vy = _mm256_set1_ps(self.filter_y(y, pi0.y, py0));
                    let (mut a, b) = (self.start[first] as usize, self.start[first + span] as usize);
                    let (vb, mut lane) = (_mm256_set1_epi32(b as i32), _mm256_add_epi32(_mm256_set1_epi32(a as i32), iota));
                    while a < b {
                        let mut mask = self.filter8(a, lane, vb, vx, vy, vz, vl);
                        while mask != 0 {
                            let t = mask.trailing_zeros() as usize;
                            mask &= mask - 1;
                            exact!(a + t);
                        }
                        a += 8;
                        lane = _mm256_add_epi32(lane, eight);
                    }
                }
            }
            return;
        }
        #[cfg(target_arch = "x86_64")]
        if self.filter == Filter::Avx512 {
            use std::arch::x86_64::*;
            // SAFETY: the AVX-512 filter is only chosen where the CPU has what it needs; callers
            // compiled for it by `neighbour_pass!` inline it. Rows end within the arrays.
            unsafe {
                let (vx, vz, vl) = (_mm512_set1_ps(px), _mm512_set1_ps(pz), _mm512_set1_ps(lim));
                for (&row, &dy) in rows.iter().zip(dys) {
                    let (first, y) = self.row_start(c, row, dy, yc, pi0.y);
                    pi = DVec3::new(pi0.x, y, pi0.z);
                    let vy = _mm512_set1_ps(self.filter_y(y, pi0.y, py0));
                    let (mut a, b) = (self.start[first] as usize, self.start[first + span] as usize);
                    while a < b {
                        let mut mask = self.filter16(a, b, vx, vy, vz, vl) as u32;
                        while mask != 0 {
                            let t = mask.trailing_zeros() as usize;
                            mask &= mask - 1;
                            exact!(a + t);
                        }
                        a += 16;
                    }
                }
            }
            return;
        }
        for (&row, &dy) in rows.iter().zip(dys) {
            let (first, y) = self.row_start(c, row, dy, yc, pi0.y);
            pi = DVec3::new(pi0.x, y, pi0.z);
            let py = self.filter_y(y, pi0.y, py0);
            let (a, b) = (self.start[first] as usize, self.start[first + span] as usize);
            let (xs, ys, zs) = (&self.xs[a..b], &self.ys[a..b], &self.zs[a..b]);
            let n = b - a;
            let mut k = 0;
            while k + 4 <= n {
                let mut mask = self.filter4(a + k, px, py, pz, lim);
                while mask != 0 {
                    let t = mask.trailing_zeros() as usize;
                    mask &= mask - 1;
                    exact!(a + k + t);
                }
                k += 4;
            }
            while k < n {
                let (dx, dy, dz) = (xs[k] - px, ys[k] - py, zs[k] - pz);
                if dx * dx + dy * dy + dz * dz < lim {
                    exact!(a + k);
                }
                k += 1;
            }
        }
    }
}

/// Packed pairs are handed on once more than this many are waiting.
const FLUSH: usize = 64;
/// Entries past the last particle in the single-precision arrays, so that a wide filter may
/// read a whole vector at the end of a row.
const PAD: usize = 16;
/// Room for FLUSH + 16 packed entries plus the 8 that a last group of the exact stage may store
/// beyond them.
const ROOM: usize = FLUSH + 16 + 8;

/// Where a pair scan of one particle stands between two batches.
struct PairScan {
    pi0: DVec3,
    /// The particle's single-precision position (the grid's copies).
    px: f32,
    py0: f32,
    pz: f32,
    /// The filter's squared radius (single precision, with the rounding margin).
    lim: f32,
    /// The particle's cell, its padded y index (periodic grids) and the cells per row.
    c: isize,
    yc: usize,
    span: usize,
    /// The next row to start, and the candidates `a..b` of the row being read.
    next_row: usize,
    a: usize,
    b: usize,
    /// The y that the row being read is scanned from (`pi0.y`, or shifted by a period), and the
    /// filter's single-precision copy of it.
    y: f64,
    fy: f32,
}

/// One batch of pairs, as the exact stage leaves them: j, dx, dy, dz, r2, r and 1 / r.
struct PairBatch {
    j: [MaybeUninit<u32>; ROOM],
    t: [[MaybeUninit<f64>; ROOM]; 6],
}

impl PairBatch {
    /// # Safety
    /// Entry k must have been written.
    #[inline(always)]
    unsafe fn pair(&self, k: usize) -> Pair {
        let v = |q: usize| self.t[q][k].assume_init();
        Pair { j: self.j[k].assume_init() as usize, d: DVec3::new(v(0), v(1), v(2)), r2: v(3), r: v(4), inv_r: v(5) }
    }

    #[inline(always)]
    fn put(&mut self, k: usize, j: usize, d: DVec3, r2: f64, r: f64, inv_r: f64) {
        self.j[k] = MaybeUninit::new(j as u32);
        for (q, v) in [d.x, d.y, d.z, r2, r, inv_r].into_iter().enumerate() {
            self.t[q][k] = MaybeUninit::new(v);
        }
    }
}

impl CellGrid {
    /// Calls `f` for every particle j != i closer than `sqrt(r2max)` to particle i, in the order
    /// of [`for_each_neighbour`](Self::for_each_neighbour), with `r` and `1 / r` as well.
    ///
    /// `inv_r` is [`inverse_sqrt`]`(r2)` and `r` is `r2 * inv_r` (both within about two ulps of
    /// the correctly rounded values). The candidates that pass the single-precision filter are
    /// packed, their exact distances and these terms computed (eight or four at a time with the
    /// wide filters, with the same IEEE operations in the same order, so the values are bitwise
    /// those of the scalar path) into a batch of about 64 pairs, and `f` then runs over the
    /// batch. `f` is called from one place only whatever the filter, so that the compiler
    /// inlines it into the pass (called from several, a pass's pair body stayed a function
    /// call per pair, with its sums in memory: twice the time).
    #[inline(always)]
    pub fn for_each_pair(&self, i: usize, pos: &[DVec3], r2max: f64, mut f: impl FnMut(&Pair)) {
        self.check_lengths(pos);
        let (px, py0, pz) = (self.xs[i], self.ys[i], self.zs[i]);
        let loose = r2max.sqrt() + 2.0 * self.filter_slack;
        let c = self.cell[i] as isize;
        let mut scan = PairScan {
            pi0: pos[i],
            px,
            py0,
            pz,
            lim: (loose * loose * (1.0 + 1e-6)) as f32,
            c,
            yc: if self.periodic_y.is_some() { self.coords(c as usize)[1] } else { 0 },
            span: 2 * self.per_reach[0] + 1,
            next_row: 0,
            a: 0,
            b: 0,
            y: pos[i].y,
            fy: py0,
        };
        // Left uninitialised (clearing it cost more than a pass's arithmetic): every entry read
        // was written by the fill first.
        let mut batch = PairBatch { j: [MaybeUninit::uninit(); ROOM], t: [[MaybeUninit::uninit(); ROOM]; 6] };
        // The gathers index f64 coordinates with 32-bit offsets (3 per particle).
        #[cfg(target_arch = "x86_64")]
        let gathers = pos.len() <= (i32::MAX / 3) as usize;
        loop {
            let kept = match self.filter {
                // SAFETY: the AVX-512 and AVX2 filters are only chosen where the CPU has what
                // they need; callers compiled for them by `neighbour_pass!` inline them.
                #[cfg(target_arch = "x86_64")]
                Filter::Avx512 if gathers => unsafe { self.fill_avx512(&mut scan, i, pos, r2max, &mut batch) },
                #[cfg(target_arch = "x86_64")]
                Filter::Avx2 if gathers => unsafe { self.fill_avx2(&mut scan, i, pos, r2max, &mut batch) },
                _ => self.fill_narrow(&mut scan, i, pos, r2max, &mut batch),
            };
            for k in 0..kept {
                // SAFETY: the fill wrote the entries below `kept`.
                f(&unsafe { batch.pair(k) });
            }
            if scan.a >= scan.b && scan.next_row == self.rows.len() {
                return;
            }
        }
    }

    /// Starts the next row of `scan`: its candidates and the y it is scanned from. Returns false
    /// where a batch is waiting that was packed with another y (it must be computed first).
    #[inline(always)]
    fn next_row(&self, scan: &mut PairScan, waiting: bool) -> bool {
        let r = scan.next_row;
        let (first, y) = self.row_start(scan.c, self.rows[r], self.row_dy[r], scan.yc, scan.pi0.y);
        if y.to_bits() != scan.y.to_bits() {
            if waiting {
                return false;
            }
            scan.y = y;
            scan.fy = self.filter_y(y, scan.pi0.y, scan.py0);
        }
        (scan.a, scan.b) = (self.start[first] as usize, self.start[first + scan.span] as usize);
        scan.next_row += 1;
        true
    }

    /// The scalar pair path's next batch (four candidates per compare with SSE2 or NEON): the
    /// candidates are tested in double precision one by one as the filter passes them. Returns
    /// how many pairs it wrote.
    #[inline(never)]
    fn fill_narrow(&self, scan: &mut PairScan, i: usize, pos: &[DVec3], r2max: f64, out: &mut PairBatch) -> usize {
        let mut kept = 0usize;
        macro_rules! exact {
            ($j:expr) => {{
                let j = $j;
                let d = pos[j] - DVec3::new(scan.pi0.x, scan.y, scan.pi0.z);
                let r2 = d.x * d.x + d.y * d.y + d.z * d.z;
                if r2 < r2max && j != i {
                    let inv_r = inverse_sqrt(r2);
                    out.put(kept, j, d, r2, r2 * inv_r, inv_r);
                    kept += 1;
                }
            }};
        }
        // Four survivors at most per group: stop with room for one more.
        while kept <= FLUSH {
            if scan.a >= scan.b {
                if scan.next_row == self.rows.len() {
                    break;
                }
                self.next_row(scan, false);
                continue;
            }
            let (a, (px, py, pz, lim)) = (scan.a, (scan.px, scan.fy, scan.pz, scan.lim));
            if scan.b - a >= 4 {
                let mut mask = self.filter4(a, px, py, pz, lim);
                while mask != 0 {
                    let t = mask.trailing_zeros() as usize;
                    mask &= mask - 1;
                    exact!(a + t);
                }
                scan.a += 4;
                continue;
            }
            let (dx, dy, dz) = (self.xs[a] - px, self.ys[a] - py, self.zs[a] - pz);
            if dx * dx + dy * dy + dz * dz < lim {
                exact!(a);
            }
            scan.a += 1;
        }
        kept
    }

    /// The baseline filter on candidates `a..a + 4` (all four must exist): a bit for each within
    /// the squared radius `lim` of (px, py, pz), in single precision, with the arithmetic of the
    /// wider filters. SSE2 on x86_64 (one movemask), NEON on aarch64 (the lanes' bits gathered by
    /// a weighted horizontal add: NEON has no movemask), one by one elsewhere.
    #[inline(always)]
    fn filter4(&self, a: usize, px: f32, py: f32, pz: f32, lim: f32) -> u32 {
        assert!(a + 4 <= self.xs.len() && a + 4 <= self.ys.len() && a + 4 <= self.zs.len());
        #[cfg(target_arch = "x86_64")]
        {
            use std::arch::x86_64::*;
            // SAFETY: SSE2 is part of x86_64; the unaligned loads stay within the arrays (above).
            unsafe {
                let dx = _mm_sub_ps(_mm_loadu_ps(self.xs.as_ptr().add(a)), _mm_set1_ps(px));
                let dy = _mm_sub_ps(_mm_loadu_ps(self.ys.as_ptr().add(a)), _mm_set1_ps(py));
                let dz = _mm_sub_ps(_mm_loadu_ps(self.zs.as_ptr().add(a)), _mm_set1_ps(pz));
                let r2 = _mm_add_ps(_mm_add_ps(_mm_mul_ps(dx, dx), _mm_mul_ps(dy, dy)), _mm_mul_ps(dz, dz));
                _mm_movemask_ps(_mm_cmplt_ps(r2, _mm_set1_ps(lim))) as u32
            }
        }
        #[cfg(target_arch = "aarch64")]
        {
            use std::arch::aarch64::*;
            // SAFETY: NEON is part of aarch64; the loads stay within the arrays (above).
            unsafe {
                let bit = vld1q_u32([1u32, 2, 4, 8].as_ptr());
                let dx = vsubq_f32(vld1q_f32(self.xs.as_ptr().add(a)), vdupq_n_f32(px));
                let dy = vsubq_f32(vld1q_f32(self.ys.as_ptr().add(a)), vdupq_n_f32(py));
                let dz = vsubq_f32(vld1q_f32(self.zs.as_ptr().add(a)), vdupq_n_f32(pz));
                let r2 = vaddq_f32(vaddq_f32(vmulq_f32(dx, dx), vmulq_f32(dy, dy)), vmulq_f32(dz, dz));
                vaddvq_u32(vandq_u32(vcltq_f32(r2, vdupq_n_f32(lim)), bit))
            }
        }
        #[cfg(not(any(target_arch = "x86_64", target_arch = "aarch64")))]
        {
            (0..4).fold(0u32, |mask, k| {
                let (dx, dy, dz) = (self.xs[a + k] - px, self.ys[a + k] - py, self.zs[a + k] - pz);
                mask | ((dx * dx + dy * dy + dz * dz < lim) as u32) << k
            })
        }
    }

    /// The AVX2 filter on the eight candidates from `a` whose indices `lane` holds (a + 0..8): a
    /// bit for each below `vb` (the row's end b in every lane) and within the squared radius `vl`
    /// of the point (vx, vy, vz), in single precision. Whole vectors are read whatever the count
    /// (the arrays have PAD entries past the last particle), so a row's tail needs no branch.
    /// r^2 is taken by fused multiply-adds: a filter only has to keep every pair within the
    /// radius (its margin covers either rounding), and the exact double-precision test decides.
    ///
    /// # Safety
    /// The CPU must have AVX2 and FMA, and `a + 8 <= xs.len()` (so for any `a` below the
    /// particle count: the arrays have PAD entries past it).
    #[cfg(target_arch = "x86_64")]
    #[inline(always)]
    #[allow(clippy::too_many_arguments)]
    unsafe fn filter8(
        &self,
        a: usize,
        lane: std::arch::x86_64::__m256i,
        vb: std::arch::x86_64::__m256i,
        vx: std::arch::x86_64::__m256,
        vy: std::arch::x86_64::__m256,
        vz: std::arch::x86_64::__m256,
        vl: std::arch::x86_64::__m256,
    ) -> usize {
        use std::arch::x86_64::*;
        let dx = _mm256_sub_ps(_mm256_loadu_ps(self.xs.as_ptr().add(a)), vx);
        let dy = _mm256_sub_ps(_mm256_loadu_ps(self.ys.as_ptr().add(a)), vy);
        let dz = _mm256_sub_ps(_mm256_loadu_ps(self.zs.as_ptr().add(a)), vz);
        let r2 = _mm256_fmadd_ps(dz, dz, _mm256_fmadd_ps(dy, dy, _mm256_mul_ps(dx, dx)));
        let near = _mm256_and_ps(_mm256_cmp_ps::<_CMP_LT_OQ>(r2, vl), _mm256_castsi256_ps(_mm256_cmpgt_epi32(vb, lane)));
        _mm256_movemask_ps(near) as usize
    }

    /// The AVX2 pair path's next batch: candidates filtered eight at a time and packed until more
    /// than FLUSH wait (or a row scanned from another y comes), then their exact distances, r and
    /// 1 / r four at a time with the scalar path's operations in its order (so the values are
    /// bitwise those of [`for_each_neighbour`] with [`inverse_sqrt`]). Returns how many pairs it
    /// wrote.
    ///
    /// # Safety
    /// The CPU must have AVX2, and `pos.len() <= i32::MAX / 3`.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma,popcnt,bmi1")]
    #[inline(never)]
    unsafe fn fill_avx2(&self, scan: &mut PairScan, i: usize, pos: &[DVec3], r2max: f64, out: &mut PairBatch) -> usize {
        use std::arch::x86_64::*;
        // Room for FLUSH + 8 candidates, plus 3 a last group of four may read past them. Left
        // uninitialised (as the AVX-512 fill's): every entry below len + 3 is written first.
        let mut packed = [MaybeUninit::<u32>::uninit(); FLUSH + 8 + 3];
        let mut len = 0usize;
        let (vx, vz, vl) = (_mm256_set1_ps(scan.px), _mm256_set1_ps(scan.pz), _mm256_set1_ps(scan.lim));
        let (iota, eight) = (_mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7), _mm256_set1_epi32(8));
        while len <= FLUSH {
            if scan.a < scan.b {
                // The rest of the row, eight candidates at a time (whole vectors: the arrays
                // are padded), until it ends or the batch is full. `lane` holds the candidates'
                // indices; those at or past b are masked off.
                let (mut a, b) = (scan.a, scan.b);
                let (vy, vb) = (_mm256_set1_ps(scan.fy), _mm256_set1_epi32(b as i32));
                let mut lane = _mm256_add_epi32(_mm256_set1_epi32(a as i32), iota);
                loop {
                    let mask = self.filter8(a, lane, vb, vx, vy, vz, vl);
                    // The survivors' indices packed in lane order by a permutation from a table
                    // (AVX2 has no compress), stored eight at a time.
                    let order = _mm256_loadu_si256(COMPRESS8[mask].as_ptr() as *const __m256i);
                    _mm256_storeu_si256(packed.as_mut_ptr().add(len) as *mut __m256i, _mm256_permutevar8x32_epi32(lane, order));
                    len += mask.count_ones() as usize;
                    a += 8;
                    lane = _mm256_add_epi32(lane, eight);
                    if a >= b || len > FLUSH {
                        break;
                    }
                }
                scan.a = a;
                continue;
            }
            if scan.next_row == self.rows.len() || !self.next_row(scan, len > 0) {
                break;
            }
        }
        let base = pos.as_ptr() as *const f64;
        let (qx, qy, qz, vr2) = (_mm256_set1_pd(scan.pi0.x), _mm256_set1_pd(scan.y), _mm256_set1_pd(scan.pi0.z), _mm256_set1_pd(r2max));
        let (three_halves, half_k) = (_mm256_set1_pd(1.5), _mm256_set1_pd(0.5));
        let me = i as u32;
        let mut kept = 0usize;
        // The lanes past the last candidate read particle i itself (a valid index, never kept).
        packed[len..len + 3].fill(MaybeUninit::new(me));
        let mut g = 0;
        while g < len {
            let n = (len - g).min(4);
            let idx = _mm_loadu_si128(packed.as_ptr().add(g) as *const __m128i);
            // Four positions loaded whole and transposed: on AMD's cores (Zen 3 here) three
            // gathers of four cost more than these eight loads and five shuffles.
            let at = |q: usize| base.add(3 * packed.get_unchecked(g + q).assume_init() as usize);
            let (p0, p1, p2, p3) = (at(0), at(1), at(2), at(3));
            let xy02 = _mm256_insertf128_pd::<1>(_mm256_castpd128_pd256(_mm_loadu_pd(p0)), _mm_loadu_pd(p2));
            let xy13 = _mm256_insertf128_pd::<1>(_mm256_castpd128_pd256(_mm_loadu_pd(p1)), _mm_loadu_pd(p3));
            let z01 = _mm_loadh_pd(_mm_load_sd(p0.add(2)), p1.add(2));
            let z23 = _mm_loadh_pd(_mm_load_sd(p2.add(2)), p3.add(2));
            let dx = _mm256_sub_pd(_mm256_unpacklo_pd(xy02, xy13), qx);
            let dy = _mm256_sub_pd(_mm256_unpackhi_pd(xy02, xy13), qy);
            let dz = _mm256_sub_pd(_mm256_insertf128_pd::<1>(_mm256_castpd128_pd256(z01), z23), qz);
            let r2 = _mm256_add_pd(_mm256_add_pd(_mm256_mul_pd(dx, dx), _mm256_mul_pd(dy, dy)), _mm256_mul_pd(dz, dz));
            let inside = _mm256_movemask_pd(_mm256_cmp_pd::<_CMP_LT_OQ>(r2, vr2)) as u32 & ((1u32 << n) - 1);
            let seed = _mm256_cvtps_pd(_mm_div_ps(_mm_set1_ps(1.0), _mm_sqrt_ps(_mm256_cvtpd_ps(r2))));
            let half = _mm256_mul_pd(half_k, r2);
            let y = _mm256_mul_pd(seed, _mm256_sub_pd(three_halves, _mm256_mul_pd(_mm256_mul_pd(half, seed), seed)));
            let inv_r = _mm256_mul_pd(y, _mm256_sub_pd(three_halves, _mm256_mul_pd(_mm256_mul_pd(half, y), y)));
            let r = _mm256_mul_pd(r2, inv_r);
            // The survivors other than i itself, compressed into the batch in lane order by
            // a permutation from a table (AVX2 has no compress): full-width stores, the lanes
            // past the survivors overwritten by the next group or never read.
            let me_lanes = _mm_movemask_ps(_mm_castsi128_ps(_mm_cmpeq_epi32(idx, _mm_set1_epi32(me as i32)))) as u32;
            let keep = (inside & !me_lanes) as usize;
            let perm = _mm256_loadu_si256(COMPRESS4_PD[keep].as_ptr() as *const __m256i);
            let js =
                _mm_castps_si128(_mm_permutevar_ps(_mm_castsi128_ps(idx), _mm_loadu_si128(COMPRESS8[keep].as_ptr() as *const __m128i)));
            _mm_storeu_si128(out.j.as_mut_ptr().add(kept) as *mut __m128i, js);
            for (q, v) in [dx, dy, dz, r2, r, inv_r].into_iter().enumerate() {
                _mm256_storeu_pd(
                    out.t[q].as_mut_ptr().add(kept) as *mut f64,
                    _mm256_castps_pd(_mm256_permutevar8x32_ps(_mm256_castpd_ps(v), perm)),
                );
            }
            kept += keep.count_ones() as usize;
            g += 4;
        }
        kept
    }

    /// The wide filter on candidates `a..min(a + 16, b)`: a bit for each within the squared radius
    /// `vl` of the point (vx, vy, vz), in single precision. Masked loads read only lanes below `b`.
    ///
    /// # Safety
    /// The CPU must support what [`Filter::Avx512`] needs, and `b <= xs.len()`.
    #[cfg(target_arch = "x86_64")]
    #[inline(always)]
    unsafe fn filter16(
        &self,
        a: usize,
        b: usize,
        vx: std::arch::x86_64::__m512,
        vy: std::arch::x86_64::__m512,
        vz: std::arch::x86_64::__m512,
        vl: std::arch::x86_64::__m512,
    ) -> u16 {
        use std::arch::x86_64::*;
        let left = b - a;
        let lanes: u16 = if left >= 16 { u16::MAX } else { (1u16 << left) - 1 };
        let dx = _mm512_sub_ps(_mm512_maskz_loadu_ps(lanes, self.xs.as_ptr().add(a)), vx);
        let dy = _mm512_sub_ps(_mm512_maskz_loadu_ps(lanes, self.ys.as_ptr().add(a)), vy);
        let dz = _mm512_sub_ps(_mm512_maskz_loadu_ps(lanes, self.zs.as_ptr().add(a)), vz);
        let r2 = _mm512_add_ps(_mm512_add_ps(_mm512_mul_ps(dx, dx), _mm512_mul_ps(dy, dy)), _mm512_mul_ps(dz, dz));
        _mm512_mask_cmplt_ps_mask(lanes, r2, vl)
    }

    /// The AVX-512 pair path's next batch: candidates filtered sixteen at a time and packed until
    /// more than FLUSH wait (or a row scanned from another y comes), then every group of eight
    /// computed and its survivors compressed into the batch (no data-dependent branch, so the
    /// groups overlap in the pipeline). Returns how many pairs it wrote.
    ///
    /// # Safety
    /// The CPU must support what [`Filter::Avx512`] needs, and `pos.len() <= i32::MAX / 3`.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f,avx512vl,avx2,popcnt,bmi1")]
    #[inline(never)]
    unsafe fn fill_avx512(&self, scan: &mut PairScan, i: usize, pos: &[DVec3], r2max: f64, out: &mut PairBatch) -> usize {
        use std::arch::x86_64::*;
        // Left uninitialised: every element read below was written first, and the partial group
        // is read with a masked load.
        let mut packed = [MaybeUninit::<u32>::uninit(); ROOM];
        let mut len = 0usize;
        let (vx, vz, vl) = (_mm512_set1_ps(scan.px), _mm512_set1_ps(scan.pz), _mm512_set1_ps(scan.lim));
        let iota = _mm512_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15);
        while len <= FLUSH {
            if scan.a < scan.b {
                let mask = self.filter16(scan.a, scan.b, vx, _mm512_set1_ps(scan.fy), vz, vl);
                let idx = _mm512_add_epi32(_mm512_set1_epi32(scan.a as i32), iota);
                _mm512_storeu_si512(packed.as_mut_ptr().add(len) as *mut __m512i, _mm512_maskz_compress_epi32(mask, idx));
                len += mask.count_ones() as usize;
                scan.a += 16;
                continue;
            }
            if scan.next_row == self.rows.len() || !self.next_row(scan, len > 0) {
                break;
            }
        }
        let base = pos.as_ptr() as *const f64;
        let (qx, qy, qz, vr2) = (_mm512_set1_pd(scan.pi0.x), _mm512_set1_pd(scan.y), _mm512_set1_pd(scan.pi0.z), _mm512_set1_pd(r2max));
        let (one, me, three_halves) = (_mm256_set1_epi32(1), _mm256_set1_epi32(i as i32), _mm512_set1_pd(1.5));
        let mut kept = 0usize;
        let mut g = 0;
        while g < len {
            let lanes: u8 = if len - g >= 8 { u8::MAX } else { (1u8 << (len - g)) - 1 };
            let idx = _mm256_maskz_loadu_epi32(lanes, packed.as_ptr().add(g) as *const i32);
            // Offsets of x, y, z in units of f64 (a DVec3 is three f64s).
            let ox = _mm256_add_epi32(_mm256_slli_epi32(idx, 1), idx);
            let oy = _mm256_add_epi32(ox, one);
            let oz = _mm256_add_epi32(oy, one);
            let zero = _mm512_setzero_pd();
            let dx = _mm512_sub_pd(_mm512_mask_i32gather_pd::<8>(zero, lanes, ox, base), qx);
            let dy = _mm512_sub_pd(_mm512_mask_i32gather_pd::<8>(zero, lanes, oy, base), qy);
            let dz = _mm512_sub_pd(_mm512_mask_i32gather_pd::<8>(zero, lanes, oz, base), qz);
            // The order of operations of the scalar `d.x * d.x + d.y * d.y + d.z * d.z`.
            let r2 = _mm512_add_pd(_mm512_add_pd(_mm512_mul_pd(dx, dx), _mm512_mul_pd(dy, dy)), _mm512_mul_pd(dz, dz));
            let keep = _mm512_mask_cmplt_pd_mask(lanes, r2, vr2) & _mm256_cmpneq_epi32_mask(idx, me);
            // `inverse_sqrt`, operation for operation: a correctly rounded f32 seed, then two
            // Newton steps in f64.
            let seed = _mm512_cvtps_pd(_mm256_div_ps(_mm256_set1_ps(1.0), _mm256_sqrt_ps(_mm512_cvtpd_ps(r2))));
            let half = _mm512_mul_pd(_mm512_set1_pd(0.5), r2);
            let y = _mm512_mul_pd(seed, _mm512_sub_pd(three_halves, _mm512_mul_pd(_mm512_mul_pd(half, seed), seed)));
            let inv_r = _mm512_mul_pd(y, _mm512_sub_pd(three_halves, _mm512_mul_pd(_mm512_mul_pd(half, y), y)));
            let r = _mm512_mul_pd(r2, inv_r);
            // Full-width stores of the compressed vectors: the lanes past the survivors are
            // overwritten by the next group or never read.
            _mm256_storeu_si256(out.j.as_mut_ptr().add(kept) as *mut __m256i, _mm256_maskz_compress_epi32(keep, idx));
            for (q, v) in [dx, dy, dz, r2, r, inv_r].into_iter().enumerate() {
                _mm512_storeu_pd(out.t[q].as_mut_ptr().add(kept) as *mut f64, _mm512_maskz_compress_pd(keep, v));
            }
            kept += keep.count_ones() as usize;
            g += 8;
        }
        kept
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A small deterministic generator of numbers in [0, 1).
    fn lcg(seed: u64) -> impl FnMut() -> f64 {
        let mut state = seed;
        move || {
            state = state.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            (state >> 11) as f64 / (1u64 << 53) as f64
        }
    }

    /// The grid finds exactly the pairs all-pairs search finds, after particles moved by less
    /// than the skin.
    #[test]
    fn grid_search_matches_brute_force() {
        let re = 0.021;
        let skin = 0.003;
        let mut rnd = lcg(7);
        let mut pts: Vec<DVec3> = (0..3000).map(|_| DVec3::new(rnd() * 0.2, rnd() * 0.1, rnd() * 0.15)).collect();
        // A dense cluster: hundreds of neighbours and rows longer than one 16-wide compare, so
        // the packed path flushes more than once per particle.
        pts.extend((0..400).map(|_| DVec3::new(0.1, 0.05, 0.07) + 0.01 * DVec3::new(rnd(), rnd(), rnd())));
        for per_reach in [[1, 1, 1], [2, 2, 2], [3, 3, 3], [2, 1, 1], [3, 1, 2]] {
            let mut grid = CellGrid::new(DVec3::ZERO, DVec3::new(0.2, 0.1, 0.15), re + 2.0 * skin, skin, per_reach);
            let cells: Vec<u32> = pts.iter().map(|p| grid.cell_of(*p)).collect();
            // Ids against the input order, so the sort within cells has work to do.
            let ids: Vec<u32> = (0..pts.len() as u32).rev().collect();
            let mut perm = Vec::new();
            grid.sort(&cells, &ids, &mut perm);
            let sorted_ids: Vec<u32> = perm.iter().map(|&o| ids[o as usize]).collect();
            assert!(grid.ids_ordered(&sorted_ids));
            assert_eq!(perm.len(), pts.len());
            // Move every particle by up to `skin` after binning.
            let moved: Vec<DVec3> =
                perm.iter().map(|&o| pts[o as usize] + skin * 0.999 * (DVec3::new(rnd(), rnd(), rnd()) * 2.0 - 1.0).normalize()).collect();
            for i in 0..moved.len() {
                let mut found = Vec::new();
                grid.for_each_candidate(i, |j| {
                    if j != i && moved[j].distance(moved[i]) < re {
                        found.push(j);
                    }
                });
                found.sort();
                let brute: Vec<usize> = (0..moved.len()).filter(|&j| j != i && moved[j].distance(moved[i]) < re).collect();
                assert_eq!(found, brute, "particle {i}");
                let mut filtered = Vec::new();
                if i == 0 {
                    grid.refresh_positions(&moved);
                }
                grid.for_each_neighbour(i, &moved, re * re, |j, d, r2| {
                    assert!((d - (moved[j] - moved[i])).length() == 0.0 && r2 < re * re);
                    filtered.push(j);
                });
                // The pair form gives the same neighbours in the same order with either filter,
                // and r, 1 / r bitwise equal to the scalar square root and division.
                for wide in Filter::ALL {
                    grid.set_filter(wide);
                    let mut pairs = Vec::new();
                    grid.for_each_pair(i, &moved, re * re, |p| {
                        assert_eq!(p.d, moved[p.j] - moved[i]);
                        assert_eq!(p.r2, p.d.x * p.d.x + p.d.y * p.d.y + p.d.z * p.d.z);
                        assert_eq!(p.inv_r, inverse_sqrt(p.r2));
                        assert_eq!(p.r, p.r2 * p.inv_r);
                        pairs.push(p.j);
                    });
                    assert_eq!(pairs, filtered, "particle {i}, filter {wide:?}");
                }
                filtered.sort();
                assert_eq!(filtered, brute, "particle {i}");
                let close = 0.5 * grid.cell_size.min_element() - 2.0 * skin;
                if close > 0.0 {
                    for wide in Filter::ALL {
                        grid.set_filter(wide);
                        let mut near = Vec::new();
                        grid.for_each_close_neighbour(i, &moved, close * close, |j, _, _| near.push(j));
                        near.sort();
                        let brute: Vec<usize> = (0..moved.len()).filter(|&j| j != i && moved[j].distance(moved[i]) < close).collect();
                        assert_eq!(near, brute, "particle {i}, filter {wide:?}");
                    }
                }
            }
        }
    }

    /// With a periodic y axis the grid finds every pair within re of each other's nearest image,
    /// with d the distance to that image, in the same order with either filter.
    #[test]
    fn periodic_search_matches_brute_force_with_images() {
        let re = 0.021;
        let skin = 0.003;
        let mut rnd = lcg(11);
        let (lo, hi) = (DVec3::new(0.0, -0.03, 0.0), DVec3::new(0.2, 0.052, 0.1));
        let period = hi.y - lo.y;
        let mut pts: Vec<DVec3> = (0..2500).map(|_| lo + (hi - lo) * DVec3::new(rnd(), rnd(), rnd())).collect();
        // A dense cluster across the period's ends: hundreds of neighbours, many seen through the
        // wrap, so that the pair path's batches fill up within a row and also end where a row
        // scanned from another y comes.
        pts.extend((0..400).map(|_| {
            let mut p = DVec3::new(0.1, lo.y - 0.005, 0.05) + 0.01 * DVec3::new(rnd(), rnd(), rnd());
            if p.y < lo.y {
                p.y += period;
            }
            p
        }));
        let image = |d: DVec3| {
            let mut d = d;
            if d.y > 0.5 * period {
                d.y -= period;
            } else if d.y < -0.5 * period {
                d.y += period;
            }
            d
        };
        for per_reach in [[1, 1, 1], [3, 1, 1], [2, 2, 2], [3, 3, 1]] {
            let reach = re + 2.0 * skin;
            let Some(mut grid) = CellGrid::new_periodic_y(lo, hi, reach, skin, per_reach) else {
                // 0.082 m holds 2 m + 1 cells of reach / m only up to m = 2.
                assert!(per_reach[1] == 3 && period < 7.0 * reach / 3.0);
                continue;
            };
            let cells: Vec<u32> = pts.iter().map(|p| grid.cell_of(*p)).collect();
            // Ids against the input order, so the sort within cells has work to do.
            let ids: Vec<u32> = (0..pts.len() as u32).rev().collect();
            let mut perm = Vec::new();
            grid.sort(&cells, &ids, &mut perm);
            let sorted_ids: Vec<u32> = perm.iter().map(|&o| ids[o as usize]).collect();
            assert!(grid.ids_ordered(&sorted_ids));
            assert_eq!(perm.len(), pts.len());
            // Moved by up to the skin, some across the period's ends (not wrapped until the next sort).
            let moved: Vec<DVec3> =
                perm.iter().map(|&o| pts[o as usize] + skin * 0.999 * (DVec3::new(rnd(), rnd(), rnd()) * 2.0 - 1.0).normalize()).collect();
            grid.refresh_positions(&moved);
            let mut wrapped_pairs = 0;
            for i in 0..moved.len() {
                let brute: Vec<usize> = (0..moved.len()).filter(|&j| j != i && image(moved[j] - moved[i]).length() < re).collect();
                let mut found = Vec::new();
                grid.for_each_neighbour(i, &moved, re * re, |j, d, _| {
                    assert!((d - image(moved[j] - moved[i])).length() < 1e-12, "particle {i}, {j}: {d}");
                    wrapped_pairs += (d.y - (moved[j] - moved[i]).y).abs().gt(&1e-9) as usize;
                    found.push(j);
                });
                for wide in Filter::ALL {
                    grid.set_filter(wide);
                    let mut pairs = Vec::new();
                    let mut ds = Vec::new();
                    grid.for_each_pair(i, &moved, re * re, |p| {
                        pairs.push(p.j);
                        ds.push(p.d);
                    });
                    assert_eq!(pairs, found, "particle {i}, filter {wide:?}");
                    let mut again = Vec::new();
                    grid.for_each_neighbour(i, &moved, re * re, |_, d, _| again.push(d));
                    assert_eq!(ds, again, "particle {i}, filter {wide:?}: the same distance bits");
                }
                found.sort();
                assert_eq!(found, brute, "particle {i}, cells per reach {per_reach:?}");
                let close = 0.5 * grid.cell_size.min_element() - 2.0 * skin;
                if close > 0.0 {
                    let mut near = Vec::new();
                    grid.for_each_close_neighbour(i, &moved, close * close, |j, _, _| near.push(j));
                    near.sort();
                    let brute: Vec<usize> = (0..moved.len()).filter(|&j| j != i && image(moved[j] - moved[i]).length() < close).collect();
                    assert_eq!(near, brute, "particle {i}");
                }
            }
            assert!(wrapped_pairs > 100, "{wrapped_pairs} pairs across the period's ends");
            // The point query (the instruments'): every particle within a radius of a point,
            // through the seam, each once, seen at its nearest image; points on and off the seam,
            // some outside the period.
            let mut seen_across = 0;
            for k in 0..200 {
                let x = DVec3::new(lo.x + 0.2 * rnd(), lo.y - 0.01 + (period + 0.02) * rnd(), lo.z + 0.1 * rnd());
                let radius = if k % 2 == 0 { re } else { 0.5 * re };
                let mut found = Vec::new();
                grid.for_each_near_point(x, radius, skin, &moved, |j, at| {
                    assert!((at - x - image(moved[j] - x)).length() < 1e-12, "point {x}, particle {j} seen at {at}");
                    seen_across += (at.y != moved[j].y) as usize;
                    found.push(j);
                });
                let n = found.len();
                found.sort();
                found.dedup();
                assert_eq!(found.len(), n, "point {x}: a particle seen twice");
                let brute: Vec<usize> = (0..moved.len()).filter(|&j| image(moved[j] - x).length() <= radius).collect();
                assert_eq!(found, brute, "point {x}, radius {radius}, cells per reach {per_reach:?}");
            }
            assert!(seen_across > 20, "{seen_across} particles seen across the seam");
        }
        // Too narrow a period is refused.
        assert!(
            CellGrid::new_periodic_y(lo, DVec3::new(0.2, -0.03 + 2.5 * (re + 2.0 * skin), 0.1), re + 2.0 * skin, skin, [1, 1, 1]).is_none()
        );
        // Wrapping brings positions into the period.
        let grid = CellGrid::new_periodic_y(lo, hi, re + 2.0 * skin, skin, [1, 1, 1]).unwrap();
        for y in [-0.031, 0.0521, 0.01, -0.03, 0.052 - 1e-17] {
            let w = grid.wrap(DVec3::new(0.1, y, 0.05));
            assert!(w.y >= lo.y && w.y < hi.y && grid.cell_of(w) != OUTSIDE, "{y} -> {}", w.y);
        }
    }

    #[test]
    fn particles_outside_are_dropped_and_cells_are_sorted_by_id() {
        let mut grid = CellGrid::new(DVec3::ZERO, DVec3::ONE, 0.5, 0.0, [1, 1, 1]);
        let pts = [DVec3::splat(0.1), DVec3::splat(2.0), DVec3::splat(0.2), DVec3::splat(-0.1), DVec3::splat(0.9), DVec3::splat(0.15)];
        let cells: Vec<u32> = pts.iter().map(|p| grid.cell_of(*p)).collect();
        assert_eq!(cells[1], OUTSIDE);
        assert_eq!(cells[3], OUTSIDE);
        let mut perm = Vec::new();
        grid.sort(&cells, &[0, 1, 2, 3, 4, 5], &mut perm);
        assert_eq!(perm, vec![0, 2, 5, 4]);
        // The same cells with other ids: within the first cell by id, whatever the input order.
        grid.sort(&cells, &[7, 1, 3, 0, 2, 5], &mut perm);
        assert_eq!(perm, vec![2, 5, 0, 4]);
        assert!(grid.ids_ordered(&[3, 5, 7, 2]));
        assert!(!grid.ids_ordered(&[7, 3, 5, 2]));
    }
}
