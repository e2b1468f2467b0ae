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
        Ok(VoxelGrid { voxel_size, min: [range[0], range[1], range[2]], size_f, size })
    }

    /// Cells per axis `(nx, ny, nz)`.
    pub fn size(&self) -> [u64; 3] {
        self.size
    }

    /// Cell `(x, y, z)` of a point, `None` when it is dropped.
    #[inline]
    pub fn cell(&self, p: &[f32]) -> Option<[u32; 3]> {
        let mut c = [0u32; 3];
        for k in 0..3 {
            let v = (p[k] - self.min[k]) / self.voxel_size[k];
            // floor(v) in [0, n) <=> v in [0, n) for integer n; NaN fails both tests.
            // For v >= 0 truncation is floor, which avoids a libm call.
            if !(v >= 0.0 && v < self.size_f[k]) {
                return None;
            }
            c[k] = v as u32;
        }
        Some(c)
    }

    /// Linear cell index `(z * ny + y) * nx + x`, or [`DROPPED`].
    #[inline]
    fn key(&self, p: &[f32]) -> u64 {
        match self.cell(p) {
            Some([x, y, z]) => (z as u64 * self.size[1] + y as u64) * self.size[0] + x as u64,
            None => DROPPED,
        }
    }

    /// `(z, y, x)` of a linear cell index.
    #[inline]
    fn zyx(&self, key: u64) -> [i32; 3] {
        let x = key % self.size[0];
        let rest = key / self.size[0];
        [(rest / self.size[1]) as i32, (rest % self.size[1]) as i32, x as i32]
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

/// Open-addressing (linear probing) map from linear cell index to voxel id.
struct CellMap {
    keys: Vec<u64>,
    values: Vec<u32>,
    shift: u32,
    mask: usize,
}

impl CellMap {
    /// A map for up to `capacity` entries at load factor <= 1/2.
    fn with_capacity(capacity: usize) -> Self {
        let slots = (2 * capacity).next_power_of_two().max(16);
        CellMap { keys: vec![DROPPED; slots], values: vec![0; slots], shift: 64 - slots.trailing_zeros(), mask: slots - 1 }
    }

    /// The voxel of `key`, or a new one from `next()` when the key is absent
    /// (`None` from `next` leaves the key absent).
    #[inline]
    fn get_or_insert(&mut self, key: u64, next: impl FnOnce() -> Option<u32>) -> Option<u32> {
        let mut slot = (key.wrapping_mul(0x9E37_79B9_7F4A_7C15) >> self.shift) as usize;
        loop {
            let k = self.keys[slot];
            if k == key {
                return Some(self.values[slot]);
            }
            if k == DROPPED {
                let v = next()?;
                self.keys[slot] = key;
                self.values[slot] = v;
                return Some(v);
            }
            slot = (slot + 1) & self.mask;
        }
    }
}

fn check_points(points: &[f32], num_features: usize) -> Result<usize> {
    if num_features < 3 {
        return Err(Error::invalid("points", format!("expected at least 3 feature columns (x, y, z), got {num_features}")));
    }
    if points.len() % num_features != 0 {
        return Err(Error::invalid("points", format!("buffer of {} values is not a multiple of {num_features} columns", points.len())));
    }
    let n = points.len() / num_features;
    if n >= u32::MAX as usize {
        return Err(Error::invalid("points", format!("at most {} points are supported, got {n}", u32::MAX - 1)));
    }
    Ok(n)
}

/// Linear cell index of every point (parallel; [`DROPPED`] for dropped points).
fn cell_keys(points: &[f32], num_features: usize, grid: &VoxelGrid) -> Vec<u64> {
    let mut keys = vec![0u64; points.len() / num_features];
    keys.par_chunks_mut(4096).zip(points.par_chunks(4096 * num_features)).for_each(|(k, p)| {
        for (key, row) in k.iter_mut().zip(p.chunks_exact(num_features)) {
            *key = grid.key(row);
        }
    });
    keys
}

/// Hard voxelisation of `points` (row-major `(N, num_features)`, x y z first).
///
/// `max_points >= 1` slots per voxel, at most `max_voxels` voxels (0 gives none).
pub fn voxelize(points: &[f32], num_features: usize, grid: &VoxelGrid, max_points: usize, max_voxels: usize) -> Result<Voxels> {
    let n = check_points(points, num_features)?;
    if max_points == 0 {
        return Err(Error::invalid("max_points_per_voxel", "expected a value >= 1, got 0"));
    }
    let max_voxels = max_voxels.min(n); // never more voxels than points
    threads::install(|| {
        let keys = cell_keys(points, num_features, grid);

        // Sequential pass: the input order defines voxel ids and slot order.
        let mut map = CellMap::with_capacity(max_voxels);
        let mut first_key: Vec<u64> = Vec::new();
        let mut count: Vec<u32> = Vec::new();
        let mut source: Vec<u32> = Vec::new(); // (num_voxels, max_points) point index per slot
        let (mut last_key, mut last_voxel) = (DROPPED, 0u32);
        for (i, &key) in keys.iter().enumerate() {
            if key == DROPPED {
                continue;
            }
            let voxel = if key == last_key {
                last_voxel
            } else {
                let opened = first_key.len();
                let found = map.get_or_insert(key, || (opened < max_voxels).then_some(opened as u32));
                let Some(v) = found else { continue };
                if v as usize == opened {
                    first_key.push(key);
                    count.push(0);
                    source.resize(source.len() + max_points, 0);
                }
                (last_key, last_voxel) = (key, v);
                v
            };
            let c = &mut count[voxel as usize];
            if (*c as usize) < max_points {
                source[voxel as usize * max_points + *c as usize] = i as u32;
                *c += 1;
            }
        }

        // Parallel fill: each voxel copies its own points; the rest stays zero.
        let m = first_key.len();
        let stride = max_points * num_features;
        let mut voxels = vec![0.0f32; m * stride];
        voxels.par_chunks_mut(stride).zip(source.par_chunks(max_points)).zip(count.par_iter()).for_each(
            |((dst, src), &c)| {
                for (slot, &i) in src[..c as usize].iter().enumerate() {
                    let row = &points[i as usize * num_features..(i as usize + 1) * num_features];
                    dst[slot * num_features..(slot + 1) * num_features].copy_from_slice(row);
                }
            },
        );
        let coords: Vec<i32> = first_key.par_iter().flat_map_iter(|&k| grid.zyx(k)).collect();
        let num_points = count.iter().map(|&c| c as i32).collect();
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
                if let Some([x, y, z]) = grid.cell(row) {
                    dst.copy_from_slice(&[z as i32, y as i32, x as i32]);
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
                if !(v >= 0.0) || v as i64 >= size[k] {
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
                    out.voxels.extend(std::iter::repeat(0.0).take(max_points * f));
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
            0.1, 0.1, 0.1, 1.0, // cell (x4, y4, z1)
            -1.9, 1.9, -0.9, 2.0, // cell (0, 7, 0)
            0.2, 0.3, 0.4, 3.0, // same voxel as the first
            2.0, 0.0, 0.0, 4.0, // x == max: dropped
            f32::NAN, 0.0, 0.0, 5.0, // non-finite: dropped
            0.4, 0.4, 0.9, 6.0, // third point of voxel 0: over the cap of 2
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
