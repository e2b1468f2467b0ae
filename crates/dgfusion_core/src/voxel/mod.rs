//! Hard and dynamic voxelisation with the semantics of spconv 2.x `PointToVoxel` (CPU).
//!
//! Rules (all in `f32`, exactly as spconv computes them):
//! - grid size per axis `round((max - min) / voxel_size)` (half away from zero);
//! - a point's cell is `floor((p - min) / voxel_size)`; a point is dropped when any
//!   index is `< 0` or `>= grid size` (non-finite x, y or z therefore drop too);
//! - voxels are numbered in the order of their first point; once `max_voxels`
//!   exist, points that would open a new voxel are dropped while later points still
//!   fill existing voxels; a voxel keeps its first `max_points` points in input order;
//!   empty slots are zero.
//!
//! Instead of spconv's dense grid of cell -> voxel ids (332 MB for a nuScenes-sized
//! grid) a small open-addressing hash table is keyed by the cell; grids of up to 2^21
//! keys (pillars: 540 x 540) get a dense table of `u32`, which needs no hashing or
//! probing and is emptied slot by slot after use. The passes:
//! 1. cell keys of all points, in parallel and in vector lanes;
//! 2. one sequential pass assigns voxel ids and member slots in input order (that
//!    order defines the numbering), counting members in the map's slots;
//! 3. the member rows are copied out voxel by voxel (CSR order), reading the points
//!    in input order;
//! 4. the voxel buffer is filled in parallel from those contiguous rows, blocks
//!    assembled in cache and streamed to memory with non-temporal stores.
//!
//! The output does not depend on the thread count. The working memory of passes 1-3
//! (about 10 MB for a 300,000-point sweep, and up to 8 MB of dense table) is kept
//! between calls.
//!
//! Modules: `grid` (the grid and pass 1), `cell_map` (the maps of pass 2),
//! `fill` (pass 4); the passes are put together here.

use rayon::prelude::*;

use crate::buffers::recycled;
use crate::error::{Error, Result};
use crate::simd::{self, Isa, Kernel, Path, Site};
use crate::threads;

/// Calls `$f::<F>` with the column count as a constant for the common widths (so row
/// loops unroll and vectorise), or `$f::<0>` (the width read at run time).
macro_rules! by_width {
    ($f:ident, $num_features:expr, $($arg:expr),*) => {
        match $num_features {
            3 => $f::<3>($($arg),*),
            4 => $f::<4>($($arg),*),
            5 => $f::<5>($($arg),*),
            _ => $f::<0>($($arg),*),
        }
    };
}

/// The column count: `F`, or `f` when `F == 0`.
#[inline(always)]
fn width<const F: usize>(f: usize) -> usize {
    if F == 0 {
        f
    } else {
        F
    }
}

mod cell_map;
mod fill;
mod grid;

use cell_map::{CellMap, DenseMap, PackedMap, Place, WideMap};
use fill::{fill_chunk, FILL_CHUNK};
pub use grid::VoxelGrid;
use grid::{cell_keys, DROPPED};

/// Output of [`voxelize`]: `num_voxels` voxels of `max_points` slots of `num_features`.
#[derive(Debug, Clone, PartialEq)]
pub struct Voxels {
    /// `(num_voxels, max_points, num_features)` row-major, zero in empty slots.
    pub voxels: Vec<f32>,
    /// `(num_voxels, 3)` cell indices `(z, y, x)`.
    pub coords: Vec<i32>,
    /// `(num_voxels,)` points stored per voxel (`<= max_points`).
    pub num_points: Vec<i32>,
}

impl Voxels {
    pub fn num_voxels(&self) -> usize {
        self.num_points.len()
    }
}

/// Working memory of [`voxelize`], kept between calls: its pages stay mapped, so a
/// call neither faults them in again nor zeroes them.
#[derive(Default)]
pub(super) struct Scratch {
    /// Per point: its cell key, then (after [`assign`]) its [`Place`], [`DROPPED`] for
    /// points no voxel keeps.
    keys: Vec<u64>,
    /// Hash table of the cell map.
    table: Vec<u64>,
    /// Table of a [`DenseMap`], all empty between calls.
    dense: Vec<u32>,
    /// Per voxel, in order of first point: its cell key and the row where its members
    /// start in `rows` (one more entry: the end).
    voxel_keys: Vec<u64>,
    offsets: Vec<u32>,
    /// The point rows of all voxels, voxel after voxel, each in input order, then a
    /// voxel's length of padding (the fill reads whole voxel lengths).
    rows: Vec<f32>,
}

/// One cached [`Scratch`]; concurrent calls beyond the first use fresh ones. The lock
/// is only tried, never waited for: a process forked while another thread held it
/// (a DataLoader worker) must not block on it.
static SCRATCH: std::sync::Mutex<Option<Scratch>> = std::sync::Mutex::new(None);

fn take_scratch() -> Scratch {
    SCRATCH.try_lock().ok().and_then(|mut s| s.take()).unwrap_or_default()
}

fn return_scratch(scratch: Scratch) {
    if let Ok(mut s) = SCRATCH.try_lock() {
        *s = Some(scratch);
    }
}

/// Sets `v` to `len` values, keeping old ones (callers overwrite what they read) and the
/// capacity, so a reused vector is not written again.
fn set_len<T: Copy + Default>(v: &mut Vec<T>, len: usize, argument: &'static str) -> Result<()> {
    v.try_reserve(len.saturating_sub(v.len())).map_err(|_| Error::invalid(argument, "the working memory does not fit in memory"))?;
    v.resize(len, T::default());
    Ok(())
}

/// The sequential pass ([`cell_map::assign_loop`]) on `path`, then the voxels' member
/// offsets in `offsets`; returns the number of voxels and how places are packed.
/// Compiled for BMI2 on the x86 paths: the shifts of a [`PackedMap`] by its run-time
/// field widths then take one instruction instead of three.
fn assign<M: CellMap>(
    path: Path,
    keys: &mut [u64],
    map: M,
    voxel_keys: &mut Vec<u64>,
    offsets: &mut Vec<u32>,
    max_voxels: usize,
) -> Result<(usize, Place)> {
    simd::dispatch(path, Assign { keys, map, voxel_keys, offsets, max_voxels })
}

struct Assign<'a, M> {
    keys: &'a mut [u64],
    map: M,
    voxel_keys: &'a mut Vec<u64>,
    offsets: &'a mut Vec<u32>,
    max_voxels: usize,
}

impl<M: CellMap> Kernel for Assign<'_, M> {
    type Output = Result<(usize, Place)>;
    const SITE: Site = Site::VoxelAssign;

    #[inline(always)]
    fn run<S: Isa>(self, isa: S) -> Self::Output {
        let Assign { keys, mut map, voxel_keys, offsets, max_voxels } = self;
        // Allocated before the map is touched: nothing may fail between its first `add`
        // and `counts`, which leaves a dense map empty for the next call.
        set_len(voxel_keys, max_voxels + 1, "max_voxels")?;
        set_len(offsets, max_voxels + 2, "max_voxels")?;
        let place = map.place();
        let num_voxels = map.assign(isa, keys, voxel_keys, max_voxels);
        voxel_keys.truncate(num_voxels);
        // Counts of voxels 0..num_voxels at offsets[1..], then the sink entry.
        map.counts(voxel_keys, &mut offsets[1..num_voxels + 2]);
        offsets.truncate(num_voxels + 1);
        offsets[0] = 0;
        let mut total = 0;
        for o in offsets.iter_mut() {
            total += *o;
            *o = total;
        }
        Ok((num_voxels, place))
    }
}

/// Copies each kept point's row to its place in `rows`: voxel after voxel, members in
/// input order. The points are read in order (streamed, unlike the voxel-order reads of
/// a list of member indices: 5-10 % faster when other work has flushed the caches).
///
/// `rows` gets `pad` more values at its end, so the fill may read a voxel's stride of
/// values from the start of any voxel's rows.
fn gather_rows<const F: usize>(s: &mut Scratch, place: Place, points: &[f32], num_features: usize, pad: usize) -> Result<()> {
    let f = width::<F>(num_features);
    let Scratch { keys, offsets, rows, .. } = s;
    let total = *offsets.last().unwrap_or(&0) as usize;
    set_len(rows, total * f + pad, "points")?;
    for (&d, row) in keys.iter().zip(points.chunks_exact(f)) {
        if d != DROPPED {
            let (voxel, slot) = place.split(d);
            let at = (offsets[voxel] as usize + slot) * f;
            rows[at..at + f].copy_from_slice(row);
        }
    }
    Ok(())
}

fn check_points(points: &[f32], num_features: usize) -> Result<usize> {
    if num_features < 3 {
        return Err(Error::invalid("points", format!("expected at least 3 feature columns (x, y, z), got {num_features}")));
    }
    // Rows are processed in chunks of 4096: a chunk's byte size must not wrap (an empty
    // array may have any column count).
    if num_features.checked_mul(4096 * 4).is_none_or(|b| b > isize::MAX as usize) {
        return Err(Error::invalid("points", format!("{num_features} feature columns are too many")));
    }
    if !points.len().is_multiple_of(num_features) {
        return Err(Error::invalid("points", format!("buffer of {} values is not a multiple of {num_features} columns", points.len())));
    }
    let n = points.len() / num_features;
    if n >= u32::MAX as usize {
        return Err(Error::invalid("points", format!("at most {} points are supported, got {n}", u32::MAX - 1)));
    }
    Ok(n)
}

/// Hard voxelisation of `points` (row-major `(N, num_features)`, x y z first).
///
/// `max_points >= 1` slots per voxel, at most `max_voxels` voxels (0 gives none).
/// The voxel buffer may be a recycled one; hand it back with
/// [`recycle`](crate::buffers::recycle) when done to spare the next call fresh pages.
pub fn voxelize(points: &[f32], num_features: usize, grid: &VoxelGrid, max_points: usize, max_voxels: usize) -> Result<Voxels> {
    voxelize_on(simd::path(), points, num_features, grid, max_points, max_voxels)
}

/// [`voxelize`] with its kernels on `path` (see [`crate::simd`]).
pub fn voxelize_on(
    path: Path,
    points: &[f32],
    num_features: usize,
    grid: &VoxelGrid,
    max_points: usize,
    max_voxels: usize,
) -> Result<Voxels> {
    voxelize_with(path, None, points, num_features, grid, max_points, max_voxels)
}

/// The cell maps, fastest first: [`DenseMap`] for grids of few cells (pillars), else a
/// hash table, [`PackedMap`] where key, id and count share a `u64`.
#[derive(Debug, Clone, Copy, PartialEq)]
enum MapKind {
    Dense,
    Packed,
    Wide,
}

impl MapKind {
    fn fits(self, key_bits: u32, max_voxels: usize, slots: usize) -> bool {
        match self {
            MapKind::Dense => DenseMap::fits(key_bits, max_voxels, slots),
            MapKind::Packed => PackedMap::fits(key_bits, max_voxels, slots),
            MapKind::Wide => true,
        }
    }
}

/// [`voxelize_on`] with the cell map `map` (the first that fits when `None`, or when
/// `map` does not fit).
fn voxelize_with(
    path: Path,
    map: Option<MapKind>,
    points: &[f32],
    num_features: usize,
    grid: &VoxelGrid,
    max_points: usize,
    max_voxels: usize,
) -> Result<Voxels> {
    let n = check_points(points, num_features)?;
    if max_points == 0 {
        return Err(Error::invalid("max_points_per_voxel", "expected a value >= 1, got 0"));
    }
    // Never more voxels than points, nor more points in a voxel than points.
    let max_voxels = max_voxels.min(n);
    let slots = max_points.min(n.max(1));
    let too_large = || Error::invalid("max_points_per_voxel", "the voxel buffer does not fit in memory");
    // The fill splits the buffer into FILL_CHUNK voxels a job: that size must not wrap either.
    let stride = max_points.checked_mul(num_features).filter(|s| s.checked_mul(FILL_CHUNK).is_some()).ok_or_else(too_large)?;
    let fits = |m: &MapKind| m.fits(grid.key_bits, max_voxels, slots);
    let map = map.filter(fits).or_else(|| [MapKind::Dense, MapKind::Packed, MapKind::Wide].into_iter().find(fits)).unwrap_or(MapKind::Wide);
    let mut s = take_scratch();
    let out = threads::install(|| {
        set_len(&mut s.keys, n, "points")?;
        cell_keys(path, &mut s.keys, points, num_features, grid);
        let Scratch { keys, table, dense, voxel_keys, offsets, .. } = &mut s;
        let (m, place) = match map {
            MapKind::Dense => assign(path, keys, DenseMap::over(dense, grid.key_bits, max_voxels, slots), voxel_keys, offsets, max_voxels)?,
            MapKind::Packed => assign(path, keys, PackedMap::new(table, max_voxels, slots), voxel_keys, offsets, max_voxels)?,
            MapKind::Wide => assign(path, keys, WideMap::new(table, max_voxels, slots), voxel_keys, offsets, max_voxels)?,
        };
        // Allocated first: then the rows' padding (one voxel) fits too.
        let mut voxels: Vec<f32> = recycled(m.checked_mul(stride).ok_or_else(too_large)?, "max_points_per_voxel")?;
        by_width!(gather_rows, num_features, &mut s, place, points, num_features, if m > 0 { stride } else { 0 })?;
        // Parallel fill: every value written once, no separate zeroing pass.
        let mut coords = vec![0i32; m * 3];
        let s = &s;
        voxels.spare_capacity_mut()[..m * stride]
            .par_chunks_mut(stride * FILL_CHUNK)
            .zip(coords.par_chunks_mut(3 * FILL_CHUNK))
            .enumerate()
            .for_each(|(c, (dst, cells))| fill_chunk(path, dst, cells, c * FILL_CHUNK, s, num_features, grid));
        // SAFETY: the loop above wrote all m * stride values.
        unsafe { voxels.set_len(m * stride) };
        let num_points = s.offsets.windows(2).map(|w| (w[1] - w[0]) as i32).collect();
        Ok(Voxels { voxels, coords, num_points })
    });
    return_scratch(s);
    out
}

/// Cell `(z, y, x)` of every point, row-major `(N, 3)`, `-1` rows for dropped points.
pub fn dynamic_voxelize(points: &[f32], num_features: usize, grid: &VoxelGrid) -> Result<Vec<i32>> {
    dynamic_voxelize_on(simd::path(), points, num_features, grid)
}

/// [`dynamic_voxelize`] with its kernel on `path`.
pub fn dynamic_voxelize_on(path: Path, points: &[f32], num_features: usize, grid: &VoxelGrid) -> Result<Vec<i32>> {
    let n = check_points(points, num_features)?;
    let mut keys = vec![0u64; n];
    let mut out = vec![-1i32; n * 3];
    threads::install(|| {
        cell_keys(path, &mut keys, points, num_features, grid);
        out.par_chunks_mut(3 * 4096).zip(keys.par_chunks(4096)).for_each(|(o, k)| {
            for (dst, &key) in o.chunks_exact_mut(3).zip(k) {
                if key != DROPPED {
                    dst.copy_from_slice(&grid.cell_of_key(key));
                }
            }
        })
    });
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;
    use std::collections::HashMap;

    /// spconv's loop, written plainly with a std HashMap.
    fn reference(points: &[f32], f: usize, vs: [f32; 3], r: [f32; 6], max_points: usize, max_voxels: usize) -> Voxels {
        let size: Vec<i64> = (0..3).map(|k| ((r[k + 3] - r[k]) / vs[k]).round() as i64).collect();
        let mut ids: HashMap<[i64; 3], usize> = HashMap::new();
        let mut out = Voxels { voxels: vec![], coords: vec![], num_points: vec![] };
        'points: for row in points.chunks_exact(f) {
            let mut c = [0i64; 3];
            for k in 0..3 {
                let v = ((row[k] - r[k]) / vs[k]).floor();
                if v.is_nan() || v < 0.0 || v as i64 >= size[k] {
                    continue 'points;
                }
                c[k] = v as i64;
            }
            let id = match ids.get(&c) {
                Some(&id) => id,
                None if ids.len() < max_voxels => {
                    ids.insert(c, ids.len());
                    out.coords.extend([c[2] as i32, c[1] as i32, c[0] as i32]);
                    out.num_points.push(0);
                    out.voxels.extend(std::iter::repeat_n(0.0, max_points * f));
                    ids.len() - 1
                }
                None => continue,
            };
            let n = out.num_points[id] as usize;
            if n < max_points {
                out.voxels[(id * max_points + n) * f..(id * max_points + n + 1) * f].copy_from_slice(row);
                out.num_points[id] += 1;
            }
        }
        out
    }

    const VS: [f32; 3] = [0.5, 0.5, 1.0];
    const R: [f32; 6] = [-2.0, -2.0, -1.0, 2.0, 2.0, 1.0];

    #[test]
    fn hand_computed() {
        let pts = [
            0.1,
            0.1,
            0.1,
            1.0, // cell (x4, y4, z1)
            -1.9,
            1.9,
            -0.9,
            2.0, // cell (0, 7, 0)
            0.2,
            0.3,
            0.4,
            3.0, // same voxel as the first
            2.0,
            0.0,
            0.0,
            4.0, // x == max: dropped
            f32::NAN,
            0.0,
            0.0,
            5.0, // non-finite: dropped
            0.4,
            0.4,
            0.9,
            6.0, // third point of voxel 0: over the cap of 2
        ];
        let grid = VoxelGrid::new(VS, R).unwrap();
        assert_eq!(grid.size(), [8, 8, 2]);
        let v = voxelize(&pts, 4, &grid, 2, 10).unwrap();
        assert_eq!(v.coords, vec![1, 4, 4, 0, 7, 0]);
        assert_eq!(v.num_points, vec![2, 1]);
        assert_eq!(&v.voxels[0..8], &pts[0..4].iter().chain(&pts[8..12]).copied().collect::<Vec<_>>()[..]);
        assert_eq!(&v.voxels[8..12], &pts[4..8]);
        assert_eq!(&v.voxels[12..16], &[0.0; 4]);
        // max_voxels = 1: the second voxel is never opened, later points still fill the first.
        let one = voxelize(&pts, 4, &grid, 3, 1).unwrap();
        assert_eq!(one.num_points, vec![3]);
        let d = dynamic_voxelize(&pts, 4, &grid).unwrap();
        assert_eq!(d, vec![1, 4, 4, 0, 7, 0, 1, 4, 4, -1, -1, -1, -1, -1, -1, 1, 4, 4]);
    }

    #[test]
    fn bad_arguments() {
        assert!(VoxelGrid::new([0.0, 1.0, 1.0], R).is_err());
        assert!(VoxelGrid::new(VS, [0.0, 0.0, 0.0, 1.0, -1.0, 1.0]).is_err());
        let grid = VoxelGrid::new(VS, R).unwrap();
        assert!(voxelize(&[0.0; 4], 2, &grid, 1, 1).is_err());
        assert!(voxelize(&[0.0; 5], 4, &grid, 1, 1).is_err());
        assert!(voxelize(&[0.0; 4], 4, &grid, 0, 1).is_err());
        assert_eq!(voxelize(&[], 4, &grid, 5, 5).unwrap().num_voxels(), 0);
    }

    #[test]
    fn an_axis_of_no_cells_drops_every_point() {
        // round(0.4 / 1) = 0 cells along x (spconv's rule): no point has a cell, and the
        // clamp stays at index 0 instead of going below it.
        let grid = VoxelGrid::new([1.0; 3], [0.0, 0.0, 0.0, 0.4, 10.0, 10.0]).unwrap();
        assert_eq!(grid.size(), [0, 10, 10]);
        assert_eq!(grid.top, [0.0, 9.0, 9.0]);
        let pts: Vec<f32> = (0..40).map(|i| (i % 4) as f32 * 0.1).collect();
        assert_eq!(voxelize(&pts, 4, &grid, 5, 5).unwrap().num_voxels(), 0);
        assert!(dynamic_voxelize(&pts, 4, &grid).unwrap().iter().all(|&c| c == -1));
        assert_eq!(grid.cell(&[0.2, 1.0, 1.0]), None);
    }

    /// Deterministic uniform floats in `[lo, hi)` (a 64-bit LCG).
    fn uniform(n: usize, lo: f32, hi: f32, seed: u64) -> Vec<f32> {
        let mut x = seed;
        (0..n)
            .map(|_| {
                x = x.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
                lo + (hi - lo) * ((x >> 40) as f32 / (1u64 << 24) as f32)
            })
            .collect()
    }

    #[test]
    fn many_voxels_over_several_fill_jobs() {
        // ~20k voxels: more than FILL_CHUNK, so the fill splits into jobs and blocks.
        let (vs, f) = ([0.02, 0.02, 0.02], 4);
        let mut pts = uniform(16_000 * f, -2.2, 2.2, 7);
        pts.extend_from_within(..6_000 * f); // second members for some voxels
        for threads_n in [1, 2] {
            threads::set_num_threads(threads_n).unwrap();
            let grid = VoxelGrid::new(vs, R).unwrap();
            for (max_points, max_voxels) in [(2, 100_000), (1, 5_000), (3, 9_000)] {
                let got = voxelize(&pts, f, &grid, max_points, max_voxels).unwrap();
                assert_eq!(got, reference(&pts, f, vs, R, max_points, max_voxels));
            }
        }
    }

    #[test]
    fn every_path_agrees_with_the_generic_one() {
        // Widths 3-5 (constant-width kernels) and 7 (run-time width); packed and wide maps;
        // a range so that a third of the points drop; not a whole number of key blocks.
        for f in [3, 4, 5, 7] {
            let pts = uniform(20_001 * f, -3.0, 3.0, f as u64);
            for vs in [[0.05, 0.05, 0.1], [4.0 / (1 << 20) as f32; 3]] {
                let grid = VoxelGrid::new(vs, R).unwrap();
                let generic = (
                    voxelize_on(Path::Generic, &pts, f, &grid, 3, 5_000).unwrap(),
                    dynamic_voxelize_on(Path::Generic, &pts, f, &grid).unwrap(),
                );
                assert_eq!(generic.0, reference(&pts, f, vs, R, 3, 5_000));
                for path in simd::available() {
                    let got = (voxelize_on(path, &pts, f, &grid, 3, 5_000).unwrap(), dynamic_voxelize_on(path, &pts, f, &grid).unwrap());
                    assert!(got == generic, "{path}, width {f}, voxel {vs:?}");
                }
            }
        }
    }

    #[test]
    fn every_cell_map_agrees_with_the_reference() {
        // Grids of 19-bit keys take every map, on every path; calls in turn share (and
        // must leave clean) the dense table.
        let f = 4;
        let pts = uniform(12_001 * f, -2.5, 2.5, 3);
        for (vs, max_points, max_voxels) in [([0.05, 0.05, 0.1], 3, 5_000), ([0.1, 0.1, 0.2], 2, 100_000), ([0.5, 0.5, 1.0], 40, 7)] {
            let grid = VoxelGrid::new(vs, R).unwrap();
            let want = reference(&pts, f, vs, R, max_points, max_voxels);
            for path in simd::available() {
                for map in [MapKind::Dense, MapKind::Packed, MapKind::Wide, MapKind::Dense] {
                    assert!(map.fits(grid.key_bits, max_voxels, max_points));
                    let got = voxelize_with(path, Some(map), &pts, f, &grid, max_points, max_voxels).unwrap();
                    assert!(got == want, "{path}, {map:?}, voxel {vs:?}");
                }
            }
        }
        // Keys of 22 bits and more take a hash table.
        let grid = VoxelGrid::new([0.01, 0.01, 0.1], R).unwrap();
        assert!(!MapKind::Dense.fits(grid.key_bits, 10, 10) && MapKind::Packed.fits(grid.key_bits, 10, 10));
    }

    #[test]
    fn voxels_longer_than_a_fill_block() {
        // 3000 slots of 5 floats: a voxel longer than its members' rows and the rows after them.
        let (vs, f) = ([0.5, 0.5, 1.0], 5);
        let pts = uniform(2_500 * f, -2.2, 2.2, 11);
        for threads_n in [1, 2] {
            threads::set_num_threads(threads_n).unwrap();
            let grid = VoxelGrid::new(vs, R).unwrap();
            for max_voxels in [3, 200] {
                let got = voxelize(&pts, f, &grid, 3_000, max_voxels).unwrap();
                assert_eq!(got, reference(&pts, f, vs, R, 3_000, max_voxels));
            }
        }
    }

    proptest! {
        #[test]
        fn keys_split_into_their_cells(nx in 1u32..5000, ny in 1u32..5000, nz in 1u32..64, t in (0.0f32..1.0, 0.0f32..1.0, 0.0f32..1.0)) {
            let grid = VoxelGrid::new([1.0; 3], [0.0, 0.0, 0.0, nx as f32, ny as f32, nz as f32]).unwrap();
            let cell = [(t.0 * nx as f32) as u32 % nx, (t.1 * ny as f32) as u32 % ny, (t.2 * nz as f32) as u32 % nz];
            let key = grid.key(&[cell[0] as f32 + 0.5, cell[1] as f32 + 0.5, cell[2] as f32 + 0.5]);
            prop_assert!(key < 1 << 63);
            prop_assert_eq!(grid.cell_of_key(key), [cell[2] as i32, cell[1] as i32, cell[0] as i32]);
        }

        #[test]
        fn wide_keys_match_reference(
            pts in prop::collection::vec(-2.5f32..2.5, 30..300),
            max_points in 1usize..4,
            max_voxels in 8usize..40,
        ) {
            // 2^20 cells per axis: keys of 60 bits, too wide to share a slot with id and count.
            let vs = [4.0 / (1 << 20) as f32; 3];
            let r = [-2.0, -2.0, -2.0, 2.0, 2.0, 2.0];
            let pts: Vec<f32> = pts[..pts.len() / 3 * 3].repeat(2);
            let grid = VoxelGrid::new(vs, r).unwrap();
            prop_assert!(!PackedMap::fits(grid.key_bits, max_voxels.min(pts.len() / 3), max_points.min(pts.len() / 3)));
            prop_assert_eq!(voxelize(&pts, 3, &grid, max_points, max_voxels).unwrap(), reference(&pts, 3, vs, r, max_points, max_voxels));
        }

        #[test]
        fn matches_reference(
            pts in prop::collection::vec(-2.5f32..2.5, 0..600),
            f in 3usize..7,
            max_points in 1usize..4,
            max_voxels in 0usize..40,
            threads_n in 1usize..4,
        ) {
            let pts = &pts[..pts.len() / f * f];
            let grid = VoxelGrid::new(VS, R).unwrap();
            threads::set_num_threads(threads_n).unwrap();
            let got = voxelize(pts, f, &grid, max_points, max_voxels).unwrap();
            prop_assert_eq!(&got, &reference(pts, f, VS, R, max_points, max_voxels));
            for path in simd::available() {
                prop_assert_eq!(&voxelize_on(path, pts, f, &grid, max_points, max_voxels).unwrap(), &got, "{}", path);
            }
            prop_assert!(got.num_voxels() <= max_voxels);
            prop_assert!(got.num_points.iter().all(|&c| c >= 1 && c as usize <= max_points));
            let d = dynamic_voxelize(pts, f, &grid).unwrap();
            for (row, c) in pts.chunks_exact(f).zip(d.chunks_exact(3)) {
                let cell: Vec<f32> = (0..3).map(|k| ((row[k] - R[k]) / VS[k]).floor()).collect();
                let inside = (0..3).all(|k| cell[k] >= 0.0 && cell[k] < grid.size()[k] as f32);
                let want = if inside { [cell[2] as i32, cell[1] as i32, cell[0] as i32] } else { [-1; 3] };
                prop_assert_eq!(c, &want[..]);
            }
        }
    }
}
