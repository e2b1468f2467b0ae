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
//! grid, reset every call) a small open-addressing hash table is keyed by the linear
//! cell index. Cell indices are computed in parallel, voxel ids are assigned in one
//! sequential pass (that order defines the numbering), and the voxel buffer is filled
//! in parallel; the output does not depend on the thread count.

use rayon::prelude::*;

use crate::buffers::buffer;
use crate::error::{Error, Result};
use crate::threads;

/// Linear cell index of a dropped point.
const DROPPED: u64 = u64::MAX;

/// A voxel grid over a point-cloud range (axes x, y, z).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct VoxelGrid {
    voxel_size: [f32; 3],
    min: [f32; 3],
    /// Cells per axis as the exact integer-valued float spconv compares against.
    size_f: [f32; 3],
    size: [u64; 3],
}

impl VoxelGrid {
    /// Grid of `voxel_size = (vx, vy, vz)` over `range = (x_min, y_min, z_min, x_max, y_max, z_max)`.
    pub fn new(voxel_size: [f32; 3], range: [f32; 6]) -> Result<Self> {
        if !voxel_size.iter().all(|v| v.is_finite() && *v > 0.0) {
            return Err(Error::invalid("voxel_size", format!("expected 3 finite values > 0, got {voxel_size:?}")));
        }
        if !range.iter().all(|v| v.is_finite()) || (0..3).any(|k| range[k] >= range[k + 3]) {
            return Err(Error::invalid(
                "point_cloud_range",
                format!("expected finite (x_min, y_min, z_min, x_max, y_max, z_max) with min < max, got {range:?}"),
            ));
        }
        let mut size_f = [0.0f32; 3];
        let mut size = [0u64; 3];
        for k in 0..3 {
            size_f[k] = ((range[k + 3] - range[k]) / voxel_size[k]).round();
            if size_f[k] > i32::MAX as f32 / 2.0 {
                return Err(Error::invalid("voxel_size", format!("grid of {} cells along axis {k} is too large", size_f[k])));
            }
            size[k] = size_f[k] as u64;
        }
        if size[0].checked_mul(size[1]).and_then(|c| c.checked_mul(size[2])).is_none_or(|c| c == u64::MAX) {
            return Err(Error::invalid("voxel_size", format!("grid of {size:?} cells has too many cells")));
        }
        Ok(VoxelGrid { voxel_size, min: [range[0], range[1], range[2]], size_f, size })
    }

    /// Cells per axis `(nx, ny, nz)`.
    pub fn size(&self) -> [u64; 3] {
        self.size
    }

    /// Cell `(x, y, z)` of a point, `None` when it is dropped.
    #[inline]
    pub fn cell(&self, p: &[f32]) -> Option<[u32; 3]> {
        let (c, inside) = self.cell_unchecked(p);
        inside.then_some(c)
    }

    /// Cell of a point (garbage when outside) and whether it is inside, without branches
    /// (a third of a LiDAR sweep can lie outside the range, in no predictable order).
    #[inline]
    fn cell_unchecked(&self, p: &[f32]) -> ([u32; 3], bool) {
        let mut c = [0u32; 3];
        let mut inside = true;
        for k in 0..3 {
            let v = (p[k] - self.min[k]) / self.voxel_size[k];
            // floor(v) in [0, n) <=> v in [0, n) for integer n; NaN fails both tests.
            // For v >= 0 truncation is floor, which avoids a libm call (`as` saturates).
            inside &= (v >= 0.0) & (v < self.size_f[k]);
            c[k] = v as u32;
        }
        (c, inside)
    }

    /// Linear cell index `(z * ny + y) * nx + x`, or [`DROPPED`].
    #[inline]
    fn key(&self, p: &[f32]) -> u64 {
        let ([x, y, z], inside) = self.cell_unchecked(p);
        let key = (z as u64 * self.size[1] + y as u64) * self.size[0] + x as u64;
        if inside {
            key
        } else {
            DROPPED
        }
    }

    /// Number of cells `nx * ny * nz` (checked to be < `u64::MAX` by [`VoxelGrid::new`]).
    fn cells(&self) -> u64 {
        self.size[0] * self.size[1] * self.size[2]
    }
}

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

/// A map from linear cell index to voxel id (open addressing, linear probing,
/// load factor <= 1/2).
trait CellMap {
    fn with_capacity(capacity: usize) -> Self;
    /// Prefetches the slot where `key` starts probing.
    fn prefetch(&self, key: u64);
    /// The voxel of `key`, or a new one from `next()` when the key is absent
    /// (`None` from `next` leaves the key absent).
    fn get_or_insert(&mut self, key: u64, next: impl FnOnce() -> Option<u32>) -> Option<u32>;
}

fn slots_for(capacity: usize) -> (usize, u32) {
    let slots = (2 * capacity).next_power_of_two().max(16);
    (slots, 64 - slots.trailing_zeros())
}

#[inline]
fn home(key: u64, shift: u32) -> usize {
    (key.wrapping_mul(0x9E37_79B9_7F4A_7C15) >> shift) as usize
}

#[inline]
fn prefetch_read<T>(p: *const T) {
    #[cfg(target_arch = "x86_64")]
    // SAFETY: a prefetch is a hint; it never faults, whatever the address.
    unsafe {
        std::arch::x86_64::_mm_prefetch(p as *const i8, std::arch::x86_64::_MM_HINT_T0)
    }
    #[cfg(not(target_arch = "x86_64"))]
    let _ = p;
}

/// Grids of fewer than 2^32 - 1 cells: key and voxel id share one `u64` slot, so
/// a lookup touches one cache line.
struct PackedMap {
    slots: Vec<u64>,
    shift: u32,
}

const EMPTY: u64 = u64::MAX;

impl CellMap for PackedMap {
    fn with_capacity(capacity: usize) -> Self {
        let (n, shift) = slots_for(capacity);
        PackedMap { slots: vec![EMPTY; n], shift }
    }

    #[inline]
    fn prefetch(&self, key: u64) {
        prefetch_read(self.slots.as_ptr().wrapping_add(home(key, self.shift)));
    }

    #[inline]
    fn get_or_insert(&mut self, key: u64, next: impl FnOnce() -> Option<u32>) -> Option<u32> {
        let mask = self.slots.len() - 1;
        let mut i = home(key, self.shift);
        loop {
            let s = self.slots[i];
            if s == EMPTY {
                let v = next()?;
                self.slots[i] = (key << 32) | v as u64;
                return Some(v);
            }
            if s >> 32 == key {
                return Some(s as u32);
            }
            i = (i + 1) & mask;
        }
    }
}

/// Any grid: 64-bit keys beside 32-bit voxel ids.
struct WideMap {
    keys: Vec<u64>,
    values: Vec<u32>,
    shift: u32,
}

impl CellMap for WideMap {
    fn with_capacity(capacity: usize) -> Self {
        let (n, shift) = slots_for(capacity);
        WideMap { keys: vec![DROPPED; n], values: vec![0; n], shift }
    }

    #[inline]
    fn prefetch(&self, key: u64) {
        prefetch_read(self.keys.as_ptr().wrapping_add(home(key, self.shift)));
    }

    #[inline]
    fn get_or_insert(&mut self, key: u64, next: impl FnOnce() -> Option<u32>) -> Option<u32> {
        let mask = self.keys.len() - 1;
        let mut i = home(key, self.shift);
        loop {
            let k = self.keys[i];
            if k == key {
                return Some(self.values[i]);
            }
            if k == DROPPED {
                let v = next()?;
                self.keys[i] = key;
                self.values[i] = v;
                return Some(v);
            }
            i = (i + 1) & mask;
        }
    }
}

/// Per voxel, in order of first point, a record `[count, point index x max_points]`
/// (count and slots share cache lines; slot 0 is the voxel's first point).
struct Assignment {
    num_voxels: usize,
    records: Vec<u32>,
}

/// Voxels per parallel job of the fill, and how many voxels ahead their point rows are prefetched.
const FILL_CHUNK: usize = 2048;
const FILL_PREFETCH: usize = 8;

/// How far ahead of the current point the hash slot is prefetched.
const PREFETCH_DISTANCE: usize = 16;

/// The sequential pass: input order defines voxel ids and slot order.
fn assign<M: CellMap>(keys: &[u64], max_points: usize, max_voxels: usize) -> Result<Assignment> {
    let stride = 1 + max_points;
    let mut map = M::with_capacity(max_voxels);
    let mut num_voxels = 0usize;
    // Room for every voxel that may open, so the loop never reallocates.
    let room = max_voxels.checked_mul(stride).ok_or_else(|| Error::invalid("max_points_per_voxel", "too large"))?;
    let mut records: Vec<u32> = buffer(room, "max_points_per_voxel")?;
    let (mut last_key, mut last_voxel) = (DROPPED, 0usize);
    for (i, &key) in keys.iter().enumerate() {
        if let Some(&ahead) = keys.get(i + PREFETCH_DISTANCE) {
            if ahead != DROPPED {
                map.prefetch(ahead);
            }
        }
        if key == DROPPED {
            continue;
        }
        let voxel = if key == last_key {
            last_voxel
        } else {
            let found = map.get_or_insert(key, || (num_voxels < max_voxels).then_some(num_voxels as u32));
            let Some(v) = found else { continue };
            let v = v as usize;
            if v == num_voxels {
                num_voxels += 1;
                records.resize(records.len() + stride, 0);
            }
            (last_key, last_voxel) = (key, v);
            v
        };
        let record = &mut records[voxel * stride..(voxel + 1) * stride];
        let c = record[0] as usize;
        if c < max_points {
            record[1 + c] = i as u32;
            record[0] += 1;
        }
    }
    Ok(Assignment { num_voxels, records })
}

fn check_points(points: &[f32], num_features: usize) -> Result<usize> {
    if num_features < 3 {
        return Err(Error::invalid("points", format!("expected at least 3 feature columns (x, y, z), got {num_features}")));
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

/// Linear cell index of every point (parallel; [`DROPPED`] for dropped points).
fn cell_keys(points: &[f32], num_features: usize, grid: &VoxelGrid) -> Result<Vec<u64>> {
    let n = points.len() / num_features;
    let mut keys: Vec<u64> = buffer(n, "points")?;
    keys.resize(n, 0);
    keys.par_chunks_mut(4096).zip(points.par_chunks(4096 * num_features)).for_each(|(k, p)| {
        // Blocks of 8 points, axis by axis, so the divisions vectorise.
        let mut kb = k.chunks_exact_mut(8);
        let mut pb = p.chunks_exact(8 * num_features);
        for (kk, pp) in (&mut kb).zip(&mut pb) {
            let mut inside = [true; 8];
            let mut key = [0u64; 8];
            for axis in (0..3).rev() {
                let mut v = [0f32; 8];
                for j in 0..8 {
                    v[j] = (pp[j * num_features + axis] - grid.min[axis]) / grid.voxel_size[axis];
                }
                for j in 0..8 {
                    inside[j] &= (v[j] >= 0.0) & (v[j] < grid.size_f[axis]);
                    key[j] = key[j] * grid.size[axis] + v[j] as u32 as u64;
                }
            }
            for j in 0..8 {
                kk[j] = if inside[j] { key[j] } else { DROPPED };
            }
        }
        for (key, row) in kb.into_remainder().iter_mut().zip(pb.remainder().chunks_exact(num_features)) {
            *key = grid.key(row);
        }
    });
    Ok(keys)
}

/// Hard voxelisation of `points` (row-major `(N, num_features)`, x y z first).
///
/// `max_points >= 1` slots per voxel, at most `max_voxels` voxels (0 gives none).
pub fn voxelize(points: &[f32], num_features: usize, grid: &VoxelGrid, max_points: usize, max_voxels: usize) -> Result<Voxels> {
    let n = check_points(points, num_features)?;
    if max_points == 0 {
        return Err(Error::invalid("max_points_per_voxel", "expected a value >= 1, got 0"));
    }
    // Never more voxels than points, nor more points in a voxel than points.
    let max_voxels = max_voxels.min(n);
    let slots = max_points.min(n.max(1));
    threads::install(|| {
        let keys = cell_keys(points, num_features, grid)?;
        let Assignment { num_voxels: m, records } = if grid.cells() < EMPTY >> 32 {
            assign::<PackedMap>(&keys, slots, max_voxels)?
        } else {
            assign::<WideMap>(&keys, slots, max_voxels)?
        };
        // Parallel fill: each voxel writes its points, zeros and cell (every value
        // written once; no separate zeroing pass).
        let too_large = || Error::invalid("max_points_per_voxel", "the voxel buffer does not fit in memory");
        let stride = max_points.checked_mul(num_features).ok_or_else(too_large)?;
        let mut voxels: Vec<f32> = buffer(m.checked_mul(stride).ok_or_else(too_large)?, "max_points_per_voxel")?;
        let mut coords = vec![0i32; m * 3];
        let record_len = 1 + slots;
        voxels.spare_capacity_mut()[..m * stride]
            .par_chunks_mut(stride * FILL_CHUNK)
            .zip(coords.par_chunks_mut(3 * FILL_CHUNK))
            .zip(records.par_chunks(record_len * FILL_CHUNK))
            .for_each(|((dst, cells), records)| {
                let voxels = dst.chunks_mut(stride).zip(cells.chunks_exact_mut(3)).zip(records.chunks_exact(record_len));
                for (v, ((dst, cell), record)) in voxels.enumerate() {
                    // The rows of a voxel lie anywhere in `points` (one per sweep): fetch ahead.
                    if let Some(ahead) = records.get((v + FILL_PREFETCH) * record_len..(v + FILL_PREFETCH + 1) * record_len) {
                        for &i in &ahead[1..1 + ahead[0] as usize] {
                            prefetch_read(points.as_ptr().wrapping_add(i as usize * num_features));
                        }
                    }
                    let c = record[0] as usize;
                    let (filled, empty) = dst.split_at_mut(c * num_features);
                    for (out, &i) in filled.chunks_exact_mut(num_features).zip(&record[1..]) {
                        let row = &points[i as usize * num_features..(i as usize + 1) * num_features];
                        for (o, &x) in out.iter_mut().zip(row) {
                            o.write(x);
                        }
                    }
                    for o in empty {
                        o.write(0.0);
                    }
                    let first = record[1] as usize;
                    let ([x, y, z], _) = grid.cell_unchecked(&points[first * num_features..(first + 1) * num_features]);
                    cell.copy_from_slice(&[z as i32, y as i32, x as i32]);
                }
            });
        // SAFETY: the loop above wrote all m * stride values.
        unsafe { voxels.set_len(m * stride) };
        let num_points = records.chunks_exact(1 + slots).map(|r| r[0] as i32).collect();
        Ok(Voxels { voxels, coords, num_points })
    })
}

/// Cell `(z, y, x)` of every point, row-major `(N, 3)`, `-1` rows for dropped points.
pub fn dynamic_voxelize(points: &[f32], num_features: usize, grid: &VoxelGrid) -> Result<Vec<i32>> {
    let n = check_points(points, num_features)?;
    let mut out = vec![-1i32; n * 3];
    threads::install(|| {
        out.par_chunks_mut(3 * 4096).zip(points.par_chunks(4096 * num_features)).for_each(|(o, p)| {
            for (dst, row) in o.chunks_exact_mut(3).zip(p.chunks_exact(num_features)) {
                let ([x, y, z], inside) = grid.cell_unchecked(row);
                let keep = -(inside as i32); // all ones when inside
                dst.copy_from_slice(&[(z as i32 & keep) | !keep, (y as i32 & keep) | !keep, (x as i32 & keep) | !keep]);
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

    proptest! {
        #[test]
        fn matches_reference(
            pts in prop::collection::vec(-2.5f32..2.5, 0..600),
            max_points in 1usize..4,
            max_voxels in 0usize..40,
            threads_n in 1usize..4,
        ) {
            let f = 3;
            let pts = &pts[..pts.len() / f * f];
            let grid = VoxelGrid::new(VS, R).unwrap();
            threads::set_num_threads(threads_n).unwrap();
            let got = voxelize(pts, f, &grid, max_points, max_voxels).unwrap();
            prop_assert_eq!(&got, &reference(pts, f, VS, R, max_points, max_voxels));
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
