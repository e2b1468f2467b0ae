//! The voxel grid and the cell key of every point (pass 1).

use rayon::prelude::*;

use super::width;
use crate::error::{Error, Result};
use crate::simd::{self, Isa, Kernel, Path, Site};

/// Cell key of a dropped point (keys use at most 63 bits, so no cell has this key).
pub(super) const DROPPED: u64 = u64::MAX;

/// A voxel grid over a point-cloud range (axes x, y, z).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct VoxelGrid {
    voxel_size: [f32; 3],
    min: [f32; 3],
    /// Cells per axis as the exact integer-valued float spconv compares against.
    size_f: [f32; 3],
    /// The largest cell index per axis as a float, the clamp of out-of-range points (0 for
    /// an axis of no cells, whose points all drop).
    pub(super) top: [f32; 3],
    size: [u64; 3],
    /// Bit offset of each axis in a cell key (see [`VoxelGrid::key`]).
    shift: [u32; 3],
    /// Bits a cell key spans.
    pub(super) key_bits: u32,
}

/// Bits needed for the values `0..n`.
pub(super) fn bits_below(n: u64) -> u32 {
    u64::BITS - n.saturating_sub(1).leading_zeros()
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
        let bits = size.map(bits_below);
        let shift = [0, bits[0], bits[0] + bits[1]];
        let key_bits = shift[2] + bits[2];
        if key_bits > 63 {
            return Err(Error::invalid("voxel_size", format!("grid of {size:?} cells has too many cells (2^{key_bits})")));
        }
        let top = size_f.map(|n| (n - 1.0).max(0.0));
        Ok(VoxelGrid { voxel_size, min: [range[0], range[1], range[2]], size_f, top, size, shift, key_bits })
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

    /// Cell of a point (clamped into the grid when outside) and whether it is inside,
    /// without branches (a third of a LiDAR sweep can lie outside the range, in no
    /// predictable order).
    #[inline(always)]
    fn cell_unchecked(&self, p: &[f32]) -> ([u32; 3], bool) {
        let mut c = [0u32; 3];
        let mut inside = true;
        for k in 0..3 {
            let v = (p[k] - self.min[k]) / self.voxel_size[k];
            // floor(v) in [0, n) <=> v in [0, n) for integer n; NaN fails both tests.
            inside &= (v >= 0.0) & (v < self.size_f[k]);
            // For v >= 0 truncation is floor. The clamp (NaN goes to 0) keeps the
            // conversion in range, so it needs no saturation code and vectorises.
            let clamped = v.max(0.0).min(self.top[k]);
            // SAFETY: `clamped` is a finite float in [0, max(n - 1, 0)] with n < 2^30.
            c[k] = unsafe { clamped.to_int_unchecked::<u32>() };
        }
        (c, inside)
    }

    /// Cell key `x | y << bx | z << (bx + by)` (`bx`, `by` the bits of `nx - 1`, `ny - 1`),
    /// or [`DROPPED`]: unique per cell and split into the cell by shifts alone.
    #[inline(always)]
    pub(super) fn key(&self, p: &[f32]) -> u64 {
        let ([x, y, z], inside) = self.cell_unchecked(p);
        let key = x as u64 | (y as u64) << self.shift[1] | (z as u64) << self.shift[2];
        if inside {
            key
        } else {
            DROPPED
        }
    }

    /// Cell `(z, y, x)` of a key made by [`VoxelGrid::key`].
    #[inline]
    pub(super) fn cell_of_key(&self, key: u64) -> [i32; 3] {
        let mask = |k: usize| (1u64 << (self.shift.get(k + 1).copied().unwrap_or(self.key_bits) - self.shift[k])) - 1;
        [2, 1, 0].map(|k| ((key >> self.shift[k]) & mask(k)) as i32)
    }
}

/// Points per block of the key kernel: the divisions of a block run in vector lanes.
const KEY_LANES: usize = 16;

/// Cell keys of the rows of `points` ([`DROPPED`] for dropped points), axis by axis
/// over blocks of [`KEY_LANES`] points, in the vector lanes of the path it runs on.
struct CellKeys<'a, const F: usize> {
    keys: &'a mut [u64],
    points: &'a [f32],
    num_features: usize,
    grid: &'a VoxelGrid,
}

impl<const F: usize> Kernel for CellKeys<'_, F> {
    type Output = ();
    const SITE: Site = Site::VoxelCellKeys;
    /// The AVX-512 build took 2.5-3.3x the time of the AVX2 one on Zen 4 (1.4-1.9 ms
    /// against 0.43-0.58 for 300,000 points, with blocks of 8 lanes too): LLVM gathers
    /// the strided coordinates there.
    const MAX_PATH: Path = Path::Avx2;

    #[inline(always)]
    fn run<S: Isa>(self, _: S) {
        let CellKeys { keys, points, num_features, grid } = self;
        let f = width::<F>(num_features);
        let mut kb = keys.chunks_exact_mut(KEY_LANES);
        let mut pb = points.chunks_exact(KEY_LANES * f);
        for (k, p) in (&mut kb).zip(&mut pb) {
            let mut inside = [true; KEY_LANES];
            let mut key = [0u64; KEY_LANES];
            for axis in 0..3 {
                let mut v = [0f32; KEY_LANES];
                for j in 0..KEY_LANES {
                    v[j] = (p[j * f + axis] - grid.min[axis]) / grid.voxel_size[axis];
                }
                for j in 0..KEY_LANES {
                    inside[j] &= (v[j] >= 0.0) & (v[j] < grid.size_f[axis]);
                    let clamped = v[j].max(0.0).min(grid.top[axis]);
                    // SAFETY: as in `cell_unchecked` (and below 2^30, so a signed
                    // conversion, the one every path has in vector form, is exact).
                    key[j] |= (unsafe { clamped.to_int_unchecked::<i32>() } as u32 as u64) << grid.shift[axis];
                }
            }
            for j in 0..KEY_LANES {
                k[j] = if inside[j] { key[j] } else { DROPPED };
            }
        }
        for (key, row) in kb.into_remainder().iter_mut().zip(pb.remainder().chunks_exact(f)) {
            *key = grid.key(row);
        }
    }
}

fn keys_into<const F: usize>(path: Path, keys: &mut [u64], points: &[f32], num_features: usize, grid: &VoxelGrid) {
    simd::dispatch(path, CellKeys::<F> { keys, points, num_features, grid });
}

/// Cell key of every point (parallel; [`DROPPED`] for dropped points), on `path`.
pub(super) fn cell_keys(path: Path, keys: &mut [u64], points: &[f32], num_features: usize, grid: &VoxelGrid) {
    keys.par_chunks_mut(4096).zip(points.par_chunks(4096 * num_features)).for_each(|(k, p)| {
        by_width!(keys_into, num_features, path, k, p, num_features, grid);
    });
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cell_keys_of_every_path_are_the_scalar_keys() {
        // Coordinates on and around the range's edges and non-finite ones, in rows of 3-7
        // columns and counts that leave partial blocks and several parallel chunks.
        let grid = VoxelGrid::new([0.1, 0.2, 0.5], [-3.0, -2.0, -1.0, 3.0, 2.0, 1.0]).unwrap();
        #[rustfmt::skip]
        let special =
            [f32::NAN, f32::INFINITY, f32::NEG_INFINITY, -0.0, 0.0, -3.0, 3.0, 2.9999998, -3.0000002, 1e30, -1e30, 1.0, -1.0, 0.05, 2.0, -2.0];
        let mut state = 7u64;
        let mut next = || {
            state = state.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            state >> 33
        };
        for f in [3, 4, 5, 7] {
            for n in [0, 1, 7, 8, 9, 16, 17, 37, 100, 4100] {
                let points: Vec<f32> = (0..n * f)
                    .map(|_| if next() % 3 == 0 { special[next() as usize % special.len()] } else { (next() % 8000) as f32 / 1000.0 - 4.0 })
                    .collect();
                let want: Vec<u64> = points.chunks_exact(f).map(|row| grid.key(row)).collect();
                for path in simd::available() {
                    let mut keys = vec![0u64; n];
                    cell_keys(path, &mut keys, &points, f, &grid);
                    assert_eq!(keys, want, "{path}, {f} columns, {n} rows");
                }
            }
        }
    }

    #[test]
    fn grid_limits() {
        // 2^21 + 1 cells per axis need 22 key bits each: 66 > 63.
        let n = (1u32 << 21) as f32 + 1.0;
        assert!(VoxelGrid::new([1.0; 3], [0.0, 0.0, 0.0, n, n, n]).is_err());
        assert!(VoxelGrid::new([1.0; 3], [0.0, 0.0, 0.0, n, n, 1.0]).is_ok());
        assert_eq!(bits_below(1), 0);
        assert_eq!(bits_below(2), 1);
        assert_eq!(bits_below(1024), 10);
        assert_eq!(bits_below(1025), 11);
    }
}
